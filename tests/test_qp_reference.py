"""An extended-precision QP reference, independent of controllers.qp, and its own validation.

``reference`` returns the minimiser of min 1/2 x'Hx + g'x s.t. C x = d, l <= G x <= u
computed in x87 long double (64-bit mantissa, 2^11 times the precision of float64): the
equality-constrained point of a working set (null-space method with Householder QR), accepted
only if it passes the KKT conditions in long double. For a strictly convex QP a KKT point is
the unique minimiser, so the result does not depend on where the working set came from (a
guess, e.g. quadprog's active set, is tried first; then every working set of at most n - n_eq
rows). ``kkt_sensitivity`` bounds, to first order, how far the exact KKT point (x and the
multipliers) of the float64 data moves when every data entry is perturbed by one rounding
(relative 2^-53): no float64 solver can be asked to agree with the reference better than that.
"""

import itertools

import numpy as np
import pytest

from controllers.qp import InequalityQP, friction_cone_rows, stack_tasks

LD = np.longdouble
EPS64 = 2.0**-53


def qr_ld(A):
    """Householder QR of A (rows >= cols) in long double: Q (rows x rows), R (cols x cols)."""
    A = np.array(A, dtype=LD)
    rows, cols = A.shape
    Q = np.eye(rows, dtype=LD)
    for k in range(cols):
        x = A[k:, k].copy()
        norm = np.sqrt(np.sum(x * x))
        if norm == 0:
            continue
        v = x.copy()
        v[0] -= -norm if x[0] >= 0 else norm
        v /= np.sqrt(np.sum(v * v))
        A[k:, :] -= 2 * np.outer(v, v @ A[k:, :])
        Q[:, k:] -= 2 * np.outer(Q[:, k:] @ v, v)
    return Q, A[:cols, :cols]


def _lower_solve(L, b):
    out = np.zeros(len(b), dtype=LD)
    for i in range(len(b)):
        out[i] = (b[i] - L[i, :i] @ out[:i]) / L[i, i]
    return out


def _upper_solve(U, b):
    out = np.zeros(len(b), dtype=LD)
    for i in range(len(b) - 1, -1, -1):
        out[i] = (b[i] - U[i, i + 1 :] @ out[i + 1 :]) / U[i, i]
    return out


def _cholesky_ld(A):
    n = A.shape[0]
    L = np.zeros_like(A)
    for k in range(n):
        s = A[k, k] - L[k, :k] @ L[k, :k]
        if not s > 0:
            raise np.linalg.LinAlgError("not positive definite")
        L[k, k] = np.sqrt(s)
        L[k + 1 :, k] = (A[k + 1 :, k] - L[k + 1 :, :k] @ L[k, :k]) / L[k, k]
    return L


def _null_space(E):
    """(Y R^-T as a function, Z) for the rows E (k x n), in long double."""
    n, k = E.shape[1], E.shape[0]
    if k == 0:
        return np.zeros((n, 0), dtype=LD), np.eye(n, dtype=LD), None
    Q, R = qr_ld(E.T)
    return Q[:, :k], Q[:, k:], R


def eqp_ld(H, g, E, e):
    """min 1/2 x'Hx + g'x s.t. E x = e in long double; returns (x, lam) with Hx + g + E'lam = 0."""
    H, g, E, e = (np.asarray(a, dtype=LD) for a in (H, g, E, e))
    Y, Z, R = _null_space(E)
    x_p = Y @ _lower_solve(R.T, e) if R is not None else np.zeros(H.shape[0], dtype=LD)
    if Z.shape[1]:
        Hr = Z.T @ H @ Z
        L = _cholesky_ld((Hr + Hr.T) / 2)
        x = x_p - Z @ _upper_solve(L.T, _lower_solve(L, Z.T @ (H @ x_p + g)))
    else:
        x = x_p
    lam = -_upper_solve(R, Y.T @ (H @ x + g)) if R is not None else np.zeros(0, dtype=LD)
    return x, lam


def _working_set_rows(C, d, G, lower, upper, sides):
    rows = np.flatnonzero(sides)
    E = np.vstack([C, G[rows]])
    e = np.concatenate([d, np.where(sides[rows] > 0, upper[rows], lower[rows])])
    return rows, E, e


