"""Compiled dense QP solver: exact scaling, variable-reduction null space, Goldfarb-Idnani dual active set.

Solves, for small dense problems (n <= ~20 variables),

    minimise 1/2 x^T H x + g^T x   subject to   C x = d,   l <= G x <= u,

H symmetric positive definite, C of full row rank, bounds possibly infinite (absent). The
result is the exact minimiser up to rounding, or a certificate of infeasibility, after a
number of iterations bounded in advance. ``controllers.qp`` wraps it; the steps are:

1. Scaling. x = S x~ with S = diag(2^-round(log2(H_ii)/2)): powers of two, so the scaled data
   S H S, S g, C S, G S are exact and the problem is unchanged; diag(S H S) lies in [1/2, 2].
   (The controllers' H spans 1e-8 to beyond 1e10 on its diagonal.)
2. Equalities, by variable reduction. Gaussian elimination of C S with row interchanges
   (rows with one non-zero first: they fix one variable exactly and create no fill-in; then
   complete pivoting) splits x~ into m basic and n - m non-basic variables, C S P = [B N].
   Every solution of C x = d is x~ = x~_p + Z z with x~_p = (B^-1 d, 0) and
   Z = (-B^-1 N; I): each basic variable is computed from its own pivot row, so variables of
   very different sizes (accelerations, forces, torques) are not mixed as an orthonormal
   basis would mix them. In z the problem reads

       minimise 1/2 z^T H_r z + c_r^T z   subject to   a_k^T z <= b_k,
       H_r = Z^T S H S Z,   c_r = Z^T (S H S x~_p + S g),

   with one row a_k = +-Z^T S G_i^T, b_k = +-(bound - G_i S x~_p) per finite bound (upper:
   +, lower: -). C is declared rank deficient if a pivot falls below RANK_TOL times its
   row's largest entry.
3. Dual active set (Goldfarb and Idnani, Math. Programming 27, 1983), in null-space form.
   The iterate (z, u, W) keeps the working set W linearly independent, z optimal for the
   rows of W held at their bounds and the multipliers u >= 0 (dual feasible), i.e. the KKT
   conditions of the problem restricted to W:

       H_r z + c_r + sum_{j in W} u_j a_j = 0,   a_j^T z = b_j (j in W),   u >= 0.

   Start: W empty, z = -H_r^-1 c_r. Each iteration picks the most violated row p
   (a_p^T z - b_p > PRIMAL_TOL (|bound| + sum_j |G_ij x_j|), largest violation / |a_p|;
   none: z is optimal) and moves along the dual ray that raises u_p from 0: with
   A_W^T = Q [R; 0] (Householder) and N = Q[:, |W|:] the null space of W,

       dz = -N (N^T H_r N)^-1 N^T a_p        (primal direction, a_j^T dz = 0 on W)
       r  = R^-1 Q_1^T (H_r dz + a_p)        (dual direction: u_W <- u_W - t r, u_p <- u_p + t)

   The full step t2 = (a_p^T z - b_p) / (a_p^T N (N^T H_r N)^-1 N^T a_p) makes row p tight;
   the partial step t1 = min_{r_j > 0} u_j / r_j is where a multiplier of W reaches zero.
   If t2 <= t1, z += t2 dz and p joins W (z is then recomputed from the factors of the new
   W, so rounding does not accumulate); otherwise z += t1 dz and the blocking row leaves W,
   and the same p is continued. If a_p is dependent on W (|N^T a_p| <= DEPENDENCE_TOL rho_p,
   rho_p = sum of |terms| of a_p) dz = 0 and only the partial step exists; if no r_j > 0
   either, a_p = sum_{j in W} r_j a_j with r <= 0, and the weights (1 on p, -r_j on W) are a
   Farkas certificate: a non-negative combination of rows whose normals cancel and whose
   bounds sum to a negative number, so the problem is infeasible. The certificate is
   returned in full-space form (y_eq, y_in) with C^T y_eq + G^T y_in = 0 and
   d^T y_eq + sum_i y_i (u_i if y_i > 0 else l_i) < 0, max |y_in| = 1.
4. Termination bound. Each full step raises the objective strictly, and after it z is the
   minimiser of the problem whose only rows are W, all tight; so no working set recurs after
   a full step. With nr = n - m and p finite bounds there are at most
   sum_{k <= min(nr, p)} C(p, k) linearly independent working sets, and at most nr partial
   steps between two full steps, so the solver stops after at most
   (nr + 1) sum_{k <= min(nr, p)} C(p, k) iterations (``iteration_bound``; 285 for nr = 4,
   p = 6). The bound is enforced (HDR_BOUND can lower it): exceeding it returns
   QP_ITERATION_BOUND (a bug, never observed).
5. x = S (x~_p + Z z); y_in from u (+u on an upper bound, -u on a lower bound); y_eq, on
   request (``qp_multipliers``), from the basic rows of S (H x + g + C^T y_eq + G^T y_in) = 0
   through the factors of step 2.

Precision. The working set is decided in float64. Where the optimum's smallest multiplier is
within its rounding uncertainty of zero (a one-ulp change of the data can flip its sign), the
data do not determine the active set and the result is the exact optimum of a problem within
rounding of the data; in the controllers this was seen only after a run had diverged (task
entries of 1e14 against a posture curvature of 0.09). If the reduced Hessian has a squared
Cholesky pivot <= PIVOT_TOL eps times its largest diagonal entry, it is singular to rounding
and the solver reports QP_NOT_CONVEX instead of returning an undetermined point.

All work arrays are preallocated: a QP lives in three arrays (``controllers.qp.QP``), so a
compiled caller passes it as three arguments:
  mats (MAT_COUNT, rows, cols) float64: one matrix per slot, used in its leading block;
  vecs (VEC_COUNT, length) float64 and ints (INT_COUNT, length) int64: one vector per slot;
  ints[INT_HEADER] holds the sizes, the iteration bound and the per-solve results (HDR_*).
No step depends on time or on earlier solves: the same data give the same bits.
"""

