"""TSID-Adm: desired forces, admittance on the contact deflection, inverse dynamics (docs/model.md §3.3).

Each control step, with gains (K_p^adm, K_d^adm, K_p^m, K_d^m, K_f = c / K):

1. desired forces f_d: the friction-cone QP of ``controllers.force_distribution`` (as Adm-Ctrl);
2. admittance on the foot deflection p = -K^-1 f_est (p' = -K^-1 f'_est), position form as
   published::

       p_d = p_0 - K_f (f_d - f_est),   p_0 = (0, -m g / (2 K)) per foot,
       p''* = K_p^adm (p_d - p) - K_d^adm p'

   or, with ``admittance="velocity"``, the paper's Eqs. (16) and (19)::

       p'_d = -K_f (f_d - f_est),   p''* = K_d^adm (p'_d - p');

3. QP over x = (v', f, tau)::

       min || Jc v' + Jc' v - p''* ||^2 + w_post^2 || v'_j + K_p^post q_j + K_d^post v_j ||^2
       s.t. M v' + h = Jc^T f + S^T tau,   f = f_meas + dt/2 f'_est

   (w_post = 1e-3; the force equality is the force-variation compensation of the paper's
   Eq. (25), which the published code applies here as well). No inequalities: the equality-only
   problem is solved exactly.

On a failed solve the controller raises ``controllers.qp.SolverError`` (the run ends).
"""

from __future__ import annotations

import numpy as np

from controllers.common import POSTURE_KD, POSTURE_KP, QP_REGULARIZATION
from controllers.estimation import KinematicEstimator
from controllers.force_distribution import ForceDistribution
from controllers.kernels import admittance_foot_acceleration, least_squares_rows, tsid_equality_rows
from controllers.lqr_tuning import TsidAdmGains
from controllers.qp import EqualityQP
from viscobal_env.errors import ConfigError
from viscobal_env.model import BipedModel
from viscobal_env.sensors import Measurement
from viscobal_env.validation import check_positive

N_X = 15
W_POSTURE = 1e-3
ADMITTANCE_FORMS = ("position", "velocity")


class TsidAdm:
    """The published TSID-Adm controller.

    Args:
        gains: the LQR-mapped gains (docs/model.md §5.2).
        model: the robot model (assumed perfect).
        contact_stiffness: K the controller assumes for the ground [N/m].
        admittance: "position" (published code) or "velocity" (the paper's equations).
        control_period: dt of the force-variation compensation [s].
        estimator: source of the state estimates; defaults to the measurements themselves.
    """

    name = "tsid-adm"

    def __init__(
        self,
        gains: TsidAdmGains,
        model: BipedModel | None = None,
        *,
        contact_stiffness: float = 2.0e5,
        admittance: str = "position",
        control_period: float = 1e-3,
        estimator=None,
    ) -> None:
        check_positive("contact_stiffness", contact_stiffness, "[N/m]")
        check_positive("control_period", control_period, "[s]")
        if admittance not in ADMITTANCE_FORMS:
            raise ConfigError(f"admittance must be one of {ADMITTANCE_FORMS}, got {admittance!r}")
        self.gains = gains
        self.model = model if model is not None else BipedModel()
        self.stiffness = contact_stiffness
        self.admittance = admittance
        self.dt = control_period
        self.estimator = estimator if estimator is not None else KinematicEstimator(self.model)
        self.com_ref = np.zeros(2)
        self.f_des = np.zeros(4)
        self.foot_acc_des = np.zeros(4)
        half_weight = 0.5 * self.model.mass * self.model.gravity
        self._rest_deflection = np.array([0.0, -half_weight / contact_stiffness] * 2)
        self._forces = ForceDistribution(self.model)
        self._qp = EqualityQP(N_X, 11)
        self._C = np.zeros((11, N_X))
        self._d = np.zeros(11)
        self._H = np.zeros((N_X, N_X))
        self._grad = np.zeros(N_X)
        self._f_eq = np.zeros(4)
        self._H_reg = QP_REGULARIZATION * np.eye(N_X)
        for j in range(3, 7):
            self._H_reg[j, j] += W_POSTURE**2

    def reset(self, meas: Measurement) -> None:
        """Take the CoM at the first measurement as the reference c*."""
        self.estimator.reset(meas)
        self.com_ref[:] = self.estimator.update(meas).com
        self._forces.reset()

    def compute(self, meas: Measurement) -> np.ndarray:
        """Joint torques (rhip, rknee, lhip, lknee) for this control step."""
        est = self.estimator.update(meas)
        t = est.terms
        g = self.gains
        self.f_des = self._forces.solve(est, self.com_ref, g.kp_mom, g.kd_mom)
        acc = self.foot_acc_des
        admittance_foot_acceleration(
            est.f, est.df, self.f_des, self.stiffness, g.kf, g.kp_adm, g.kd_adm, self._rest_deflection,
            self.admittance == "position", acc,
        )  # fmt: skip
        H = self._H
        H[:] = self._H_reg
        grad = self._grad
        grad[:] = 0.0
        least_squares_rows(t.Jc, acc - t.Jc_dot_v, 1.0, H, grad)
        grad[3:7] += W_POSTURE**2 * (POSTURE_KP * meas.q[4:] + POSTURE_KD * meas.v[3:])
        self._f_eq[:] = meas.f + 0.5 * self.dt * est.df
        C, d = self._C, self._d
        tsid_equality_rows(t.M, t.h, t.Jc, self._f_eq, False, C, d)
        x = self._qp.solve(H, grad, C, d)
        return x[11:15].copy()
