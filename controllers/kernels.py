"""Compiled per-step work of the controllers: task and constraint rows, and one fused kernel per controller.

Each controller's ``compute`` is one call of its ``*_step`` kernel (after the estimator's
update): it builds the QP rows in the QP's own workspace (``controllers.qp.QP``), solves it
with ``controllers.active_set.qp_solve`` and writes the torques, all in compiled code. The
``stage`` argument splits a step for the "osqp" backend, whose solve runs in Python:
STAGE_LOAD builds the inequality QP and returns, STAGE_FINISH takes its solution from there
on; STAGE_ALL does everything. A step returns 0, or 1 + the index of the QP that failed (the
caller raises through that QP's ``check``).

Parameters, then outputs and state, live in one float array per controller, laid out by the
``*_`` index constants below (the state block starts at ``*_SIZE``). The estimates come as
``Estimate.vector`` (c, c', l, f, f'): few arguments, since each one costs dispatch time.
Also here: the exact working-set stage of the "osqp" backend (``working_set_solve``). All
kernels are ``viscobal_env.jit.kernel``s.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.active_set import (
    MAT_C,
    MAT_G,
    MAT_H,
    QP_OK,
    VEC_D,
    VEC_G,
    VEC_UP,
    VEC_X,
    qp_solve,
)
from controllers.estimation import E_COM, E_COM_VEL, E_DF, E_F, E_L
from viscobal_env import kernels as vk
from viscobal_env.jit import kernel

STAGE_ALL, STAGE_LOAD, STAGE_FINISH = 0, 1, 2


@kernel
def _lu_solve(kkt, sol, size):
    """Solve kkt[:size, :size] z = sol[:size] in place by LU with partial pivoting.

    Returns the smallest pivot relative to the largest entry, or 0 on an exactly zero pivot
    or a non-finite solution (non-finite data).
    """
    scale = 0.0
    for i in range(size):
        for j in range(size):
            a = abs(kkt[i, j])
            if a > scale:
                scale = a
    if scale == 0.0:
        return 0.0
    min_ratio = np.inf
    for k in range(size):
        p = k
        best = abs(kkt[k, k])
        for i in range(k + 1, size):
            a = abs(kkt[i, k])
            if a > best:
                best = a
                p = i
        ratio = best / scale
        if ratio < min_ratio:
            min_ratio = ratio
        if best == 0.0:
            return 0.0
        if p != k:
            for j in range(size):
                tmp = kkt[k, j]
                kkt[k, j] = kkt[p, j]
                kkt[p, j] = tmp
            tmp = sol[k]
            sol[k] = sol[p]
            sol[p] = tmp
        pivot = kkt[k, k]
        for i in range(k + 1, size):
            factor = kkt[i, k] / pivot
            if factor != 0.0:
                for j in range(k + 1, size):
                    kkt[i, j] -= factor * kkt[k, j]
                sol[i] -= factor * sol[k]
    for i in range(size - 1, -1, -1):
        acc = sol[i]
        for j in range(i + 1, size):
            acc -= kkt[i, j] * sol[j]
        sol[i] = acc / kkt[i, i]
        if not np.isfinite(sol[i]):
            return 0.0
    return min_ratio


@kernel
def working_set_solve(H, g, C, d, G, lo, up, side, tol, kkt, sol, x, y, info):
    """KKT point of a working set of min 1/2 x'Hx + g'x s.t. C x = d, lo <= G x <= up.

    The rows of G with ``side`` != 0 are held at their bound (+1 upper, -1 lower).
    Fills x (n,) and y (n_eq + n_in,) with H x + g + C'y_eq + G'y_in = 0 (y_in = 0 off the
    working set). ``info`` receives: [0] the smallest relative LU pivot, [1] the inactive row
    violating its bounds the most beyond tol (1 + max|G x|), or -1, [2] the working-set row
    whose multiplier has the wrong sign the most beyond tol (1 + max|y|), or -1.
    """
    n = H.shape[0]
    n_eq = C.shape[0]
    n_in = G.shape[0]
    k = 0
    for i in range(n_in):
        if side[i] != 0:
            k += 1
    m = n_eq + k
    size = n + m
    for i in range(size):
        for j in range(size):
            kkt[i, j] = 0.0
    for i in range(n):
        for j in range(n):
            kkt[i, j] = H[i, j]
        sol[i] = -g[i]
    for r in range(n_eq):
        for j in range(n):
            kkt[n + r, j] = C[r, j]
            kkt[j, n + r] = C[r, j]
        sol[n + r] = d[r]
    r = n_eq
    for i in range(n_in):
        if side[i] != 0:
            for j in range(n):
                kkt[n + r, j] = G[i, j]
                kkt[j, n + r] = G[i, j]
            sol[n + r] = up[i] if side[i] > 0 else lo[i]
            r += 1
    info[0] = _lu_solve(kkt, sol, size)
    info[1] = -1.0
    info[2] = -1.0
    for j in range(n):
        x[j] = sol[j]
    y_scale = 0.0
    for r in range(n_eq):
        y[r] = sol[n + r]
        y_scale = max(y_scale, abs(y[r]))
    r = n_eq
    for i in range(n_in):
        if side[i] != 0:
            y[n_eq + i] = sol[n + r]
            r += 1
        else:
            y[n_eq + i] = 0.0
        y_scale = max(y_scale, abs(y[n_eq + i]))
    gx_scale = 0.0
    worst = -np.inf
    worst_row = -1
    for i in range(n_in):
        gx = 0.0
        for j in range(n):
            gx += G[i, j] * x[j]
        gx_scale = max(gx_scale, abs(gx))
        if side[i] == 0:
            violation = max(gx - up[i], lo[i] - gx)
            if violation > worst:
                worst = violation
                worst_row = i
    if worst_row >= 0 and worst > tol * (1.0 + gx_scale):
        info[1] = worst_row
    worst = -np.inf
    worst_row = -1
    for i in range(n_in):
        if side[i] != 0:
            wrong = -y[n_eq + i] * side[i]
            if wrong > worst:
                worst = wrong
                worst_row = i
    if worst_row >= 0 and worst > tol * (1.0 + y_scale):
        info[2] = worst_row


@kernel
def viability_bounds(s, ds, s_max_in, a_max_in, horizon, margin, out):
    """Per-row upper bounds on s'' of ``controllers.tsid_flex_k.viability_upper_bounds``, into ``out``."""
    d2 = horizon * horizon
    for i in range(s.shape[0]):
        si = s[i]
        vi = ds[i]
        s_max = s_max_in[i]
        a_max = a_max_in[i]
        if si >= s_max:
            s_max = (si + vi * vi / (2.0 * a_max) if vi > 0.0 else si) + margin
        elif vi > 0.0:
            stop = vi * vi / (2.0 * (s_max - si))
            if stop > a_max:
                a_max = stop
        gap = s_max - si
        p_bound = 2.0 * (gap - horizon * vi) / d2
        if vi <= 0.0 or p_bound > -vi / horizon:
            u_a = p_bound
        elif gap > 0.0:
            u_a = min(-vi * vi / (2.0 * gap), -vi / horizon)
        else:
            u_a = 0.0
        b = 2.0 * horizon * vi + a_max * d2
        c = vi * vi - 2.0 * a_max * (gap - horizon * vi)
        disc = b * b - 4.0 * d2 * c
        u_c = (-b + np.sqrt(disc)) / (2.0 * d2) if disc >= 0.0 else -vi / horizon
        if u_c < -vi / horizon:
            u_c = -vi / horizon
        out[i] = min(u_a, u_c)


@kernel
def tsid_equality_rows(M, h, Jc, rhs4, rigid_contacts, C, d):
    """Equality rows of the TSID QPs over x = (v' 7, f 4, tau 4), written into (C (11, 15), d).

    Rows 0-6: the dynamics M v' - Jc^T f - S^T tau = -h. Rows 7-10: the rigid contacts
    Jc v' = rhs4 (rhs4 = -Jc' v) if ``rigid_contacts``, else the force equality f = rhs4.
    """
    for i in range(11):
        for j in range(15):
            C[i, j] = 0.0
    for i in range(7):
        for j in range(7):
            C[i, j] = M[i, j]
        for r in range(4):
            C[i, 7 + r] = -Jc[r, i]
        d[i] = -h[i]
    for j in range(4):
        C[3 + j, 11 + j] = -1.0
        if rigid_contacts:
            for k in range(7):
                C[7 + j, k] = Jc[j, k]
        else:
            C[7 + j, 7 + j] = 1.0
        d[7 + j] = rhs4[j]


@kernel
def least_squares_rows(A, b, w2, H, grad):
    """Add w2 || A v' - b ||^2 to (H, grad) over the first A.shape[1] variables (H += w2 A'A, grad -= w2 A'b)."""
    k = A.shape[0]
    n = A.shape[1]
    for i in range(n):
        acc = 0.0
        for r in range(k):
            acc += A[r, i] * b[r]
        grad[i] -= w2 * acc
        for j in range(i, n):
            s = 0.0
            for r in range(k):
                s += A[r, i] * A[r, j]
            H[i, j] += w2 * s
            if j != i:
                H[j, i] += w2 * s


