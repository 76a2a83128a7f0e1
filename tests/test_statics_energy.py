"""Physics identities of the simulator: statics on pre-loaded springs, energy conservation."""

import numpy as np
import pytest

from viscobal_env.config import SimConfig
from viscobal_env.robot import reference_configuration
from viscobal_env.sim import Simulator, study_initial_state


def preloaded_reference(sim):
    """The reference posture lowered by m g / (2 K_z): each spring carries half the weight."""
    q = reference_configuration()
    q[1] -= 0.5 * sim.model.mass * sim.model.gravity / sim.config.stiffness
    return q


@pytest.mark.parametrize("alpha", [0.01, 0.1, 1.0])
def test_statics_on_preloaded_springs(alpha):
    sim = Simulator(SimConfig(stiffness_multiplier=alpha))
    sim.reset(preloaded_reference(sim), np.zeros(7))
    weight = sim.model.mass * sim.model.gravity
    assert sim.f[1] + sim.f[3] == pytest.approx(weight, rel=1e-3)
    tau = sim.static_torques()
    terms = sim.terms
    vdot = np.linalg.solve(terms.M, sim.model.S.T @ tau - terms.h + terms.Jc.T @ sim.f)
    np.testing.assert_allclose(terms.J_com @ vdot + terms.com_drift, 0.0, atol=1e-9)
    np.testing.assert_allclose(sim.contact_com_acceleration(), 0.0, atol=1e-9)
    com0 = sim.terms.com.copy()
    for _ in range(100):
        assert sim.step(tau)
    np.testing.assert_allclose(sim.terms.com, com0, atol=1e-9)  # equilibrium is held for 0.1 s
    np.testing.assert_allclose(sim.report[4:6], 0.0, atol=1e-6)  # reported CoM acceleration


@pytest.mark.parametrize("alpha", [0.01, 0.1, 1.0])
def test_study_initial_state(alpha):
    """The paper's start: springs carry the weight (to the 4-digit rounding of the published q0)
    and the null-space projected velocity gives the ~0.1 m/s lateral CoM push, feet still."""
    sim = Simulator(SimConfig(stiffness_multiplier=alpha))
    sim.reset()
    weight = sim.model.mass * sim.model.gravity
    # The published q0 is 8 um below the reference base height and has 0.1 mm knee offsets;
    # on stiff ground that is 3.8 N (0.83 %) more than m g.
    assert sim.f[1] + sim.f[3] == pytest.approx(weight, rel=1e-2)
    np.testing.assert_allclose(sim.terms.Jc @ sim.v, 0.0, atol=1e-12)
    assert sim.terms.com_vel[0] == pytest.approx(0.109, abs=1e-3)
    assert abs(sim.terms.com_vel[1]) < 1e-4
    np.testing.assert_array_equal(sim.df, 0.0)
    q0, _ = study_initial_state(sim.model, sim.config)
    assert q0[1] == pytest.approx(0.56963 - 0.5 * weight / sim.config.stiffness)


def energy_drift(alpha, n_substeps, integrator, force_lag, duration=1.0):
    """Max |E(t) - E(0)| / E(0) over ``duration`` with only conservative forces.

    Undamped contacts (B = 0), no slip, no friction, zero command, and passive joint springs
    whose rest posture makes the springs hold the robot at the start. E counts kinetic,
    gravitational (zero at z = 0), contact-spring and joint-spring energy.
    """
    base = SimConfig(stiffness_multiplier=alpha, damping_ratio=0.0, slip=False)
    probe = Simulator(base)
    q, v = study_initial_state(probe.model, base)
    probe.reset(q, np.zeros(7))
    k_joint = np.array([2000.0, 5.0e4, 2000.0, 5.0e4])  # [N m/rad, N/m, N m/rad, N/m]
    rest = q[4:] + probe.static_torques() / k_joint
    cfg = base.replace(
        n_substeps=n_substeps,
        integrator=integrator,
        force_lag=force_lag,
        joint_spring_stiffness=tuple(k_joint),
        joint_spring_rest=tuple(rest),
    )
    sim = Simulator(cfg)
    sim.reset(q, 0.3 * v)
    e0 = sim.total_energy()
    worst = 0.0
    for _ in range(int(round(duration / cfg.control_period))):
        assert sim.step(np.zeros(4)), sim.divergence_reason
        assert sim.in_contact.all()  # no contact transitions: the system stays conservative
        worst = max(worst, abs(sim.total_energy() - e0))
    return worst / e0


def observed_orders(drifts):
    """log2 of the drift ratio of successive halvings of the sub-step."""
    return np.log2(np.asarray(drifts[:-1]) / np.asarray(drifts[1:]))


@pytest.mark.parametrize("alpha", [0.01, 0.1])
def test_energy_published_scheme(alpha):
    substeps = [10, 20, 40, 80]
    drifts = [energy_drift(alpha, n, "published", True) for n in substeps]
    assert drifts[0] < 5e-3  # < 0.5 % over 1 s at the default sub-step
    orders = observed_orders(drifts)
    # first order asymptotically; at coarse steps on medium ground the scheme's exponential
    # energy growth (rate ~ dt) still shows, so the first halvings gain more (measured 2.1, 1.4, 1.1)
    assert np.all(orders > 0.9)
    assert 0.9 < orders[-1] < 1.3


@pytest.mark.parametrize("alpha", [0.01, 0.1, 1.0])
def test_energy_symplectic_scheme(alpha):
    substeps = [10, 20, 40, 80]
    drifts = [energy_drift(alpha, n, "symplectic", False) for n in substeps]
    assert drifts[0] < 5e-3
    np.testing.assert_allclose(observed_orders(drifts), 1.0, atol=0.05)  # first order, exactly halving


def test_published_scheme_is_unstable_on_undamped_stiff_contacts():
    """A known property of the published scheme, kept on purpose: its midpoint position update
    grows an undamped oscillator's energy at dt omega^2 / 2 per second and the one-sub-step force
    lag acts as a negative damping K dt. On stiff ground (foot mode ~380 rad/s) that outgrows
    everything at 10 sub-steps when B = 0; the paper's B = 268 N s/m dominates it."""
    assert energy_drift(1.0, 20, "published", True) > 1e-3
    assert energy_drift(1.0, 10, "symplectic", False) < 1e-6