from __future__ import annotations

import math

from viscobal_env.jit import kernel

MAT_H, MAT_C, MAT_G, MAT_HS, MAT_W, MAT_L, MAT_Z, MAT_HZ, MAT_HR, MAT_A, MAT_F, MAT_QA, MAT_HN, MAT_HQ = range(14)
MAT_COUNT = 14
(
    VEC_G, VEC_D, VEC_LO, VEC_UP, VEC_X, VEC_Y, VEC_CERT, VEC_SC, VEC_DW, VEC_XP, VEC_TMP, VEC_CR, VEC_B,
    VEC_BASE, VEC_RHO, VEC_ANORM, VEC_Z, VEC_DZ, VEC_R, VEC_U, VEC_TV, VEC_TAU, VEC_ROWMAX, VEC_WEIGHT,
) = range(24)  # fmt: skip
VEC_COUNT = 24
(
    INT_HEADER, INT_SIDE, INT_ORIG, INT_SGN, INT_INACT, INT_ACT, INT_BASIC, INT_NONBASIC, INT_ROWPERM, INT_FLAG,
    INT_ZROWS,
) = range(11)  # fmt: skip
INT_COUNT = 11
(
    HDR_N, HDR_NEQ, HDR_NIN, HDR_BOUND, HDR_STATUS, HDR_ITER, HDR_ITER_MAX, HDR_SOLVES, HDR_ROW, HDR_ROW_SIDE,
    HDR_MULTIPLIERS, HDR_ZROWS,
) = range(12)  # fmt: skip
HDR_SIZE = 12

QP_OK, QP_INFEASIBLE, QP_RANK_DEFICIENT, QP_NOT_CONVEX, QP_NONFINITE, QP_ITERATION_BOUND = range(6)

#: Equality row k is dependent if its pivot is below this fraction of its largest scaled entry.
RANK_TOL = 1e-12
#: A row is violated if G x exceeds its bound by more than this fraction of |bound| + sum |G_ij x_j|.
PRIMAL_TOL = 1e-10
#: A reduced row normal within this fraction of rho (the sum of |terms| that formed it) of the
#: span of the working set is dependent on it.
DEPENDENCE_TOL = 1e-10
#: A dual direction component r_j counts as positive if r_j |a_j| exceeds this fraction of rho_p.
DUAL_TOL = 1e-12
#: The reduced Hessian is not positive definite if a squared Cholesky pivot is at most this
#: multiple of the machine epsilon times its largest diagonal entry (singular to rounding).
PIVOT_TOL = 16.0
_EPS = 2.220446049250313e-16

# The kernels index the workspace arrays directly (mats[MAT_H, i, j]): a view per slot would
# cost a reference-count update each, about as much as the rest of a small solve.


@kernel
def _apply_reflector(mats, k, nr, tau, target, j_start, j_end):
    """mats[target][:nr, j_start:j_end] <- (I - tau v v^T) (same), v_k = 1, v_i = MAT_F[i, k] (i > k).

    Column k of MAT_F must lie outside the columns updated (j_start > k when target is MAT_F).
    """
    for j in range(j_start, j_end):
        s = mats[target, k, j]
        for i in range(k + 1, nr):
            s += mats[MAT_F, i, k] * mats[target, i, j]
        s *= tau
        mats[target, k, j] -= s
        for i in range(k + 1, nr):
            mats[target, i, j] -= s * mats[MAT_F, i, k]


