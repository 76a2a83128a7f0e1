"""TSID-Flex-K: 4th-order feedback linearisation through the contact stiffness (docs/model.md §3.4, 3.5).

The contact force of a stiff-enough spring follows the foot: f = -K p, so f'' = -K p'' =
-K (Jc v' + Jc' v), and the CoM snap and the angular momentum's third derivative are affine in
v'. With estimates c, c', l, f, f' (c'' = sum f / m + g, c''' = sum f' / m, p' = -K^-1 f'):

    c'''' = X_c f'',                 X_c = (1/m) [I2 I2]
    l'''  = X_l f'' + N_l,           X_l per foot = (-f_z/K - (p_z - c_z), f_y/K + (p_y - c_y))
    N_l   = sum_i f_y c''_z - f_z c''_y + 2 (p'_y - c'_y) f'_z - 2 (p'_z - c'_z) f'_y
    l'    = sum_i (p_y - c_y) f_z - (p_z - c_z) f_y
    l''   = sum_i (p'_y - c'_y) f_z + (p_y - c_y) f'_z - (p'_z - c'_z) f_y - (p_z - c_z) f'_y

The desired snap and angular jerk share the four scalar LQR gains (CoM in metres, the angular
channel in momentum units, with the angular "position" I_c theta, as published)::

    s_d  = -K_p (c - c*) - K_d c' - K_a c'' - K_j c'''
    l'''_d = -K_p I_c theta - K_d l - K_a l' - K_j l''

QP over x = (v', f, tau)::

    min || [X_c; X_l] (-K) (Jc v' + Jc' v) - (s_d, l'''_d - N_l) ||^2
        + 0.3^2 || v' + 10 e + 2 sqrt(10) v ||^2          (posture on all 7 DoF)
    s.t. M v' + h = Jc^T f + S^T tau,   f = f_meas + dt/2 f'_est,
         B_f (-K) (Jc v' + Jc' v) <= U                    (friction cones, viability bounds)

with the posture error e = (base y - 0, base z - 0.569638, asin(sin theta), q_j): the
published reference is the *unlowered* base height. After the solve, f''_d = -K (Jc v'* + Jc' v)
is kept (``last_force_acc``): it is the EKF's control input at the next step.

Friction cones (``viability_upper_bounds``): each cone row s = b^T f <= s_max is bounded in
acceleration, s'' <= U, so that over the horizon Delta = 1.1 dt the row can still be stopped
before its limit with a deceleration of at most a_max = |b^T 1| f''_max (f''_max = 2e4 N/s^2).

One control step is the estimator's update plus one compiled call (``controllers.kernels.
flex_k_step``). The cone rows are grouped "viability bound f'' left foot" (rows 0-2) and
"... right foot" (rows 3-5): if they are infeasible the controller raises
``controllers.qp.QPInfeasible`` naming the group ("qp-infeasible: viability bound f'' left
foot"); any other failed solve raises ``controllers.qp.SolverError``. Either ends the run.
"""

from __future__ import annotations

import numpy as np

from controllers import kernels as ck
from controllers.common import F_MIN, MU, POSTURE_KD, POSTURE_KP, QP_REGULARIZATION
from controllers.estimation import KinematicEstimator
from controllers.kernels import viability_bounds
from controllers.lqr_tuning import TsidFlexKGains
from controllers.qp import InequalityQP, cone_row_groups, friction_cone_rows, run_control_step
from viscobal_env.model import BipedModel
from viscobal_env.robot import REFERENCE_BASE_HEIGHT
from viscobal_env.sensors import Measurement
from viscobal_env.validation import check_positive

N_X = 15
W_POSTURE = 0.3
FORCE_ACC_MAX = 2.0e4  # [N/s^2] f''_max of the viability bounds
HORIZON_FACTOR = 1.1  # Delta = 1.1 dt
VIOLATION_MARGIN = 1e-6  # added to the limit of rows that already violate it


def viability_upper_bounds(s, ds, s_max, a_max, horizon):
    """Upper bounds U on s'' keeping each row s <= s_max reachable-safe (docs/model.md §3.5).

    Per row, with Delta the horizon:

    - rows already at or past their limit (s >= s_max) get s_max <- s + s'^2/(2 a_max) if
      s' > 0 (else s), plus ``VIOLATION_MARGIN``;
    - for rows strictly inside, a_max is raised to the stopping deceleration
      s'^2 / (2 (s_max - s)) where that is larger;
    - position bound: P = 2 (s_max - s - Delta s') / Delta^2; U_a = P if s' <= 0 or
      P > -s'/Delta, else min(-s'^2 / (2 (s_max - s)), -s'/Delta) (0 at s = s_max);
    - viability bound: U_c = max(u1, -s'/Delta), u1 the larger root of
      Delta^2 u^2 + (2 Delta s' + a_max Delta^2) u + s'^2 - 2 a_max (s_max - s - Delta s') = 0
      (-s'/Delta if it has no real root), i.e. after one step with s'' = u the row can still
      stop: s'+ <= sqrt(2 a_max (s_max - s+));
    - U = min(U_a, U_c).

    The published rows have no lower limit (s_min = -1e100) and no velocity limit, so the
    library's lower bounds are never binding and its relaxation (drop the viability bound,
    then fall back to the position bound, when a lower bound exceeds U) never triggers; the
    velocity bound (about 1e103) is omitted.

    Args:
        s: row values, shape (k,).
        ds: their rates, shape (k,).
        s_max: row limits, shape (k,).
        a_max: per-row deceleration capacity, shape (k,), > 0.
        horizon: Delta [s].

    Returns:
        U, shape (k,).
    """
    out = np.empty(len(s))
    viability_bounds(
        np.asarray(s, dtype=np.float64),
        np.asarray(ds, dtype=np.float64),
        np.asarray(s_max, dtype=np.float64),
        np.asarray(a_max, dtype=np.float64),
        float(horizon),
        VIOLATION_MARGIN,
        out,
    )
    return out


