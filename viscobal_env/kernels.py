"""Compiled physics: closed-form planar rigid-body terms, contact law, integrator, control step.

The kernels of the Gym task (observation, reward inputs) are in ``viscobal_env.env_kernels``;
``viscobal_env.jit.kernel`` keeps the on-disk cache of both consistent across files.

Rigid-body terms (``rigid_body_terms``)
---------------------------------------
Bodies: base, right thigh, right shank, left thigh, left shank. For a body point P with world
position p_P, the point Jacobian J_P (2 x 7) maps the generalised velocity v to the world
velocity of P, and the drift d_P = J_P' v is its acceleration when v' = 0 (the "classical"
acceleration, pinocchio's LOCAL_WORLD_ALIGNED convention). With omega_b = v[2] the base rate,
omega_t = omega_b + v_hip the thigh/shank rate, r_hb the base-origin->hip vector, r_P the
hip->P vector, s' the knee rate and e_t = R(theta + phi) (0, 1) the knee axis::

    d_P = omega_b x u_b - omega_b^2 r_hb - omega_t^2 r_P + 2 omega_t s' (z x e_t)

where u_b = R(theta) (v[0], v[1]) is the base velocity in world axes and z x (a_y, a_z) =
(-a_z, a_y). By the principle of virtual power (valid for the base-frame quasi-velocities of
the planar joint):

    M = sum_b m_b J_b^T J_b + I_b j_b^T j_b,   h = sum_b m_b J_b^T (d_b + (0, g))

with J_b the Jacobian of body b's COM and j_b its (constant) angular-velocity row. In the plane
the rotational inertia contributes no Coriolis term. The CoM, its Jacobian and drift are the
mass-weighted means; the centroidal angular momentum about world X is

    L = A_g v,  A_g = sum_b m_b (p_b - c) x J_b + I_b j_b,  dA_g v = sum_b m_b (p_b - c) x d_b

with a x b = a_y b_z - a_z b_y (the sum of m_b (p_b' - c') x p_b' vanishes).

Workspace layout: ``terms`` is a flat float64 buffer; the ``OFF_*`` constants below give the
offset of each quantity. ``viscobal_env.model.ModelTerms`` exposes named views of it.
"""

from __future__ import annotations

import numpy as np

from viscobal_env.jit import kernel

# ---- parameter vector (viscobal_env.robot.BipedParams.to_array field order) -----------------
P_BASE_M, P_BASE_I, P_BASE_CY, P_BASE_CZ = 0, 1, 2, 3
P_THIGH_M, P_THIGH_I, P_THIGH_CY, P_THIGH_CZ = 4, 5, 6, 7
P_SHANK_M, P_SHANK_I, P_SHANK_CY, P_SHANK_CZ = 8, 9, 10, 11
P_HIP_W, P_HIP_Z, P_KNEE_Y, P_KNEE_Z, P_ANKLE_Z, P_GRAVITY = 12, 13, 14, 15, 16, 17

# ---- rigid-body terms workspace ---------------------------------------------------------------
OFF_M = 0  # (7, 7) joint-space inertia matrix
OFF_H = 49  # (7,) Coriolis + gravity, h(q, v)
OFF_JC = 56  # (4, 7) contact Jacobian, rows (L y, L z, R y, R z)
OFF_DJC = 84  # (4,) contact drift Jc' v [m/s^2]
OFF_PF = 88  # (4,) foot positions (L y, L z, R y, R z) [m]
OFF_VF = 92  # (4,) foot velocities [m/s]
OFF_COM = 96  # (2,) CoM (y, z) [m]
OFF_VCOM = 98  # (2,) CoM velocity [m/s]
OFF_JCOM = 100  # (2, 7) CoM Jacobian
OFF_DCOM = 114  # (2,) CoM drift Jcom' v [m/s^2]
OFF_AG = 116  # (7,) centroidal angular-momentum row A_g
OFF_L = 123  # angular momentum about the CoM, world X [kg m^2/s]
OFF_DAGV = 124  # its drift dA_g v [N m]
OFF_SCRATCH = 125  # 7 points x (pos 2 + J 14 + drift 2)
N_POINTS = 7
POINT_STRIDE = 18
TERMS_SIZE = OFF_SCRATCH + N_POINTS * POINT_STRIDE