@kernel
def _qr_active(mats, vecs, ints, q, nr):
    """Householder QR of A_W^T (columns: reduced normals of the working set act[:q]) into MAT_F, MAT_QA.

    R is left on and above the diagonal of MAT_F[:q, :q]; Q_A = H_0 ... H_{q-1} (nr x nr) in
    MAT_QA, reflector k being I - tau_k v v^T with v_k = 1, v_i = F[i, k] (i > k).
    """
    for j in range(q):
        row = ints[INT_ACT, j]
        for i in range(nr):
            mats[MAT_F, i, j] = mats[MAT_A, row, i]
    for k in range(q):
        norm = 0.0
        for i in range(k, nr):
            norm += mats[MAT_F, i, k] * mats[MAT_F, i, k]
        norm = math.sqrt(norm)
        if norm == 0.0:
            vecs[VEC_TAU, k] = 0.0
            continue
        alpha = -norm if mats[MAT_F, k, k] >= 0.0 else norm
        v0 = mats[MAT_F, k, k] - alpha
        for i in range(k + 1, nr):
            mats[MAT_F, i, k] /= v0
        tau = -v0 / alpha
        vecs[VEC_TAU, k] = tau
        mats[MAT_F, k, k] = alpha
        _apply_reflector(mats, k, nr, tau, MAT_F, k + 1, q)
    for i in range(nr):
        for j in range(nr):
            mats[MAT_QA, i, j] = 1.0 if i == j else 0.0
    for k in range(q - 1, -1, -1):
        tau = vecs[VEC_TAU, k]
        if tau != 0.0:
            _apply_reflector(mats, k, nr, tau, MAT_QA, k, nr)


@kernel
def _factor_working_set(mats, vecs, ints, q, nr, tiny):
    """Factors of the working set: A_W^T = Q_A [R; 0] and the Cholesky factor of N^T H_r N (MAT_HN).

    N = Q_A[:, q:] spans the null space of the working-set rows (N = I for an empty working
    set). Returns False if N^T H_r N is not positive definite (a squared pivot <= tiny).
    """
    k = nr - q
    if q == 0:
        for i in range(nr):
            for j in range(nr):
                mats[MAT_QA, i, j] = 1.0 if i == j else 0.0
                mats[MAT_HN, i, j] = mats[MAT_HR, i, j]
    else:
        _qr_active(mats, vecs, ints, q, nr)
        for i in range(nr):
            for b in range(k):
                s = 0.0
                for j in range(nr):
                    s += mats[MAT_HR, i, j] * mats[MAT_QA, j, q + b]
                mats[MAT_HQ, i, b] = s
        for a in range(k):
            for b in range(a + 1):
                s = 0.0
                for i in range(nr):
                    s += mats[MAT_QA, i, q + a] * mats[MAT_HQ, i, b]
                mats[MAT_HN, a, b] = s
    for j in range(k):
        s = mats[MAT_HN, j, j]
        for c in range(j):
            s -= mats[MAT_HN, j, c] * mats[MAT_HN, j, c]
        if not s > tiny:
            return False
        s = math.sqrt(s)
        mats[MAT_HN, j, j] = s
        for i in range(j + 1, k):
            t = mats[MAT_HN, i, j]
            for c in range(j):
                t -= mats[MAT_HN, i, c] * mats[MAT_HN, j, c]
            mats[MAT_HN, i, j] = t / s
    return True


@kernel
def _solve_hn(mats, vecs, k):
    """VEC_TV[:k] <- (N^T H_r N)^-1 VEC_TV[:k] with the Cholesky factor in MAT_HN."""
    for i in range(k):
        s = vecs[VEC_TV, i]
        for c in range(i):
            s -= mats[MAT_HN, i, c] * vecs[VEC_TV, c]
        vecs[VEC_TV, i] = s / mats[MAT_HN, i, i]
    for i in range(k - 1, -1, -1):
        s = vecs[VEC_TV, i]
        for c in range(i + 1, k):
            s -= mats[MAT_HN, c, i] * vecs[VEC_TV, c]
        vecs[VEC_TV, i] = s / mats[MAT_HN, i, i]


