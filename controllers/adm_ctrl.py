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

One control step is the estimator's update plus one compiled call (``controllers.kernels.
adm_ctrl_step``). On a failed QP the controller raises ``controllers.qp.SolverError`` (the run
ends); infeasible cones raise its subclass ``controllers.qp.QPInfeasible``.
"""

from __future__ import annotations

import numpy as np

from controllers import kernels as ck
from controllers.common import POSTURE_KP, QP_REGULARIZATION, equilibrium_torques
from controllers.estimation import KinematicEstimator
from controllers.force_distribution import ForceDistribution
from controllers.lqr_tuning import AdmCtrlGains
from controllers.qp import EqualityQP, run_control_step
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
        qp_backend: solver of the force QP (``controllers.qp.BACKENDS``).

    Attributes:
        qps: the QPs by role, {"force distribution", "ik"} (for their solve statistics).
    """

    name = "adm-ctrl"

    def __init__(
        self,
        gains: AdmCtrlGains | None = None,
        model: BipedModel | None = None,
        *,
        control_period: float = 1e-3,
        estimator=None,
        qp_backend: str = "active-set",
    ) -> None:
        self.gains = gains if gains is not None else AdmCtrlGains()
        self.model = model if model is not None else BipedModel()
        self.dt = control_period
        self.estimator = estimator if estimator is not None else KinematicEstimator(self.model)
        self._forces = ForceDistribution(self.model, backend=qp_backend)
        self._ik = EqualityQP(4, 0)
        self.qps = {"force distribution": self._forces.qp, "ik": self._ik}
        p = self._params = np.zeros(ck.AC_SIZE + ck.ACS_SIZE)  # parameters, then the state
        self._forces.write_params(p, self.gains.kp_mom, self.gains.kd_mom)
        p[ck.AC_DT] = control_period
        p[ck.AC_W_IK2] = W_POSTURE_IK**2
        p[ck.AC_POSTURE_KP] = POSTURE_KP
        p[ck.AC_REG] = QP_REGULARIZATION
        p[ck.AC_KF : ck.AC_KF + 4] = [self.gains.kf_y, self.gains.kf_z] * 2
        self._state = p[ck.AC_SIZE :]
        self._tau = self._state[ck.ACS_TAU : ck.ACS_TAU + 4]
        #: the QP the "osqp" backend solves in Python between the kernel's two stages (None: compiled)
        self._python_qp = None if self._forces.qp.compiled else self._forces.qp
        self._fd_ws = self._forces.qp.workspace
        self._ik_ws = self._ik.workspace

    @property
    def com_ref(self) -> np.ndarray:
        """CoM reference c* [m], set at ``reset``."""
        return self._params[ck.FD_COM_REF : ck.FD_COM_REF + 2]

    @property
    def q_cmd(self) -> np.ndarray:
        """Joint reference q_cmd [rad, m] (updated in place each step)."""
        return self._state[ck.ACS_Q_CMD : ck.ACS_Q_CMD + 4]

    @property
    def f_des(self) -> np.ndarray:
        """Desired forces f_d of the latest step [N] (updated in place)."""
        return self._state[ck.ACS_F_DES : ck.ACS_F_DES + 4]

    @property
    def kp_pos(self) -> np.ndarray:
        """Joint-PD stiffness K_p^pos = kp_bar diag(M0)_j, set at ``reset``."""
        return self._params[ck.AC_KP_POS : ck.AC_KP_POS + 4]

    @property
    def kd_pos(self) -> np.ndarray:
        """Joint-PD damping K_d^pos = kd_bar diag(M0)_j, set at ``reset``."""
        return self._params[ck.AC_KD_POS : ck.AC_KD_POS + 4]

    def reset(self, meas: Measurement) -> None:
        """Joint-PD gains from diag(M0), the CoM reference, and the gravity-offset q_cmd."""
        self.estimator.reset(meas)
        est = self.estimator.update(meas)
        self.com_ref[:] = est.com
        diag = np.diag(est.terms.M)[3:]
        self.kp_pos[:] = self.gains.kp_bar * diag
        self.kd_pos[:] = self.gains.kd_bar * diag
        _, tau0 = equilibrium_torques(self.model, meas.q)
        self.q_cmd[:] = meas.q[4:] + tau0 / self.kp_pos
        self._state[ck.ACS_F_DES :] = 0.0
        self._forces.reset()

    def compute(self, meas: Measurement) -> np.ndarray:
        """Joint torques (rhip, rknee, lhip, lknee) for this control step."""
        est = self.estimator.update(meas)
        run_control_step(self._step, self._python_qp, est, meas)
        return self._tau.copy()

    def _step(self, stage: int, est, meas: Measurement) -> None:
        failed = ck.adm_ctrl_step(
            stage, est.terms.buffer, est.vector, meas.q, meas.v, self._params, *self._fd_ws, *self._ik_ws
        )
        if failed:  # the QP that failed: 1 the force QP, 2 the IK QP
            (self._forces.qp, self._ik)[failed - 1].check()
