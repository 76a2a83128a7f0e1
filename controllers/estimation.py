"""What the controllers believe about the robot: centroidal estimates from a measurement.

In the study's noiseless runs there is no filtering: c, c' and the angular momentum l come
from the kinematics at the measured (q, v) and f_est = f_meas, f'_est = f'_meas
(``KinematicEstimator``). The noisy runs use the momentum EKF (``controllers.ekf``) instead,
which has the same ``reset(meas)`` / ``update(meas, u) -> Estimate`` interface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viscobal_env.model import BipedModel, ModelTerms
from viscobal_env.sensors import Measurement


@dataclass
class Estimate:
    """A controller's view of the state at one control step (arrays owned by the estimator).

    Attributes:
        terms: model terms at the measured (q, v): M, h, Jacobians, foot positions...
        com, com_vel: CoM position [m] and velocity [m/s], (2,).
        ang_mom: centroidal angular momentum [kg m^2/s].
        f, df: contact forces [N] and their derivatives [N/s], (4,).
        theta: base angle [rad].
    """

    terms: ModelTerms
    com: np.ndarray
    com_vel: np.ndarray
    ang_mom: float
    f: np.ndarray
    df: np.ndarray
    theta: float


class KinematicEstimator:
    """Estimates straight from the measurement (no filter), as the noiseless study runs."""

    def __init__(self, model: BipedModel) -> None:
        self.model = model
        self.terms = ModelTerms()
        self._estimate = Estimate(self.terms, self.terms.com, self.terms.com_vel, 0.0, np.zeros(4), np.zeros(4), 0.0)

    @property
    def latest(self) -> Estimate:
        """The estimate of the latest ``update``."""
        return self._estimate

    def reset(self, meas: Measurement) -> None:
        """Nothing to reset: the estimator keeps no state between steps."""

    def update(self, meas: Measurement, u: np.ndarray | None = None) -> Estimate:
        """Kinematics at (q, v); forces as measured (``u``, the EKF's input, is not used)."""
        self.model.compute(meas.q, meas.v, self.terms, full=True)
        est = self._estimate
        est.ang_mom = self.terms.ang_mom
        est.f[:] = meas.f
        est.df[:] = meas.df
        est.theta = float(np.arctan2(meas.q[3], meas.q[2]))
        return est