@kernel
def _working_set_point(mats, vecs, ints, q, nr):
    """VEC_Z = argmin 1/2 z^T H_r z + c_r^T z with the working-set rows at their bounds.

    z = z_W + N w: z_W = Q_1 R^-T b_W, w = -(N^T H_r N)^-1 N^T (H_r z_W + c_r).
    """
    for i in range(q):
        s = vecs[VEC_B, ints[INT_ACT, i]]
        for j in range(i):
            s -= mats[MAT_F, j, i] * vecs[VEC_TV, j]
        vecs[VEC_TV, i] = s / mats[MAT_F, i, i]
    for i in range(nr):
        s = 0.0
        for j in range(q):
            s += mats[MAT_QA, i, j] * vecs[VEC_TV, j]
        vecs[VEC_Z, i] = s
    for i in range(nr):
        t = vecs[VEC_CR, i]
        for j in range(nr):
            t += mats[MAT_HR, i, j] * vecs[VEC_Z, j]
        vecs[VEC_DZ, i] = t  # gradient at z_W (VEC_DZ as scratch)
    k = nr - q
    for a in range(k):
        s = 0.0
        for i in range(nr):
            s += mats[MAT_QA, i, q + a] * vecs[VEC_DZ, i]
        vecs[VEC_TV, a] = -s
    _solve_hn(mats, vecs, k)
    for i in range(nr):
        s = 0.0
        for a in range(k):
            s += mats[MAT_QA, i, q + a] * vecs[VEC_TV, a]
        vecs[VEC_Z, i] += s


@kernel
def _eliminate_equalities(mats, vecs, ints, n, m):  # noqa: C901 (a dense numerical kernel)
    """Variable-reduction null space of the scaled equalities C S (module docstring, step 2).

    Gaussian elimination of W = C S with row interchanges: the rows with a single non-zero
    first (each fixes its variable; eliminating that column from the other rows changes only
    that column, so they stay single), then complete pivoting. Leaves the basic variables
    (INT_BASIC, in pivot order), the non-basic ones (INT_NONBASIC), U in MAT_W, the multipliers
    of L in MAT_L, the row order in INT_ROWPERM, x~_p (x~_N = 0) in VEC_XP and Z in MAT_Z.
    Returns QP_RANK_DEFICIENT if a pivot is at most RANK_TOL times its row's largest scaled
    entry, QP_NONFINITE if C or d is not finite, else QP_OK.
    """
    for j in range(n):
        ints[INT_FLAG, j] = 0
    finite = 0.0
    for i in range(m):
        big = 0.0
        count = 0
        for j in range(n):
            w = mats[MAT_C, i, j] * vecs[VEC_SC, j]
            finite += w * 0.0
            mats[MAT_W, i, j] = w
            big = max(big, abs(w))
            count += w != 0.0
        finite += vecs[VEC_D, i] * 0.0
        vecs[VEC_ROWMAX, i] = big
        vecs[VEC_DW, i] = vecs[VEC_D, i]
        ints[INT_ROWPERM, i] = i
        ints[INT_ORIG, i] = count == 1  # single-entry row (INT_ORIG as scratch until the rows are built)
    if finite != 0.0:
        return QP_NONFINITE
    for k in range(m):
        pr, pc, best = -1, -1, -1.0
        for i in range(k, m):
            if ints[INT_ORIG, i]:
                for j in range(n):
                    if ints[INT_FLAG, j] == 0 and mats[MAT_W, i, j] != 0.0:
                        pr, pc, best = i, j, abs(mats[MAT_W, i, j])
                break
        if pr < 0:
            for i in range(k, m):
                for j in range(n):
                    if ints[INT_FLAG, j] == 0 and abs(mats[MAT_W, i, j]) > best:
                        pr, pc, best = i, j, abs(mats[MAT_W, i, j])
        if pr < 0 or not best > RANK_TOL * vecs[VEC_ROWMAX, pr]:
            return QP_RANK_DEFICIENT
        if pr != k:
            for j in range(n):
                mats[MAT_W, k, j], mats[MAT_W, pr, j] = mats[MAT_W, pr, j], mats[MAT_W, k, j]
            for j in range(k):
                mats[MAT_L, k, j], mats[MAT_L, pr, j] = mats[MAT_L, pr, j], mats[MAT_L, k, j]
            vecs[VEC_DW, k], vecs[VEC_DW, pr] = vecs[VEC_DW, pr], vecs[VEC_DW, k]
            vecs[VEC_ROWMAX, k], vecs[VEC_ROWMAX, pr] = vecs[VEC_ROWMAX, pr], vecs[VEC_ROWMAX, k]
            ints[INT_ROWPERM, k], ints[INT_ROWPERM, pr] = ints[INT_ROWPERM, pr], ints[INT_ROWPERM, k]
            ints[INT_ORIG, k], ints[INT_ORIG, pr] = ints[INT_ORIG, pr], ints[INT_ORIG, k]
        ints[INT_BASIC, k] = pc
        ints[INT_FLAG, pc] = 1
        pivot = mats[MAT_W, k, pc]
        single = ints[INT_ORIG, k] == 1  # the pivot row has no other entry: only column pc changes
        for i in range(k + 1, m):
            factor = mats[MAT_W, i, pc] / pivot
            mats[MAT_L, i, k] = factor
            if factor != 0.0:
                if not single:
                    for j in range(n):
                        if ints[INT_FLAG, j] == 0:
                            mats[MAT_W, i, j] -= factor * mats[MAT_W, k, j]
                mats[MAT_W, i, pc] = 0.0
                vecs[VEC_DW, i] -= factor * vecs[VEC_DW, k]
    a = 0
    for j in range(n):
        if ints[INT_FLAG, j] == 0:
            ints[INT_NONBASIC, a] = j
            a += 1
    nr = n - m
    for j in range(n):
        vecs[VEC_XP, j] = 0.0
        for c in range(nr):
            mats[MAT_Z, j, c] = 0.0
    for c in range(nr):
        mats[MAT_Z, ints[INT_NONBASIC, c], c] = 1.0
    for k in range(m - 1, -1, -1):
        bk = ints[INT_BASIC, k]
        pivot = mats[MAT_W, k, bk]
        s = vecs[VEC_DW, k]
        for j in range(k + 1, m):
            s -= mats[MAT_W, k, ints[INT_BASIC, j]] * vecs[VEC_XP, ints[INT_BASIC, j]]
        vecs[VEC_XP, bk] = s / pivot
        for c in range(nr):
            s = -mats[MAT_W, k, ints[INT_NONBASIC, c]]
            for j in range(k + 1, m):
                s -= mats[MAT_W, k, ints[INT_BASIC, j]] * mats[MAT_Z, ints[INT_BASIC, j], c]
            mats[MAT_Z, bk, c] = s / pivot
    # the rows of Z that are not zero (variables the equalities fix have none)
    count = 0
    for j in range(n):
        nonzero = False
        for c in range(nr):
            nonzero = nonzero or mats[MAT_Z, j, c] != 0.0
        if nonzero:
            ints[INT_ZROWS, count] = j
            count += 1
    ints[INT_HEADER, HDR_ZROWS] = count
    return QP_OK