@kernel
def force_distribution_terms(
    com, com_vel, com_ref, ang_mom, theta, robot_inertia, foot_pos, mass, gravity, kp, kd, reg, H, grad
):
    """H = X'X + reg I and grad = -X' x''_d of the force-distribution QP (``controllers.force_distribution``)."""
    r0 = mass * (-kp * (com[0] - com_ref[0]) - kd * com_vel[0])
    r1 = mass * (-kp * (com[1] - com_ref[1]) - kd * com_vel[1] + gravity)
    r2 = -kp * robot_inertia * theta - kd * ang_mom
    X = np.zeros((3, 4))
    X[0, 0] = X[0, 2] = X[1, 1] = X[1, 3] = 1.0
    for foot in range(2):
        X[2, 2 * foot] = -(foot_pos[2 * foot + 1] - com[1])
        X[2, 2 * foot + 1] = foot_pos[2 * foot] - com[0]
    for i in range(4):
        grad[i] = -(X[0, i] * r0 + X[1, i] * r1 + X[2, i] * r2)
        for j in range(4):
            H[i, j] = X[0, i] * X[0, j] + X[1, i] * X[1, j] + X[2, i] * X[2, j]
        H[i, i] += reg


@kernel
def flex_k_task(
    com,
    com_vel,
    com_ref,
    ang_mom,
    theta,
    robot_inertia,
    foot_pos,
    Jc,
    Jc_dot_v,
    f,
    df,
    gains,
    K,
    mass,
    gravity,
    A,
    target,
):
    """Feedback-linearisation rows of TSID-Flex-K: A v' = target (``controllers.tsid_flex_k``).

    A = [X_c; X_l] (-K) Jc (3 x 7), target = (s_d, l'''_d - N_l) + K [X_c; X_l] Jc' v.
    """
    kp, kd, ka, kj = gains[0], gains[1], gains[2], gains[3]
    acc_y = (f[0] + f[2]) / mass
    acc_z = (f[1] + f[3]) / mass - gravity
    jerk_y = (df[0] + df[2]) / mass
    jerk_z = (df[1] + df[3]) / mass
    dl = 0.0
    ddl = 0.0
    n_l = 0.0
    X = np.zeros((3, 4))
    for i in (0, 2):
        ry = foot_pos[i] - com[0]
        rz = foot_pos[i + 1] - com[1]
        wy = -df[i] / K - com_vel[0]
        wz = -df[i + 1] / K - com_vel[1]
        fy, fz, dfy, dfz = f[i], f[i + 1], df[i], df[i + 1]
        dl += ry * fz - rz * fy
        ddl += wy * fz + ry * dfz - wz * fy - rz * dfy
        n_l += fy * acc_z - fz * acc_y + 2.0 * wy * dfz - 2.0 * wz * dfy
        X[0, i] = 1.0 / mass
        X[1, i + 1] = 1.0 / mass
        X[2, i] = -fz / K - rz
        X[2, i + 1] = fy / K + ry
    target[0] = -kp * (com[0] - com_ref[0]) - kd * com_vel[0] - ka * acc_y - kj * jerk_y
    target[1] = -kp * (com[1] - com_ref[1]) - kd * com_vel[1] - ka * acc_z - kj * jerk_z
    target[2] = -kp * robot_inertia * theta - kd * ang_mom - ka * dl - kj * ddl - n_l
    for r in range(3):
        drift = 0.0
        for c in range(4):
            drift += X[r, c] * Jc_dot_v[c]
        target[r] += K * drift
        for j in range(7):
            acc = 0.0
            for c in range(4):
                acc += X[r, c] * Jc[c, j]
            A[r, j] = -K * acc