def kkt_point(H, g, C, d, G, lower, upper, sides):
    """Long-double EQP point of the working set ``sides`` (+1 upper, -1 lower, 0 off): (x, y_eq, y_in)."""
    rows, E, e = _working_set_rows(C, d, G, lower, upper, sides)
    x, lam = eqp_ld(H, g, E, e)
    y_in = np.zeros(G.shape[0], dtype=LD)
    y_in[rows] = lam[C.shape[0] :]
    return x, lam[: C.shape[0]], y_in


def kkt_violations(G, lower, upper, sides, x, y_in):
    """(primal, dual) KKT violations in long double, relative to |bound| + sum_j |G_ij x_j| and to max |y|."""
    Gx = G.astype(LD) @ x
    scale = np.abs(G.astype(LD)) @ np.abs(x)
    up, lo = np.where(np.isfinite(upper), upper, 0.0), np.where(np.isfinite(lower), lower, 0.0)
    with np.errstate(invalid="ignore"):
        over = np.where(np.isfinite(upper), (Gx - up) / (np.abs(up) + scale), -1)
        under = np.where(np.isfinite(lower), (lo - Gx) / (np.abs(lo) + scale), -1)
    primal = float(np.max(np.maximum(over, under), initial=-1.0))
    wrong_sign = -y_in * sides
    dual = float(np.max(wrong_sign, initial=0.0) / (np.max(np.abs(y_in), initial=0.0) + 1e-300))
    return primal, dual


def reference(H, g, C, d, G, lower, upper, guess=None, tol=1e-11):
    """(x, y_eq, y_in, sides) of the working set that passes the long-double KKT check, or None.

    ``guess`` (a sides array) is tried first, then every working set of at most n - n_eq rows.
    tol: relative primal and dual tolerance (the long-double KKT points of the true working
    set satisfy the conditions to ~1e-16 on the controllers' problems).
    """
    n_in = G.shape[0]
    nr = H.shape[0] - C.shape[0]
    candidates = [np.asarray(guess)] if guess is not None else []
    for k in range(min(nr, n_in) + 1):
        for rows in itertools.combinations(range(n_in), k):
            options = [[s for s, b in ((1, upper[i]), (-1, lower[i])) if np.isfinite(b)] for i in rows]
            for signs in itertools.product(*options):
                sides = np.zeros(n_in, dtype=int)
                sides[list(rows)] = signs
                candidates.append(sides)
    for sides in candidates:
        try:
            with np.errstate(all="raise"):  # a dependent working set divides by zero
                x, y_eq, y_in = kkt_point(H, g, C, d, G, lower, upper, sides)
        except (np.linalg.LinAlgError, FloatingPointError):
            continue
        if not np.all(np.isfinite(x)):
            continue
        primal, dual = kkt_violations(G, lower, upper, sides, x, y_in)
        if primal <= tol and dual <= tol:
            return x, y_eq, y_in, sides
    return None


def kkt_sensitivity(H, g, C, d, G, lower, upper, sides, eps=EPS64):
    """First-order rounding sensitivity of the working set's KKT point (x, lam) (long double).

    With K = [[H, E^T], [E, 0]] (E = [C; G_W], e = [d; b_W]) and K (x, lam) = (-g, e), a
    relative perturbation of at most eps of every entry of H, g, E, e moves (x, lam) by at most
    eps |K^-1| (|K| |(x, lam)| + |(g, e)|) componentwise, to first order. K^-1 is formed column
    by column with ``eqp_ld``.

    Returns:
        (max |delta x| / max |x|, bound on |delta lam_in| per inequality row (0 off the working set)).
    """
    rows, E, e = _working_set_rows(C, d, G, lower, upper, sides)
    n, k, m = H.shape[0], E.shape[0], C.shape[0]
    H_, E_ = H.astype(LD), E.astype(LD)
    K = np.zeros((n + k, n + k), dtype=LD)
    K[:n, :n], K[:n, n:], K[n:, :n] = H_, E_.T, E_
    K_inv = np.zeros_like(K)
    for j in range(n + k):
        unit = np.zeros(n + k, dtype=LD)
        unit[j] = 1.0
        x_j, lam_j = eqp_ld(H_, -unit[:n], E_, unit[n:])
        K_inv[:, j] = np.concatenate([x_j, lam_j])
    x, lam = eqp_ld(H, g, E, e)
    w = np.concatenate([x, lam])
    bound = eps * (np.abs(K_inv) @ (np.abs(K) @ np.abs(w) + np.abs(np.concatenate([g, e]).astype(LD))))
    d_lam = np.zeros(G.shape[0])
    d_lam[rows] = bound[n + m :].astype(float)
    return float(bound[:n].max() / np.abs(x).max()), d_lam


