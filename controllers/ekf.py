"""Momentum EKF: filtered CoM, CoM velocity, angular momentum, contact forces and their rates.

The published estimator (docs/model.md §4.1, paper Appendix B), a drop-in alternative to
``KinematicEstimator`` for the noisy runs.

State, measurement and input (2-D, forces ordered (L y, L z, R y, R z))::

    s = (c_y, c_z, c'_y, c'_z, l, f (4), f' (4))  in R^13   [m, m/s, kg m^2/s, N, N/s]
    z = (c, c', l, f) = H s + v,  H = [I_9 0],  v ~ N(0, R)  in R^9
    u = f''  in R^4  [N/s^2]  (zero for every controller except Flex-K)

Prediction over one step dt (an exact Taylor polynomial to the order shown), with
f_net = sum_i f_i, f'_net = sum_i f'_i, a x b = a_y b_z - a_z b_y, g = (0, -9.81) and the
contact points p_i taken from the kinematics at the measured q (p_i' neglected)::

    c''   = g + f_net / m,       c''' = f'_net / m,       c'''' = sum_i u_i / m
    l'    = sum_i (p_i - c) x f_i
    l''   = f_net x c' + sum_i (p_i - c) x f'_i
    l'''  = 2 f'_net x c' + sum_i (p_i - c) x u_i + f_net x c''
    c+  = c  + dt c'  + dt^2/2 c''  + dt^3/6 c'''  + dt^4/24 c''''
    c'+ = c' + dt c'' + dt^2/2 c''' + dt^3/6 c''''
    l+  = l  + dt l'  + dt^2/2 l''  + dt^3/6 l'''
    f+  = f  + dt f'  + dt^2/2 u
    f'+ = f' + dt u

Transition Jacobian F = d s+ / d s at the previous posterior: the linear blocks are exact
(c+ / c': dt I; c+ / f_i: dt^2/(2m) I; c+ / f'_i: dt^3/(6m) I; c'+ / f_i: dt/m I;
c'+ / f'_i: dt^2/(2m) I; f+ / f': dt I; unit diagonal). The l-row is the published
analytic approximation, with [a]_x = (-a_z, a_y) a 1 x 2 row::

    dl+/dc    = dt [f_net]_x + dt^2/2 [f'_net]_x
    dl+/dc'   = dt^2/2 [f_net]_x + dt^3/3 [f'_net]_x
    dl+/df_i  = dt [p_i - c]_x - dt^2/2 [c']_x
    dl+/df'_i = dt^2/2 [p_i - c]_x

It drops the dt^3 terms of the exact derivative: dt^3/6 [sum u]_x in dl+/dc,
-dt^3/6 [g]_x in dl+/df_i and -dt^3/3 [c']_x in dl+/df'_i (relative size ~1e-6).

Process and measurement noise::

    Q = B_u diag(sigma_u^2) B_u^T + B_d diag(sigma_d^2) B_d^T
    B_u (13 x 4), per force component: c rows dt^4/(24 m), c' rows dt^3/(6 m),
        l row dt^3 (the published placeholder, reproduced), f rows dt^2/2, f' rows dt
    B_d (13 x 2), a disturbance force at the CoM: c rows dt^2/(2 m) I_2, c' rows dt/m I_2
    R = diag(sigma_c^2 I_2, sigma_c'^2 I_2, sigma_l^2, sigma_f^2 I_4)

One step (the generic linear core ``kf_predict_covariance`` / ``kf_update``)::

    s- = taylor(s, u, p),  P- = F P F^T + Q
    S = H P- H^T + R,  K = P- H^T S^-1,  s = s- + K (z - H s-)
    P = (I - K H) P- (I - K H)^T + K R K^T        (Joseph form)

Initialisation (``reset``): s0 = (c0, c0', l0 = 0, f0, f0' = 0) from the measurement's
kinematics and forces, P0 = sigma_p0^2 I_13.

Timing: at step k the filter first predicts from the posterior of step k-1 to step k with
the input u_{k-1} applied over that interval (passed by the caller with z_k, as the
published Flex-K passes its previous f''_d) and the contact points of z_k, then fuses z_k.
Whether to predict is decided by the measurement time: an update whose ``meas.t`` equals
the previous one (the first ``update`` after ``reset`` with the reset measurement, or a
second measurement of the same instant) only fuses; a time step of ``dt`` predicts once
first; any other step raises ``ValueError``. (Two times within 1e-6 dt are the same instant.)

Failures are raised, never propagated as NaN: a non-finite measurement or input raises
``ValueError`` naming the step and leaves the filter unchanged; a step whose state or
covariance would become non-finite (overflow), or whose innovation covariance is not positive
definite, raises ``controllers.errors.EstimatorFailure`` (a ``ControllerFailure``, so the
episode ends as on a failed QP, and a ``FloatingPointError``), keeps the last finite state and
sets ``MomentumEKF.nonfinite``, after which ``update`` raises until ``reset``.

Implementation: one compiled kernel per step (time check, model terms at the measured (q, v),
predict, update) on a preallocated flat workspace; the covariance is symmetrised after each
product so it stays exactly symmetric. The step runs the generic core specialised to n = 13,
m = 9, H = [I_9 0] and a diagonal R: the same operations in the same order, so bit-identical
to ``kf_predict_covariance`` / ``kf_update``, without the products by H and R.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from controllers.errors import EstimatorFailure
from controllers.estimation import E_COM, E_COM_VEL, E_DF, E_F, E_L, Estimate
from viscobal_env import kernels as vk
from viscobal_env.errors import DimensionError
from viscobal_env.jit import kernel
from viscobal_env.model import BipedModel, ModelTerms
from viscobal_env.sensors import Measurement
from viscobal_env.validation import check_nonnegative, check_positive

#: Sizes of the state, the measurement and the input.
NX = 13
NZ = 9
NU = 4
#: State layout: c (2), c' (2), l (1), f (4), f' (4), that of ``Estimate.vector`` (the estimate is x).
IC, IDC, IL, IF, IDF = E_COM, E_COM_VEL, E_L, E_F, E_DF

#: Status codes of the kernels.
STATUS_OK = 0
STATUS_NONFINITE_INNOVATION = 1  # z - H x is not finite
STATUS_NOT_POSITIVE_DEFINITE = 2  # S = H P H^T + R has a pivot <= 0 or non-finite
STATUS_NONFINITE_INPUT = 3  # the measurement or the input u is not finite
STATUS_NONFINITE_POSTERIOR = 4  # the updated state or covariance is not finite
STATUS_BAD_TIME = 5  # the measurement time is neither the previous one nor the previous one + dt

# Layout of MomentumEKF's flat workspace (one array, so the step kernel has few arguments).
_SIZES = (
    ("x", NX),  # posterior state
    ("P", NX * NX),  # posterior covariance
    ("F", NX * NX),  # transition Jacobian (constant linear blocks, l-row per step)
    ("Q", NX * NX),  # process noise
    ("H", NZ * NX),  # measurement matrix [I_9 0]
    ("R", NZ * NZ),  # measurement noise
    ("K", NX * NZ),  # last Kalman gain
    ("out", NX),  # copy of x handed out through the Estimate
    ("z", NZ),  # measurement (c, c', l, f)
    ("p", 4),  # contact points (L y, L z, R y, R z) [m]
    ("xn", NX),  # candidate state of this step
    ("Pn", NX * NX),  # candidate covariance of this step
    ("Wnn", 3 * NX * NX),  # scratch of the core, (3, n, n)
    ("Wmn", 3 * NZ * NX),  # scratch of the core, (3, m, n)
    ("S", NZ * NZ),  # innovation covariance / its Cholesky factor
    ("y", NZ),  # innovation
    ("cfg", 5),  # time of the last measurement, dt, mass, gravity, time tolerance
)
_OFF = {}
_end = 0
for _name, _size in _SIZES:
    _OFF[_name] = _end
    _end += _size
WORKSPACE_SIZE = _end
_X, _P, _F, _Q, _H, _R, _K = (_OFF[n] for n in ("x", "P", "F", "Q", "H", "R", "K"))
_OUT, _Z, _PF, _XN, _PN = (_OFF[n] for n in ("out", "z", "p", "xn", "Pn"))
_WNN, _WMN, _S, _Y, _CFG = (_OFF[n] for n in ("Wnn", "Wmn", "S", "y", "cfg"))


@dataclass(frozen=True, kw_only=True)
class EkfParams:
    """Noise model of the momentum EKF. Defaults are the published code's (``track_com.py``).

    ``paper_table4()`` gives the paper's Table 4 instead.
    """

    sigma_c: float = 1e-3  # [m] CoM position measurement noise
    sigma_dc: float = 6.371e-3  # [m/s] CoM velocity measurement noise (the code's gyro sigma)
    sigma_l: float = 0.1  # [kg m^2/s] angular-momentum measurement noise
    sigma_f: float = 1.0  # [N] contact-force measurement noise
    sigma_u: float = 1e4  # [N/s^2] force-acceleration (f'') process noise
    sigma_d: float = 10.0  # [N] disturbance force at the CoM (process noise)
    sigma_p0: float = 1e-2  # [state units] initial standard deviation, P0 = sigma_p0^2 I_13
    dt: float = 1e-3  # [s] filter period; must equal the control period

    def __post_init__(self) -> None:
        units = {
            "sigma_c": "[m]",
            "sigma_dc": "[m/s]",
            "sigma_l": "[kg m^2/s]",
            "sigma_f": "[N]",
            "sigma_u": "[N/s^2]",
            "sigma_d": "[N]",
            "sigma_p0": "[state units]",
            "dt": "[s]",
        }
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name in ("sigma_u", "sigma_d", "sigma_p0"):
                check_nonnegative(field.name, value, units[field.name])
            else:  # measurement noise (R must be positive definite) and the period
                check_positive(field.name, value, units[field.name])

    @classmethod
    def paper_table4(cls, mass: float | None = None) -> EkfParams:
        """The paper's Table 4: sigma_c' = 1e-2 m/s and a CoM-acceleration disturbance of 10.

        The table gives the disturbance as a CoM acceleration without a unit; read as
        10 m/s^2, it is the force sigma_d = 10 m [N] in this filter's B_d (which divides by
        m), whereas the published code's 10 N is only 10/m ~ 0.21 m/s^2.

        Args:
            mass: robot mass m [kg]; defaults to ``BipedModel().mass``.
        """
        m = BipedModel().mass if mass is None else mass
        check_positive("mass", m, "[kg]")
        return cls(sigma_dc=1e-2, sigma_d=10.0 * m)


DEFAULT_PARAMS = EkfParams()


# ---- generic linear Kalman-filter core ---------------------------------------------------------
# Products are written row by row (out[i, :] += a * B[k, :]) rather than as dot products: the
# independent updates pipeline, where 13-term dot products would wait on each addition.
@kernel
def _matmul(A, B, out):
    """Matrix product out = A B; out must not alias A or B."""
    out[:, :] = 0.0
    _matmul_add(A, B, out)


@kernel
def _matmul_add(A, B, out):
    """Accumulating product out += A B, skipping zero entries of A; out must not alias A or B."""
    for i in range(A.shape[0]):
        for k in range(A.shape[1]):
            a = A[i, k]
            if a != 0.0:  # F, H, R and I - K H are sparse
                for j in range(B.shape[1]):
                    out[i, j] += a * B[k, j]


@kernel
def _transpose(A, out):
    """Transpose out = A^T."""
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            out[j, i] = A[i, j]


@kernel
def _symmetrize(P):
    """P <- (P + P^T) / 2: the covariance stays exactly symmetric despite rounding."""
    n = P.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            s = 0.5 * (P[i, j] + P[j, i])
            P[i, j] = s
            P[j, i] = s


@kernel
def kf_predict_covariance(P, F, Q, W):
    """Covariance prediction P <- F P F^T + Q, in place (P symmetric: F P F^T = F (F P)^T).

    Args:
        P: symmetric covariance (n, n), overwritten.
        F: transition matrix (n, n).
        Q: process-noise covariance (n, n), symmetric.
        W: scratch (>= 2, n, n).
    """
    _matmul(F, P, W[0])
    _transpose(W[0], W[1])
    _matmul(F, W[1], P)
    for i in range(P.shape[0]):
        for j in range(P.shape[1]):
            P[i, j] += Q[i, j]
    _symmetrize(P)


@kernel
def _cholesky_in_place(S):
    """Overwrite the lower triangle of S with L, S = L L^T; False if S is not positive definite."""
    m = S.shape[0]
    for j in range(m):
        d = S[j, j]
        for k in range(j):
            d -= S[j, k] * S[j, k]
        if not d > 0.0:
            return False
        d = math.sqrt(d)
        S[j, j] = d
        for i in range(j + 1, m):
            s = S[i, j]
            for k in range(j):
                s -= S[i, k] * S[j, k]
            S[i, j] = s / d
    return True


@kernel
def _cholesky_solve_rows(L, B):
    """B <- S^-1 B in place for S = L L^T (m, m) and B (m, n): forward then back substitution."""
    m, n = B.shape
    for r in range(m):
        for k in range(r):
            a = L[r, k]
            for j in range(n):
                B[r, j] -= a * B[k, j]
        d = 1.0 / L[r, r]
        for j in range(n):
            B[r, j] *= d
    for r in range(m - 1, -1, -1):
        for k in range(r + 1, m):
            a = L[k, r]
            for j in range(n):
                B[r, j] -= a * B[k, j]
        d = 1.0 / L[r, r]
        for j in range(n):
            B[r, j] *= d


@kernel
def kf_update(x, P, H, R, z, K, y, S, Wmn, Wnn):
    """Measurement update with the Joseph-form covariance, in place on (x, P).

    y = z - H x, S = H P H^T + R, K = P H^T S^-1, x <- x + K y,
    P <- (I - K H) P (I - K H)^T + K R K^T (P symmetric: A P A^T = A (A P)^T).

    Args:
        x: prior state (n,), overwritten by the posterior.
        P: symmetric prior covariance (n, n), overwritten by the posterior.
        H: measurement matrix (m, n).
        R: measurement-noise covariance (m, m), symmetric positive definite.
        z: measurement (m,).
        K: the gain (n, m), output.
        y: the innovation (m,), output.
        S: scratch (m, m); holds the Cholesky factor of H P H^T + R on return.
        Wmn: scratch (>= 3, m, n).
        Wnn: scratch (>= 3, n, n).

    Returns:
        ``STATUS_OK``; ``STATUS_NONFINITE_INNOVATION`` or ``STATUS_NOT_POSITIVE_DEFINITE``
        leave (x, P) unchanged.
    """
    m, n = H.shape
    for r in range(m):
        s = z[r]
        for k in range(n):
            s -= H[r, k] * x[k]
        if not math.isfinite(s):
            return STATUS_NONFINITE_INNOVATION
        y[r] = s
    HP, KT, RKT = Wmn[0], Wmn[1], Wmn[2]
    A, AP, T = Wnn[0], Wnn[1], Wnn[2]
    _matmul(H, P, HP)
    _transpose(HP, T)  # P H^T (n, m) in the leading columns of T
    S[:, :] = R
    _matmul_add(H, T[:, :m], S)
    if not _cholesky_in_place(S):
        return STATUS_NOT_POSITIVE_DEFINITE
    KT[:, :] = HP
    _cholesky_solve_rows(S, KT)  # K^T = S^-1 H P
    _transpose(KT, K)
    for r in range(m):
        a = y[r]
        for i in range(n):
            x[i] += a * KT[r, i]
    _matmul(K, H, A)
    for i in range(n):
        for j in range(n):
            A[i, j] = (1.0 if i == j else 0.0) - A[i, j]
    _matmul(A, P, AP)
    _transpose(AP, T)
    _matmul(A, T, P)
    _matmul(R, KT, RKT)
    _matmul_add(K, RKT, P)
    _symmetrize(P)
    return STATUS_OK


class LinearKalmanFilter:
    """The linear Kalman filter on the generic core: x+ = F x + b + w, z = H x + v.

    (MomentumEKF runs the core specialised to its sizes, with bit-identical results.)

    Args:
        F: transition matrix (n, n).
        Q: process-noise covariance (n, n).
        H: measurement matrix (m, n).
        R: measurement-noise covariance (m, m), positive definite.
        x0: initial state (n,).
        P0: initial covariance (n, n).
    """

    def __init__(self, F, Q, H, R, x0, P0) -> None:
        self.F = np.array(F, dtype=np.float64)
        n = self.F.shape[0]
        self.Q = np.array(Q, dtype=np.float64)
        self.H = np.array(H, dtype=np.float64)
        m = self.H.shape[0]
        self.R = np.array(R, dtype=np.float64)
        self.x = np.array(x0, dtype=np.float64)
        self.P = np.array(P0, dtype=np.float64)
        expected = {"F": (n, n), "Q": (n, n), "H": (m, n), "R": (m, m), "x0": (n,), "P0": (n, n)}
        actual = {"F": self.F, "Q": self.Q, "H": self.H, "R": self.R, "x0": self.x, "P0": self.P}
        for name, shape in expected.items():
            if actual[name].shape != shape:
                raise DimensionError(f"{name} must have shape {shape}, got shape {actual[name].shape}")
        self.K = np.zeros((n, m))
        self.y = np.zeros(m)
        self._S = np.zeros((m, m))
        self._Wmn = np.zeros((3, m, n))
        self._Wnn = np.zeros((3, n, n))

    def predict(self, b=None) -> None:
        """Predict: x <- F x + b (b defaults to 0), P <- F P F^T + Q."""
        self.x = self.F @ self.x + (0.0 if b is None else np.asarray(b, dtype=np.float64))
        kf_predict_covariance(self.P, self.F, self.Q, self._Wnn)

    def update(self, z) -> None:
        """Fuse the measurement z (m,) with the Joseph-form update.

        Raises:
            FloatingPointError: the innovation is not finite or H P H^T + R is not
                positive definite (x, P unchanged).
        """
        z = np.asarray(z, dtype=np.float64)
        status = kf_update(self.x, self.P, self.H, self.R, z, self.K, self.y, self._S, self._Wmn, self._Wnn)
        if status != STATUS_OK:
            raise FloatingPointError(f"Kalman update failed: {_STATUS_TEXT[status]}")


# ---- the momentum model -------------------------------------------------------------------------
@kernel
def predict_state(x, u, p, dt, mass, gravity, out):
    """The Taylor prediction map s+ = taylor(s, u, p) of the module docstring.

    Args:
        x: state s (13,).
        u: force accelerations f'' (4,) [N/s^2].
        p: contact points (L y, L z, R y, R z) (4,) [m].
        dt: step [s].
        mass: m [kg].
        gravity: |g| [m/s^2] (g points along -z).
        out: the predicted state (13,), must not alias x.
    """
    cy, cz, dcy, dcz = x[IC], x[IC + 1], x[IDC], x[IDC + 1]
    fny = x[IF] + x[IF + 2]
    fnz = x[IF + 1] + x[IF + 3]
    dfny = x[IDF] + x[IDF + 2]
    dfnz = x[IDF + 1] + x[IDF + 3]
    ddcy = fny / mass
    ddcz = fnz / mass - gravity
    d3cy = dfny / mass
    d3cz = dfnz / mass
    d4cy = (u[0] + u[2]) / mass
    d4cz = (u[1] + u[3]) / mass
    dl = 0.0
    ddl = fny * dcz - fnz * dcy
    d3l = 2.0 * (dfny * dcz - dfnz * dcy) + fny * ddcz - fnz * ddcy
    for i in range(2):
        ay = p[2 * i] - cy
        az = p[2 * i + 1] - cz
        dl += ay * x[IF + 2 * i + 1] - az * x[IF + 2 * i]
        ddl += ay * x[IDF + 2 * i + 1] - az * x[IDF + 2 * i]
        d3l += ay * u[2 * i + 1] - az * u[2 * i]
    dt2 = dt * dt
    dt3 = dt2 * dt
    dt4 = dt3 * dt
    out[IC] = cy + dt * dcy + 0.5 * dt2 * ddcy + dt3 / 6.0 * d3cy + dt4 / 24.0 * d4cy
    out[IC + 1] = cz + dt * dcz + 0.5 * dt2 * ddcz + dt3 / 6.0 * d3cz + dt4 / 24.0 * d4cz
    out[IDC] = dcy + dt * ddcy + 0.5 * dt2 * d3cy + dt3 / 6.0 * d4cy
    out[IDC + 1] = dcz + dt * ddcz + 0.5 * dt2 * d3cz + dt3 / 6.0 * d4cz
    out[IL] = x[IL] + dt * dl + 0.5 * dt2 * ddl + dt3 / 6.0 * d3l
    for j in range(4):
        out[IF + j] = x[IF + j] + dt * x[IDF + j] + 0.5 * dt2 * u[j]
        out[IDF + j] = x[IDF + j] + dt * u[j]


@kernel
def fill_angular_row(F, x, p, dt):
    """Write the published l-row of the transition Jacobian at state x into F[IL, :].

    Args:
        F: transition Jacobian (13, 13); only row ``IL`` is written.
        x: state s (13,) at which to linearise (the previous posterior).
        p: contact points (4,) [m].
        dt: step [s].
    """
    dt2h = 0.5 * dt * dt
    dt3t = dt * dt * dt / 3.0
    fny = x[IF] + x[IF + 2]
    fnz = x[IF + 1] + x[IF + 3]
    dfny = x[IDF] + x[IDF + 2]
    dfnz = x[IDF + 1] + x[IDF + 3]
    # [a]_x = (-a_z, a_y)
    F[IL, IC] = -dt * fnz - dt2h * dfnz
    F[IL, IC + 1] = dt * fny + dt2h * dfny
    F[IL, IDC] = -dt2h * fnz - dt3t * dfnz
    F[IL, IDC + 1] = dt2h * fny + dt3t * dfny
    for i in range(2):
        ay = p[2 * i] - x[IC]
        az = p[2 * i + 1] - x[IC + 1]
        F[IL, IF + 2 * i] = -dt * az + dt2h * x[IDC + 1]
        F[IL, IF + 2 * i + 1] = dt * ay - dt2h * x[IDC]
        F[IL, IDF + 2 * i] = -dt2h * az
        F[IL, IDF + 2 * i + 1] = dt2h * ay


# ---- MomentumEKF's step: the linear core specialised to its sizes and to H = [I_9 0], R diagonal ----
# Same operations in the same order as kf_predict_covariance / kf_update (bit-identical results),
# without the products by H and R (selections and row scalings) and with constant loop bounds.
@kernel
def _product_13(A, B, out):
    """Product out = A B of (13, 13) matrices, skipping zero entries of A; out must not alias A or B."""
    for i in range(NX):
        for j in range(NX):
            out[i, j] = 0.0
        for k in range(NX):
            a = A[i, k]
            if a != 0.0:
                for j in range(NX):
                    out[i, j] += a * B[k, j]


@kernel
def _transpose_13(A, out):
    """Transpose out = A^T of a (13, 13) matrix."""
    for i in range(NX):
        for j in range(NX):
            out[j, i] = A[i, j]


@kernel
def _predict_covariance_13(P, F, Q, W0, W1):
    """``kf_predict_covariance`` for n = 13: P <- F P F^T + Q in place (W0, W1 scratch (13, 13))."""
    _product_13(F, P, W0)
    _transpose_13(W0, W1)
    _product_13(F, W1, P)
    for i in range(NX):
        for j in range(NX):
            P[i, j] += Q[i, j]
    _symmetrize(P)


@kernel
def _gain_13(x, P, R, z, K, y, S, KT):
    """The first half of ``kf_update`` for H = [I_9 0] (9, 13): innovation, gain, state.

    H x, H P and H P H^T are selections of x and P. Fills y, S (Cholesky factor), K^T (9, 13)
    and K, updates x. Returns ``STATUS_OK``, or the ``kf_update`` failure code (x unchanged).
    """
    for r in range(NZ):
        s = z[r] - x[r]
        if not math.isfinite(s):
            return STATUS_NONFINITE_INNOVATION
        y[r] = s
    for i in range(NZ):
        for j in range(NZ):
            S[i, j] = R[i, j] + P[j, i]  # R + H P H^T
    if not _cholesky_in_place(S):
        return STATUS_NOT_POSITIVE_DEFINITE
    for r in range(NZ):
        for j in range(NX):
            KT[r, j] = P[r, j]  # H P
    _cholesky_solve_rows(S, KT)  # K^T = S^-1 H P
    for i in range(NX):
        for r in range(NZ):
            K[i, r] = KT[r, i]
    for r in range(NZ):
        a = y[r]
        for i in range(NX):
            x[i] += a * KT[r, i]
    return STATUS_OK


@kernel
def _joseph_13(P, R, K, KT, A, AP, T):
    """The second half of ``kf_update``: P <- A P A^T + K R K^T, A = I - K H = I - [K 0], R diagonal.

    R K^T scales the rows of K^T. A, AP and T (13, 13) are scratch.
    """
    for i in range(NX):
        for j in range(NX):
            d = 1.0 if i == j else 0.0
            A[i, j] = d - K[i, j] if j < NZ else d
    _product_13(A, P, AP)
    _transpose_13(AP, T)
    _product_13(A, T, P)
    for r in range(NZ):  # R K^T (into AP, free again)
        d = R[r, r]
        for j in range(NX):
            AP[r, j] = d * KT[r, j]
    for i in range(NX):  # P += K (R K^T)
        for r in range(NZ):
            a = K[i, r]
            if a != 0.0:
                for j in range(NX):
                    P[i, j] += a * AP[r, j]
    _symmetrize(P)


@kernel
def ekf_step(ws, model_params, q, v, f_meas, u, t, terms):
    """One MomentumEKF step on its flat workspace ``ws``: time check, model terms, predict, update.

    Decides from t and the previous time whether to predict (``STATUS_BAD_TIME`` if t is
    neither), fills ``terms`` (``rigid_body_terms`` at (q, v), full), builds z = (c, c', l,
    f_meas) and p from them, works on candidate copies (xn, Pn) and commits them to
    (x, P, out) and the time only if everything stayed finite. One call per step: each call
    and each argument costs dispatch time.

    Returns:
        (``STATUS_*`` code, the filtered angular momentum, the base angle atan2(q[3], q[2])).
    """
    t_last, dt, mass, gravity, t_tol = ws[_CFG], ws[_CFG + 1], ws[_CFG + 2], ws[_CFG + 3], ws[_CFG + 4]
    gap = t - t_last
    if abs(gap) <= t_tol:
        predict = False
    elif abs(gap - dt) <= t_tol:
        predict = True
    else:
        return STATUS_BAD_TIME, 0.0, 0.0
    vk.rigid_body_terms(model_params, q, v, True, terms)
    x = ws[_X : _X + NX]
    P = ws[_P : _P + NX * NX].reshape((NX, NX))
    F = ws[_F : _F + NX * NX].reshape((NX, NX))
    z = ws[_Z : _Z + NZ]
    p = ws[_PF : _PF + 4]
    xn = ws[_XN : _XN + NX]
    Pn = ws[_PN : _PN + NX * NX].reshape((NX, NX))
    for j in range(2):
        z[IC + j] = terms[vk.OFF_COM + j]
        z[IDC + j] = terms[vk.OFF_VCOM + j]
    z[IL] = terms[vk.OFF_L]
    for j in range(4):
        z[IF + j] = f_meas[j]
        p[j] = terms[vk.OFF_PF + j]
    finite = True
    for j in range(NZ):
        finite = finite and math.isfinite(z[j])
    for j in range(4):
        finite = finite and math.isfinite(p[j]) and math.isfinite(u[j])
    if not finite:
        return STATUS_NONFINITE_INPUT, 0.0, 0.0
    Wnn = ws[_WNN : _WNN + 3 * NX * NX].reshape((3, NX, NX))
    Pn[:, :] = P
    if predict:
        fill_angular_row(F, x, p, dt)
        predict_state(x, u, p, dt, mass, gravity, xn)
        _predict_covariance_13(Pn, F, ws[_Q : _Q + NX * NX].reshape((NX, NX)), Wnn[0], Wnn[1])
    else:
        xn[:] = x
    R = ws[_R : _R + NZ * NZ].reshape((NZ, NZ))
    K = ws[_K : _K + NX * NZ].reshape((NX, NZ))
    KT = ws[_WMN : _WMN + NZ * NX].reshape((NZ, NX))
    status = _gain_13(xn, Pn, R, z, K, ws[_Y : _Y + NZ], ws[_S : _S + NZ * NZ].reshape((NZ, NZ)), KT)
    if status != STATUS_OK:
        return status, 0.0, 0.0
    _joseph_13(Pn, R, K, KT, Wnn[0], Wnn[1], Wnn[2])
    for j in range(NX):
        if not math.isfinite(xn[j]):
            return STATUS_NONFINITE_POSTERIOR, 0.0, 0.0
        for k in range(NX):
            if not math.isfinite(Pn[j, k]):
                return STATUS_NONFINITE_POSTERIOR, 0.0, 0.0
    x[:] = xn
    P[:, :] = Pn
    ws[_OUT : _OUT + NX] = xn
    ws[_CFG] = t
    return STATUS_OK, xn[IL], math.atan2(q[3], q[2])


_STATUS_TEXT = {
    STATUS_NONFINITE_INNOVATION: "the innovation z - H x is not finite",
    STATUS_NOT_POSITIVE_DEFINITE: "the innovation covariance H P H^T + R is not positive definite",
    STATUS_NONFINITE_INPUT: "the measurement z = (c, c', l, f) or the input u is not finite",
    STATUS_NONFINITE_POSTERIOR: "the updated state or covariance is not finite",
}


class MomentumEKF:
    """The published momentum EKF behind the ``KinematicEstimator`` interface.

    Args:
        model: the robot model (kinematics of the measured (q, v)).
        params: noise model and period; the published code's values by default.
        mass: m [kg] of the filter's dynamics; defaults to ``model.mass``.

    Attributes:
        terms: model terms at the last measured (q, v) (``Estimate.terms``).
        steps: number of successful ``update`` calls since ``reset``.
        nonfinite: True once a step produced a non-finite state or covariance (the stored
            state is then the last finite one and ``update`` raises until ``reset``).
    """

    def __init__(self, model: BipedModel, params: EkfParams = DEFAULT_PARAMS, mass: float | None = None) -> None:
        self.model = model
        self.params = params
        mass = model.mass if mass is None else mass
        check_positive("mass", mass, "[kg]")
        self.mass = float(mass)
        self.gravity = float(model.gravity)
        self.terms = ModelTerms()
        self._ws = np.zeros(WORKSPACE_SIZE)
        ws = self._ws
        self._x = ws[_X : _X + NX]
        self._P = ws[_P : _P + NX * NX].reshape(NX, NX)
        self._F = ws[_F : _F + NX * NX].reshape(NX, NX)
        self._Q = ws[_Q : _Q + NX * NX].reshape(NX, NX)
        self._H = ws[_H : _H + NZ * NX].reshape(NZ, NX)
        self._R = ws[_R : _R + NZ * NZ].reshape(NZ, NZ)
        self._K = ws[_K : _K + NX * NZ].reshape(NX, NZ)
        self._out = ws[_OUT : _OUT + NX]
        self._fill_constant_matrices()
        self._zero_u = np.zeros(NU)
        # time of the last measurement, dt, m, |g|, and the tolerance within which two times are the same instant
        ws[_CFG : _CFG + 5] = [0.0, params.dt, self.mass, self.gravity, 1e-6 * params.dt]
        self._is_reset = False
        self._ready = False  # reset and not non-finite: update may run
        self._nonfinite = False
        self.steps = 0
        out = self._out
        self._estimate = Estimate(
            self.terms, out[IC : IC + 2], out[IDC : IDC + 2], 0.0, out[IF : IF + 4], out[IDF : IDF + 4], 0.0, out
        )

    @property
    def nonfinite(self) -> bool:
        """True once a step produced a non-finite state or covariance, until ``reset``."""
        return self._nonfinite

    @nonfinite.setter
    def nonfinite(self, value: bool) -> None:
        self._nonfinite = bool(value)
        self._ready = self._is_reset and not self._nonfinite

    @property
    def _t_last(self) -> float:
        """Time of the last fused measurement [s]."""
        return float(self._ws[_CFG])

    def _fill_constant_matrices(self) -> None:
        """F's linear blocks, Q, H and R (docs/model.md §4.1)."""
        p, m = self.params, self.mass
        dt = p.dt
        F = self._F
        F[:] = np.eye(NX)
        for i in range(2):
            for axis in range(2):
                fi = IF + 2 * i + axis
                dfi = IDF + 2 * i + axis
                F[IC + axis, IDC + axis] = dt
                F[IC + axis, fi] = dt**2 / (2 * m)
                F[IC + axis, dfi] = dt**3 / (6 * m)
                F[IDC + axis, fi] = dt / m
                F[IDC + axis, dfi] = dt**2 / (2 * m)
                F[fi, dfi] = dt
        Bu = np.zeros((NX, NU))
        for j in range(NU):
            axis = j % 2
            Bu[IC + axis, j] = dt**4 / (24 * m)
            Bu[IDC + axis, j] = dt**3 / (6 * m)
            Bu[IL, j] = dt**3  # the published placeholder (not (p - c) x / 6)
            Bu[IF + j, j] = 0.5 * dt**2
            Bu[IDF + j, j] = dt
        Bd = np.zeros((NX, 2))
        Bd[IC : IC + 2] = dt**2 / (2 * m) * np.eye(2)
        Bd[IDC : IDC + 2] = dt / m * np.eye(2)
        self._Q[:] = p.sigma_u**2 * Bu @ Bu.T + p.sigma_d**2 * Bd @ Bd.T
        self._H[:, :NZ] = np.eye(NZ)
        self._R[:] = np.diag([p.sigma_c**2] * 2 + [p.sigma_dc**2] * 2 + [p.sigma_l**2] + [p.sigma_f**2] * 4)

    # ---- estimator interface --------------------------------------------------------------------
    def reset(self, meas: Measurement) -> None:
        """Start from s0 = (c0, c0', 0, f0, 0) at the kinematics of meas, P0 = sigma_p0^2 I.

        Raises:
            ValueError: the initial state is not finite.
        """
        t = self.model.compute(meas.q, meas.v, self.terms, full=True)
        x = self._x
        x[IC : IC + 2] = t.com
        x[IDC : IDC + 2] = t.com_vel
        x[IL] = 0.0
        x[IF : IF + 4] = meas.f
        x[IDF : IDF + 4] = 0.0
        if not np.all(np.isfinite(x)):
            self._is_reset = self._ready = False
            raise ValueError(f"MomentumEKF.reset: the initial state (c, c', l, f, f') is not finite: {x.tolist()}")
        self._P[:] = self.params.sigma_p0**2 * np.eye(NX)
        self._K[:] = 0.0
        self._out[:] = x
        self._ws[_CFG] = float(meas.t)
        self._is_reset = True
        self.steps = 0
        self.nonfinite = False

    def update(self, meas: Measurement, u: np.ndarray | None = None) -> Estimate:
        """Predict to ``meas.t`` (if time advanced by dt) with input u, then fuse the measurement.

        Args:
            meas: the noisy measurement; z = (c, c', l) from the kinematics at (q, v), and f.
            u: f'' [N/s^2] (4,) applied since the previous measurement (u_{k-1}; Flex-K's
                previous f''_d); None means zero. Ignored when no prediction happens.

        Returns:
            The ``Estimate`` (arrays owned by the filter, overwritten by the next call):
            com, com_vel, ang_mom, f, df filtered; terms at the measured (q, v); theta
            = atan2(q[3], q[2]).

        Raises:
            RuntimeError: ``reset`` was never called.
            ValueError: meas.t is neither the previous time nor the previous time + dt, or
                the measurement or u is not finite (the filter is unchanged).
            DimensionError: u is not of shape (4,).
            EstimatorFailure: (a ``ControllerFailure`` and a ``FloatingPointError``) the step
                produced a non-finite state or covariance, or an innovation covariance that is
                not positive definite (sets ``nonfinite``), or ``nonfinite`` was already set.
        """
        if not self._ready:
            self._raise_not_ready(meas)
        if u is None:
            u = self._zero_u
        else:
            if type(u) is not np.ndarray or u.dtype != np.float64:
                u = np.asarray(u, dtype=np.float64)
            if u.shape != (NU,):
                raise DimensionError(f"u must have shape (4,) [N/s^2], got shape {u.shape}")
        # the measurement's arrays are float64 (Measurement); others would compile their own variant
        status, ang_mom, theta = ekf_step(
            self._ws, self.model.packed, meas.q, meas.v, meas.f, u, meas.t, self.terms.buffer
        )
        if status != STATUS_OK:
            self._raise_failed_step(status, meas, u)
        self.steps += 1
        est = self._estimate
        est.ang_mom = ang_mom
        est.theta = theta
        return est

    def kernel_arguments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
        """(model parameters, terms buffer, estimate vector, workspace): ``ekf_step``'s arrays.

        For a caller that runs ``update`` in its own compiled loop (``agents.residual``), with
        ``ekf_step(workspace, model parameters, q, v, f, u, t, terms buffer)`` per step; the
        estimate vector is the workspace's posterior (``latest.vector``). The caller hands back
        the number of successful steps and the last one's scalars with ``record``. Only while
        ``update`` may run (reset, not non-finite): None otherwise.
        """
        if not self._ready:
            return None
        return self.model.packed, self.terms.buffer, self._out, self._ws

    def record(self, updates: int, ang_mom: float, theta: float) -> None:
        """Book ``updates`` successful steps run by the caller (``kernel_arguments``) and the last one's scalars."""
        self.steps += updates
        est = self._estimate
        est.ang_mom = ang_mom
        est.theta = theta

    def _raise_not_ready(self, meas: Measurement) -> None:
        if not self._is_reset:
            raise RuntimeError("MomentumEKF.update called before reset(meas)")
        raise EstimatorFailure(
            f"MomentumEKF step {self.steps + 1} (t = {meas.t:.6g} s): the filter became non-finite earlier; "
            "call reset()"
        )

    def _raise_failed_step(self, status: int, meas: Measurement, u: np.ndarray) -> None:
        step = self.steps + 1
        if status == STATUS_BAD_TIME:
            gap = float(meas.t) - self._t_last
            raise ValueError(
                f"MomentumEKF step {step}: measurement time {meas.t!r} s is {gap!r} s after the previous one; "
                f"expected 0 or dt = {self.params.dt!r} s"
            )
        where = f"MomentumEKF step {step} (t = {meas.t:.6g} s)"
        if status == STATUS_NONFINITE_INPUT:
            raise ValueError(f"{where}: {_STATUS_TEXT[status]}: z = {self.measurement.tolist()}, u = {u.tolist()}")
        self.nonfinite = True
        raise EstimatorFailure(f"{where}: {_STATUS_TEXT[status]}; the last finite state is kept")

    # ---- inspection -----------------------------------------------------------------------------
    @property
    def latest(self) -> Estimate:
        """The estimate of the latest ``update``."""
        return self._estimate

    @property
    def state(self) -> np.ndarray:
        """Copy of the posterior state s (13,) [m, m/s, kg m^2/s, N, N/s]."""
        return self._x.copy()

    @property
    def covariance(self) -> np.ndarray:
        """Copy of the posterior covariance P (13, 13)."""
        return self._P.copy()

    @property
    def last_gain(self) -> np.ndarray:
        """Copy of the Kalman gain K (13, 9) of the last update (zeros after reset)."""
        return self._K.copy()

    @property
    def measurement(self) -> np.ndarray:
        """Copy of the last measurement z = (c, c', l, f) (9,)."""
        return self._ws[_Z : _Z + NZ].copy()

    @property
    def process_noise(self) -> np.ndarray:
        """Copy of Q (13, 13)."""
        return self._Q.copy()

    @property
    def measurement_noise(self) -> np.ndarray:
        """Copy of R (9, 9)."""
        return self._R.copy()

    @property
    def measurement_matrix(self) -> np.ndarray:
        """Copy of H = [I_9 0] (9, 13)."""
        return self._H.copy()

    def predict_map(self, x, p, u=None) -> np.ndarray:
        """The prediction s+ = taylor(s, u, p) (allocating; for analysis and tests).

        Args:
            x: state (13,).
            p: contact points (L y, L z, R y, R z) (4,) [m].
            u: f'' (4,) [N/s^2]; None means zero.
        """
        out = np.zeros(NX)
        u = self._zero_u if u is None else np.asarray(u, dtype=np.float64)
        predict_state(
            np.asarray(x, dtype=np.float64),
            u,
            np.asarray(p, dtype=np.float64),
            self.params.dt,
            self.mass,
            self.gravity,
            out,
        )
        return out

    def jacobian(self, x, p) -> np.ndarray:
        """The transition Jacobian F (13, 13) used at state x with contact points p (allocating)."""
        F = self._F.copy()
        fill_angular_row(F, np.asarray(x, dtype=np.float64), np.asarray(p, dtype=np.float64), self.params.dt)
        return F