@kernel
def admittance_foot_acceleration(f_est, df_est, f_des, K, kf, kp_adm, kd_adm, rest_deflection, position_form, out):
    """Desired foot accelerations p''* of TSID-Adm (``controllers.tsid_adm``), into ``out``.

    With the deflection p = -f/K and p' = -f'/K: position form
    p''* = K_p^adm (p_0 - K_f (f_d - f) - p) - K_d^adm p'; velocity form
    p''* = K_d^adm (-K_f (f_d - f) - p').
    """
    for i in range(4):
        p_vel = -df_est[i] / K
        if position_form:
            target = rest_deflection[i] - kf * (f_des[i] - f_est[i])
            out[i] = kp_adm * (target + f_est[i] / K) - kd_adm * p_vel
        else:
            out[i] = kd_adm * (-kf * (f_des[i] - f_est[i]) - p_vel)


@kernel
def flex_k_cone_rows(B, f, df, Jc, Jc_dot_v, K, limit, a_max, horizon, margin, s, ds, bounds, G, upper):
    """Friction-cone rows of TSID-Flex-K on f'' = -K (Jc v' + Jc' v): G v' <= upper.

    s = B f and s' = B f' are the cone rows and their rates; ``bounds`` receives the viability
    bounds U on s'' (``viability_bounds``); then G = -K B Jc (v' columns) and
    upper = U + K B Jc' v.
    """
    rows = B.shape[0]
    for r in range(rows):
        acc_s = 0.0
        acc_ds = 0.0
        for c in range(4):
            acc_s += B[r, c] * f[c]
            acc_ds += B[r, c] * df[c]
        s[r] = acc_s
        ds[r] = acc_ds
    viability_bounds(s, ds, limit, a_max, horizon, margin, bounds)
    for r in range(rows):
        drift = 0.0
        for c in range(4):
            drift += B[r, c] * Jc_dot_v[c]
        upper[r] = bounds[r] + K * drift
        for j in range(7):
            acc = 0.0
            for c in range(4):
                acc += B[r, c] * Jc[c, j]
            G[r, j] = -K * acc


