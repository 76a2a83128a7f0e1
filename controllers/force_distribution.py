"""Desired contact forces from a desired momentum rate (Adm-Ctrl and TSID-Adm, docs/model.md §3.2).

With momentum gains (K_p^m, K_d^m), the estimated CoM c, c', angular momentum l and base angle
theta (l^Sigma = I_c theta, references 0 except c*):

    c''_d = -K_p^m (c - c*) - K_d^m c',   l'_d = -K_p^m I_c theta - K_d^m l,
    x''_d = (m (c''_d - g), l'_d)
    f_d = argmin || X f - x''_d ||^2 + 1e-8 ||f||^2   s.t. the friction cones (mu = 0.3, f_z >= 10 N)

with X = [[I2, I2], [-(p_z^L - c_z), p_y^L - c_y, -(p_z^R - c_z), p_y^R - c_y]] from the
kinematic foot positions p at the measured q.
"""

from __future__ import annotations

import numpy as np

from controllers.common import F_MIN, MU, QP_REGULARIZATION
from controllers.estimation import Estimate
from controllers.kernels import force_distribution_terms
from controllers.qp import InequalityQP, friction_cone_rows
from viscobal_env.model import BipedModel


class ForceDistribution:
    """The friction-cone force-distribution QP, set up once (OSQP pattern, warm start)."""

    def __init__(self, model: BipedModel) -> None:
        self.model = model
        self._G, self._cone_upper = friction_cone_rows(MU, F_MIN)
        self._qp = InequalityQP(np.ones((4, 4)), np.zeros((0, 4)), self._G)
        self._H = np.zeros((4, 4))
        self._grad = np.zeros(4)
        self._empty_C = np.zeros((0, 4))
        self._empty_d = np.zeros(0)

    def reset(self) -> None:
        """Forget the warm-start state."""
        self._qp.reset()

    def solve(self, est: Estimate, com_ref: np.ndarray, kp_mom: float, kd_mom: float) -> np.ndarray:
        """Desired forces f_d (L y, L z, R y, R z) [N] for this step (module docstring)."""
        force_distribution_terms(
            est.com,
            est.com_vel,
            com_ref,
            est.ang_mom,
            est.theta,
            est.terms.robot_inertia,
            est.terms.foot_pos,
            self.model.mass,
            self.model.gravity,
            kp_mom,
            kd_mom,
            QP_REGULARIZATION,
            self._H,
            self._grad,
        )
        return self._qp.solve(self._H, self._grad, self._empty_C, self._empty_d, self._G, self._cone_upper)
