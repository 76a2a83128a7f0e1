"""Compiled dense linear algebra of the controllers' QP layer (``viscobal_env.jit.kernel``)."""

from __future__ import annotations

import numpy as np

from viscobal_env.jit import kernel


@kernel
def kkt_solve(H, g, C, d, kkt, sol):
    """Solve [[H, C^T], [C, 0]] [x; lam] = [-g; d] by LU with partial pivoting, in place.

    ``kkt`` is an (n + m, n + m) workspace, ``sol`` (n + m,) receives (x, lam). Returns the
    smallest pivot relative to the largest entry of the KKT matrix, a cheap singularity
    indicator: it is ~1e-16 or 0 when C is row-rank deficient (an exactly dependent row
    eliminates to round-off), and it is returned before the back substitution when a pivot
    is exactly zero (sol is then undefined).
    """
    n = H.shape[0]
    m = C.shape[0]
    size = n + m
    for i in range(n):
        for j in range(n):
            kkt[i, j] = H[i, j]
        for j in range(m):
            kkt[i, n + j] = C[j, i]
        sol[i] = -g[i]
    for i in range(m):
        for j in range(n):
            kkt[n + i, j] = C[i, j]
        for j in range(m):
            kkt[n + i, n + j] = 0.0
        sol[n + i] = d[i]
    return _lu_solve(kkt, sol, size)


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
