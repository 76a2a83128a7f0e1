"""The QP layer on problem instances recorded from closed-loop runs, against dense references;
the two backends against each other in closed loop, and closed-loop determinism."""

import numpy as np
import pytest
from test_qp import _reference_qp

import controllers.qp as qp_module
from controllers.registry import make_controller
from eval.episode import run_episode
from eval.grid import estimator_for
from viscobal_env.config import SimConfig
from viscobal_env.scenarios import scenario
from viscobal_env.sensors import exact_measurement
from viscobal_env.sim import Simulator

# (ground alpha, lateral push on the base [N] during steps 100-200): the pushes drive the
# desired forces onto the friction cones and the 10 N floor, so instances cover both cases.
SCENARIOS = [(0.01, 0.0), (0.1, 150.0), (1.0, 300.0), (0.01, 80.0)]


def snapshot(qp):
    """Copies of the problem a QP object last solved, its solution and active set."""
    problem = (qp.H, qp.g, qp.C, qp.d) + ((qp.G, qp.upper) if qp.n_in else ())
    return tuple(a.copy() for a in problem), qp.x.copy(), qp.active.copy()


def record(controller, role, scenarios=SCENARIOS, steps=400, every=5, **options):
    """Run ``controller`` per scenario; snapshot its QP ``role`` after every ``every``-th step."""
    records = []
    for alpha, push in scenarios:
        sim = Simulator(SimConfig(stiffness_multiplier=alpha))
        ctrl = make_controller(controller, gain_index=0, alpha=alpha, model=sim.model, **options)
        qp = ctrl.qps[role]
        sim.reset()
        ctrl.reset(exact_measurement(0.0, sim.q, sim.v, sim.f, sim.df))
        for i in range(steps):
            tau = ctrl.compute(exact_measurement(sim.time, sim.q, sim.v, sim.f, sim.df))
            if i % every == 0:
                records.append(snapshot(qp))
            wrench = np.array([push, 0.0, 0.0]) if 100 <= i < 200 else None
            assert sim.step(tau, base_wrench=wrench)
    return records


def test_force_distribution_qps_match_the_dense_reference():
    records = record("adm-ctrl", "force distribution")
    assert len(records) >= 200
    n_active = 0
    for args, x, active in records:
        x_ref = _reference_qp(*args, tol=1e-10)
        assert np.abs(x - x_ref).max() <= 1e-6 * np.abs(x_ref).max()
        n_active += bool(np.any(active))
    assert 50 <= n_active <= len(records) - 50  # both active and inactive cones are covered


def test_tsid_equality_qps_match_a_null_space_solution():
    records = record("tsid-rigid", "inverse dynamics", scenarios=SCENARIOS[:2], steps=500, every=4)
    assert len(records) >= 200
    for (H, g, C, d), x, _ in records:
        # independent route: x = x_p + Z z with an orthonormal null-space basis Z of C
        x_p = np.linalg.lstsq(C, d, rcond=None)[0]
        _, s, vt = np.linalg.svd(C)
        Z = vt[np.sum(s > 1e-12 * s[0]) :].T
        z = np.linalg.solve(Z.T @ H @ Z, -Z.T @ (g + H @ x_p))
        x_ref = x_p + Z @ z
        assert np.abs(x - x_ref).max() <= 1e-6 * np.abs(x_ref).max()


def test_warm_start_cuts_iterations_in_closed_loop(monkeypatch):
    """With the "osqp" backend, warm starting reuses the active set on most steps: ADMM runs rarely."""
    counts = {}
    for warm in (True, False):
        original_init = qp_module.InequalityQP.__init__

        def init(self, *args, _warm=warm, _init=original_init, **kwargs):
            kwargs["warm_start"] = _warm
            _init(self, *args, **kwargs)

        monkeypatch.setattr(qp_module.InequalityQP, "__init__", init)
        sim = Simulator(SimConfig(stiffness_multiplier=0.1))
        ctrl = make_controller("adm-ctrl", alpha=0.1, model=sim.model, qp_backend="osqp")
        qp = ctrl.qps["force distribution"]
        sim.reset()
        ctrl.reset(exact_measurement(0.0, sim.q, sim.v, sim.f, sim.df))
        total = 0
        for i in range(300):
            tau = ctrl.compute(exact_measurement(sim.time, sim.q, sim.v, sim.f, sim.df))
            total += qp.iterations
            assert sim.step(tau, base_wrench=np.array([150.0, 0.0, 0.0]) if 100 <= i < 200 else None)
        counts[warm] = total
        monkeypatch.undo()
    assert counts[True] < 0.2 * counts[False], counts


@pytest.mark.parametrize("name", ["tsid-rigid", "adm-ctrl", "tsid-adm", "tsid-flex-k"])
def test_backends_agree_in_closed_loop(name):
    """The same noisy 0.3 s run with either backend: the torques agree to the QPs' rounding.

    Both backends return the exact optimum (to ~1e-9 relative on these problems), so the runs
    start equal and separate only as fast as the closed loop amplifies rounding.
    """
    sc = scenario("medium-noisy")
    taus = {}
    for backend in qp_module.BACKENDS:
        sim = Simulator(sc.sim_config())
        options = {"paper_form": True} if name == "tsid-rigid" else {}
        ctrl = make_controller(name, gain_index=0 if name == "adm-ctrl" else 3, alpha=sc.alpha, model=sim.model,
                               estimator="ekf", qp_backend=backend, **options)  # fmt: skip
        traj = run_episode(sim, ctrl, 0.3, sensors=sc.sensors(sim.model), rng=np.random.default_rng(3))
        assert traj.outcome == "completed", traj.reason
        taus[backend] = traj.tau
    scale = np.abs(taus["active-set"]).max()
    assert np.abs(taus["osqp"] - taus["active-set"]).max() <= 1e-6 * scale


@pytest.mark.parametrize("name", ["tsid-rigid", "adm-ctrl", "tsid-adm", "tsid-flex-k"])
def test_a_full_noisy_run_is_bit_identical_when_repeated(name):
    sc = scenario("medium-noisy")

    def run():
        sim = Simulator(sc.sim_config())
        ctrl = make_controller(name, gain_index=0 if name == "adm-ctrl" else 3, alpha=sc.alpha, model=sim.model,
                               estimator=estimator_for(sc))  # fmt: skip
        return run_episode(sim, ctrl, 6.0, sensors=sc.sensors(sim.model), rng=np.random.default_rng(7))

    a, b = run(), run()
    assert a.n_steps == b.n_steps and a.tau.shape[0] > 0
    np.testing.assert_array_equal(a.tau, b.tau)
