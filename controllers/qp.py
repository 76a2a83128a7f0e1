"""Weighted least-squares task stacks as QPs: an exact KKT solver and a set-up-once OSQP wrapper.

The inverse-dynamics controllers choose x = (v', f, tau) in R^15 (7 accelerations, 4 contact
forces ordered (f_y^L, f_z^L, f_y^R, f_z^R), 4 joint torques) by solving

    minimise    sum_i || W_i (A_i x - b_i) ||^2 + eps ||x||^2
    subject to  C x = d
                l <= G x <= u                     (optional)

where W_i = diag(w_i) multiplies the residual rows, so the quadratic weight is w_i^2
(docs/model.md §3.0), and eps = 1e-8 is the Tikhonov term the published code adds. Up to a
constant and a factor 1/2 the cost is the standard form

    1/2 x^T H x + g^T x,    H = sum_i A_i^T W_i^2 A_i + eps I,    g = -sum_i A_i^T W_i^2 b_i,

built by ``stack_tasks``. H is symmetric positive definite, so each problem has a unique
solution.

Equality-only problems (``EqualityQP``) are solved exactly from the KKT system of the
Lagrangian 1/2 x^T H x + g^T x + lambda^T (C x - d):

    [ H  C^T ] [ x      ]   [ -g ]
    [ C  0   ] [ lambda ] = [  d ],

which is non-singular exactly when C has full row rank.

Problems with inequalities (``InequalityQP``) are solved in two stages.

1. OSQP (ADMM) solves

       minimise 1/2 x^T P x + q^T x  subject to  l_A <= A x <= u_A,
       P = H,  q = g,  A = [C; G],  l_A = [d; l],  u_A = [d; u],

   with the equalities as rows whose bounds coincide. Its iterate (x, y) gives the active
   set by OSQP's own polishing rule: row i is upper-active if u_i - (G x)_i < y_i and
   lower-active if (G x)_i - l_i < -y_i.
2. The KKT system of C x = d together with the active rows held at their bounds is solved
   exactly (as for ``EqualityQP``), and the point is accepted if it satisfies the KKT
   conditions of the full problem: l - tol <= G x <= u + tol on every row, y_i >= -tol on
   upper-active rows and y_i <= tol on lower-active rows (tol = 1e-9 relative). Otherwise the
   active set is corrected one row at a time (add the most violated row, else drop the row
   whose multiplier has the wrong sign by most) and the check repeats.

A point that passes the check is the unique minimiser, computed to the accuracy of one dense
LU solve, as the published code's dual active-set solver (quadprog) computes it. The second
stage is needed because ADMM stops on residuals relative to ||q||, while the controllers'
weights put curvatures of 1e-8 (force task weight 1e-4, plus eps) along the distribution of
force between the feet: there, OSQP's "solved" answers, polished or not, were measured off by
up to 82 % (relative, max norm) on random TSID-shaped problems; the exact stage brings them to
the reference to rounding.

Both solvers return multipliers with the sign convention H x + g + A^T y = 0 (y > 0 on an
active upper bound, y < 0 on an active lower bound), so ``EqualityQP.multipliers`` and
``InequalityQP.multipliers`` read the same way.

The friction cone of each foot (mu = 0.3, f_min = 10 N, docs/model.md §3.0) is
f_y - mu f_z <= 0, -f_y - mu f_z <= 0, -f_z <= -f_min (``friction_cone_rows``).
"""

from __future__ import annotations

from collections.abc import Sequence
from types import MappingProxyType

import numpy as np
import osqp
import scipy.sparse as sp

from controllers.kernels import kkt_solve, working_set_solve
from controllers.errors import SolverError
from viscobal_env.errors import DimensionError
from viscobal_env.validation import check_nonnegative, check_positive

__all__ = [
    "OSQP_SETTINGS",
    "EqualityQP",
    "InequalityQP",
    "KKT_TOLERANCE",
    "SolverError",
    "friction_cone_rows",
    "stack_tasks",
]

#: Tikhonov term eps of the published task stacks (quadprog's H = A^T A + 1e-8 I).
REGULARIZATION = 1e-8