@kernel
def _equality_multipliers(mats, vecs, ints, m, w_slot, y_slot):
    """vecs[y_slot, :m] solving (C S)_B^T y = -w_B, w = vecs[w_slot] (length n), by the factors of step 2.

    (C S)_B = P^T L U in pivot order, so U^T t = -w_B, L^T s = t, y = P^T s.
    """
    for k in range(m):
        s = -vecs[w_slot, ints[INT_BASIC, k]]
        for j in range(k):
            s -= mats[MAT_W, j, ints[INT_BASIC, k]] * vecs[VEC_TMP, j]
        vecs[VEC_TMP, k] = s / mats[MAT_W, k, ints[INT_BASIC, k]]
    for k in range(m - 1, -1, -1):
        s = vecs[VEC_TMP, k]
        for i in range(k + 1, m):
            s -= mats[MAT_L, i, k] * vecs[VEC_TMP, i]
        vecs[VEC_TMP, k] = s
    for k in range(m):
        vecs[y_slot, ints[INT_ROWPERM, k]] = vecs[VEC_TMP, k]


@kernel
def qp_solve(mats, vecs, ints):
    """Solve the QP held in (mats, vecs, ints); returns a QP_* status (also stored in the header).

    On QP_OK: x in VEC_X, multipliers in VEC_Y (equality rows first, H x + g + C^T y_eq +
    G^T y_in = 0), the active side of each inequality row in INT_SIDE. On QP_INFEASIBLE: a
    Farkas certificate in VEC_CERT (same layout as y) and the row the dual active set could
    not satisfy in the header (HDR_ROW, HDR_ROW_SIDE). Iterations in HDR_ITER; HDR_SOLVES and
    HDR_ITER_MAX are accumulated.
    """
    n, m, n_in = ints[INT_HEADER, HDR_N], ints[INT_HEADER, HDR_NEQ], ints[INT_HEADER, HDR_NIN]
    ints[INT_HEADER, HDR_SOLVES] += 1
    ints[INT_HEADER, HDR_ITER] = 0
    ints[INT_HEADER, HDR_ROW] = -1
    ints[INT_HEADER, HDR_ROW_SIDE] = 0
    status = _solve(mats, vecs, ints, n, m, n_in, ints[INT_HEADER, HDR_BOUND])
    ints[INT_HEADER, HDR_STATUS] = status
    if ints[INT_HEADER, HDR_ITER] > ints[INT_HEADER, HDR_ITER_MAX]:
        ints[INT_HEADER, HDR_ITER_MAX] = ints[INT_HEADER, HDR_ITER]
    return status


