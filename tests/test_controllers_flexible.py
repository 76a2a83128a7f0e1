"""Controllers II: TSID-Adm and TSID-Flex-K, the friction-cone viability bounds, noisy sensing."""

import numpy as np
import pytest

from controllers.lqr_tuning import FLEX_K_WU, design_flex_k, expected_costs
from controllers.qp import friction_cone_rows
from controllers.registry import make_controller
from controllers.tsid_flex_k import FORCE_ACC_MAX, viability_upper_bounds
from eval.episode import run_episode
from eval.grid import estimator_for
from eval.metrics import score_run
from viscobal_env.scenarios import SCENARIOS, scenario
from viscobal_env.sim import Simulator


def closed_loop(name, gain_index, scenario_name, seed=0, duration=6.0, **sim_overrides):
    sc = scenario(scenario_name)
    sim = Simulator(sc.sim_config(**sim_overrides))
    ctrl = make_controller(name, gain_index=gain_index, alpha=sc.alpha, model=sim.model, estimator=estimator_for(sc))
    traj = run_episode(sim, ctrl, duration, sensors=sc.sensors(sim.model), rng=np.random.default_rng(seed))
    n = traj.n_steps
    scores = score_run(traj.signals["com"][:n], traj.signals["com_jerk"][:n], traj.signals["com"][0], 1e-3,
                       traj.outcome == "completed", traj.reason)  # fmt: skip
    return scores, traj, ctrl


def test_viability_bounds_keep_every_row_stoppable(rng):
    """After one horizon step at s'' = U, each row can still stop before its limit with a_max."""
    B, limit = friction_cone_rows(0.3, 10.0)
    a_max = np.abs(B @ np.ones(4)) * FORCE_ACC_MAX
    np.testing.assert_allclose(a_max, [14000, 26000, 20000] * 2)
    horizon = 1.1e-3
    for _ in range(500):
        s = limit - rng.uniform(0.0, 50.0, 6)  # strictly inside the cone
        ds = rng.normal(scale=2000.0, size=6)
        U = viability_upper_bounds(s, ds, limit, a_max, horizon)
        s_next = s + horizon * ds + 0.5 * horizon**2 * U
        ds_next = ds + horizon * U
        assert np.all(s_next <= limit + 1e-9)
        a_eff = np.maximum(a_max, np.where(ds > 0, ds**2 / (2 * (limit - s)), 0.0))
        stoppable = (ds_next <= 0) | (ds_next**2 <= 2 * a_eff * (limit - s_next) * (1 + 1e-9) + 1e-9)
        assert np.all(stoppable)


def test_viability_bounds_on_violating_rows():
    """A row past its limit and still moving out gets a limit at its stopping point (+1e-6)."""
    U = viability_upper_bounds(np.array([1.0]), np.array([100.0]), np.array([0.0]), np.array([2e4]), 1.1e-3)
    new_limit = 1.0 + 100.0**2 / (2 * 2e4) + 1e-6
    p = 2 * (new_limit - 1.0 - 1.1e-3 * 100.0) / 1.1e-3**2
    assert U[0] <= p + 1e-6
    assert U[0] < 0  # it must decelerate


def test_flex_k_peak_jerk_on_soft_ground():
    """Paper: peak CoM jerk about 7 m/s^3 for TSID-Flex-K (w_u = 1e-8) on soft contacts."""
    scores, _, _ = closed_loop("tsid-flex-k", 2, "soft")
    assert scores.stable and 5.0 <= scores.peak_jerk <= 10.0, scores


def cost_ratios(damping_ratio):
    """Realised / linear-model (state, snap) costs of TSID-Flex-K on soft noiseless ground."""
    ratios = []
    for i, w_u in enumerate(FLEX_K_WU):
        scores, traj, _ = closed_loop("tsid-flex-k", i, "soft", damping_ratio=damping_ratio)
        assert scores.stable
        x0 = (0.0, float(traj.signals["com_vel"][0, 0]), 0.0, 0.0)  # the run's own initial state (5.3)
        expected = expected_costs(design_flex_k(w_u).to_array(), x0=x0)
        ratios.append((scores.state_cost / expected["state_cost"], scores.snap_cost / expected["snap_cost"]))
    return np.array(ratios)