# ---------------------------------------------------------------------------------------------
# Fused control steps. ``tb`` is a ModelTerms buffer (viscobal_env.kernels offsets); ``e`` the
# estimate vector (c, c', l, f, f'); q, v, f_meas the measurement; ``p`` the controller's
# parameters followed by its state.


@kernel
def _terms(tb):
    """Views (M, h, Jc, Jc' v, foot positions) of a ModelTerms buffer."""
    M = tb[vk.OFF_M : vk.OFF_M + 49].reshape((7, 7))
    Jc = tb[vk.OFF_JC : vk.OFF_JC + 28].reshape((4, 7))
    return M, tb[vk.OFF_H : vk.OFF_H + 7], Jc, tb[vk.OFF_DJC : vk.OFF_DJC + 4], tb[vk.OFF_PF : vk.OFF_PF + 4]


@kernel
def _estimates(e):
    """Views (com, com_vel, f, df) and the value ang_mom of an estimate vector."""
    return e[E_COM : E_COM + 2], e[E_COM_VEL : E_COM_VEL + 2], e[E_L], e[E_F : E_F + 4], e[E_DF : E_DF + 4]


@kernel
def _solve_qp(mats, vecs, ints, index):
    """qp_solve, mapped to the step's return convention (0, or 1 + index of the failed QP)."""
    return 0 if qp_solve(mats, vecs, ints) == QP_OK else 1 + index


