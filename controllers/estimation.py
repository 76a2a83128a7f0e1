"""What the controllers believe about the robot: centroidal estimates from a measurement.

In the study's noiseless runs there is no filtering: c, c' and the angular momentum l come
from the kinematics at the measured (q, v) and f_est = f_meas, f'_est = f'_meas
(``KinematicEstimator``). The noisy runs use the momentum EKF (``controllers.ekf``) instead,
which has the same ``reset(meas)`` / ``update(meas, u) -> Estimate`` interface.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from viscobal_env import kernels as vk
from viscobal_env.jit import kernel
from viscobal_env.model import BipedModel, ModelTerms
from viscobal_env.sensors import Measurement

#: Layout of ``Estimate.vector``: c (2), c' (2), l (1), f (4), f' (4) (also the EKF's state).
E_COM, E_COM_VEL, E_L, E_F, E_DF = 0, 2, 4, 5, 9
E_SIZE = 13


@dataclass
class Estimate:
    """A controller's view of the state at one control step (arrays owned by the estimator).

    Attributes:
        terms: model terms at the measured (q, v): M, h, Jacobians, foot positions...
        com, com_vel: CoM position [m] and velocity [m/s], (2,).
        ang_mom: centroidal angular momentum [kg m^2/s].
        f, df: contact forces [N] and their derivatives [N/s], (4,).
        theta: base angle [rad].
        vector: (c, c', l, f, f') (13,), the array com, com_vel, f and df are views of (what
            the compiled controller steps read).
    """

    terms: ModelTerms
    com: np.ndarray
    com_vel: np.ndarray
    ang_mom: float
    f: np.ndarray
    df: np.ndarray
    theta: float
    vector: np.ndarray


@kernel
def kinematic_estimate(model_params, q, v, f, df, terms, e):
    """Model terms at (q, v) (full) into ``terms``; e = (c, c', l, f, f') from them and the measurement.

    Returns:
        (l, the base angle atan2(q[3], q[2])).
    """
    vk.rigid_body_terms(model_params, q, v, True, terms)
    for j in range(2):
        e[E_COM + j] = terms[vk.OFF_COM + j]
        e[E_COM_VEL + j] = terms[vk.OFF_VCOM + j]
    e[E_L] = terms[vk.OFF_L]
    for j in range(4):
        e[E_F + j] = f[j]
        e[E_DF + j] = df[j]
    return e[E_L], math.atan2(q[3], q[2])


#: The kinematic estimator's filter workspace in ``kernel_arguments``: none.
_NO_WORKSPACE = np.zeros(0)


class KinematicEstimator:
    """Estimates straight from the measurement (no filter), as the noiseless study runs."""

    def __init__(self, model: BipedModel) -> None:
        self.model = model
        self.terms = ModelTerms()
        e = self._vector = np.zeros(E_SIZE)
        self._estimate = Estimate(
            self.terms,
            e[E_COM : E_COM + 2],
            e[E_COM_VEL : E_COM_VEL + 2],
            0.0,
            e[E_F : E_F + 4],
            e[E_DF : E_DF + 4],
            0.0,
            e,
        )

    @property
    def latest(self) -> Estimate:
        """The estimate of the latest ``update``."""
        return self._estimate

    def reset(self, meas: Measurement) -> None:
        """Nothing to reset: the estimator keeps no state between steps."""

    def kernel_arguments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(model parameters, terms buffer, estimate vector, workspace): ``kinematic_estimate``'s arrays.

        The contract of ``MomentumEKF.kernel_arguments`` (the workspace is empty: no filter),
        for a caller that runs ``update`` in its own compiled loop (``agents.residual``); it then
        hands back the last update's angular momentum and base angle with ``record``.
        """
        return self.model.packed, self.terms.buffer, self._vector, _NO_WORKSPACE

    def record(self, updates: int, ang_mom: float, theta: float) -> None:
        """Set the latest estimate's scalars after ``updates`` updates run by the caller (``kernel_arguments``)."""
        self._estimate.ang_mom = ang_mom
        self._estimate.theta = theta

    def update(self, meas: Measurement, u: np.ndarray | None = None) -> Estimate:
        """Kinematics at (q, v); forces as measured (``u``, the EKF's input, is not used)."""
        est = self._estimate
        est.ang_mom, est.theta = kinematic_estimate(
            self.model.packed, meas.q, meas.v, meas.f, meas.df, self.terms.buffer, self._vector
        )
        return est
