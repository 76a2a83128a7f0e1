"""The closed-form model against pinocchio, finite differences and the published numbers."""

import numpy as np
import pinocchio as pin
import pytest
from pinocchio_oracle import build_pinocchio_model, pinocchio_terms

from viscobal_env.errors import DimensionError
from viscobal_env.model import BipedModel
from viscobal_env.robot import PUBLISHED_TOTAL_MASS, BipedParams, reference_configuration

TERMS = ("M", "h", "Jc", "Jc_dot_v", "foot_pos", "foot_vel", "com", "com_vel", "com_drift", "J_com", "A_ang")


def random_state(rng, large=True):
    """A random state; 'large' spans full base turns, hips beyond +-90 deg and long knee travel."""
    q = reference_configuration()
    theta = rng.uniform(-np.pi, np.pi) if large else rng.uniform(-0.1, 0.1)
    q[0:2] += rng.normal(scale=0.2, size=2)
    q[2], q[3] = np.cos(theta), np.sin(theta)
    span = np.array([2.0, 0.2, 2.0, 0.2]) if large else np.array([0.2, 0.02, 0.2, 0.02])
    q[4:] = rng.uniform(-1, 1, 4) * span
    v = rng.normal(scale=2.0, size=7)
    return q, v


def asymmetric_params():
    """Every proposed offset non-zero, so that no term hides behind a zero parameter."""
    return BipedParams(
        base_com_y=0.03,
        base_com_z=0.05,
        thigh_com_y=0.01,
        shank_com_y=-0.015,
        hip_z=-0.02,
        knee_y=0.035,
        thigh_inertia=0.03,
        shank_inertia=0.012,
        base_inertia=1.3,
    )


@pytest.mark.parametrize("params", [BipedParams(), asymmetric_params()], ids=["published", "asymmetric"])
def test_matches_pinocchio_at_random_states(params, rng):
    model = BipedModel(params)
    pmodel, frames = build_pinocchio_model(params)
    worst = dict.fromkeys(TERMS + ("ang_mom", "ang_mom_drift"), 0.0)
    for i in range(60):
        q, v = random_state(rng, large=i % 3 != 0)
        ours = model.terms(q, v)
        ref = pinocchio_terms(pmodel, frames, q, v)
        for name in TERMS:
            worst[name] = max(worst[name], float(np.max(np.abs(getattr(ours, name) - ref[name]))))
        worst["ang_mom"] = max(worst["ang_mom"], abs(ours.ang_mom - ref["ang_mom"]))
        worst["ang_mom_drift"] = max(worst["ang_mom_drift"], abs(ours.ang_mom_drift - ref["ang_mom_drift"]))
    assert max(worst.values()) < 1e-9, worst
    assert model.mass == pytest.approx(pinocchio_terms(pmodel, frames, q, v)["mass"], abs=1e-12)


def test_dynamics_identity_with_rnea(rng):
    """M a + h equals pinocchio's recursive Newton-Euler inverse dynamics for random a."""
    model = BipedModel(asymmetric_params())
    pmodel, _ = build_pinocchio_model(model.params)
    data = pmodel.createData()
    for _ in range(50):
        q, v = random_state(rng)
        a = rng.normal(size=7)
        terms = model.terms(q, v)
        np.testing.assert_allclose(terms.M @ a + terms.h, pin.rnea(pmodel, data, q, v, a), rtol=0, atol=1e-9)


def test_integrate_matches_pinocchio(rng):
    model = BipedModel()
    pmodel, _ = build_pinocchio_model(model.params)
    for _ in range(50):
        q, _ = random_state(rng)
        dq = rng.normal(size=7) * np.array([0.3, 0.3, 2.0, 1, 0.1, 1, 0.1])
        np.testing.assert_allclose(model.integrate(q, dq), pin.integrate(pmodel, q, dq), rtol=0, atol=1e-12)
    q, _ = random_state(rng)
    tiny = np.full(7, 1e-9)
    np.testing.assert_allclose(model.integrate(q, tiny), pin.integrate(pmodel, q, tiny), rtol=0, atol=1e-15)


def _along(model, q, direction, eps):
    """Terms at q (+) eps * direction (constant generalised velocity, i.e. v' = 0)."""
    return model.terms(model.integrate(q, eps * direction), np.zeros(7))