# ---- simulator parameter vector ---------------------------------------------------------------
S_KY, S_KZ, S_BY, S_BZ, S_MU = 0, 1, 2, 3, 4
S_DT, S_NSUB, S_FILTER_TAU = 5, 6, 7
S_COULOMB = 8  # 4 entries, joint order
S_FORCE_BOUND = 12
S_FORCE_LAG = 13
S_SPRING_K = 14  # 4 entries
S_SPRING_REST = 18  # 4 entries
S_POS_WEIGHT = 22  # w in q+ = q (+) dt (v + w dt v'): 0.5 published, 1.0 symplectic Euler
SIM_PARAMS_SIZE = 23

# ---- per-control-step report --------------------------------------------------------------------
R_COM, R_VCOM, R_ACOM, R_JCOM, R_SCOM = 0, 2, 4, 6, 8  # (y, z) each
R_L = 10  # centroidal angular momentum at the end of the step [kg m^2/s]
R_SUBSTEPS = 11  # sub-steps completed (= n_substeps unless diverged)
REPORT_SIZE = 12

# ---- status codes -------------------------------------------------------------------------------
STATUS_OK = 0
STATUS_NONFINITE_STATE = 1
STATUS_FORCE_BOUND = 2
STATUS_NONFINITE_INPUT = 3

# ---- simulator state buffer (one flat array, so that a control step is a 4-argument call) -----
X_Q = 0  # (8,) configuration
X_V = 8  # (7,) generalised velocity
X_F = 15  # (4,) stored contact force [N]
X_DF = 19  # (4,) its derivative -K p' [N/s]
X_REST = 23  # (4,) spring rest positions p0 [m]
X_CONTACT = 27  # (2,) contact flags (1.0 = in contact)
X_FILTER = 29  # (15,) torque filter: previous input (7), previous output (7), initialised flag
X_CMD = 44  # (7,) command: base generalised force (3), joint torques (4)
X_REPORT = 51  # (REPORT_SIZE,) per-control-step report
X_SCRATCH = X_REPORT + REPORT_SIZE  # sub-step scratch: gen, rhs, vdot, dq (7 each), q_new (8), chol (49)
STATE_SIZE = X_SCRATCH + 36 + 49


@kernel
def _point(p, q, v, leg, ct, st, on_shank, ly, lz, out):
    """Position, 2x7 Jacobian and drift of a body-fixed point (layout: pos 2, J 14, drift 2).

    ``leg`` is -1 for the base, 0 for the right leg, 1 for the left leg; (ct, st) are the cosine
    and sine of the leg's absolute angle theta + phi_hip (unused for the base). ``(ly, lz)`` is the
    point in the base frame (base), hip frame (thigh) or knee frame (shank); the lateral
    coordinate is given outward and mirrored here.
    """
    c = q[2]
    s = q[3]
    wb = v[2]
    uby = c * v[0] - s * v[1]
    ubz = s * v[0] + c * v[1]
    for k in range(2, 18):
        out[k] = 0.0
    out[2 + 0] = c
    out[2 + 7] = s
    out[2 + 1] = -s
    out[2 + 8] = c
    if leg < 0:
        ry = c * ly - s * lz
        rz = s * ly + c * lz
        out[0] = q[0] + ry
        out[1] = q[1] + rz
        out[2 + 2] = -rz
        out[2 + 9] = ry
        out[16] = -wb * ubz - wb * wb * ry
        out[17] = wb * uby - wb * wb * rz
        return
    sigma = -1.0 if leg == 0 else 1.0
    qi = 4 + 2 * leg
    vi = 3 + 2 * leg
    hy = sigma * p[P_HIP_W]
    hz = p[P_HIP_Z]
    rhy = c * hy - s * hz
    rhz = s * hy + c * hz
    if on_shank:
        ky = sigma * (p[P_KNEE_Y] + ly)
        kz = p[P_KNEE_Z] + q[qi + 1] + lz
    else:
        ky = sigma * ly
        kz = lz
    rpy = ct * ky - st * kz
    rpz = st * ky + ct * kz
    out[0] = q[0] + rhy + rpy
    out[1] = q[1] + rhz + rpz
    out[2 + 2] = -(rhz + rpz)
    out[2 + 9] = rhy + rpy
    out[2 + vi] = -rpz
    out[2 + 7 + vi] = rpy
    wt = wb + v[vi]
    dy = -wb * ubz - wb * wb * rhy - wt * wt * rpy
    dz = wb * uby - wb * wb * rhz - wt * wt * rpz
    if on_shank:
        out[2 + vi + 1] = -st
        out[2 + 7 + vi + 1] = ct
        sd = v[vi + 1]
        dy -= 2.0 * wt * sd * ct
        dz -= 2.0 * wt * sd * st
    out[16] = dy
    out[17] = dz