# Force distribution (Adm-Ctrl, TSID-Adm): p[FD_*]
FD_MASS, FD_GRAVITY, FD_KP, FD_KD, FD_REG = range(5)
FD_COM_REF = 5  # (2,)
FD_SIZE = 7


@kernel
def _force_distribution_stage(stage, tb, e, q, fd, mats, vecs, ints):
    """The force-distribution stage of Adm-Ctrl and TSID-Adm: load H, g of the QP, then solve it.

    (Its cone rows G, upper are constant.) Returns 0 to go on (solved, or nothing to do at
    STAGE_FINISH), -1 to stop after loading (STAGE_LOAD), or 1 if the solve failed.
    """
    if stage == STAGE_FINISH:
        return 0
    com, com_vel, ang_mom, _, _ = _estimates(e)
    force_distribution_terms(
        com, com_vel, fd[FD_COM_REF : FD_COM_REF + 2], ang_mom, math.atan2(q[3], q[2]), tb[vk.OFF_AG + 2],
        tb[vk.OFF_PF : vk.OFF_PF + 4], fd[FD_MASS], fd[FD_GRAVITY], fd[FD_KP], fd[FD_KD], fd[FD_REG], mats[MAT_H],
        vecs[VEC_G],
    )  # fmt: skip
    if stage == STAGE_LOAD:
        return -1
    return _solve_qp(mats, vecs, ints, 0)


# Adm-Ctrl: p[AC_*] after the force-distribution block; state s[ACS_*], s = p[AC_SIZE:]
AC_DT, AC_W_IK2, AC_POSTURE_KP, AC_REG = FD_SIZE, FD_SIZE + 1, FD_SIZE + 2, FD_SIZE + 3
AC_KF, AC_KP_POS, AC_KD_POS = FD_SIZE + 4, FD_SIZE + 8, FD_SIZE + 12  # (4,) each
AC_SIZE = FD_SIZE + 16
ACS_Q_CMD, ACS_F_DES, ACS_TAU, ACS_FOOT_VEL = 0, 4, 8, 12  # (4,) each
ACS_SIZE = 16


