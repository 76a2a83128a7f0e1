"""The paper's scores of one run (docs/model.md §6.3, 6.4), from the noise-free 1 kHz log.

The costs are defined in ``viscobal_env.costs`` (shared with the Gym env). With samples
i = 0 .. N-1 taken at the start of each control step (T = N dt), the CoM
reference c* and the logged CoM jerk j_i (the simulator's force-based finite difference):

    snap_i       = (j_{i+1} - j_i) / dt   for i < N - 1,   u_{N-1} = 0
    state cost   = sqrt( (1/T) sum_i dt |c_i - c*|^2 )     [m]      (Q = position only)
    snap cost    = sqrt( (1/T) sum_i dt |u_i|^2 )          [m/s^4]
    peak jerk    = max_i,axis |j_i|                         [m/s^3]

Both costs are RMS values over time of 2-D norms (y and z), as the published figures used;
the paper's Eq. (31)/(32) write sums with stale weights (docs/model.md §6.3, 8.11).
A run is unstable when it did not complete (QP failure, divergence, fall), when any logged
value is non-finite, or when its state cost exceeds 0.07 m (the edge of Figure 6).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viscobal_env.costs import snap_cost, state_cost

#: State cost beyond which the published Figure 6 drops a point [m].
UNSTABLE_STATE_COST = 0.07


@dataclass(frozen=True)
class RunScores:
    """Scores of one run."""

    state_cost: float  # [m]
    snap_cost: float  # [m/s^4]
    peak_jerk: float  # [m/s^3]
    stable: bool
    reason: str  # why the run is unstable ("" when stable)


def score_run(
    com: np.ndarray, jerk: np.ndarray, com_ref: np.ndarray, dt: float, completed: bool, why: str = ""
) -> RunScores:
    """Costs and the stability verdict of §6.4 for the samples at the start of each step.

    Args:
        com: CoM (N, 2) [m].
        jerk: CoM jerk (N, 2) [m/s^3].
        com_ref: CoM reference (2,) [m].
        dt: control period [s].
        completed: whether the run reached its end (no QP failure, divergence or fall).
        why: the reason it did not complete, carried into ``reason``.
    """
    if not completed:
        return RunScores(float("nan"), float("nan"), float("nan"), False, why or "did not complete")
    if not (np.all(np.isfinite(com)) and np.all(np.isfinite(jerk))):
        return RunScores(float("nan"), float("nan"), float("nan"), False, "non-finite log")
    sc = state_cost(com, com_ref, dt)
    scores = RunScores(sc, snap_cost(jerk, dt), float(np.max(np.abs(jerk))), True, "")
    if sc > UNSTABLE_STATE_COST:
        return RunScores(
            scores.state_cost,
            scores.snap_cost,
            scores.peak_jerk,
            False,
            f"state cost {sc:.3g} m > {UNSTABLE_STATE_COST} m",
        )
    return scores