@kernel(inline="always")
def _add_body(terms, sc, o, m, inertia, g, hip_v, shank):
    """Add one body's terms to M and h: m J^T J + I j^T j and m J^T (d + (0, g)).

    The body's COM point block starts at ``sc[o]`` (``_point`` layout). Its Jacobian is
    non-zero in columns 0, 1, 2 (the base), then ``hip_v`` (its hip; -1 for the base) and, for a
    shank, ``hip_v + 1`` (its knee); only those products are formed. ``inline="always"``: the
    call sites pass constants, so the compiler unrolls the loops over known columns, with the
    same operations in the same order as the loop over a column table this replaced, so the same
    bits (docs/performance.md: the control step before and after).
    """
    gy = sc[o + 16]
    gz = sc[o + 17] + g
    ncols = 5 if shank else (4 if hip_v > 0 else 3)
    for a in range(ncols):
        i = a if a < 3 else hip_v + a - 3
        jyi = sc[o + 2 + i]
        jzi = sc[o + 9 + i]
        terms[OFF_H + i] += m * (jyi * gy + jzi * gz)
        # M is symmetric: each product once (the columns ascend, so j < i), written to both
        # halves (the same bits as computing M[j, i] on its own: products commute exactly)
        for b in range(a):
            j = b if b < 3 else hip_v + b - 3
            mij = m * (jyi * sc[o + 2 + j] + jzi * sc[o + 9 + j])
            terms[OFF_M + 7 * i + j] += mij
            terms[OFF_M + 7 * j + i] += mij
        terms[OFF_M + 8 * i] += m * (jyi * jyi + jzi * jzi)
    terms[OFF_M + 7 * 2 + 2] += inertia
    if hip_v > 0:
        terms[OFF_M + 7 * 2 + hip_v] += inertia
        terms[OFF_M + 7 * hip_v + 2] += inertia
        terms[OFF_M + 7 * hip_v + hip_v] += inertia


