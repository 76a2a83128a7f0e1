"""The QP layer on problem instances recorded from closed-loop runs, against dense references."""

import numpy as np
import pytest
from test_qp import _reference_qp

import controllers.qp as qp_module
from controllers.registry import make_controller
from viscobal_env.config import SimConfig
from viscobal_env.sensors import exact_measurement
from viscobal_env.sim import Simulator

# (ground alpha, lateral push on the base [N] during steps 100-200): the pushes drive the
# desired forces onto the friction cones and the 10 N floor, so instances cover both cases.
SCENARIOS = [(0.01, 0.0), (0.1, 150.0), (1.0, 300.0), (0.01, 80.0)]


def record(controller, qp_class, scenarios=SCENARIOS, steps=400, every=5):
    """Run ``controller`` per scenario; return the (args, solution) of every ``every``-th solve."""
    records = []
    original = qp_class.solve

    def spy(self, *args, **kwargs):
        x = original(self, *args, **kwargs)
        records.append((tuple(np.array(a, copy=True) for a in args), x.copy(), getattr(self, "active", None)))
        return x

    qp_class.solve = spy
    try:
        for alpha, push in scenarios:
            sim = Simulator(SimConfig(stiffness_multiplier=alpha))
            ctrl = make_controller(controller, gain_index=0, alpha=alpha, model=sim.model)
            sim.reset()
            ctrl.reset(exact_measurement(0.0, sim.q, sim.v, sim.f, sim.df))
            for i in range(steps):
                tau = ctrl.compute(exact_measurement(sim.time, sim.q, sim.v, sim.f, sim.df))
                wrench = np.array([push, 0.0, 0.0]) if 100 <= i < 200 else None
                assert sim.step(tau, base_wrench=wrench)
    finally:
        qp_class.solve = original
    return records[::every]


def test_force_distribution_qps_match_the_dense_reference():
    records = record("adm-ctrl", qp_module.InequalityQP)
    assert len(records) >= 200
    n_active = 0
    for args, x, active in records:
        H, g, C, d, G, upper = args
        x_ref = _reference_qp(H, g, C, d, G, upper, tol=1e-10)
        assert np.abs(x - x_ref).max() <= 1e-6 * np.abs(x_ref).max()
        n_active += bool(np.any(active))
    assert 50 <= n_active <= len(records) - 50  # both active and inactive cones are covered


def test_tsid_equality_qps_match_a_null_space_solution():
    records = record("tsid-rigid", qp_module.EqualityQP, scenarios=SCENARIOS[:2], steps=500, every=4)
    assert len(records) >= 200
    for (H, g, C, d), x, _ in records:
        # independent route: x = x_p + Z z with C Z = 0, minimising over z
        x_p = np.linalg.lstsq(C, d, rcond=None)[0]
        _, s, vt = np.linalg.svd(C)
        Z = vt[np.sum(s > 1e-12 * s[0]) :].T
        z = np.linalg.solve(Z.T @ H @ Z, -Z.T @ (g + H @ x_p))
        x_ref = x_p + Z @ z
        assert np.abs(x - x_ref).max() <= 1e-6 * np.abs(x_ref).max()


@pytest.mark.parametrize("controller", ["adm-ctrl"])
def test_warm_start_cuts_iterations_in_closed_loop(controller, monkeypatch):
    """With warm starting, most closed-loop steps reuse the active set and ADMM runs rarely."""
    counts = {}
    for warm in (True, False):
        original_init = qp_module.InequalityQP.__init__

        def init(self, *args, _warm=warm, _init=original_init, **kwargs):
            kwargs["warm_start"] = _warm
            _init(self, *args, **kwargs)

        monkeypatch.setattr(qp_module.InequalityQP, "__init__", init)
        total = 0
        original_solve = qp_module.InequalityQP.solve

        def solve(self, *args, _solve=original_solve, **kwargs):
            nonlocal total
            x = _solve(self, *args, **kwargs)
            total += self.last_iterations
            return x

        monkeypatch.setattr(qp_module.InequalityQP, "solve", solve)
        record(controller, qp_module.InequalityQP, scenarios=SCENARIOS[1:2], steps=300)
        counts[warm] = total
        monkeypatch.undo()
    assert counts[True] < 0.2 * counts[False], counts