@kernel
def adm_ctrl_step(stage, tb, e, q, v, p, fd_mats, fd_vecs, fd_ints, ik_mats, ik_vecs, ik_ints):
    """One Adm-Ctrl step (``controllers.adm_ctrl``): force QP, admittance, per-limb IK, q_cmd, joint PD."""
    status = _force_distribution_stage(stage, tb, e, q, p, fd_mats, fd_vecs, fd_ints)
    if status:
        return max(status, 0)
    f = e[E_F : E_F + 4]
    s = p[AC_SIZE:]
    Jc = tb[vk.OFF_JC : vk.OFF_JC + 28].reshape((4, 7))
    f_des, foot_vel = s[ACS_F_DES : ACS_F_DES + 4], s[ACS_FOOT_VEL : ACS_FOOT_VEL + 4]
    x_fd = fd_vecs[VEC_X]
    for i in range(4):
        f_des[i] = x_fd[i]
        foot_vel[i] = -p[AC_KF + i] * (f_des[i] - f[i])
    # IK over the joint columns of Jc (the base columns are zeroed): H = Jj'Jj + (w^2 + eps) I,
    # g = -(Jj' p'_d - w^2 K_p q_j)
    H, g = ik_mats[MAT_H], ik_vecs[VEC_G]
    diag = p[AC_W_IK2] + p[AC_REG]
    for i in range(4):
        acc = 0.0
        for r in range(4):
            acc += Jc[r, 3 + i] * foot_vel[r]
        g[i] = -(acc - p[AC_W_IK2] * p[AC_POSTURE_KP] * q[4 + i])
        for j in range(4):
            acc = 0.0
            for r in range(4):
                acc += Jc[r, 3 + i] * Jc[r, 3 + j]
            H[i, j] = acc + (diag if i == j else 0.0)
    status = _solve_qp(ik_mats, ik_vecs, ik_ints, 1)
    if status:
        return status
    q_cmd, tau, dq = s[ACS_Q_CMD : ACS_Q_CMD + 4], s[ACS_TAU : ACS_TAU + 4], ik_vecs[VEC_X]
    for i in range(4):
        q_cmd[i] += p[AC_DT] * dq[i]
        tau[i] = p[AC_KP_POS + i] * (q_cmd[i] - q[4 + i]) - p[AC_KD_POS + i] * v[3 + i]
    return 0


# TSID-Adm: p[TA_*] after the force-distribution block; state s[TAS_*], s = p[TA_SIZE:]
TA_STIFFNESS, TA_KF, TA_KP_ADM, TA_KD_ADM, TA_POSITION_FORM = range(FD_SIZE, FD_SIZE + 5)
TA_DT, TA_W_POSTURE2, TA_POSTURE_KP, TA_POSTURE_KD = range(FD_SIZE + 5, FD_SIZE + 9)
TA_REST_DEFLECTION = FD_SIZE + 9  # (4,)
TA_H_REG = FD_SIZE + 13  # (15,) diagonal of the regularisation + posture Hessian
TA_SIZE = FD_SIZE + 28
TAS_F_DES, TAS_FOOT_ACC, TAS_TAU, TAS_RHS, TAS_F_EQ = 0, 4, 8, 12, 16  # (4,) each
TAS_SIZE = 20


@kernel
def tsid_adm_step(stage, tb, e, q, v, f_meas, p, fd_mats, fd_vecs, fd_ints, mats, vecs, ints):
    """One TSID-Adm step (``controllers.tsid_adm``): force QP, admittance, inverse-dynamics QP."""
    status = _force_distribution_stage(stage, tb, e, q, p, fd_mats, fd_vecs, fd_ints)
    if status:
        return max(status, 0)
    _, _, _, f, df = _estimates(e)
    s = p[TA_SIZE:]
    M, h, Jc, Jc_dot_v, _ = _terms(tb)
    f_des, acc = s[TAS_F_DES : TAS_F_DES + 4], s[TAS_FOOT_ACC : TAS_FOOT_ACC + 4]
    rhs, f_eq = s[TAS_RHS : TAS_RHS + 4], s[TAS_F_EQ : TAS_F_EQ + 4]
    f_des[:] = fd_vecs[VEC_X, :4]
    admittance_foot_acceleration(
        f, df, f_des, p[TA_STIFFNESS], p[TA_KF], p[TA_KP_ADM], p[TA_KD_ADM],
        p[TA_REST_DEFLECTION : TA_REST_DEFLECTION + 4], p[TA_POSITION_FORM] != 0.0, acc,
    )  # fmt: skip
    H, g = mats[MAT_H], vecs[VEC_G]
    for i in range(15):
        g[i] = 0.0
        for j in range(15):
            H[i, j] = p[TA_H_REG + i] if i == j else 0.0
    for i in range(4):
        rhs[i] = acc[i] - Jc_dot_v[i]
        f_eq[i] = f_meas[i] + 0.5 * p[TA_DT] * df[i]
    least_squares_rows(Jc, rhs, 1.0, H, g)
    for j in range(4):
        g[3 + j] += p[TA_W_POSTURE2] * (p[TA_POSTURE_KP] * q[4 + j] + p[TA_POSTURE_KD] * v[3 + j])
    tsid_equality_rows(M, h, Jc, f_eq, False, mats[MAT_C], vecs[VEC_D])
    status = _solve_qp(mats, vecs, ints, 1)
    if status:
        return status
    s[TAS_TAU : TAS_TAU + 4] = vecs[VEC_X, 11:15]
    return 0


