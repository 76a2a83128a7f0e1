"""Desired contact forces from a desired momentum rate (Adm-Ctrl and TSID-Adm, docs/model.md §3.2).

With momentum gains (K_p^m, K_d^m), the estimated CoM c, c', angular momentum l and base angle
theta (l^Sigma = I_c theta, references 0 except c*):

    c''_d = -K_p^m (c - c*) - K_d^m c',   l'_d = -K_p^m I_c theta - K_d^m l,
    x''_d = (m (c''_d - g), l'_d)
    f_d = argmin || X f - x''_d ||^2 + 1e-8 ||f||^2   s.t. the friction cones (mu = 0.3, f_z >= 10 N)

with X = [[I2, I2], [-(p_z^L - c_z), p_y^L - c_y, -(p_z^R - c_z), p_y^R - c_y]] from the
kinematic foot positions p at the measured q. The QP is built and solved inside the step
kernels of the two controllers (``controllers.kernels``); this module owns it.
"""

from __future__ import annotations

import numpy as np

from controllers import kernels as ck
from controllers.common import F_MIN, MU, QP_REGULARIZATION
from controllers.qp import InequalityQP, cone_row_groups, friction_cone_rows
from viscobal_env.model import BipedModel


class ForceDistribution:
    """The friction-cone force-distribution QP (4 forces, 6 cone rows) and its kernel parameters.

    Args:
        model: the robot model (mass, gravity).
        backend: the QP backend (``controllers.qp.BACKENDS``).

    Attributes:
        qp: the ``InequalityQP``; its rows are grouped "friction cone left foot" (rows 0-2) and
            "friction cone right foot" (rows 3-5).
    """

    def __init__(self, model: BipedModel, *, backend: str = "active-set") -> None:
        self.model = model
        G, upper = friction_cone_rows(MU, F_MIN)
        self.qp = InequalityQP(
            np.ones((4, 4)), np.zeros((0, 4)), G, groups=cone_row_groups("friction cone"), backend=backend
        )
        self.qp.G[:] = G
        self.qp.upper[:] = upper

    def write_params(self, p: np.ndarray, kp_mom: float, kd_mom: float) -> None:
        """Fill the force-distribution block p[:FD_SIZE] of a step kernel's parameters (c* left at 0)."""
        p[ck.FD_MASS] = self.model.mass
        p[ck.FD_GRAVITY] = self.model.gravity
        p[ck.FD_KP] = kp_mom
        p[ck.FD_KD] = kd_mom
        p[ck.FD_REG] = QP_REGULARIZATION

    def reset(self) -> None:
        """Forget the warm-start state (the "osqp" backend's)."""
        self.qp.reset()
