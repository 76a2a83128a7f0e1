"""Controllers I: registry, QP identities, and closed-loop stability from the paper's start."""

import numpy as np
import pytest

from controllers.registry import CONTROLLERS, gain_sets, make_controller
from eval.episode import run_episode
from eval.metrics import score_run
from viscobal_env.config import SimConfig
from viscobal_env.errors import ConfigError
from viscobal_env.sensors import exact_measurement
from viscobal_env.sim import Simulator


def closed_loop(name, gain_index, alpha, duration=6.0, **options):
    sim = Simulator(SimConfig(stiffness_multiplier=alpha))
    ctrl = make_controller(name, gain_index=gain_index, alpha=alpha, model=sim.model, **options)
    traj = run_episode(sim, ctrl, duration)  # a failed QP ends the run, as a crash did in the study
    n = traj.n_steps
    return score_run(
        traj.signals["com"][:n],
        traj.signals["com_jerk"][:n],
        ctrl.com_ref,
        1e-3,
        traj.outcome == "completed",
        traj.reason,
    )


def test_registry_names_and_errors():
    assert set(CONTROLLERS) == {"tsid-rigid", "adm-ctrl", "tsid-adm", "tsid-flex-k"}
    with pytest.raises(
        ConfigError, match=r"controller must be one of \[.*\], got 'tsid_rigid' \(did you mean 'tsid-rigid'\?\)"
    ):
        make_controller("tsid_rigid")
    with pytest.raises(ConfigError, match=r"gain_index for 'adm-ctrl' must be an integer in \[0, 0\], got 3"):
        make_controller("adm-ctrl", gain_index=3)
    assert len(gain_sets("tsid-rigid", 0.01)) == 7 and len(gain_sets("adm-ctrl", 1.0)) == 1
    assert len(gain_sets("tsid-rigid", 0.05)) == 7  # an alpha outside the file is designed on the fly


def test_tsid_rigid_solution_satisfies_dynamics_and_rigid_contacts():
    sim = Simulator(SimConfig(stiffness_multiplier=0.1))
    sim.reset()
    ctrl = make_controller("tsid-rigid", gain_index=3, alpha=0.1, model=sim.model)
    meas = exact_measurement(0.0, sim.q, sim.v, sim.f, sim.df)
    ctrl.reset(meas)
    for _ in range(20):
        meas = exact_measurement(sim.time, sim.q, sim.v, sim.f, sim.df)
        tau = ctrl.compute(meas)
        x = ctrl.last_solution
        t = sim.model.terms(meas.q, meas.v)
        vdot, f = x[:7], x[7:11]
        np.testing.assert_allclose(t.M @ vdot + t.h, t.Jc.T @ f + sim.model.S.T @ tau, atol=1e-8)
        np.testing.assert_allclose(t.Jc @ vdot + t.Jc_dot_v, 0.0, atol=1e-8)
        sim.step(tau)


def test_adm_ctrl_desired_forces_respect_the_cones():
    sim = Simulator(SimConfig(stiffness_multiplier=0.1))
    sim.reset()
    ctrl = make_controller("adm-ctrl", alpha=0.1, model=sim.model)
    ctrl.reset(exact_measurement(0.0, sim.q, sim.v, sim.f, sim.df))
    for _ in range(200):
        tau = ctrl.compute(exact_measurement(sim.time, sim.q, sim.v, sim.f, sim.df))
        fd = ctrl.f_des
        for foot in range(2):
            assert abs(fd[2 * foot]) <= 0.3 * fd[2 * foot + 1] + 1e-6 and fd[2 * foot + 1] >= 10.0 - 1e-6
        sim.step(tau)
    # away from the cone, the forces carry the weight plus the feedback exactly
    assert fd[1] + fd[3] == pytest.approx(sim.model.mass * 9.81, rel=0.05)


@pytest.mark.parametrize("gain_index", range(7))
def test_tsid_rigid_is_stable_on_stiff_ground(gain_index):
    scores = closed_loop("tsid-rigid", gain_index, 1.0)
    assert scores.stable, scores.reason


@pytest.mark.parametrize("alpha", [0.01, 0.1, 1.0])
def test_adm_ctrl_is_stable_on_every_ground(alpha):
    scores = closed_loop("adm-ctrl", 0, alpha)
    assert scores.stable, scores.reason


def test_tsid_rigid_is_mostly_unstable_on_soft_ground():
    """The paper finds 1 of 7 gain sets stable; we measure 2 (the two softest, see README)."""
    stable = [closed_loop("tsid-rigid", i, 0.01).stable for i in range(7)]
    assert stable[0] and sum(stable) < 7, stable


def test_a_failing_controller_ends_the_episode_cleanly():
    sim = Simulator(SimConfig(stiffness_multiplier=0.01))
    ctrl = make_controller("tsid-rigid", gain_index=6, alpha=0.01, model=sim.model)
    traj = run_episode(sim, ctrl, 6.0)
    assert traj.outcome in ("controller-failed", "diverged") and traj.reason
    for arr in traj.signals.values():
        assert np.all(np.isfinite(arr))
