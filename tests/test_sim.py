"""Simulator behaviour: contact law, torque pipeline, divergence handling, bad input."""

import math

import numpy as np
import pytest

from viscobal_env import kernels as k
from viscobal_env.config import COULOMB_PRESETS, SimConfig, parse_stiffness
from viscobal_env.errors import ConfigError, DimensionError, SimulationDiverged
from viscobal_env.robot import reference_configuration
from viscobal_env.sim import Simulator


def lifted(sim, height, foot="left"):
    """Reference posture with the base lowered onto the springs and one knee retracted."""
    q = reference_configuration()
    q[1] -= 0.5 * sim.model.mass * sim.model.gravity / sim.config.stiffness
    q[7 if foot == "left" else 5] = height  # positive knee travel lifts the foot
    return q


def test_damping_follows_the_papers_definition():
    for name, alpha, b in (("soft", 0.01, 26.83), ("medium", 0.1, 84.85), ("stiff", 1.0, 268.3)):
        cfg = SimConfig(stiffness_multiplier=parse_stiffness(name))
        assert cfg.stiffness == pytest.approx(alpha * 2e5)
        assert cfg.damping == pytest.approx(b, rel=1e-3)  # B = 2 zeta sqrt(K), no mass


def test_contact_law_at_reset():
    """f = -K d - B p' per foot, f' starts at 0; a foot above its rest height carries nothing."""
    sim = Simulator(SimConfig(stiffness_multiplier=0.1))
    q = lifted(sim, 0.02)
    v = np.zeros(7)
    v[1] = -0.05  # base moving down (base frame = world at theta = 0)
    sim.reset(q, v)
    K, B = sim.config.stiffness, sim.config.damping
    d = sim.terms.foot_pos - sim.rest_positions
    assert d[1] > 0 and sim.in_contact.tolist() == [False, True]
    np.testing.assert_array_equal(sim.f[:2], 0.0)
    assert sim.f[3] == pytest.approx(-K * d[3] - B * sim.terms.foot_vel[3])
    assert sim.f[2] == pytest.approx(-K * d[2] - B * sim.terms.foot_vel[2], abs=1e-12)
    np.testing.assert_array_equal(sim.df, 0.0)


def test_force_derivative_omits_damping():
    cfg = SimConfig(stiffness_multiplier=0.1, force_lag=False)
    sim = Simulator(cfg)
    sim.reset()
    sim.step(sim.static_torques())
    # without the lag the stored force and its derivative belong to the final state
    np.testing.assert_allclose(sim.df, -cfg.stiffness * sim.terms.foot_vel, rtol=1e-12)
    d = sim.terms.foot_pos - sim.rest_positions
    expected = -cfg.stiffness * d - cfg.damping * sim.terms.foot_vel
    np.testing.assert_allclose(sim.f, expected, rtol=1e-12)


def test_normal_force_is_never_negative():
    """A foot pulled up fast inside its spring: damping would pull, the law clips f_z to 0."""
    sim = Simulator(SimConfig(stiffness_multiplier=1.0))
    q = lifted(sim, 0.0)
    v = np.zeros(7)
    v[6] = 2.0  # left knee retracting at 2 m/s: foot moving up inside the spring
    sim.reset(q, v)
    assert sim.config.damping * sim.terms.foot_vel[1] > sim.model.mass * sim.model.gravity / 2  # B p' > K d
    assert sim.f[1] == 0.0 and sim.in_contact[0]


def test_touchdown_resets_the_tangential_anchor():
    sim = Simulator(SimConfig(stiffness_multiplier=0.1))
    q = lifted(sim, 0.02)
    v = np.zeros(7)
    v[0] = 0.2  # base drifting laterally while the left foot is in the air
    sim.reset(q, v)
    assert not sim.in_contact[0]
    tau = sim.static_torques()
    tau[3] = 0.0  # let the left knee drop
    touched = None
    for _ in range(500):
        assert sim.step(tau)
        if sim.in_contact[0]:
            touched = sim._rest[0]
            break
    assert touched is not None, "the left foot never touched down"
    assert touched != pytest.approx(sim.rest_positions[0], abs=1e-4)  # anchor moved with the foot
    assert sim._rest[1] == sim.rest_positions[1]  # the normal anchor is kept


def test_slip_saturates_tangential_force_without_moving_the_anchor():
    """Base shifted 1 mm on stiff ground: the springs ask K d = 200 N per foot, the cone allows
    mu f_z ~ 70 N; the force saturates while the anchor stays put (no kinematic sliding)."""
    cfg = SimConfig(stiffness_multiplier=1.0)
    q = lifted(Simulator(cfg), 0.0)
    q[0] += 1e-3
    sim = Simulator(cfg)
    sim.reset(q, np.zeros(7))
    for foot in range(2):
        assert sim.f[2 * foot] == pytest.approx(-cfg.friction_coefficient * sim.f[2 * foot + 1], rel=1e-12)
    sim.step(sim.static_torques())
    np.testing.assert_array_equal(sim._rest, sim.rest_positions)
    no_slip = Simulator(cfg.replace(slip=False))
    no_slip.reset(q, np.zeros(7))
    np.testing.assert_allclose(no_slip.f[[0, 2]], -cfg.stiffness * 1e-3, rtol=1e-9)


