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

One control step is the estimator's update plus one compiled call (``controllers.kernels.
tsid_adm_step``). On a failed solve the controller raises ``controllers.qp.SolverError`` (the
run ends); infeasible cones raise its subclass ``controllers.qp.QPInfeasible``.
"""

from __future__ import annotations

import numpy as np

from controllers import kernels as ck
from controllers.common import POSTURE_KD, POSTURE_KP, QP_REGULARIZATION
from controllers.estimation import KinematicEstimator
from controllers.force_distribution import ForceDistribution
from controllers.lqr_tuning import TsidAdmGains
from controllers.qp import EqualityQP, run_control_step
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
        qp_backend: solver of the force QP (``controllers.qp.BACKENDS``).

    Attributes:
        qps: the QPs by role, {"force distribution", "inverse dynamics"}.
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
        qp_backend: str = "active-set",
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
        self._forces = ForceDistribution(self.model, backend=qp_backend)
        self._qp = EqualityQP(N_X, 11)
        self.qps = {"force distribution": self._forces.qp, "inverse dynamics": self._qp}
        p = self._params = np.zeros(ck.TA_SIZE + ck.TAS_SIZE)  # parameters, then the state
        self._forces.write_params(p, gains.kp_mom, gains.kd_mom)
        half_weight = 0.5 * self.model.mass * self.model.gravity
        p[ck.TA_STIFFNESS] = contact_stiffness
        p[ck.TA_KF] = gains.kf
        p[ck.TA_KP_ADM] = gains.kp_adm
        p[ck.TA_KD_ADM] = gains.kd_adm
        p[ck.TA_POSITION_FORM] = 1.0 if admittance == "position" else 0.0
        p[ck.TA_DT] = control_period
        p[ck.TA_W_POSTURE2] = W_POSTURE**2
        p[ck.TA_POSTURE_KP] = POSTURE_KP
        p[ck.TA_POSTURE_KD] = POSTURE_KD
        p[ck.TA_REST_DEFLECTION : ck.TA_REST_DEFLECTION + 4] = [0.0, -half_weight / contact_stiffness] * 2
        h_reg = p[ck.TA_H_REG : ck.TA_H_REG + N_X]
        h_reg[:] = QP_REGULARIZATION
        h_reg[3:7] += W_POSTURE**2
        self._state = p[ck.TA_SIZE :]
        self._tau = self._state[ck.TAS_TAU : ck.TAS_TAU + 4]
        #: the QP the "osqp" backend solves in Python between the kernel's two stages (None: compiled)
        self._python_qp = None if self._forces.qp.compiled else self._forces.qp
        self._fd_ws = self._forces.qp.workspace
        self._qp_ws = self._qp.workspace

    @property
    def com_ref(self) -> np.ndarray:
        """CoM reference c* [m], set at ``reset``."""
        return self._params[ck.FD_COM_REF : ck.FD_COM_REF + 2]

    @property
    def f_des(self) -> np.ndarray:
        """Desired forces f_d of the latest step [N] (updated in place)."""
        return self._state[ck.TAS_F_DES : ck.TAS_F_DES + 4]

    @property
    def foot_acc_des(self) -> np.ndarray:
        """Desired foot accelerations p''* of the latest step [m/s^2]."""
        return self._state[ck.TAS_FOOT_ACC : ck.TAS_FOOT_ACC + 4]

    def reset(self, meas: Measurement) -> None:
        """Take the CoM at the first measurement as the reference c*."""
        self.estimator.reset(meas)
        self.com_ref[:] = self.estimator.update(meas).com
        self._state[:] = 0.0
        self._forces.reset()

    def compute(self, meas: Measurement) -> np.ndarray:
        """Joint torques (rhip, rknee, lhip, lknee) for this control step."""
        est = self.estimator.update(meas)
        run_control_step(self._step, self._python_qp, est, meas)
        return self._tau.copy()

    def kernel_arguments(self) -> tuple[np.ndarray, ...] | None:
        """The arrays ``ck.tsid_adm_step`` takes after (stage, terms, estimate, q, v, f), or None.

        The parameters and state, then the force QP's and the whole-body QP's workspaces: for a
        caller that runs whole control steps in its own compiled loop (``agents.residual``), as
        ``compute`` would with ``STAGE_ALL``; the torques are then at ``ck.TA_SIZE + ck.TAS_TAU``
        of the first array. None on the "osqp" backend, whose force QP is solved in Python.
        """
        if self._python_qp is not None:
            return None
        return (self._params, *self._fd_ws, *self._qp_ws)

    def raise_failure(self, failed: int) -> None:
        """Raise the ``ControllerFailure`` of a step whose ``ck.tsid_adm_step`` returned ``failed`` != 0.

        ``failed`` names the QP: 1 the force QP, 2 the whole-body QP.
        """
        (self._forces.qp, self._qp)[failed - 1].check()
        raise RuntimeError(f"tsid_adm_step reported QP {failed} failed, but its status is OK")

    def _step(self, stage: int, est, meas: Measurement) -> None:
        failed = ck.tsid_adm_step(
            stage, est.terms.buffer, est.vector, meas.q, meas.v, meas.f, self._params, *self._fd_ws, *self._qp_ws
        )
        if failed:
            self.raise_failure(failed)