@kernel
def _reduce(mats, vecs, ints, n, m, n_in):  # noqa: C901 (a dense numerical kernel)
    """Steps 1-2 and the rows of the reduced problem; returns (status, number of rows p, tiny)."""
    nr = n - m
    for i in range(n):
        h = mats[MAT_H, i, i]
        if not math.isfinite(h):
            return QP_NONFINITE, 0, 0.0
        if not h > 0.0:
            return QP_NOT_CONVEX, 0, 0.0
        vecs[VEC_SC, i] = math.ldexp(1.0, -round(0.5 * math.log2(h)))
    finite = 0.0  # stays 0 unless an entry is Inf or NaN (x * 0 = 0 exactly for finite x)
    for i in range(n):
        si = vecs[VEC_SC, i]
        finite += vecs[VEC_G, i] * 0.0
        for j in range(n):
            h = mats[MAT_H, i, j]
            finite += h * 0.0
            mats[MAT_HS, i, j] = h * si * vecs[VEC_SC, j]
    if finite != 0.0:
        return QP_NONFINITE, 0, 0.0
    status = _eliminate_equalities(mats, vecs, ints, n, m)
    if status != QP_OK:
        return status, 0, 0.0
    # H_r = Z^T H~ Z, c_r = Z^T (H~ x~_p + g~), over the rows of Z that are not zero
    nz = ints[INT_HEADER, HDR_ZROWS]
    for r in range(nz):
        i = ints[INT_ZROWS, r]
        s = vecs[VEC_G, i] * vecs[VEC_SC, i]
        for j in range(n):
            s += mats[MAT_HS, i, j] * vecs[VEC_XP, j]
        vecs[VEC_TMP, i] = s
        for c in range(nr):
            s = 0.0
            for t in range(nz):
                j = ints[INT_ZROWS, t]
                s += mats[MAT_HS, i, j] * mats[MAT_Z, j, c]
            mats[MAT_HZ, i, c] = s
    for a in range(nr):
        s = 0.0
        for r in range(nz):
            i = ints[INT_ZROWS, r]
            s += mats[MAT_Z, i, a] * vecs[VEC_TMP, i]
        vecs[VEC_CR, a] = s
        for c in range(a + 1):
            s = 0.0
            for r in range(nz):
                i = ints[INT_ZROWS, r]
                s += mats[MAT_Z, i, a] * mats[MAT_HZ, i, c]
            mats[MAT_HR, a, c] = s
            mats[MAT_HR, c, a] = s
    diag_max = 0.0
    for a in range(nr):
        diag_max = max(diag_max, mats[MAT_HR, a, a])
    # rows a_k^T z <= b_k, one per finite bound (upper: +, lower: -)
    p = 0
    for i in range(n_in):
        gxp = 0.0
        gabs = 0.0
        for j in range(n):
            finite += mats[MAT_G, i, j] * 0.0
            t = mats[MAT_G, i, j] * vecs[VEC_SC, j] * vecs[VEC_XP, j]
            gxp += t
            gabs += abs(t)
        if math.isnan(vecs[VEC_UP, i]) or math.isnan(vecs[VEC_LO, i]):
            finite = math.nan
        for side in (1, -1):
            bound = vecs[VEC_UP, i] if side > 0 else vecs[VEC_LO, i]
            if not math.isfinite(bound):
                continue
            size = 0.0
            norm = 0.0
            for c in range(nr):
                s = 0.0
                for r in range(nz):
                    j = ints[INT_ZROWS, r]
                    t = mats[MAT_G, i, j] * vecs[VEC_SC, j] * mats[MAT_Z, j, c]
                    s += t
                    size += abs(t)
                mats[MAT_A, p, c] = side * s
                norm += s * s
            vecs[VEC_B, p] = side * (bound - gxp)
            vecs[VEC_BASE, p] = abs(bound) + gabs
            vecs[VEC_RHO, p] = size
            vecs[VEC_ANORM, p] = math.sqrt(norm)
            ints[INT_ORIG, p] = i
            ints[INT_SGN, p] = side
            ints[INT_INACT, p] = 0
            p += 1
    if finite != 0.0:
        return QP_NONFINITE, 0, 0.0
    return QP_OK, p, PIVOT_TOL * _EPS * diag_max


@kernel
def iteration_bound(nr, p):
    """(nr + 1) sum_{k <= min(nr, p)} C(p, k): the termination bound of step 4."""
    total, binomial = 0, 1
    for k in range(min(nr, p) + 1):
        total += binomial
        binomial = binomial * (p - k) // (k + 1)
    return (nr + 1) * total


