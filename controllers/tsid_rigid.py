"""TSID-Rigid: task-space inverse dynamics that assumes rigid contacts (docs/model.md §3.1).

Decision variables x = (v' [7], f [4], tau [4]). Each control step solves

    min  || J_com v' + Jcom' v - c''_d ||^2                       (CoM, weight 1)
       + w_post^2 || v'_j + K_p^post q_j + K_d^post v_j ||^2       (joint posture, 1e-2)
       + w_f^2 || f - f_est ||^2                                   (force regularisation, 1e-4)
    s.t. Jc v' + Jc' v = 0                                         (rigid contacts)
         M v' + h = Jc^T f + S^T tau                               (dynamics)

with c''_d = -K_p (c - c*) - K_d c' (c* the CoM at reset, c*' = c*'' = 0). As published there
is no angular-momentum task and no friction cone (the force may even pull). The paper's form
(``paper_form=True``) adds a momentum task on the base angle, l'_d = -K_p I_c theta - K_d l,
with the same gains, and the friction cones on f (rows grouped "friction cone left/right foot").

One control step is the estimator's update plus one compiled call (``controllers.kernels.
tsid_rigid_step``). On a failed solve the controller raises ``controllers.qp.SolverError``
(infeasible cones: its subclass ``controllers.qp.QPInfeasible``): the run ends there, as a
crashed run did in the published study.
"""

from __future__ import annotations

import numpy as np

from controllers import kernels as ck
from controllers.common import F_MIN, MU, POSTURE_KD, POSTURE_KP, QP_REGULARIZATION
from controllers.estimation import KinematicEstimator
from controllers.lqr_tuning import TsidRigidGains
from controllers.qp import EqualityQP, InequalityQP, cone_row_groups, friction_cone_rows, run_control_step
from viscobal_env.model import BipedModel
from viscobal_env.sensors import Measurement

N_X = 15  # v' (7), f (4), tau (4)
W_POSTURE = 1e-2
W_FORCE = 1e-4


class TsidRigid:
    """The published TSID-Rigid balance controller.

    Args:
        gains: CoM PD gains (K_p [1/s^2], K_d [1/s]).
        model: the robot model (assumed perfect).
        paper_form: add the angular-momentum task and friction cones, as the paper writes it.
        estimator: source of the state estimates; defaults to the measurements themselves.
        qp_backend: solver of the paper form's QP (``controllers.qp.BACKENDS``).

    Attributes:
        qps: the QP by role, {"inverse dynamics"}.
    """

    name = "tsid-rigid"

    def __init__(
        self,
        gains: TsidRigidGains,
        model: BipedModel | None = None,
        *,
        paper_form: bool = False,
        estimator=None,
        qp_backend: str = "active-set",
    ) -> None:
        self.gains = gains
        self.model = model if model is not None else BipedModel()
        self.paper_form = paper_form
        self.estimator = estimator if estimator is not None else KinematicEstimator(self.model)
        if paper_form:
            G = np.zeros((6, N_X))
            G[:, 7:11], cone_upper = friction_cone_rows(MU, F_MIN)
            C_pattern = np.zeros((11, N_X))
            C_pattern[:7, :] = 1.0
            C_pattern[7:, :7] = 1.0
            self._qp = InequalityQP(
                np.ones((N_X, N_X)), C_pattern, G, groups=cone_row_groups("friction cone"), backend=qp_backend
            )
            self._qp.G[:] = G
            self._qp.upper[:] = cone_upper
        else:
            self._qp = EqualityQP(N_X, 11)
        self.qps = {"inverse dynamics": self._qp}
        p = self._params = np.zeros(ck.TR_SIZE + ck.TRS_SIZE)  # parameters, then the state
        p[ck.TR_KP] = gains.kp
        p[ck.TR_KD] = gains.kd
        p[ck.TR_W_POSTURE2] = W_POSTURE**2
        p[ck.TR_POSTURE_KP] = POSTURE_KP
        p[ck.TR_POSTURE_KD] = POSTURE_KD
        p[ck.TR_W_FORCE2] = W_FORCE**2
        p[ck.TR_PAPER_FORM] = 1.0 if paper_form else 0.0
        h_reg = p[ck.TR_H_REG : ck.TR_H_REG + N_X]
        h_reg[:] = QP_REGULARIZATION
        h_reg[3:7] += W_POSTURE**2
        h_reg[7:11] += W_FORCE**2
        self._state = p[ck.TR_SIZE :]
        self._tau = self._state[ck.TRS_TAU : ck.TRS_TAU + 4]
        #: the QP the "osqp" backend solves in Python between the kernel's two stages (None: compiled)
        self._python_qp = None if self._qp.compiled else self._qp
        self._qp_ws = self._qp.workspace

    @property
    def com_ref(self) -> np.ndarray:
        """CoM reference c* [m], set at ``reset``."""
        return self._params[ck.TR_COM_REF : ck.TR_COM_REF + 2]

    @property
    def last_solution(self) -> np.ndarray:
        """The latest QP solution x = (v' [7], f [4], tau [4]) (a copy)."""
        return self._qp.x.copy()

    def reset(self, meas: Measurement) -> None:
        """Take the CoM at the first measurement as the reference c*."""
        self.estimator.reset(meas)
        self.com_ref[:] = self.estimator.update(meas).com
        self._qp.reset()

    def compute(self, meas: Measurement) -> np.ndarray:
        """Joint torques (rhip, rknee, lhip, lknee) for this control step."""
        est = self.estimator.update(meas)
        run_control_step(self._step, self._python_qp, est, meas)
        return self._tau.copy()

    def _step(self, stage: int, est, meas: Measurement) -> None:
        if ck.tsid_rigid_step(stage, est.terms.buffer, est.vector, meas.q, meas.v, self._params, *self._qp_ws):
            self._qp.check()
