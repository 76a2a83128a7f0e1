"""Ingredients every balance controller of the study shares (docs/model.md §3.0)."""

from __future__ import annotations

import math

import numpy as np

from viscobal_env.model import BipedModel

#: Joint-posture task gains of all controllers: K_p = 10 [1/s^2] and K_d = 2 sqrt(10) [1/s]
#: (the code's critically damped value; the paper's Table 2 prints 6).
POSTURE_KP = 10.0
POSTURE_KD = 2.0 * math.sqrt(10.0)
#: Friction coefficient and minimum normal force of the controllers' cones [-], [N].
MU = 0.3
F_MIN = 10.0
#: Tikhonov term of every QP Hessian.
QP_REGULARIZATION = 1e-8


def equilibrium_torques(model: BipedModel, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contact forces and joint torques that hold the robot still at q (v = 0, v' = 0).

    The forces are the least-norm solution of the base (Newton-Euler) rows
    Jc_base^T f = h_base; the torques are then the joint rows of h - Jc^T f. This is the
    published Adm-Ctrl's tau_0, recomputed from this model rather than copied.

    Returns:
        (f [4] in N, tau [4] in N m / N).
    """
    terms = model.terms(q, np.zeros(7))
    f = np.linalg.lstsq(terms.Jc[:, :3].T, terms.h[:3], rcond=None)[0]
    return f, model.static_torques(q, f)