# TSID-Flex-K: p[FK_*]; state s[FKS_*], s = p[FK_SIZE:]
FK_MASS, FK_GRAVITY, FK_STIFFNESS, FK_DT, FK_HORIZON, FK_MARGIN, FK_W_POSTURE2, FK_CONES = range(8)
FK_POSTURE_KP, FK_POSTURE_KD = 8, 9
FK_GAINS = 10  # (4,) kp, kd, ka, kj
FK_COM_REF = 14  # (2,)
FK_POSTURE_REF = 16  # (7,)
FK_CONE_B = 23  # (6, 4) row-major
FK_CONE_LIMIT = 47  # (6,)
FK_A_MAX = 53  # (6,)
FK_H_REG = 59  # (15,)
FK_SIZE = 74
FKS_TAU, FKS_FORCE_ACC, FKS_F_EQ = 0, 4, 8  # (4,) each
FKS_TARGET = 12  # (3,)
FKS_TASK = 15  # (3, 7)
FKS_S, FKS_DS, FKS_U = 36, 42, 48  # (6,) each
FKS_SIZE = 54


@kernel
def flex_k_step(stage, tb, e, q, v, f_meas, p, mats, vecs, ints):
    """One TSID-Flex-K step (``controllers.tsid_flex_k``): feedback-linearisation QP with viability bounds."""
    com, com_vel, ang_mom, f, df = _estimates(e)
    s = p[FK_SIZE:]
    M, h, Jc, Jc_dot_v, foot_pos = _terms(tb)
    K = p[FK_STIFFNESS]
    if stage != STAGE_FINISH:
        A = s[FKS_TASK : FKS_TASK + 21].reshape((3, 7))
        target, f_eq = s[FKS_TARGET : FKS_TARGET + 3], s[FKS_F_EQ : FKS_F_EQ + 4]
        flex_k_task(
            com, com_vel, p[FK_COM_REF : FK_COM_REF + 2], ang_mom, math.atan2(q[3], q[2]), tb[vk.OFF_AG + 2], foot_pos,
            Jc, Jc_dot_v, f, df, p[FK_GAINS : FK_GAINS + 4], K, p[FK_MASS], p[FK_GRAVITY], A, target,
        )  # fmt: skip
        H, g = mats[MAT_H], vecs[VEC_G]
        for i in range(15):
            g[i] = 0.0
            for j in range(15):
                H[i, j] = p[FK_H_REG + i] if i == j else 0.0
        least_squares_rows(A, target, 1.0, H, g)
        # posture error e = (base y, base z, asin(sin theta), q_j) - reference
        w2, kp, kd = p[FK_W_POSTURE2], p[FK_POSTURE_KP], p[FK_POSTURE_KD]
        for j in range(7):
            if j < 2:
                e = q[j]
            elif j == 2:
                e = math.asin(min(1.0, max(-1.0, q[3])))  # round-off guard
            else:
                e = q[j + 1]
            g[j] += w2 * (kp * (e - p[FK_POSTURE_REF + j]) + kd * v[j])
        for i in range(4):
            f_eq[i] = f_meas[i] + 0.5 * p[FK_DT] * df[i]
        tsid_equality_rows(M, h, Jc, f_eq, False, mats[MAT_C], vecs[VEC_D])
        if p[FK_CONES] != 0.0:
            flex_k_cone_rows(
                p[FK_CONE_B : FK_CONE_B + 24].reshape((6, 4)), f, df, Jc, Jc_dot_v, K,
                p[FK_CONE_LIMIT : FK_CONE_LIMIT + 6], p[FK_A_MAX : FK_A_MAX + 6], p[FK_HORIZON], p[FK_MARGIN],
                s[FKS_S : FKS_S + 6], s[FKS_DS : FKS_DS + 6], s[FKS_U : FKS_U + 6], mats[MAT_G], vecs[VEC_UP],
            )  # fmt: skip
        if stage == STAGE_LOAD:
            return 0
        status = _solve_qp(mats, vecs, ints, 0)
        if status:
            return status
    x = vecs[VEC_X]
    for r in range(4):
        acc = Jc_dot_v[r]
        for j in range(7):
            acc += Jc[r, j] * x[j]
        s[FKS_FORCE_ACC + r] = -K * acc
        s[FKS_TAU + r] = x[11 + r]
    return 0