@kernel
def _most_violated(mats, vecs, ints, p, nr):
    """Index of the most violated row not in the working set (violation / |a_k|), or -1."""
    best = 0.0
    pv = -1
    for k in range(p):
        if ints[INT_INACT, k]:
            continue
        v = -vecs[VEC_B, k]
        scale = vecs[VEC_BASE, k]
        for c in range(nr):
            t = mats[MAT_A, k, c] * vecs[VEC_Z, c]
            v += t
            scale += abs(t)
        if v > PRIMAL_TOL * scale:
            score = v / max(vecs[VEC_ANORM, k], DEPENDENCE_TOL * vecs[VEC_RHO, k])
            if score > best:
                best = score
                pv = k
    return pv


@kernel
def _solve(mats, vecs, ints, n, m, n_in, bound):  # noqa: C901 (a dense numerical kernel)
    nr = n - m
    for i in range(n_in):
        ints[INT_SIDE, i] = 0
    if nr < 0:
        return QP_RANK_DEFICIENT
    status, p, tiny = _reduce(mats, vecs, ints, n, m, n_in)
    if status != QP_OK:
        return status
    bound = min(bound, iteration_bound(nr, p))
    # Step 3: dual active set from the unconstrained minimum (working set act[:q], multipliers u[:q])
    q = 0
    if not _factor_working_set(mats, vecs, ints, q, nr, tiny):
        return QP_NOT_CONVEX
    _working_set_point(mats, vecs, ints, q, nr)
    it = 0
    while True:
        pv = _most_violated(mats, vecs, ints, p, nr)
        if pv < 0:
            break
        vecs[VEC_U, q] = 0.0  # multiplier of row pv, raised along the dual ray
        while True:
            it += 1
            ints[INT_HEADER, HDR_ITER] = it
            if it > bound:
                return QP_ITERATION_BOUND
            k = q
            nk = nr - k
            rho_p = vecs[VEC_RHO, pv]
            # N^T a_p: dependence test, then dz = -N (N^T H_r N)^-1 N^T a_p
            res = 0.0
            for a in range(nk):
                s = 0.0
                for i in range(nr):
                    s += mats[MAT_QA, i, k + a] * mats[MAT_A, pv, i]
                vecs[VEC_TV, a] = s
                vecs[VEC_TMP, a] = s
                res += s * s
            dependent = math.sqrt(res) <= DEPENDENCE_TOL * rho_p
            kappa = 0.0
            if dependent:
                for i in range(nr):
                    vecs[VEC_DZ, i] = 0.0
            else:
                _solve_hn(mats, vecs, nk)
                for a in range(nk):
                    kappa += vecs[VEC_TMP, a] * vecs[VEC_TV, a]
                for i in range(nr):
                    s = 0.0
                    for a in range(nk):
                        s += mats[MAT_QA, i, k + a] * vecs[VEC_TV, a]
                    vecs[VEC_DZ, i] = -s
            # r = R^-1 Q_1^T (H_r dz + a_p)
            for j in range(k):
                s = 0.0
                for i in range(nr):
                    t = mats[MAT_A, pv, i]
                    for c in range(nr):
                        t += mats[MAT_HR, i, c] * vecs[VEC_DZ, c]
                    s += mats[MAT_QA, i, j] * t
                vecs[VEC_TV, j] = s
            for j in range(k - 1, -1, -1):
                s = vecs[VEC_TV, j]
                for c in range(j + 1, k):
                    s -= mats[MAT_F, j, c] * vecs[VEC_R, c]
                vecs[VEC_R, j] = s / mats[MAT_F, j, j]
            t1 = math.inf
            drop = -1
            for j in range(k):
                r = vecs[VEC_R, j]
                if r * vecs[VEC_ANORM, ints[INT_ACT, j]] > DUAL_TOL * rho_p:
                    ratio = vecs[VEC_U, j] / r
                    if ratio < t1:
                        t1 = ratio
                        drop = j
            if dependent and drop < 0:
                # a_p = sum_j r_j a_j with r <= 0: weights (1, -r) certify infeasibility
                for j in range(p):
                    vecs[VEC_WEIGHT, j] = 0.0
                vecs[VEC_WEIGHT, pv] = 1.0
                for j in range(k):
                    r = vecs[VEC_R, j]
                    if -r * vecs[VEC_ANORM, ints[INT_ACT, j]] > DUAL_TOL * rho_p:
                        vecs[VEC_WEIGHT, ints[INT_ACT, j]] = -r
                _certificate(mats, vecs, ints, n, m, n_in, p)
                ints[INT_HEADER, HDR_ROW] = ints[INT_ORIG, pv]
                ints[INT_HEADER, HDR_ROW_SIDE] = ints[INT_SGN, pv]
                return QP_INFEASIBLE
            full = False
            if dependent:
                t = t1
            else:
                v = -vecs[VEC_B, pv]
                for c in range(nr):
                    v += mats[MAT_A, pv, c] * vecs[VEC_Z, c]
                t2 = v / kappa
                if drop < 0 or t2 <= t1:
                    t = t2
                    full = True
                else:
                    t = t1
                for c in range(nr):
                    vecs[VEC_Z, c] += t * vecs[VEC_DZ, c]
            for j in range(k):
                vecs[VEC_U, j] = max(vecs[VEC_U, j] - t * vecs[VEC_R, j], 0.0)
            vecs[VEC_U, k] += t
            if full:
                ints[INT_ACT, k] = pv
                ints[INT_INACT, pv] = 1
                q = k + 1
                if not _factor_working_set(mats, vecs, ints, q, nr, tiny):
                    return QP_NOT_CONVEX
                _working_set_point(mats, vecs, ints, q, nr)
                break
            # partial step: the blocking row leaves the working set, row pv is continued
            ints[INT_INACT, ints[INT_ACT, drop]] = 0
            u_p = vecs[VEC_U, k]
            for j in range(drop, k - 1):
                ints[INT_ACT, j] = ints[INT_ACT, j + 1]
                vecs[VEC_U, j] = vecs[VEC_U, j + 1]
            q = k - 1
            vecs[VEC_U, q] = u_p
            if not _factor_working_set(mats, vecs, ints, q, nr, tiny):
                return QP_NOT_CONVEX
    # Step 5: x = S (x~_p + Z z), y_in from u
    for i in range(n):
        s = vecs[VEC_XP, i]
        for c in range(nr):
            s += mats[MAT_Z, i, c] * vecs[VEC_Z, c]
        vecs[VEC_X, i] = vecs[VEC_SC, i] * s
    for i in range(n_in):
        vecs[VEC_Y, m + i] = 0.0
    for j in range(q):
        row = ints[INT_ACT, j]
        vecs[VEC_Y, m + ints[INT_ORIG, row]] = ints[INT_SGN, row] * vecs[VEC_U, j]
        ints[INT_SIDE, ints[INT_ORIG, row]] = ints[INT_SGN, row]
    ints[INT_HEADER, HDR_MULTIPLIERS] = 0  # y_eq on request (``qp_multipliers``)
    return QP_OK


