"""Adm-Ctrl: force distribution, admittance, per-limb IK and stiff joint PD (docs/model.md §3.2).

Each control step, with gains (K_p^m, K_d^m) on the momentum, K_f the admittance and
(K_p^pos, K_d^pos) = (kp_bar, kd_bar) diag(M0)_j the joint PD:

1. desired momentum rate:  c''_d = -K_p^m (c - c*) - K_d^m c',
   l'_d = -K_p^m I_c theta - K_d^m l,   x''_d = (m (c''_d - g), l'_d);
2. desired forces f_d: the friction-cone QP of ``controllers.force_distribution``;
3. admittance (velocity form):  p'_d = -K_f (f_d - f_est);
4. per-limb IK:  q'_cmd = argmin || Jc' q' - p'_d ||^2 + w_post^2 || q'_j + K_p^post q_j ||^2
   + 1e-8 ||q'||^2, where Jc' is Jc with its base columns zeroed (w_post = 1e-3);
5. integration:  q_cmd <- q_cmd + dt q'_cmd, starting at q_j(0) + tau_0 / K_p^pos, where tau_0
   holds the robot still at the start (``equilibrium_torques``, recomputed from this model);
6. joint PD:  tau = K_p^pos (q_cmd - q_j) - K_d^pos q'_j.

On a failed force QP the controller raises ``controllers.qp.SolverError`` (the run ends).
"""

from __future__ import annotations

import numpy as np

from controllers.common import POSTURE_KP, QP_REGULARIZATION, equilibrium_torques
from controllers.estimation import KinematicEstimator
from controllers.force_distribution import ForceDistribution
from controllers.lqr_tuning import AdmCtrlGains
from controllers.qp import EqualityQP
from viscobal_env.model import BipedModel
from viscobal_env.sensors import Measurement

W_POSTURE_IK = 1e-3


class AdmCtrl:
    """The published admittance controller (Adm-Ctrl).

    Args:
        gains: the hand-tuned gain set (the study has one, for every stiffness).
        model: the robot model (assumed perfect).
        control_period: dt of the reference integration [s].
        estimator: source of the state estimates; defaults to the measurements themselves.
    """

    name = "adm-ctrl"

    def __init__(
        self,
        gains: AdmCtrlGains | None = None,
        model: BipedModel | None = None,
        *,
        control_period: float = 1e-3,
        estimator=None,
    ) -> None:
        self.gains = gains if gains is not None else AdmCtrlGains()
        self.model = model if model is not None else BipedModel()
        self.dt = control_period
        self.estimator = estimator if estimator is not None else KinematicEstimator(self.model)
        self.com_ref = np.zeros(2)
        self.q_cmd = np.zeros(4)
        self.kp_pos = np.zeros(4)
        self.kd_pos = np.zeros(4)
        self.kf = np.array([self.gains.kf_y, self.gains.kf_z] * 2)
        self.f_des = np.zeros(4)
        self._forces = ForceDistribution(self.model)
        self._ik_diag = (W_POSTURE_IK**2 + QP_REGULARIZATION) * np.eye(4)
        self._ik = EqualityQP(4, 0)
        self._no_rows = np.zeros((0, 4))
        self._no_rhs = np.zeros(0)

    def reset(self, meas: Measurement) -> None:
        """Joint-PD gains from diag(M0), the CoM reference, and the gravity-offset q_cmd."""
        self.estimator.reset(meas)
        est = self.estimator.update(meas)
        self.com_ref[:] = est.com
        diag = np.diag(est.terms.M)[3:]
        self.kp_pos = self.gains.kp_bar * diag
        self.kd_pos = self.gains.kd_bar * diag
        _, tau0 = equilibrium_torques(self.model, meas.q)
        self.q_cmd = meas.q[4:] + tau0 / self.kp_pos
        self._forces.reset()

    def compute(self, meas: Measurement) -> np.ndarray:
        """Joint torques (rhip, rknee, lhip, lknee) for this control step."""
        est = self.estimator.update(meas)
        t = est.terms
        self.f_des = self._forces.solve(est, self.com_ref, self.gains.kp_mom, self.gains.kd_mom)
        foot_vel_des = -self.kf * (self.f_des - est.f)
        # Jc' has zero base columns, so the base rows of the IK normal equations reduce to
        # 1e-8 q'_base = 0: only the 4 joint columns remain (the same minimiser).
        Jj = t.Jc[:, 3:]
        H = Jj.T @ Jj + self._ik_diag
        rhs = Jj.T @ foot_vel_des - W_POSTURE_IK**2 * POSTURE_KP * meas.q[4:]
        self.q_cmd += self.dt * self._ik.solve(H, -rhs, self._no_rows, self._no_rhs)
        return self.kp_pos * (self.q_cmd - meas.q[4:]) - self.kd_pos * meas.v[3:]