# ---------------------------------------------------------------------------------------------
# The reference itself: against 50-digit arithmetic, and its KKT point is the minimiser


def _tsid_like_problem(rng, force_weight):
    """A 15-variable QP shaped like the controllers' (dynamics + force equalities, cones on f)."""
    M = np.diag([47.2, 47.2, 1.9, 0.33, 1.75, 0.33, 1.75]) + 0.1 * np.eye(7)
    Jc = rng.normal(size=(4, 7))
    C = np.zeros((11, 15))
    C[:7, :7], C[:7, 7:11], C[3:7, 11:] = M, -Jc.T, -np.eye(4)
    C[7:, :7] = Jc
    d = rng.normal(size=11) * 50
    A = np.zeros((3, 15))
    A[:, :7] = 1e3 * rng.normal(size=(3, 7))  # stiff task rows, as in TSID-Flex-K
    H, g = stack_tasks([(A, rng.normal(size=3), 1.0), (np.eye(15)[7:11], rng.normal(size=4) * 100, force_weight)])
    G = np.zeros((6, 15))
    G[:, 7:11], upper = friction_cone_rows()
    return H, g, C, d, G, np.full(6, -np.inf), upper


def test_reference_agrees_with_50_digit_arithmetic():
    mpmath = pytest.importorskip("mpmath")
    mpmath.mp.dps = 50
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(6):
        H, g, C, d, G, lower, upper = _tsid_like_problem(rng, force_weight=1e-4)
        x, _, _, sides = reference(H, g, C, d, G, lower, upper)
        rows, E, e = _working_set_rows(C, d, G, lower, upper, sides)
        n, k = H.shape[0], E.shape[0]
        K = mpmath.matrix(n + k, n + k)
        rhs = mpmath.matrix(n + k, 1)
        for i in range(n):
            rhs[i] = -mpmath.mpf(float(g[i]))
            for j in range(n):
                K[i, j] = mpmath.mpf(float(H[i, j]))
            for j in range(k):
                K[i, n + j] = K[n + j, i] = mpmath.mpf(float(E[j, i]))
        for j in range(k):
            rhs[n + j] = mpmath.mpf(float(e[j]))
        exact = np.array([float(v) for v in mpmath.lu_solve(K, rhs)[:n]])
        worst = max(worst, float(np.abs(x.astype(float) - exact).max() / np.abs(exact).max()))
    assert worst < 1e-12, worst


def test_reference_kkt_point_is_the_minimiser():
    """No feasible perturbation of the reference point lowers the cost (a direct optimality check)."""
    rng = np.random.default_rng(1)
    H, g, C, d, G, lower, upper = _tsid_like_problem(rng, force_weight=1e-2)
    x, _, _, _ = reference(H, g, C, d, G, lower, upper)
    x = x.astype(float)
    Z = np.linalg.svd(C)[2][C.shape[0] :].T  # orthonormal null space of C
    cost = 0.5 * x @ H @ x + g @ x
    for _ in range(2000):
        step = Z @ rng.normal(size=Z.shape[1]) * 10.0 ** rng.uniform(-4, 0)
        y = x + step
        if np.all(G @ y <= upper):
            assert 0.5 * y @ H @ y + g @ y >= cost - 1e-9 * abs(cost)


def test_reference_matches_the_solver_on_random_problems():
    rng = np.random.default_rng(2)
    qp = InequalityQP(np.ones((15, 15)), np.ones((11, 15)), np.ones((6, 15)))
    for _ in range(20):
        H, g, C, d, G, lower, upper = _tsid_like_problem(rng, force_weight=10.0 ** rng.uniform(-4, 0))
        x = qp.solve(H, g, C, d, G, upper)
        x_ref = reference(H, g, C, d, G, lower, upper)[0].astype(float)
        assert np.abs(x - x_ref).max() <= 1e-9 * np.abs(x_ref).max()