def test_jacobians_by_finite_differences(rng):
    model = BipedModel(asymmetric_params())
    eps = 1e-6
    for _ in range(20):
        q, _ = random_state(rng)
        terms = model.terms(q, np.zeros(7))
        for j in range(7):
            e = np.zeros(7)
            e[j] = 1.0
            plus, minus = _along(model, q, e, eps), _along(model, q, e, -eps)
            np.testing.assert_allclose((plus.foot_pos - minus.foot_pos) / (2 * eps), terms.Jc[:, j], atol=1e-8)
            np.testing.assert_allclose((plus.com - minus.com) / (2 * eps), terms.J_com[:, j], atol=1e-8)


def test_drifts_by_finite_differences(rng):
    """Along q(t) = q (+) t v (v' = 0): p'' = Jc' v, c'' = Jcom' v, L' = dA v."""
    model = BipedModel(asymmetric_params())
    h = 1e-4
    for _ in range(20):
        q, v = random_state(rng)
        terms = model.terms(q, v)
        plus, minus = _along(model, q, v, h), _along(model, q, v, -h)
        fd_foot = (plus.foot_pos - 2 * terms.foot_pos + minus.foot_pos) / h**2
        fd_com = (plus.com - 2 * terms.com + minus.com) / h**2
        np.testing.assert_allclose(fd_foot, terms.Jc_dot_v, atol=2e-5 * (1 + np.abs(terms.Jc_dot_v).max()))
        np.testing.assert_allclose(fd_com, terms.com_drift, atol=2e-5 * (1 + np.abs(terms.com_drift).max()))
        l_plus = model.terms(model.integrate(q, h * v), v).ang_mom
        l_minus = model.terms(model.integrate(q, -h * v), v).ang_mom
        assert (l_plus - l_minus) / (2 * h) == pytest.approx(
            terms.ang_mom_drift, abs=1e-5 * (1 + abs(terms.ang_mom_drift))
        )


def test_mass_matrix_is_symmetric_positive_definite(rng):
    """M = M^T > 0, and 1/2 v'Mv is at least the CoM's share m |c'|^2 / 2 (Koenig's theorem)."""
    model = BipedModel()
    for _ in range(20):
        q, v = random_state(rng)
        M = model.terms(q, v).M
        np.testing.assert_allclose(M, M.T, atol=1e-13)
        assert np.linalg.eigvalsh(M).min() > 0
        terms = model.terms(q, v)
        assert 0.5 * v @ M @ v >= 0.5 * model.mass * terms.com_vel @ terms.com_vel - 1e-9


def test_published_numbers_at_reference_posture():
    model = BipedModel()
    terms = model.terms(reference_configuration(), np.zeros(7))
    assert model.mass == pytest.approx(PUBLISHED_TOTAL_MASS, abs=1e-9)
    assert terms.com[1] == pytest.approx(0.5302, abs=5e-4)  # controllers assume 0.53
    assert terms.com[0] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(terms.foot_pos, [0.095, 0.0, -0.095, 0.0], atol=1e-12)  # left foot is +y
    np.testing.assert_allclose(np.diag(terms.M), [47.2166, 47.2166, 1.880, 0.330, 1.748, 0.330, 1.748], atol=1e-3)
    assert terms.robot_inertia == pytest.approx(1.81, abs=0.01)
    tau = model.static_torques(reference_configuration(), [0.0, model.mass * 9.81 / 2, 0.0, model.mass * 9.81 / 2])
    np.testing.assert_allclose(tau, [0.0, -214.45, 0.0, -214.45], atol=0.01)


def test_bad_input_is_refused():
    model = BipedModel()
    with pytest.raises(DimensionError, match=r"q must have shape \(8,\)"):
        model.terms(np.zeros(7), np.zeros(7))
    q = reference_configuration()
    with pytest.raises(ValueError, match="v must be finite"):
        model.terms(q, np.full(7, np.nan))
    bad = q.copy()
    bad[2] = 2.0
    with pytest.raises(ValueError, match="norm 1"):
        model.terms(bad, np.zeros(7))
    with pytest.raises(ValueError, match="norm 1"):
        model.static_torques(bad, np.zeros(4))
    with pytest.raises(DimensionError, match=r"f must have shape \(4,\)"):
        model.static_torques(q, np.zeros(3))
    with pytest.raises(ValueError, match="base_mass must be a finite number > 0"):
        BipedParams(base_mass=-1.0)


def test_static_torques_do_not_depend_on_the_workspace_they_are_computed_in():
    # the simulator computes them in a workspace it reuses at every reset (compute_static_torques)
    model = BipedModel()
    q = reference_configuration()
    q[4], q[5] = 0.1, -0.02
    f = np.array([3.0, 120.0, -5.0, 90.0])
    dirty = model.terms(reference_configuration(), np.arange(7.0))
    np.testing.assert_array_equal(model.compute_static_torques(q, f, dirty), model.static_torques(q, f))