@kernel
def rigid_body_terms(p, q, v, full, terms):
    """Fill ``terms`` with M, h, contact kinematics and (if ``full``) CoM and momentum terms.

    Args:
        p: packed ``BipedParams``.
        q: configuration, shape (8,).
        v: generalised velocity, shape (7,).
        full: also compute the CoM, its Jacobian and drift, and the centroidal momentum.
        terms: flat workspace of size ``TERMS_SIZE``, written in place.
    """
    g = p[P_GRAVITY]
    sc = terms[OFF_SCRATCH:]
    # bodies 0..4: base, r-thigh, r-shank, l-thigh, l-shank COMs; points 5, 6: r-, l-ankle.
    c = q[2]
    s = q[3]
    cr = np.cos(q[4])
    sr = np.sin(q[4])
    cl = np.cos(q[6])
    sl = np.sin(q[6])
    ctr = c * cr - s * sr
    str_ = s * cr + c * sr
    ctl = c * cl - s * sl
    stl = s * cl + c * sl
    _point(p, q, v, -1, 1.0, 0.0, False, p[P_BASE_CY], p[P_BASE_CZ], sc[0:18])
    _point(p, q, v, 0, ctr, str_, False, p[P_THIGH_CY], p[P_THIGH_CZ], sc[18:36])
    _point(p, q, v, 0, ctr, str_, True, p[P_SHANK_CY], p[P_SHANK_CZ], sc[36:54])
    _point(p, q, v, 1, ctl, stl, False, p[P_THIGH_CY], p[P_THIGH_CZ], sc[54:72])
    _point(p, q, v, 1, ctl, stl, True, p[P_SHANK_CY], p[P_SHANK_CZ], sc[72:90])
    _point(p, q, v, 0, ctr, str_, True, 0.0, p[P_ANKLE_Z], sc[90:108])
    _point(p, q, v, 1, ctl, stl, True, 0.0, p[P_ANKLE_Z], sc[108:126])

    for k in range(OFF_M, OFF_H + 7):
        terms[k] = 0.0
    _add_body(terms, sc, 0, p[P_BASE_M], p[P_BASE_I], g, -1, False)
    _add_body(terms, sc, POINT_STRIDE, p[P_THIGH_M], p[P_THIGH_I], g, 3, False)
    _add_body(terms, sc, 2 * POINT_STRIDE, p[P_SHANK_M], p[P_SHANK_I], g, 3, True)
    _add_body(terms, sc, 3 * POINT_STRIDE, p[P_THIGH_M], p[P_THIGH_I], g, 5, False)
    _add_body(terms, sc, 4 * POINT_STRIDE, p[P_SHANK_M], p[P_SHANK_I], g, 5, True)

    # contact points: rows (L y, L z, R y, R z); point 6 is the left ankle, 5 the right.
    for foot in range(2):
        o = (6 - foot) * POINT_STRIDE
        for a in range(2):
            row = 2 * foot + a
            terms[OFF_PF + row] = sc[o + a]
            vel = 0.0
            for j in range(7):
                jj = sc[o + 2 + 7 * a + j]
                terms[OFF_JC + 7 * row + j] = jj
                vel += jj * v[j]
            terms[OFF_VF + row] = vel
            terms[OFF_DJC + row] = sc[o + 16 + a]

    if full:
        _centroidal_terms(p, v, terms)


@kernel
def _centroidal_terms(p, v, terms):
    """CoM, its Jacobian and drift, and the centroidal angular momentum (needs the point scratch)."""
    sc = terms[OFF_SCRATCH:]
    mtot = p[P_BASE_M] + 2.0 * p[P_THIGH_M] + 2.0 * p[P_SHANK_M]
    for k in range(OFF_COM, OFF_SCRATCH):
        terms[k] = 0.0
    for b in range(5):
        m = p[P_BASE_M] if b == 0 else (p[P_THIGH_M] if b == 1 or b == 3 else p[P_SHANK_M])
        o = b * POINT_STRIDE
        w = m / mtot
        terms[OFF_COM] += w * sc[o]
        terms[OFF_COM + 1] += w * sc[o + 1]
        terms[OFF_DCOM] += w * sc[o + 16]
        terms[OFF_DCOM + 1] += w * sc[o + 17]
        for j in range(14):
            terms[OFF_JCOM + j] += w * sc[o + 2 + j]
    cy = terms[OFF_COM]
    cz = terms[OFF_COM + 1]
    for a in range(2):
        acc = 0.0
        for j in range(7):
            acc += terms[OFF_JCOM + 7 * a + j] * v[j]
        terms[OFF_VCOM + a] = acc
    dagv = 0.0
    for b in range(5):
        if b == 0:
            m = p[P_BASE_M]
            inertia = p[P_BASE_I]
            hip_v = -1
        else:
            m = p[P_THIGH_M] if b == 1 or b == 3 else p[P_SHANK_M]
            inertia = p[P_THIGH_I] if b == 1 or b == 3 else p[P_SHANK_I]
            hip_v = 3 if b <= 2 else 5
        o = b * POINT_STRIDE
        ry = sc[o] - cy
        rz = sc[o + 1] - cz
        for j in range(7):
            terms[OFF_AG + j] += m * (ry * sc[o + 9 + j] - rz * sc[o + 2 + j])
        terms[OFF_AG + 2] += inertia
        if hip_v > 0:
            terms[OFF_AG + hip_v] += inertia
        dagv += m * (ry * sc[o + 17] - rz * sc[o + 16])
    ang = 0.0
    for j in range(7):
        ang += terms[OFF_AG + j] * v[j]
    terms[OFF_L] = ang
    terms[OFF_DAGV] = dagv