def test_torque_filter_recursion():
    """First-order Tustin filter at the sub-step rate, initialised y = u0, x_prev = 0 (1 % dip)."""
    fc = 30.0
    cfg = SimConfig(torque_filter_cutoff_hz=fc)
    sim = Simulator(cfg)
    sim.reset()
    u = np.array([1.0, -200.0, 2.0, -210.0])
    tau_f, ts = 1.0 / (2 * math.pi * fc), cfg.sub_dt
    y, x_prev = u.copy(), np.zeros(4)
    for step, command in enumerate((u, 0.5 * u)):
        sim.step(command)
        for _ in range(cfg.n_substeps):
            y = (ts * command + ts * x_prev - (ts - 2 * tau_f) * y) / (2 * tau_f + ts)
            x_prev = command.copy()
            if step == 0 and _ == 0:
                np.testing.assert_allclose(y, u * (1 - ts / (2 * tau_f + ts)), rtol=1e-12)
        np.testing.assert_allclose(sim._filter[7 + 3 : 14], y, rtol=1e-12)


@pytest.mark.parametrize("preset", ["published", "intended"])
def test_joint_coulomb_friction(preset):
    """One sub-step: the friction changes v by dt M^-1 S^T (-tau_c sign(v))."""
    values = np.array(COULOMB_PRESETS[preset])
    base = SimConfig(control_period=1e-4, n_substeps=1, force_lag=False)
    sims = {}
    for name, cfg in (("off", base), (preset, base.replace(joint_coulomb=preset))):
        sim = Simulator(cfg)
        sim.reset()
        v0 = sim.v.copy()
        terms = sim.terms.copy()
        sim.step(np.zeros(4))
        sims[name] = sim.v - v0
    expected = base.sub_dt * np.linalg.solve(terms.M, np.concatenate([np.zeros(3), -values * np.sign(v0[3:])]))
    np.testing.assert_allclose(sims[preset] - sims["off"], expected, rtol=1e-9, atol=1e-15)
    assert COULOMB_PRESETS["published"] == (4.0, 0.4, 4.0, 0.4)  # hips and knees swapped, as published


def test_push_is_a_world_frame_wrench():
    sim = Simulator(SimConfig(control_period=1e-4, n_substeps=1, force_lag=False))
    sim.reset()
    v0 = sim.v.copy()
    M = sim.terms.M.copy()
    c, s = sim.q[2], sim.q[3]
    sim.step(np.zeros(4), base_wrench=[100.0, 0.0, 0.0])
    ref = Simulator(SimConfig(control_period=1e-4, n_substeps=1, force_lag=False))
    ref.reset()
    ref.step(np.zeros(4))
    gen = np.array([c * 100.0, -s * 100.0, 0.0, 0, 0, 0, 0])
    np.testing.assert_allclose(sim.v - ref.v, sim.config.sub_dt * np.linalg.solve(M, gen), rtol=1e-9, atol=1e-15)
    assert not np.array_equal(v0, sim.v)


def test_divergence_on_force_bound_ends_cleanly():
    sim = Simulator(SimConfig(max_contact_force=240.0))
    sim.reset()
    ok = True
    for _ in range(2000):
        ok = sim.step(sim.static_torques() + np.array([0.0, -300.0, 0.0, -300.0]))
        if not ok:
            break
    assert not ok
    assert "max_contact_force" in sim.divergence_reason
    assert np.all(np.isfinite(sim.q)) and np.all(np.isfinite(sim.f))
    with pytest.raises(SimulationDiverged, match="call reset"):
        sim.step(np.zeros(4))
    sim.reset()
    assert sim.step(sim.static_torques())


def test_divergence_on_non_finite_state_keeps_last_finite_state():
    sim = Simulator()
    sim.reset()
    ok = sim.step(np.array([1e308, 1e308, -1e308, 1e308]))
    assert not ok
    assert "non-finite" in sim.divergence_reason
    for arr in (sim.q, sim.v, sim.f, sim.df, sim.report, sim.terms.buffer):
        assert np.all(np.isfinite(arr))