@kernel
def qp_multipliers(mats, vecs, ints):
    """Complete VEC_Y with y_eq after a successful ``qp_solve`` (once; a no-op otherwise).

    y_eq solves the basic rows of S (H x + g + C^T y_eq + G^T y_in) = 0 with the factors of
    step 2, which the solve leaves in the workspace.
    """
    n, m, n_in = ints[INT_HEADER, HDR_N], ints[INT_HEADER, HDR_NEQ], ints[INT_HEADER, HDR_NIN]
    if ints[INT_HEADER, HDR_STATUS] != QP_OK or ints[INT_HEADER, HDR_MULTIPLIERS]:
        return
    for i in range(n):
        s = vecs[VEC_G, i]
        for j in range(n):
            s += mats[MAT_H, i, j] * vecs[VEC_X, j]
        for j in range(n_in):
            s += mats[MAT_G, j, i] * vecs[VEC_Y, m + j]
        vecs[VEC_XP, i] = vecs[VEC_SC, i] * s
    _equality_multipliers(mats, vecs, ints, m, VEC_XP, VEC_Y)
    ints[INT_HEADER, HDR_MULTIPLIERS] = 1


@kernel
def _certificate(mats, vecs, ints, n, m, n_in, p):
    """Farkas certificate from the row weights VEC_WEIGHT into VEC_CERT = (y_eq, y_in), max |y_in| = 1.

    y_in >= 0 on upper and <= 0 on lower bounds, C^T y_eq + G^T y_in = 0 and
    d^T y_eq + sum_i y_i b_i < 0 (b_i the bound y_i refers to): no x satisfies the constraints.
    """
    for i in range(m + n_in):
        vecs[VEC_CERT, i] = 0.0
    for k in range(p):
        vecs[VEC_CERT, m + ints[INT_ORIG, k]] += ints[INT_SGN, k] * vecs[VEC_WEIGHT, k]
    big = 0.0
    for i in range(n_in):
        big = max(big, abs(vecs[VEC_CERT, m + i]))
    for i in range(n_in):
        vecs[VEC_CERT, m + i] /= big
    for j in range(n):
        s = 0.0
        for i in range(n_in):
            s += mats[MAT_G, i, j] * vecs[VEC_CERT, m + i]
        vecs[VEC_XP, j] = vecs[VEC_SC, j] * s
    _equality_multipliers(mats, vecs, ints, m, VEC_XP, VEC_CERT)