@kernel
def integrate_configuration(q, dq, q_out):
    """q_out = q (+) dq on R^2 x SO(2) x R^4, the planar joint's Lie-group update.

    The base increment (dq[0], dq[1]) is in the base frame and dq[2] is the rotation; the
    translation moves along the SE(2) exponential, exactly as pinocchio's ``integrate``::

        t = R(theta) V(dtheta) (dq0, dq1),  V(a) = [[sin a / a, -(1 - cos a)/a],
                                                    [(1 - cos a)/a, sin a / a]]
    """
    a = dq[2]
    if abs(a) < 1e-6:
        sa = 1.0 - a * a / 6.0
        ca = a / 2.0 - a * a * a / 24.0
    else:
        sa = np.sin(a) / a
        ca = (1.0 - np.cos(a)) / a
    ty = sa * dq[0] - ca * dq[1]
    tz = ca * dq[0] + sa * dq[1]
    c = q[2]
    s = q[3]
    q_out[0] = q[0] + c * ty - s * tz
    q_out[1] = q[1] + s * ty + c * tz
    cda = np.cos(a)
    sda = np.sin(a)
    q_out[2] = c * cda - s * sda
    q_out[3] = s * cda + c * sda
    for j in range(4):
        q_out[4 + j] = q[4 + j] + dq[3 + j]


@kernel(inline="always")
def cholesky_solve(A, b, chol, x):
    """Solve A x = b for a 7x7 symmetric positive-definite A (``chol`` is a 49-entry scratch).

    A non-positive pivot yields NaN, which the caller's finiteness check turns into divergence.
    ``inline="always"``: compiled into the sub-step that calls it (``control_step``), where the
    call's overhead was measurable; inlining the sub-step's other helpers too gained little and
    doubled the cold compile time (docs/performance.md).
    """
    n = 7
    for j in range(n):
        s = A[7 * j + j]
        for k in range(j):
            s -= chol[7 * j + k] * chol[7 * j + k]
        d = np.sqrt(s) if s > 0.0 else np.nan
        chol[7 * j + j] = d
        for i in range(j + 1, n):
            t = A[7 * i + j]
            for k in range(j):
                t -= chol[7 * i + k] * chol[7 * j + k]
            chol[7 * i + j] = t / d
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= chol[7 * i + k] * x[k]
        x[i] = t / chol[7 * i + i]
    for i in range(n - 1, -1, -1):
        t = x[i]
        for k in range(i + 1, n):
            t -= chol[7 * k + i] * x[k]
        x[i] = t / chol[7 * i + i]


@kernel
def contact_forces(pf, vf, rest, in_contact, sim_params, f, df):
    """Visco-elastic point contacts, per foot i (rows 2i, 2i+1 = y, z), in place.

    With d = p - p0 the displacement from the rest position and p' the foot velocity::

        f = -K d - B p'        (K = diag(K_y, K_z), B = diag(B_y, B_z))
        f_z <- max(f_z, 0)     (unilateral: damping may not pull)
        |f_y| <= mu f_z        (slip as force saturation; the anchor p0 is NOT moved)
        f' = -K p'             (the reported derivative omits -B p'', as the published code)

    A foot above its rest height (d_z > 0) carries no force and no derivative and is marked
    out of contact; when it comes back into contact its tangential anchor p0_y is reset to
    the current foot y (no lateral preload). ``mu < 0`` disables the slip saturation.
    """
    ky = sim_params[S_KY]
    kz = sim_params[S_KZ]
    by = sim_params[S_BY]
    bz = sim_params[S_BZ]
    mu = sim_params[S_MU]
    for i in range(2):
        iy = 2 * i
        iz = iy + 1
        dz = pf[iz] - rest[iz]
        if dz > 0.0:
            f[iy] = 0.0
            f[iz] = 0.0
            df[iy] = 0.0
            df[iz] = 0.0
            in_contact[i] = 0.0
            continue
        if in_contact[i] == 0.0:
            rest[iy] = pf[iy]
            in_contact[i] = 1.0
        fy = -ky * (pf[iy] - rest[iy]) - by * vf[iy]
        fz = -kz * dz - bz * vf[iz]
        if fz < 0.0:
            fz = 0.0
        if mu >= 0.0:
            lim = mu * fz
            if fy > lim:
                fy = lim
            elif fy < -lim:
                fy = -lim
        f[iy] = fy
        f[iz] = fz
        df[iy] = -ky * vf[iy]
        df[iz] = -kz * vf[iz]