# TSID-Rigid: p[TR_*]; state s[TRS_*], s = p[TR_SIZE:]
TR_KP, TR_KD, TR_W_POSTURE2, TR_POSTURE_KP, TR_POSTURE_KD, TR_W_FORCE2, TR_PAPER_FORM = range(7)
TR_COM_REF = 7  # (2,)
TR_H_REG = 9  # (15,)
TR_SIZE = 24
TRS_TAU, TRS_ACC, TRS_RHS4, TRS_ANG_RHS = 0, 4, 6, 10  # tau (4), c''_d (2), -Jc' v (4), angular target (1)
TRS_SIZE = 11


@kernel
def tsid_rigid_step(stage, tb, e, q, v, p, mats, vecs, ints):
    """One TSID-Rigid step (``controllers.tsid_rigid``): CoM task QP with rigid contacts (+ paper form)."""
    com, com_vel, ang_mom, f, _ = _estimates(e)
    s = p[TR_SIZE:]
    M, h, Jc, Jc_dot_v, _ = _terms(tb)
    if stage != STAGE_FINISH:
        H, g = mats[MAT_H], vecs[VEC_G]
        for i in range(15):
            g[i] = 0.0
            for j in range(15):
                H[i, j] = p[TR_H_REG + i] if i == j else 0.0
        acc = s[TRS_ACC : TRS_ACC + 2]
        for i in range(2):
            acc[i] = -p[TR_KP] * (com[i] - p[TR_COM_REF + i]) - p[TR_KD] * com_vel[i] - tb[vk.OFF_DCOM + i]
        least_squares_rows(tb[vk.OFF_JCOM : vk.OFF_JCOM + 14].reshape((2, 7)), acc, 1.0, H, g)
        for j in range(4):
            g[3 + j] += p[TR_W_POSTURE2] * (p[TR_POSTURE_KP] * q[4 + j] + p[TR_POSTURE_KD] * v[3 + j])
            g[7 + j] -= p[TR_W_FORCE2] * f[j]
        if p[TR_PAPER_FORM] != 0.0:
            ang = s[TRS_ANG_RHS : TRS_ANG_RHS + 1]
            theta = math.atan2(q[3], q[2])
            ang[0] = -p[TR_KP] * tb[vk.OFF_AG + 2] * theta - p[TR_KD] * ang_mom - tb[vk.OFF_DAGV]
            least_squares_rows(tb[vk.OFF_AG : vk.OFF_AG + 7].reshape((1, 7)), ang, 1.0, H, g)
        rhs4 = s[TRS_RHS4 : TRS_RHS4 + 4]
        for i in range(4):
            rhs4[i] = -Jc_dot_v[i]
        tsid_equality_rows(M, h, Jc, rhs4, True, mats[MAT_C], vecs[VEC_D])
        if stage == STAGE_LOAD:
            return 0
        status = _solve_qp(mats, vecs, ints, 0)
        if status:
            return status
    s[TRS_TAU : TRS_TAU + 4] = vecs[VEC_X, 11:15]
    return 0
