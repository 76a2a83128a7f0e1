"""The controller-driven episode runner (eval.episode): how a run ends."""

import numpy as np

from controllers.errors import QPInfeasible, SolverError
from eval.episode import run_episode
from viscobal_env.config import SimConfig
from viscobal_env.sim import Simulator


def test_episode_outcomes_say_whether_physics_or_the_controller_ended_a_run():
    class Limp:
        """No torques (the knees fold), then a failure at step ``fail_at``."""

        def __init__(self, error, fail_at):
            self.error, self.fail_at, self.steps = error, fail_at, 0

        def reset(self, meas):
            self.steps = 0

        def compute(self, meas):
            self.steps += 1
            if self.steps >= self.fail_at:
                raise self.error
            return np.zeros(4)

    cone = "friction cone left foot"
    infeasible = QPInfeasible(cone, (cone,), (0,), (np.zeros(0), np.ones(6)), 3)
    cases = [
        (SolverError("not positive definite"), 5, "controller-failed"),  # still standing
        (SolverError("not positive definite"), 1500, "fell"),  # long after the fall
        (infeasible, 5, "qp-infeasible"),
    ]
    for error, fail_at, outcome in cases:
        traj = run_episode(Simulator(SimConfig(stiffness_multiplier=0.01)), Limp(error, fail_at), 2.0)
        assert traj.outcome == outcome, (outcome, traj.reason)
    assert traj.reason.startswith("qp-infeasible: friction cone left foot")