class TsidFlexK:
    """The published TSID-Flex-K controller.

    Args:
        gains: the 4th-order LQR gains (K_p, K_d, K_a, K_j).
        model: the robot model (assumed perfect).
        contact_stiffness: K the controller assumes for the ground [N/m].
        control_period: dt of the compensation and of the viability horizon [s].
        estimator: source of the state estimates; defaults to the measurements themselves.
        friction_cones: impose the viability bounds (as published); False drops them.
        qp_backend: solver of the QP (``controllers.qp.BACKENDS``).

    Attributes:
        qps: the QP by role, {"inverse dynamics"}.
    """

    name = "tsid-flex-k"

    def __init__(
        self,
        gains: TsidFlexKGains,
        model: BipedModel | None = None,
        *,
        contact_stiffness: float = 2.0e5,
        control_period: float = 1e-3,
        estimator=None,
        friction_cones: bool = True,
        qp_backend: str = "active-set",
    ) -> None:
        check_positive("contact_stiffness", contact_stiffness, "[N/m]")
        check_positive("control_period", control_period, "[s]")
        self.gains = gains
        self.model = model if model is not None else BipedModel()
        self.stiffness = contact_stiffness
        self.dt = control_period
        self.friction_cones = friction_cones
        self.estimator = estimator if estimator is not None else KinematicEstimator(self.model)
        B, limit = friction_cone_rows(MU, F_MIN)
        C_pattern = np.zeros((11, N_X))
        C_pattern[:7, :] = 1.0
        C_pattern[7:, 7:11] = np.eye(4)
        G_pattern = np.zeros((6, N_X))
        G_pattern[:, :7] = 1.0
        H_pattern = np.zeros((N_X, N_X))
        H_pattern[:7, :7] = 1.0
        # Without cones the rows stay G = 0, upper = +inf (absent); with them the kernel writes both.
        self._qp = InequalityQP(
            H_pattern, C_pattern, G_pattern, groups=cone_row_groups("viability bound f''"), backend=qp_backend
        )
        self.qps = {"inverse dynamics": self._qp}
        p = self._params = np.zeros(ck.FK_SIZE + ck.FKS_SIZE)  # parameters, then the state
        p[ck.FK_MASS] = self.model.mass
        p[ck.FK_GRAVITY] = self.model.gravity
        p[ck.FK_STIFFNESS] = contact_stiffness
        p[ck.FK_DT] = control_period
        p[ck.FK_HORIZON] = HORIZON_FACTOR * control_period
        p[ck.FK_MARGIN] = VIOLATION_MARGIN
        p[ck.FK_W_POSTURE2] = W_POSTURE**2
        p[ck.FK_CONES] = 1.0 if friction_cones else 0.0
        p[ck.FK_POSTURE_KP] = POSTURE_KP
        p[ck.FK_POSTURE_KD] = POSTURE_KD
        p[ck.FK_GAINS : ck.FK_GAINS + 4] = [gains.kp, gains.kd, gains.ka, gains.kj]
        p[ck.FK_POSTURE_REF + 1] = REFERENCE_BASE_HEIGHT  # posture reference: joints 0, the unlowered base
        p[ck.FK_CONE_B : ck.FK_CONE_B + 24] = B.ravel()
        p[ck.FK_CONE_LIMIT : ck.FK_CONE_LIMIT + 6] = limit
        p[ck.FK_A_MAX : ck.FK_A_MAX + 6] = np.abs(B @ np.ones(4)) * FORCE_ACC_MAX
        h_reg = p[ck.FK_H_REG : ck.FK_H_REG + N_X]
        h_reg[:] = QP_REGULARIZATION
        h_reg[:7] += W_POSTURE**2
        self._state = p[ck.FK_SIZE :]
        self._tau = self._state[ck.FKS_TAU : ck.FKS_TAU + 4]
        self._force_acc = self._state[ck.FKS_FORCE_ACC : ck.FKS_FORCE_ACC + 4]
        #: the QP the "osqp" backend solves in Python between the kernel's two stages (None: compiled)
        self._python_qp = None if self._qp.compiled else self._qp
        self._qp_ws = self._qp.workspace

    @property
    def com_ref(self) -> np.ndarray:
        """CoM reference c* [m], set at ``reset``."""
        return self._params[ck.FK_COM_REF : ck.FK_COM_REF + 2]

    @property
    def last_force_acc(self) -> np.ndarray:
        """f''_d = -K (Jc v'* + Jc' v) of the latest step [N/s^2]: the EKF's next input."""
        return self._force_acc

    def reset(self, meas: Measurement) -> None:
        """Take the CoM at the first measurement as the reference c*; forget f''_d."""
        self.estimator.reset(meas)
        self.com_ref[:] = self.estimator.update(meas).com
        self._state[:] = 0.0
        self._qp.reset()

    def compute(self, meas: Measurement) -> np.ndarray:
        """Joint torques (rhip, rknee, lhip, lknee) for this control step."""
        est = self.estimator.update(meas, self._force_acc)  # u = f''_d of the previous step
        run_control_step(self._step, self._python_qp, est, meas)
        return self._tau.copy()

    def _step(self, stage: int, est, meas: Measurement) -> None:
        if ck.flex_k_step(stage, est.terms.buffer, est.vector, meas.q, meas.v, meas.f, self._params, *self._qp_ws):
            self._qp.check()