#: OSQP settings pinned for deterministic solves. Every value is written out, not inherited
#: from defaults, so an OSQP upgrade that changes a default does not change results.
#: - eps_abs = eps_rel = 1e-9: ADMM tolerance. The returned solution comes from the exact
#:   second stage, so this only decides how reliably ADMM identifies the active set (at 1e-9
#:   it was right on 399 of 400 TSID-shaped test problems, at 1e-5 on 348).
#: - polishing off: the exact second stage applies the same active-set rule with an
#:   unregularised dense solve. Polishing's own regularised, iteratively refined solve was
#:   measured off by up to 82 % on the controllers' flat (curvature 1e-8) problems.
#: - eps_dual_inf = 1e-12: with H from ``stack_tasks`` (H >= eps I) the problem is strictly
#:   convex, so a certificate of dual infeasibility is spurious; with the default 1e-4 ADMM
#:   reported one on 2 of 200 curvature-1e-8 problems.
#: - adaptive_rho = 1 (OSQP_ADAPTIVE_RHO_UPDATE_ITERATIONS), the default rule of OSQP 1.x,
#:   written out because the alternative (2, a fraction of the setup time) makes the
#:   iterates depend on wall-clock time. Interval 25 iterations (default 50) and
#:   check_termination = 5 (default 25): fewest iterations and about the least time among
#:   {25, 50} x {1, 5, 25} on the test problems, cold and warm started.
#: - max_iter = 4000; time_limit = 1e10 s leaves the iteration count as the only stopping
#:   rule (OSQP 1.x rejects time_limit <= 0 as "no limit").
OSQP_SETTINGS = MappingProxyType(
    {
        "eps_abs": 1e-9,
        "eps_rel": 1e-9,
        "eps_prim_inf": 1e-4,
        "eps_dual_inf": 1e-12,
        "max_iter": 4000,
        "time_limit": 1e10,
        "check_termination": 5,
        "check_dualgap": True,
        "scaled_termination": False,
        "rho": 0.1,
        "sigma": 1e-6,
        "alpha": 1.6,
        "scaling": 10,
        "adaptive_rho": 1,
        "adaptive_rho_interval": 25,
        "adaptive_rho_tolerance": 5.0,
        "polishing": False,
        "solver_type": "direct",
        "verbose": False,
    }
)

#: Smallest relative LU pivot of a non-singular KKT matrix (see ``EqualityQP``).
PIVOT_MIN = 1e-14

#: Relative tolerance of the KKT check that accepts a solution of ``InequalityQP``.
KKT_TOLERANCE = 1e-9

_OSQP_INFINITY = 1e30  # OSQP clips bounds to +-1e30 and treats them as absent

# OSQP outcomes whose final iterate is a usable active-set guess for the exact stage.
_SEED_STATUSES = frozenset(
    {
        osqp.SolverStatus.OSQP_SOLVED,
        osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
        osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
    }
)


def stack_tasks(
    tasks: Sequence[tuple[np.ndarray, np.ndarray, float | np.ndarray]],
    regularization: float = REGULARIZATION,
) -> tuple[np.ndarray, np.ndarray]:
    """Turn weighted least-squares tasks into the quadratic form (H, g) of the module docstring.

    H = sum_i A_i^T W_i^2 A_i + regularization I and g = -sum_i A_i^T W_i^2 b_i, where the
    weight w_i multiplies the residual rows of task i.

    Args:
        tasks: (A, b, w) triples: A of shape (k, n), b of shape (k,), w a scalar or shape (k,).
            All tasks share n.
        regularization: eps of the Tikhonov term eps ||x||^2, >= 0.

    Returns:
        H of shape (n, n) (symmetric) and g of shape (n,).

    Raises:
        ValueError: ``tasks`` is empty.
        DimensionError: a task's A, b or w has the wrong shape.
        ConfigError: regularization is negative or not finite.
    """
    check_nonnegative("regularization", regularization, "[-]")
    if len(tasks) == 0:
        raise ValueError("tasks must hold at least one (A, b, weight) triple, got an empty sequence")
    n = np.shape(tasks[0][0])[-1]
    H = regularization * np.eye(n)
    g = np.zeros(n)
    for i, (A, b, w) in enumerate(tasks):
        A = np.asarray(A, dtype=np.float64)
        b = np.asarray(b, dtype=np.float64)
        w = np.asarray(w, dtype=np.float64)
        _check_shape(f"tasks[{i}] A", A, (None, n))
        _check_shape(f"tasks[{i}] b", b, (A.shape[0],))
        if w.ndim != 0:
            _check_shape(f"tasks[{i}] weight", w, (A.shape[0],))
        Aw2 = A.T * (w * w)
        H += Aw2 @ A
        g -= Aw2 @ b
    return H, g