def test_bad_step_input():
    sim = Simulator()
    with pytest.raises(SimulationDiverged, match="never reset"):
        sim.step(np.zeros(4))
    sim.reset()
    with pytest.raises(DimensionError, match=r"tau must have shape \(4,\)"):
        sim.step(np.zeros(3))
    with pytest.raises(ValueError, match="tau must be finite"):
        sim.step(np.array([0.0, np.nan, 0.0, 0.0]))
    with pytest.raises(ValueError, match="base_wrench must be finite"):
        sim.step(np.zeros(4), base_wrench=[np.inf, 0, 0])
    assert sim.steps == 0  # refused commands do not advance the simulation
    with pytest.raises(DimensionError, match="q must have shape"):
        sim.reset(np.zeros(3), np.zeros(7))
    with pytest.raises(ValueError, match="v must be finite"):
        sim.reset(reference_configuration(), np.full(7, np.inf))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"stiffness_multiplier": 0.0}, "stiffness_multiplier must be a finite number > 0"),
        ({"stiffness_multiplier": float("nan")}, "stiffness_multiplier"),
        ({"damping_ratio": -0.1}, r"damping_ratio must be a finite number >= 0 \[-\], got -0.1"),
        ({"friction_coefficient": -1.0}, "friction_coefficient must be a finite number >= 0"),
        ({"control_period": 0.0}, r"control_period must be a finite number > 0 \[s\]"),
        ({"n_substeps": 0}, "n_substeps must be an integer >= 1, got 0"),
        ({"n_substeps": 2.5}, "n_substeps must be an integer"),
        ({"torque_filter_cutoff_hz": -30.0}, r"torque_filter_cutoff_hz must be a finite number > 0 \[Hz\]"),
        ({"joint_coulomb": "swapped"}, "joint_coulomb must be one of"),
        ({"integrator": "rk4"}, "integrator must be one of"),
        ({"joint_spring_stiffness": (1.0, 2.0)}, "joint_spring_stiffness must have 4 entries"),
        ({"max_contact_force": -1.0}, "max_contact_force"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        SimConfig(**kwargs)


def test_config_round_trip_and_unknown_keys():
    cfg = SimConfig(stiffness_multiplier=0.01, joint_coulomb="published", torque_filter_cutoff_hz=30.0)
    assert SimConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ConfigError, match="unknown SimConfig keys"):
        SimConfig.from_dict({"stiffnes": 1.0})
    with pytest.raises(ConfigError, match="stiffness must be one of"):
        parse_stiffness("squishy")


def test_coarse_substep_warns():
    with pytest.warns(UserWarning, match="raise n_substeps"):
        SimConfig(n_substeps=1)


def test_report_layout_is_consistent():
    assert k.REPORT_SIZE == k.R_SUBSTEPS + 1
    assert k.X_SCRATCH + 85 == k.STATE_SIZE


def test_the_study_initial_velocity_is_the_same_on_every_ground():
    """The contact Jacobian does not read the base height, the one coordinate alpha changes:
    the null-space projection of the start velocity is the same bits on every ground, so the
    env computes it once (``study_initial_velocity``)."""
    from viscobal_env.model import BipedModel
    from viscobal_env.sim import study_initial_configuration, study_initial_state, study_initial_velocity

    model = BipedModel()
    q_once = study_initial_configuration(model, SimConfig(stiffness_multiplier=1.0))
    v_once = study_initial_velocity(model, q_once)
    speed_once = model.terms(q_once, v_once).com_vel[0]  # the env's study CoM speed, also computed once
    for alpha in np.geomspace(1e-3, 3.0, 40):
        q, v = study_initial_state(model, SimConfig(stiffness_multiplier=float(alpha)))
        assert np.array_equal(v, v_once), alpha
        assert model.terms(q, v).com_vel[0] == speed_once
        assert np.array_equal(q, study_initial_configuration(model, SimConfig(stiffness_multiplier=float(alpha))))


def _trajectory(sim: Simulator, steps: int = 200) -> np.ndarray:
    """The state rows of ``steps`` steps from the study's start, holding the static torques of the reset."""
    sim.reset()
    tau = sim.static_torques() + np.array([1.0, -20.0, -1.0, 10.0])
    rows = []
    for _ in range(steps):
        assert sim.step(tau)
        rows.append(np.concatenate([sim.q, sim.v, sim.f, sim.df]))
    return np.array(rows)


def test_a_reconfigured_simulator_runs_the_same_bits_as_a_new_one():
    # env_core resets one simulator per robot on each episode's ground (``configure``) instead
    # of building a new one: the two must be indistinguishable, whatever ran before
    soft_filtered = SimConfig(stiffness_multiplier=0.05, damping_ratio=0.5, torque_filter_cutoff_hz=30.0)
    stiff_coulomb = SimConfig(stiffness_multiplier=0.8, friction_coefficient=0.2, joint_coulomb="published")
    reused = Simulator(stiff_coulomb)
    _trajectory(reused)
    reused.configure(soft_filtered)
    assert reused.config is soft_filtered
    with pytest.raises(SimulationDiverged, match="never reset"):
        reused.step(np.zeros(4))
    np.testing.assert_array_equal(_trajectory(reused), _trajectory(Simulator(soft_filtered)))
    reused.configure(stiff_coulomb)
    np.testing.assert_array_equal(_trajectory(reused), _trajectory(Simulator(stiff_coulomb)))
    with pytest.raises(TypeError, match="config must be a SimConfig, got dict"):
        reused.configure({"stiffness_multiplier": 0.5})
