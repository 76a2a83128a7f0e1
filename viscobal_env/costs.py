"""The paper's two costs of a run, defined once (docs/model.md §6.3).

With samples i = 0 .. N-1 taken at the start of each control step (T = N dt), the CoM
reference c* and the CoM jerk j_i (the simulator's force-based finite difference):

    snap_i       = (j_{i+1} - j_i) / dt   for i < N - 1,   snap_{N-1} = 0
    state cost   = sqrt( (1/T) sum_i dt |c_i - c*|^2 )     [m]
    snap cost    = sqrt( (1/T) sum_i dt |snap_i|^2 )       [m/s^4]

``state_cost`` and ``snap_cost`` evaluate them on a whole log (``eval.metrics`` scores runs
with them); ``RunningCosts`` accumulates the same sums one control step at a time, so the
Gym env reports the costs of the episode so far in every step's ``info`` at O(1) per step.
The two forms agree to summation rounding (``tests/test_env.py``).
"""

from __future__ import annotations

import math

import numpy as np


def snap_from_jerk(jerk: np.ndarray, dt: float) -> np.ndarray:
    """Forward-difference snap of the logged jerk, zero at the last sample, shape like ``jerk``."""
    snap = np.zeros_like(jerk)
    snap[:-1] = np.diff(jerk, axis=0) / dt
    return snap


def state_cost(com: np.ndarray, com_ref: np.ndarray, dt: float) -> float:
    """RMS over time of |c - c*| [m]; ``com`` has shape (N, 2)."""
    err = com - np.asarray(com_ref)[None, :]
    return float(np.sqrt(np.sum(dt * np.sum(err**2, axis=1)) / (len(com) * dt)))


def snap_cost(jerk: np.ndarray, dt: float) -> float:
    """RMS over time of the finite-difference snap norm [m/s^4]; ``jerk`` has shape (N, 2)."""
    snap = snap_from_jerk(jerk, dt)
    return float(np.sqrt(np.sum(dt * np.sum(snap**2, axis=1)) / (len(jerk) * dt)))


class RunningCosts:
    """The state and snap costs of the samples seen so far, updated once per control step.

    ``add(state_sq, snap_sq)`` takes sample i's |c_i - c*|^2 [m^2] and the snap norm
    |snap_{i-1}|^2 [m^2/s^8] that sample i completes (the finite difference needs j_i); after n
    calls the costs are those of samples 0 .. n-1, whose last snap counts 0 as in the formulas.
    """

    def __init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        """Forget every sample."""
        self.samples = 0
        self._state_sq = 0.0  # sum_i |c_i - c*|^2 [m^2]
        self._snap_sq = 0.0  # sum over completed snaps |snap_i|^2 [m^2/s^8]

    def add(self, state_sq: float, snap_sq: float) -> None:
        """Add sample i's state error and the snap of sample i - 1 (0 for the first sample)."""
        self.samples += 1
        self._state_sq += state_sq
        self._snap_sq += snap_sq

    @property
    def state_cost(self) -> float:
        """sqrt(sum |c_i - c*|^2 / n) [m]; 0 before any sample."""
        return math.sqrt(self._state_sq / self.samples) if self.samples else 0.0

    @property
    def snap_cost(self) -> float:
        """sqrt(sum |snap_i|^2 / n) [m/s^4], the newest sample's snap counting 0; 0 before any."""
        return math.sqrt(self._snap_sq / self.samples) if self.samples else 0.0