def test_flex_k_costs_follow_the_linear_model_on_soft_ground():
    """Within 30 % of the 4th-order linear model for >= 5 of 7 gain sets: the state cost with the
    paper's contact damping, and both costs without damping. With damping the snap cost is not:
    the force derivative the controller models (-K p') omits -B p'', which turns the step of the
    commanded snap at t = 0 into a one-sample snap impulse (B / K) s_d(0) / dt that dominates the
    RMS (README, "TSID-Flex-K against its linear model")."""
    damped = cost_ratios(0.3)
    assert np.sum(np.abs(damped[:, 0] - 1.0) <= 0.3) >= 5
    assert np.all(damped[:, 1] > 1.3)  # the documented deviation, measured 1.7 to 4.8
    undamped = cost_ratios(0.0)
    assert np.sum(np.all(np.abs(undamped - 1.0) <= 0.3, axis=1)) >= 5


@pytest.mark.parametrize("name", ["tsid-adm", "tsid-flex-k"])
@pytest.mark.parametrize("ground", ["soft", "medium"])
def test_novel_controllers_are_stable_for_every_gain_set(name, ground):
    unstable = [i for i in range(7) if not closed_loop(name, i, ground)[0].stable]
    assert unstable == []


def test_flex_k_feeds_its_force_acceleration_to_the_ekf():
    _, _, ctrl = closed_loop("tsid-flex-k", 3, "medium-noisy", duration=0.2)
    assert np.any(ctrl.last_force_acc != 0.0)
    assert ctrl.estimator.steps == 201  # the fuse-only update at reset, then one per control step


@pytest.mark.parametrize("name", ["tsid-rigid", "adm-ctrl", "tsid-adm", "tsid-flex-k"])
def test_noisy_pipeline_is_bit_identical_for_a_seed(name):
    a = closed_loop(name, 0, "medium-noisy", seed=5, duration=0.5)[1]
    b = closed_loop(name, 0, "medium-noisy", seed=5, duration=0.5)[1]
    np.testing.assert_array_equal(a.tau, b.tau)
    for key in a.signals:
        np.testing.assert_array_equal(a.signals[key], b.signals[key])


@pytest.mark.parametrize("ground", ["soft", "medium", "stiff"])
@pytest.mark.parametrize("name", ["tsid-rigid", "adm-ctrl", "tsid-adm", "tsid-flex-k"])
def test_one_noisy_run_per_controller_and_ground_completes_cleanly(name, ground):
    """The run ends in physics (completed, fell or diverged), never on the solver, never with NaN."""
    scores, traj, _ = closed_loop(name, 0, f"{ground}-noisy")
    assert traj.outcome in ("completed", "fell", "diverged"), traj.reason
    for arr in traj.signals.values():
        assert np.all(np.isfinite(arr))


def test_scenarios_switch_noise_filter_and_friction_together():
    noisy, quiet, no_coulomb = scenario("soft-noisy"), scenario("soft"), scenario("soft-noisy-no-coulomb")
    assert noisy.sim_config().torque_filter_cutoff_hz == 30.0 and noisy.sim_config().joint_coulomb == "published"
    assert quiet.sim_config().torque_filter_cutoff_hz is None and estimator_for(quiet) == "kinematic"
    assert estimator_for(no_coulomb) == "ekf" and no_coulomb.sim_config().joint_coulomb == "off"
    assert len(SCENARIOS) == 9
    with pytest.raises(ValueError, match="unknown scenario 'squishy'"):
        scenario("squishy")


@pytest.mark.parametrize("name", ["adm-ctrl", "tsid-adm", "tsid-flex-k"])
def test_ekf_tracks_forces_in_noisy_closed_loop_on_soft_ground(name):
    """Soft noisy ground, 2 s: estimates stay finite and f' is far better than the raw
    measurement (sigma 1000 N/s); f stays within a few newtons (README has the table)."""
    from eval.estimation import ekf_tracking_errors

    report = ekf_tracking_errors(name, "soft-noisy", gain_index=0 if name == "adm-ctrl" else 3)
    assert report["steps"] == 2000 and report["all_finite"], report
    assert report["rms_df"] < 200.0 and report["rms_f"] < 3.0, report
