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
with the same gains, and the friction cones on f (then OSQP solves it).

On a failed solve the controller raises ``controllers.qp.SolverError``: the run ends there,
as a crashed run did in the published study.
"""

from __future__ import annotations

import numpy as np

from controllers.common import F_MIN, MU, POSTURE_KD, POSTURE_KP, QP_REGULARIZATION
from controllers.estimation import KinematicEstimator
from controllers.kernels import least_squares_rows, tsid_equality_rows
from controllers.lqr_tuning import TsidRigidGains
from controllers.qp import EqualityQP, InequalityQP, friction_cone_rows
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
    """

    name = "tsid-rigid"

    def __init__(
        self,
        gains: TsidRigidGains,
        model: BipedModel | None = None,
        *,
        paper_form: bool = False,
        estimator=None,
    ) -> None:
        self.gains = gains
        self.model = model if model is not None else BipedModel()
        self.paper_form = paper_form
        self.estimator = estimator if estimator is not None else KinematicEstimator(self.model)
        self.com_ref = np.zeros(2)
        self._C = np.zeros((11, N_X))
        self._d = np.zeros(11)
        self._H = np.zeros((N_X, N_X))
        self._contact_rhs = np.zeros(4)
        self._ang_row = np.zeros((1, 7))
        self._ang_rhs = np.zeros(1)
        self._H0 = QP_REGULARIZATION * np.eye(N_X)
        for j in range(3, 7):
            self._H0[j, j] += W_POSTURE**2
        for i in range(7, 11):
            self._H0[i, i] += W_FORCE**2
        self._g = np.zeros(N_X)
        #: The latest QP solution x = (v' [7], f [4], tau [4]).
        self.last_solution = np.zeros(N_X)
        if paper_form:
            G = np.zeros((6, N_X))
            G[:, 7:11], self._cone_upper = friction_cone_rows(MU, F_MIN)
            self._G = G
            pattern = np.ones((N_X, N_X))
            C_pattern = np.zeros((11, N_X))
            C_pattern[:7, :] = 1.0
            C_pattern[7:, :7] = 1.0
            self._qp = InequalityQP(pattern, C_pattern, G)
        else:
            self._qp = EqualityQP(N_X, 11)

    def reset(self, meas: Measurement) -> None:
        """Take the CoM at the first measurement as the reference c*."""
        self.estimator.reset(meas)
        est = self.estimator.update(meas)
        self.com_ref[:] = est.com
        if self.paper_form:
            self._qp.reset()

    def compute(self, meas: Measurement) -> np.ndarray:
        """Joint torques (rhip, rknee, lhip, lknee) for this control step."""
        est = self.estimator.update(meas)
        t = est.terms
        kp, kd = self.gains.kp, self.gains.kd
        acc_des = -kp * (est.com - self.com_ref) - kd * est.com_vel
        H = self._H
        H[:] = self._H0
        g = self._g
        g[:] = 0.0
        least_squares_rows(t.J_com, acc_des - t.com_drift, 1.0, H, g)  # CoM task, weight 1
        g[3:7] += W_POSTURE**2 * (POSTURE_KP * meas.q[4:] + POSTURE_KD * meas.v[3:])
        g[7:11] -= W_FORCE**2 * est.f
        if self.paper_form:
            self._ang_row[0] = t.A_ang
            self._ang_rhs[0] = -kp * t.robot_inertia * est.theta - kd * est.ang_mom - t.ang_mom_drift
            least_squares_rows(self._ang_row, self._ang_rhs, 1.0, H, g)
        self._contact_rhs[:] = -t.Jc_dot_v
        C, d = self._C, self._d
        tsid_equality_rows(t.M, t.h, t.Jc, self._contact_rhs, True, C, d)
        if self.paper_form:
            x = self._qp.solve(H, g, C, d, self._G, self._cone_upper)
        else:
            x = self._qp.solve(H, g, C, d)
        self.last_solution = x
        return x[11:15].copy()