@kernel
def control_step(p, sp, x, terms):
    """Advance the state by one control period: ``n_substeps`` sub-steps with the command held.

    ``x`` is the flat simulator state (``X_*`` offsets); the command is read from x[X_CMD:].
    On entry ``terms`` must hold ``rigid_body_terms(q, v, full=True)``; on exit it holds the
    terms of the new state (so the next call starts without recomputing them).
    Each sub-step of length dt (docs/model.md §2.1, 2.5):

    1. u = LPF(cmd) if the torque filter is on (first-order Tustin, tau_f = 1/(2 pi f_c))::

           y_k = (dt x_k + dt x_{k-1} - (dt - 2 tau_f) y_{k-1}) / (2 tau_f + dt)

       initialised on the first sub-step after reset with y = cmd, x_prev = 0, as published;
    2. joint Coulomb friction u_j -= tau_c,j sign(v_j), then passive joint springs
       u_j -= k_j (q_j - r_j);
    3. v' = M^-1 (u - h + Jc^T f), with f the stored contact force; in the published
       ("lagged") mode f was computed from the previous sub-step's state;
    4. v+ = v + dt v',  q+ = q (+) dt (v + w dt v'), with w = 1/2 as published (Euler in v,
       midpoint in q) or w = 1 (symplectic Euler: q+ = q (+) dt v+);
    5. the contact force is recomputed; in lagged mode from the kinematics *before* step 4.

    A non-finite new state stops the step before it is committed (status 1); a contact force
    beyond the bound stops it after (status 2). A non-finite command is refused (status 3).
    After the sub-steps, the report receives the CoM state and the finite-difference
    derivatives of docs/model.md §2.4 over the control period.

    Returns:
        A status code, ``STATUS_OK`` on success.
    """
    q = x[X_Q : X_Q + 8]
    v = x[X_V : X_V + 7]
    f = x[X_F : X_F + 4]
    df = x[X_DF : X_DF + 4]
    rest = x[X_REST : X_REST + 4]
    in_contact = x[X_CONTACT : X_CONTACT + 2]
    filt = x[X_FILTER : X_FILTER + 15]
    cmd = x[X_CMD : X_CMD + 7]
    report = x[X_REPORT : X_REPORT + REPORT_SIZE]
    scratch = x[X_SCRATCH:]
    for i in range(7):
        if not np.isfinite(cmd[i]):
            return STATUS_NONFINITE_INPUT
    n_sub = int(sp[S_NSUB])
    dt = sp[S_DT]
    tau_f = sp[S_FILTER_TAU]
    lag = sp[S_FORCE_LAG] > 0.0
    bound = sp[S_FORCE_BOUND]
    w_pos = sp[S_POS_WEIGHT]
    mtot = p[P_BASE_M] + 2.0 * p[P_THIGH_M] + 2.0 * p[P_SHANK_M]
    g = p[P_GRAVITY]

    vcom0y = terms[OFF_VCOM]
    vcom0z = terms[OFF_VCOM + 1]
    af0y = (f[0] + f[2]) / mtot
    af0z = (f[1] + f[3]) / mtot - g
    j0y = (df[0] + df[2]) / mtot
    j0z = (df[1] + df[3]) / mtot

    gen = scratch[0:7]
    rhs = scratch[7:14]
    vdot = scratch[14:21]
    dq = scratch[21:28]
    qn = scratch[28:36]
    chol = scratch[36:85]
    pf = terms[OFF_PF : OFF_PF + 4]
    vf = terms[OFF_VF : OFF_VF + 4]

    done = 0
    status = STATUS_OK
    for k in range(n_sub):
        if k > 0:
            rigid_body_terms(p, q, v, False, terms)
        for i in range(7):
            u = cmd[i]
            if tau_f > 0.0:
                if filt[14] == 0.0:
                    filt[i] = 0.0
                    filt[7 + i] = u
                y = (dt * u + dt * filt[i] - (dt - 2.0 * tau_f) * filt[7 + i]) / (2.0 * tau_f + dt)
                filt[i] = u
                filt[7 + i] = y
                u = y
            gen[i] = u
        filt[14] = 1.0
        for j in range(4):
            vj = v[3 + j]
            if vj > 0.0:
                gen[3 + j] -= sp[S_COULOMB + j]
            elif vj < 0.0:
                gen[3 + j] += sp[S_COULOMB + j]
            gen[3 + j] -= sp[S_SPRING_K + j] * (q[4 + j] - sp[S_SPRING_REST + j])
        if not lag:
            contact_forces(pf, vf, rest, in_contact, sp, f, df)
        for i in range(7):
            acc = gen[i] - terms[OFF_H + i]
            for r in range(4):
                acc += terms[OFF_JC + 7 * r + i] * f[r]
            rhs[i] = acc
        cholesky_solve(terms[OFF_M : OFF_M + 49], rhs, chol, vdot)
        finite = True
        for i in range(7):
            dq[i] = dt * (v[i] + w_pos * dt * vdot[i])
            if not np.isfinite(dq[i]) or not np.isfinite(vdot[i]):
                finite = False
        if not finite:
            status = STATUS_NONFINITE_STATE
            break
        integrate_configuration(q, dq, qn)
        for i in range(8):
            if not np.isfinite(qn[i]):
                finite = False
        if not finite:
            status = STATUS_NONFINITE_STATE
            break
        if lag:
            contact_forces(pf, vf, rest, in_contact, sp, f, df)
        for i in range(8):
            q[i] = qn[i]
        for i in range(7):
            v[i] += dt * vdot[i]
        done += 1
        over = False
        for i in range(4):
            if not abs(f[i]) <= bound:
                over = True
        if over:
            status = STATUS_FORCE_BOUND
            break

    rigid_body_terms(p, q, v, True, terms)
    if not lag:
        # keep the stored force consistent with the final state (idempotent at the next step)
        contact_forces(pf, vf, rest, in_contact, sp, f, df)
    # report: CoM state at the end and finite differences over the elapsed time
    span = done * dt if done > 0 else dt
    report[R_COM] = terms[OFF_COM]
    report[R_COM + 1] = terms[OFF_COM + 1]
    report[R_VCOM] = terms[OFF_VCOM]
    report[R_VCOM + 1] = terms[OFF_VCOM + 1]
    report[R_ACOM] = (terms[OFF_VCOM] - vcom0y) / span
    report[R_ACOM + 1] = (terms[OFF_VCOM + 1] - vcom0z) / span
    report[R_JCOM] = ((f[0] + f[2]) / mtot - af0y) / span
    report[R_JCOM + 1] = ((f[1] + f[3]) / mtot - g - af0z) / span
    report[R_SCOM] = ((df[0] + df[2]) / mtot - j0y) / span
    report[R_SCOM + 1] = ((df[1] + df[3]) / mtot - j0z) / span
    report[R_L] = terms[OFF_L]
    report[R_SUBSTEPS] = done
    return status


@kernel
def set_base_command(x, wrench):
    """Write a world wrench (F_y [N], F_z [N], M_x [N m]) on the base origin into the command.

    The base velocity is in the base frame, so the generalised force is R(theta)^T (F_y, F_z)
    and M_x.
    """
    c = x[X_Q + 2]
    s = x[X_Q + 3]
    x[X_CMD] = c * wrench[0] + s * wrench[1]
    x[X_CMD + 1] = -s * wrench[0] + c * wrench[1]
    x[X_CMD + 2] = wrench[2]