def friction_cone_rows(mu: float = 0.3, f_min: float = 10.0) -> tuple[np.ndarray, np.ndarray]:
    """Linearised friction cones of both feet as G f <= u for f = (f_y^L, f_z^L, f_y^R, f_z^R).

    Per foot: f_y - mu f_z <= 0, -f_y - mu f_z <= 0, -f_z <= -f_min. Rows 0-2 are the left
    foot, rows 3-5 the right foot.

    Args:
        mu: friction coefficient, > 0.
        f_min: minimum normal force per foot [N], >= 0.

    Returns:
        G of shape (6, 4) and the upper bound u of shape (6,) [N].

    Raises:
        ConfigError: mu <= 0 or f_min < 0 (or either not finite).
    """
    check_positive("mu", mu, "[-]")
    check_nonnegative("f_min", f_min, "[N]")
    foot = np.array([[1.0, -mu], [-1.0, -mu], [0.0, -1.0]])
    G = np.zeros((6, 4))
    G[0:3, 0:2] = foot
    G[3:6, 2:4] = foot
    upper = np.array([0.0, 0.0, -f_min, 0.0, 0.0, -f_min])
    return G, upper


class EqualityQP:
    """Exact solver of min 1/2 x^T H x + g^T x subject to C x = d, through the dense KKT system.

    The (n + n_eq) square KKT matrix and its right-hand side are preallocated; each ``solve``
    assembles and LU-factorises it with partial pivoting in one compiled call
    (``controllers.kernels.kkt_solve``). The KKT matrix is treated as singular, which happens
    when C is rank deficient, if its smallest pivot relative to its largest entry is below
    ``pivot_min``. Measured on TSID-shaped problems (weights down to 1e-4, i.e. curvatures
    down to 1e-8): at most 2e-17 with a dependent row in C, at least 6e-13 in closed-loop
    TSID-Rigid runs and 2e-10 on random full-rank problems; the default 1e-14 sits between.
    (The LAPACK condition estimate is no separator here: full-rank TSID-Rigid KKT matrices
    reach reciprocal condition numbers of 1e-13.)

    Args:
        n: number of variables, >= 1.
        n_eq: number of equality rows, >= 0.
        pivot_min: smallest accepted relative pivot, in (0, 1).

    Raises:
        ValueError: n < 1, n_eq < 0, or pivot_min not in (0, 1).
    """

    def __init__(self, n: int, n_eq: int, *, pivot_min: float = PIVOT_MIN) -> None:
        _check_count("n", n, minimum=1)
        _check_count("n_eq", n_eq, minimum=0)
        if not 0.0 < pivot_min < 1.0:
            raise ValueError(f"pivot_min must lie in (0, 1), got {pivot_min!r}")
        self.n = n
        self.n_eq = n_eq
        self.pivot_min = pivot_min
        size = n + n_eq
        self._kkt = np.zeros((size, size))
        self._solution = np.zeros(size)
        self.multipliers = np.zeros(n_eq)

    def solve(self, H: np.ndarray, g: np.ndarray, C: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Solve the KKT system of the module docstring.

        Args:
            H: Hessian, shape (n, n), symmetric positive definite.
            g: linear term, shape (n,).
            C: equality matrix, shape (n_eq, n), full row rank.
            d: equality right-hand side, shape (n_eq,).

        Returns:
            The minimiser x, shape (n,) (a fresh array). The multipliers lambda
            (H x + g + C^T lambda = 0) are left in ``self.multipliers``, shape (n_eq,).

        Raises:
            SolverError: status ``"kkt singular"`` when the KKT matrix is numerically singular
                or the data are not finite.
        """
        n = self.n
        assert H.shape == (n, n) and g.shape == (n,) and C.shape == (self.n_eq, n) and d.shape == (self.n_eq,)
        ratio = kkt_solve(H, g, C, d, self._kkt, self._solution)
        solution = self._solution
        if not ratio >= self.pivot_min:  # the kernel returns 0 for non-finite data or solutions
            raise SolverError(
                "kkt singular",
                detail=f"smallest relative pivot {ratio:.3g} < pivot_min {self.pivot_min:.3g} or non-finite "
                f"data; check that C (shape {C.shape}) has full row rank and H is positive definite",
            )
        self.multipliers = solution[n:].copy()
        return solution[:n].copy()


class InequalityQP:
    """Equality- and inequality-constrained QP: OSQP set up once, then an exact active-set stage.

    Solves min 1/2 x^T H x + g^T x subject to C x = d and l <= G x <= u by the two stages of
    the module docstring. The patterns fix which entries of H, C and G may be non-zero;
    OSQP's ``setup`` runs once, in the constructor, with ``OSQP_SETTINGS``. Each ``solve``
    copies the pattern entries into preallocated CSC data arrays (upper triangle of H in CSC
    order for P, [C; G] for A), calls ``update``, warm starts from the previous solution,
    runs ADMM, and finishes with the exact KKT stage on preallocated dense workspaces. OSQP
    recomputes its data scaling on every matrix update, so the placeholder values used at
    setup never influence a result.

    Success is decided by the KKT check of the exact stage, not by OSQP's status: the final
    ADMM iterate seeds that stage when OSQP reports "solved", "solved inaccurate" or
    "maximum iterations reached". Every other OSQP status (e.g. "primal infeasible") raises,
    and so does a seed whose active set is not verified within 2 n_in + 2 corrections.

    With ``warm_start=True`` a solve first starts from the previous solution's active set and
    corrects it (at most n_in rows): a working set whose exact KKT point passes the KKT check
    gives the unique optimum, returned without running ADMM (``last_status`` "solved (active
    set reused)", ``last_iterations`` 0); in closed loop the active set changes by at most a
    row or two between 1 ms control steps. Only when that fails does ADMM run; it
    starts from the previous (exact) primal-dual solution and the step size rho that OSQP
    adapted during the previous solve. With ``warm_start=False``
    every ADMM run starts from x = y = 0 and rho = ``OSQP_SETTINGS["rho"]``. No setting
    depends on wall-clock time, so the same sequence of problems gives bit-identical results
    on a fresh or ``reset`` solver.

    Args:
        H_pattern: (n, n) array whose non-zeros mark the entries of H that may be non-zero.
            It is symmetrised and its diagonal is always included.
        C_pattern: (n_eq, n) pattern of the equality matrix C.
        G_pattern: (n_in, n) pattern of the inequality matrix G.
        warm_start: start each ADMM run from the previous solution (see above).

    Attributes:
        n, n_eq, n_in: numbers of variables, equality rows and inequality rows.
        last_status: OSQP status string of the latest ADMM run ("" before the first).
        last_iterations: ADMM iterations of the latest solve.
        last_corrections: active-set corrections the exact stage needed in the latest solve
            (0 when the ADMM active set was right).
        active: active side of each inequality row in the latest solution, shape (n_in,):
            +1 upper bound, -1 lower bound, 0 inactive.
        multipliers: dual solution y of the latest solution, shape (n_eq + n_in,), equality
            rows first (H x + g + C^T y_eq + G^T y_in = 0; zero on inactive rows).

    Raises:
        DimensionError: a pattern is not 2-D, H_pattern is not square, or the patterns
            disagree on n.
    """

    def __init__(
        self,
        H_pattern: np.ndarray,
        C_pattern: np.ndarray,
        G_pattern: np.ndarray,
        *,
        warm_start: bool = True,
    ) -> None:
        H_mask = np.asarray(H_pattern) != 0
        if H_mask.ndim != 2 or H_mask.shape[0] != H_mask.shape[1]:
            raise DimensionError(f"H_pattern must be a square (n, n) array, got shape {H_mask.shape}")
        n = H_mask.shape[0]
        C_mask = np.asarray(C_pattern) != 0
        G_mask = np.asarray(G_pattern) != 0
        _check_shape("C_pattern", C_mask, (None, n))
        _check_shape("G_pattern", G_mask, (None, n))
        self.n = n
        self.n_eq = n_eq = C_mask.shape[0]
        self.n_in = n_in = G_mask.shape[0]
        self.warm_start = bool(warm_start)
        self.max_corrections = 2 * n_in + 2
        self.pivot_min = PIVOT_MIN
        m = n_eq + n_in

        # Upper triangle of the symmetrised pattern plus the diagonal, in CSC order
        # (column-major, rows ascending), as flat indices into a C-ordered (n, n) H.
        P_mask = np.triu(H_mask | H_mask.T | np.eye(n, dtype=bool))
        P_cols, P_rows = np.nonzero(P_mask.T)
        self._P_index = P_rows * n + P_cols
        A_cols, A_rows = np.nonzero(np.vstack([C_mask, G_mask]).T)
        self._A_index = A_rows * n + A_cols

        # Placeholder data for setup: P = I and A = 1 on the patterns, the equality rows as
        # l = u = 0 and the inequality rows one-sided, so OSQP classifies the rows correctly.
        self._P0 = sp.csc_matrix(((P_rows == P_cols).astype(np.float64), P_rows, _indptr(P_cols, n)), shape=(n, n))
        self._A0 = sp.csc_matrix((np.ones(A_rows.size), A_rows, _indptr(A_cols, n)), shape=(m, n))
        self._l0 = np.concatenate([np.zeros(n_eq), np.full(n_in, -_OSQP_INFINITY)])
        self._u0 = np.zeros(m)

        # Workspaces: OSQP data, the previous solution, and the exact stage's KKT solvers for
        # every possible number k of active rows, with the stacked rows [C; G_active].
        self._Px = np.zeros(self._P_index.size)
        self._Ax = np.zeros(self._A_index.size)
        self._A_dense = np.zeros((m, n))
        self._q = np.zeros(n)
        self._lower = np.zeros(m)
        self._upper = np.zeros(m)
        self._x = np.zeros(n)
        self._y = np.zeros(m)
        self._ws_kkt = np.zeros((n + m, n + m))
        self._ws_sol = np.zeros(n + m)
        self._ws_x = np.zeros(n)
        self._ws_info = np.zeros(3)
        self._reuse_lower = np.zeros(self.n_in)
        self._reuse_side = np.zeros(n_in, dtype=np.int64)
        self.active = np.zeros(n_in, dtype=np.int64)
        self.multipliers = np.zeros(m)
        self.last_status = ""
        self.last_iterations = 0
        self.last_corrections = 0
        self.reset()

    def solve(
        self,
        H: np.ndarray,
        g: np.ndarray,
        C: np.ndarray,
        d: np.ndarray,
        G: np.ndarray,
        upper: np.ndarray,
        lower: np.ndarray | None = None,
    ) -> np.ndarray:
        """Solve min 1/2 x^T H x + g^T x subject to C x = d and lower <= G x <= upper.

        Entries of H, C and G outside the construction patterns are ignored by ADMM (not
        checked); the exact stage uses the full arrays.

        Args:
            H: Hessian, shape (n, n), symmetric positive definite.
            g: linear term, shape (n,).
            C: equality matrix, shape (n_eq, n), full row rank.
            d: equality right-hand side, shape (n_eq,).
            G: inequality matrix, shape (n_in, n).
            upper: upper bounds of G x, shape (n_in,); +inf for none.
            lower: lower bounds of G x, shape (n_in,); None for -inf on every row.

        Returns:
            The minimiser x, shape (n,) (a fresh array).

        Raises:
            SolverError: ``.status`` is OSQP's status string when ADMM gave no usable
                iterate (e.g. "primal infeasible"), or "active set not verified" when the
                exact stage found no KKT point; ``.iterations`` is the ADMM iteration count.
                The warm-start state is dropped, as by ``reset``.
        """
        n_eq = self.n_eq
        assert H.shape == (self.n, self.n) and g.shape == (self.n,)
        assert C.shape == (n_eq, self.n) and d.shape == (n_eq,)
        assert G.shape == (self.n_in, self.n) and upper.shape == (self.n_in,)
        if self.warm_start and self._has_previous:
            # Active-set warm start: correct the previous solution's active set a few rows at a
            # time; a verified KKT point is the unique optimum and ADMM is not needed.
            lo = self._reuse_lower
            lo[:] = -_OSQP_INFINITY if lower is None else lower
            side = self._reuse_side
            side[:] = self.active
            corrections, x = self._correct_active_set(H, g, C, d, G, lo, upper, side, self.n_in)
            if x is not None:
                self.active[:] = side
                self.last_status = "solved (active set reused)"
                self.last_iterations = 0
                self.last_corrections = corrections
                return x
        H.take(self._P_index, out=self._Px)
        self._A_dense[:n_eq] = C
        self._A_dense[n_eq:] = G
        self._A_dense.take(self._A_index, out=self._Ax)
        self._q[:] = g
        self._lower[:n_eq] = d
        self._upper[:n_eq] = d
        self._lower[n_eq:] = -_OSQP_INFINITY if lower is None else lower
        self._upper[n_eq:] = upper
        solver = self._solver
        solver.update(q=self._q, l=self._lower, u=self._upper, Px=self._Px, Ax=self._Ax)
        if self.warm_start and self._has_previous:
            solver.warm_start(x=self._x, y=self._y)
        elif not self.warm_start:
            solver.update_settings(rho=OSQP_SETTINGS["rho"])
        result = solver.solve(raise_error=False)
        self.last_status = result.info.status
        self.last_iterations = int(result.info.iter)
        if result.info.status_val not in _SEED_STATUSES:
            self.reset()
            raise SolverError(self.last_status, self.last_iterations)

        # Exact stage, seeded with OSQP's polishing rule on the ADMM iterate.
        lo, up = self._lower[n_eq:], self._upper[n_eq:]
        z = G @ result.x
        y_in = result.y[n_eq:]
        side = self.active
        side[:] = 0
        side[up - z < y_in] = 1
        side[z - lo < -y_in] = -1
        corrections, x = self._correct_active_set(H, g, C, d, G, lo, up, side, self.max_corrections)
        if x is not None:
            self.last_corrections = corrections
            return x
        self.reset()
        if corrections < 0:
            raise SolverError(
                "active set not verified",
                self.last_iterations,
                f"working set {np.flatnonzero(side).tolist()}: KKT matrix singular "
                f"(smallest relative pivot {self._ws_info[0]:.3g})",
            )
        raise SolverError(
            "active set not verified",
            self.last_iterations,
            f"no KKT point after {self.max_corrections} active-set corrections of the ADMM "
            f"iterate (OSQP status {self.last_status!r})",
        )

    def _correct_active_set(self, H, g, C, d, G, lo, up, side, max_corrections):
        """Primal-dual active-set corrections of working set ``side`` (modified in place).

        Each round solves the working set exactly; it adds the most violated inactive row or
        drops the working-set row with the most wrong-signed multiplier, until the point passes
        the KKT check. Returns (corrections, x) on success, (corrections, None) when the budget
        ran out, and (-1, None) on a singular working set. The solution is kept for warm starts.
        """
        for corrections in range(max_corrections + 1):
            singular, add_row, drop_row = self._working_set(H, g, C, d, G, lo, up, side)
            if singular:
                return -1, None
            if add_row >= 0:
                side[add_row] = 1 if self._ws_Gx(G, add_row) > up[add_row] else -1
            elif drop_row >= 0:
                side[drop_row] = 0
            else:
                x = self._ws_x.copy()
                np.copyto(self._x, x)
                np.copyto(self._y, self.multipliers)
                self._has_previous = True
                return corrections, x
        return max_corrections, None

    def _working_set(self, H, g, C, d, G, lo, up, side):
        """Exact KKT point of working set ``side``, left in ``_ws_x`` and ``multipliers``.

        Returns (singular, row to add or -1, row to drop or -1).
        """
        info = self._ws_info
        working_set_solve(
            H, g, C, d, G, lo, up, side, KKT_TOLERANCE, self._ws_kkt, self._ws_sol, self._ws_x, self.multipliers, info
        )
        singular = not info[0] >= self.pivot_min  # 0 for non-finite data or solutions
        return singular, int(info[1]), int(info[2])

    def _ws_Gx(self, G, row):
        return float(G[row] @ self._ws_x)

    def reset(self) -> None:
        """Drop the warm-start state by setting OSQP up anew.

        No iterate, step size rho or data scaling carries over to the next solve, which
        therefore returns what it would on a freshly constructed solver, bit for bit.
        """
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._P0, np.zeros(self.n), self._A0, self._l0, self._u0, warm_starting=self.warm_start, **OSQP_SETTINGS
        )
        self._has_previous = False


def _indptr(cols: np.ndarray, n: int) -> np.ndarray:
    """CSC column pointers for entries sorted by column."""
    return np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n))])


def _check_shape(name: str, array: np.ndarray, shape: tuple[int | None, ...]) -> None:
    """Raise ``DimensionError`` unless ``array.shape`` matches ``shape`` (None: any size)."""
    if len(array.shape) != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape, strict=True)):
        expected = "(" + ", ".join("k" if s is None else str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"
        raise DimensionError(f"{name} must have shape {expected}, got shape {array.shape}")


def _check_count(name: str, value: int, minimum: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
