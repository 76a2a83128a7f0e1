"""Weighted least-squares task stacks as QPs, solved exactly by a compiled dual active-set method.

The inverse-dynamics controllers choose x = (v', f, tau) in R^15 (7 accelerations, 4 contact
forces ordered (f_y^L, f_z^L, f_y^R, f_z^R), 4 joint torques), the force-distribution QPs
f in R^4, by solving

    minimise    sum_i || W_i (A_i x - b_i) ||^2 + eps ||x||^2
    subject to  C x = d
                l <= G x <= u                     (optional; l = -inf on every row here)

where W_i = diag(w_i) multiplies the residual rows, so the quadratic weight is w_i^2
(docs/model.md §3.0), and eps = 1e-8 is the Tikhonov term the published code adds. Up to a
constant and a factor 1/2 the cost is the standard form

    1/2 x^T H x + g^T x,    H = sum_i A_i^T W_i^2 A_i + eps I,    g = -sum_i A_i^T W_i^2 b_i,

built by ``stack_tasks``. H is symmetric positive definite, so each feasible problem has a
unique minimiser x*, characterised by the KKT conditions: there are multipliers y_eq, y_in with

    H x* + g + C^T y_eq + G^T y_in = 0,     C x* = d,     l <= G x* <= u,
    y_i >= 0 where (G x*)_i = u_i,  y_i <= 0 where (G x*)_i = l_i,  y_i = 0 elsewhere.

Solver (``backend="active-set"``, the default; ``controllers.active_set`` has the details).
The equalities are eliminated by variable reduction after an exact power-of-two scaling of
the variables, which leaves a small problem in the null space of C (4 variables for every
controller QP); the Goldfarb-Idnani dual active-set method then adds the most violated row
at a time from the unconstrained minimum, dropping rows whose multiplier would turn
negative, until no row is violated. It returns the minimiser to rounding (the working-set
point is recomputed from fresh factors after each added row), or a Farkas certificate of
infeasibility, after at most (nr + 1) sum_{k <= min(nr, p)} C(p, k) iterations (nr = n -
n_eq, p = number of finite bounds; 285 for the controllers' QPs, which took at most 12).
Nothing depends on earlier solves: the same data give the same bits.

Errors. ``QPInfeasible`` (a ``SolverError`` with status "infeasible") when the constraints
have no common point: it names the constraint group of the row that could not be satisfied
(groups are given per inequality row by the controller that builds the QP, e.g. "friction
cone left foot") and carries the certificate, so a run can end as "qp-infeasible: <group>".
``SolverError`` otherwise, only for invalid problems: non-finite data, rank-deficient C,
H not positive definite on the null space of C to rounding (seen only in diverged closed-loop
states), or the iteration bound exceeded (a bug, never seen).

The earlier solver stays selectable for comparison (``InequalityQP(..., backend="osqp")``):
OSQP (ADMM) set up once, whose final iterate seeds an exact KKT solve on its active set,
corrected one row at a time until the KKT conditions hold (tolerance ``KKT_TOLERANCE``);
with warm starting it first re-tries the previous active set. ADMM's active set is often
wrong on these problems, whose cheapest direction has a curvature of 1e-8 (force weight
1e-4), and the backend then fails with "active set not verified" on feasible problems, which
is why it is no longer the default.

Both backends return multipliers with the sign convention above (H x + g + A^T y = 0).

The friction cone of each foot (mu = 0.3, f_min = 10 N, docs/model.md §3.0) is
f_y - mu f_z <= 0, -f_y - mu f_z <= 0, -f_z <= -f_min (``friction_cone_rows``).
"""

from __future__ import annotations

from collections.abc import Sequence
from types import MappingProxyType

import numpy as np
import osqp
import scipy.sparse as sp

from controllers import active_set as qk
from controllers.errors import QPInfeasible, SolverError
from controllers.kernels import STAGE_ALL, STAGE_FINISH, STAGE_LOAD, working_set_solve
from viscobal_env.errors import DimensionError
from viscobal_env.validation import check_nonnegative, check_positive

__all__ = [
    "BACKENDS",
    "OSQP_SETTINGS",
    "EqualityQP",
    "InequalityQP",
    "KKT_TOLERANCE",
    "QP",
    "QPInfeasible",
    "SolverError",
    "cone_row_groups",
    "friction_cone_rows",
    "stack_tasks",
]

#: Tikhonov term eps of the published task stacks (quadprog's H = A^T A + 1e-8 I).
REGULARIZATION = 1e-8

#: Solvers of ``InequalityQP``: the compiled dual active-set method (default) and OSQP + KKT.
BACKENDS = ("active-set", "osqp")

#: OSQP settings of the "osqp" backend, pinned for deterministic solves. Every value is
#: written out, not inherited from defaults, so an OSQP upgrade does not change results.
#: - eps_abs = eps_rel = 1e-9: ADMM tolerance. The returned solution comes from the exact
#:   second stage, so this only decides how reliably ADMM identifies the active set.
#: - polishing off: the exact second stage applies the same active-set rule with an
#:   unregularised dense solve.
#: - eps_dual_inf = 1e-12: with H >= eps I the problem is strictly convex, so a certificate of
#:   dual infeasibility is spurious (the default 1e-4 reported one on 2 of 200 problems).
#: - adaptive_rho = 1 (iterations, not wall-clock time), interval 25, check_termination 5.
#: - max_iter = 4000; time_limit = 1e10 s leaves the iteration count as the only stopping rule.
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

#: "osqp" backend: smallest relative LU pivot of a non-singular working-set KKT matrix.
PIVOT_MIN = 1e-14

#: "osqp" backend: relative tolerance of the KKT check that accepts a working set.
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

_STATUS_TEXT = {
    qk.QP_OK: "solved",
    qk.QP_INFEASIBLE: "infeasible",
    qk.QP_RANK_DEFICIENT: "rank-deficient equalities",
    qk.QP_NOT_CONVEX: "not positive definite",
    qk.QP_NONFINITE: "non-finite data",
    qk.QP_ITERATION_BOUND: "iteration bound reached",
}
_STATUS_DETAIL = {
    qk.QP_RANK_DEFICIENT: "C does not have full row rank (a pivot of its elimination below RANK_TOL of its row)",
    qk.QP_NOT_CONVEX: "H is not positive definite on the null space of C, to rounding (a squared Cholesky pivot of "
    "the reduced Hessian at most 16 eps times its largest diagonal entry), so the data do not determine a minimiser; "
    "in closed loop this follows a diverged state, whose task rows swamp the 1e-8 regularisation",
    qk.QP_NONFINITE: "H, g, C, d or G has a non-finite entry, or a bound is NaN",
    qk.QP_ITERATION_BOUND: "the dual active-set method exceeded its termination bound: a solver bug, please report",
}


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
        _check_shape(f"tasks[{i}] A", A.shape, (None, n))
        _check_shape(f"tasks[{i}] b", b.shape, (A.shape[0],))
        if w.ndim != 0:
            _check_shape(f"tasks[{i}] weight", w.shape, (A.shape[0],))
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


def cone_row_groups(name: str) -> tuple[str, ...]:
    """Group names of the six rows of ``friction_cone_rows`` (or of rows derived from them).

    ``cone_row_groups("friction cone")`` gives "friction cone left foot" for rows 0-2 and
    "friction cone right foot" for rows 3-5.
    """
    return (f"{name} left foot",) * 3 + (f"{name} right foot",) * 3


class QP:
    """A dense QP of fixed size, held in preallocated arrays and solved by ``controllers.active_set``.

    minimise 1/2 x^T H x + g^T x subject to C x = d and lower <= G x <= upper. The problem
    arrays ``H, g, C, d, G, lower, upper`` and the results ``x, multipliers, active`` are views
    of the three workspace arrays ``workspace = (mats, vecs, ints)``: a compiled caller fills
    the problem and calls ``controllers.active_set.qp_solve(mats, vecs, ints)`` itself (one
    compiled call for assembly and solve), then ``check()`` raises on failure. ``solve`` does
    the same from Python with copies.

    Args:
        n: number of variables, >= 1.
        n_eq: number of equality rows, 0 <= n_eq <= n.
        n_in: number of inequality rows, >= 0.
        groups: constraint-group name of each inequality row (reported by ``QPInfeasible``);
            default "inequality row <i>".

    Attributes:
        n, n_eq, n_in: sizes.
        groups: tuple of n_in group names.
        compiled: True if the solve runs in compiled code (callers may then call
            ``qp_solve`` themselves); False for the "osqp" backend (call ``solve_in_place``).
        iteration_bound: the method's termination bound for this size with every bound finite
            (each solve applies the bound for its number of finite bounds; module docstring).
        x: solution, shape (n,); active: active side of each inequality row, shape (n_in,):
            +1 upper, -1 lower, 0 off (views, overwritten by the next solve).

    Raises:
        ValueError: a size is out of range, or ``groups`` does not have n_in entries.
    """

    def __init__(self, n: int, n_eq: int, n_in: int = 0, *, groups: Sequence[str] | None = None) -> None:
        _check_count("n", n, minimum=1)
        _check_count("n_eq", n_eq, minimum=0)
        _check_count("n_in", n_in, minimum=0)
        if n_eq > n:
            raise ValueError(f"n_eq must be <= n = {n} (C must have full row rank), got {n_eq}")
        groups = tuple(f"inequality row {i}" for i in range(n_in)) if groups is None else tuple(groups)
        if len(groups) != n_in or not all(isinstance(name, str) for name in groups):
            raise ValueError(f"groups must be {n_in} strings, one per inequality row, got {groups!r}")
        self.n, self.n_eq, self.n_in = n, n_eq, n_in
        self.groups = groups
        self.compiled = True
        rows = max(n, 2 * n_in)
        length = max(n, 2 * n_in, n_eq + n_in, qk.HDR_SIZE) + 1
        self.mats = np.zeros((qk.MAT_COUNT, rows, n))
        self.vecs = np.zeros((qk.VEC_COUNT, length))
        self.ints = np.zeros((qk.INT_COUNT, length), dtype=np.int64)
        self.iteration_bound = qk.iteration_bound(n - n_eq, 2 * n_in)
        header = self.ints[qk.INT_HEADER]
        header[qk.HDR_N], header[qk.HDR_NEQ], header[qk.HDR_NIN] = n, n_eq, n_in
        header[qk.HDR_BOUND] = self.iteration_bound
        self._make_views()
        self.lower[:] = -np.inf
        self.upper[:] = np.inf

    def _make_views(self) -> None:
        n, n_eq, n_in = self.n, self.n_eq, self.n_in
        self.workspace = (self.mats, self.vecs, self.ints)
        self._header = self.ints[qk.INT_HEADER]
        self.H = self.mats[qk.MAT_H, :n, :n]
        self.C = self.mats[qk.MAT_C, :n_eq, :n]
        self.G = self.mats[qk.MAT_G, :n_in, :n]
        self.g = self.vecs[qk.VEC_G, :n]
        self.d = self.vecs[qk.VEC_D, :n_eq]
        self.lower = self.vecs[qk.VEC_LO, :n_in]
        self.upper = self.vecs[qk.VEC_UP, :n_in]
        self.x = self.vecs[qk.VEC_X, :n]
        self._multipliers = self.vecs[qk.VEC_Y, : n_eq + n_in]
        self.active = self.ints[qk.INT_SIDE, :n_in]

    _VIEWS = ("workspace", "_header", "H", "C", "G", "g", "d", "lower", "upper", "x", "_multipliers", "active")

    def __getstate__(self) -> dict:
        # the problem and result arrays are views of the workspace: rebuild them, do not copy them
        return {key: value for key, value in self.__dict__.items() if key not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._make_views()

    @property
    def multipliers(self) -> np.ndarray:
        """(y_eq, y_in) of the latest solution, shape (n_eq + n_in,): H x + g + C^T y_eq + G^T y_in = 0.

        y_in is zero off the active rows. y_eq is computed on first access after a solve (the
        controllers never read it), from the factors the solve leaves in the workspace.
        """
        qk.qp_multipliers(self.mats, self.vecs, self.ints)
        return self._multipliers

    @property
    def iterations(self) -> int:
        """Iterations of the latest solve (dual active-set steps; ADMM iterations for "osqp")."""
        return int(self._header[qk.HDR_ITER])

    @property
    def iterations_max(self) -> int:
        """Largest ``iterations`` over every solve since construction or ``reset_stats``."""
        return int(self._header[qk.HDR_ITER_MAX])

    @property
    def solves(self) -> int:
        """Number of solves since construction or ``reset_stats``."""
        return int(self._header[qk.HDR_SOLVES])

    @property
    def last_status(self) -> str:
        """Status of the latest solve: "solved", "infeasible", ... ("" before the first)."""
        return _STATUS_TEXT[int(self._header[qk.HDR_STATUS])] if self.solves else ""

    def reset_stats(self) -> None:
        """Zero ``solves`` and ``iterations_max``."""
        self._header[qk.HDR_SOLVES] = 0
        self._header[qk.HDR_ITER_MAX] = 0

    def reset(self) -> None:
        """Forget warm-start state: none with the active-set method (every solve starts afresh)."""

    def _load(self, H, g, C, d, G=None, upper=None, lower=None) -> None:
        n, n_eq, n_in = self.n, self.n_eq, self.n_in
        _check_shape("H", np.shape(H), (n, n))
        _check_shape("g", np.shape(g), (n,))
        _check_shape("C", np.shape(C), (n_eq, n))
        _check_shape("d", np.shape(d), (n_eq,))
        np.copyto(self.H, H)
        np.copyto(self.g, g)
        np.copyto(self.C, C)
        np.copyto(self.d, d)
        if n_in:
            _check_shape("G", np.shape(G), (n_in, n))
            _check_shape("upper", np.shape(upper), (n_in,))
            np.copyto(self.G, G)
            np.copyto(self.upper, upper)
            if lower is None:
                self.lower[:] = -np.inf
            else:
                _check_shape("lower", np.shape(lower), (n_in,))
                np.copyto(self.lower, lower)

    def solve_in_place(self) -> np.ndarray:
        """Solve the problem currently in ``H, g, C, d, G, lower, upper``.

        Returns:
            ``x`` (the workspace view; copy it to keep it past the next solve).

        Raises:
            QPInfeasible: the constraints are infeasible.
            SolverError: invalid data (module docstring).
        """
        qk.qp_solve(self.mats, self.vecs, self.ints)
        self.check()
        return self.x

    def check(self) -> None:
        """Raise for the status of the latest solve (no-op when it succeeded)."""
        status = int(self._header[qk.HDR_STATUS])
        if status == qk.QP_OK:
            return
        if status == qk.QP_INFEASIBLE:
            row = int(self._header[qk.HDR_ROW])
            certificate = self.vecs[qk.VEC_CERT]
            self._raise_infeasible(
                row, certificate[: self.n_eq].copy(), certificate[self.n_eq : self.n_eq + self.n_in].copy()
            )
        raise SolverError(_STATUS_TEXT[status], self.iterations, _STATUS_DETAIL[status])

    def _raise_infeasible(self, row: int, y_eq: np.ndarray, y_in: np.ndarray) -> None:
        rows = tuple(int(i) for i in np.flatnonzero(np.abs(y_in) > 1e-12))
        groups = tuple(dict.fromkeys(self.groups[i] for i in rows))
        raise QPInfeasible(self.groups[row], groups, rows, (y_eq, y_in), self.iterations)


class EqualityQP(QP):
    """min 1/2 x^T H x + g^T x subject to C x = d (no inequalities), solved exactly.

    The elimination of ``controllers.active_set`` followed by one Cholesky solve of the
    reduced Hessian (no active-set iterations: ``iterations`` is 0).

    Args:
        n: number of variables, >= 1.
        n_eq: number of equality rows, 0 <= n_eq <= n.

    Raises:
        ValueError: a size is out of range.
    """

    def __init__(self, n: int, n_eq: int) -> None:
        super().__init__(n, n_eq, 0)

    def solve(self, H: np.ndarray, g: np.ndarray, C: np.ndarray, d: np.ndarray) -> np.ndarray:
        """Minimiser of the QP (a fresh array); multipliers lambda in ``multipliers`` (H x + g + C^T lambda = 0).

        Args:
            H: Hessian, shape (n, n), symmetric positive definite.
            g: linear term, shape (n,).
            C: equality matrix, shape (n_eq, n), full row rank.
            d: equality right-hand side, shape (n_eq,).

        Raises:
            DimensionError: an argument has the wrong shape.
            SolverError: status "rank-deficient equalities", "not positive definite" or
                "non-finite data" (``iterations`` 0).
        """
        self._load(H, g, C, d)
        return self.solve_in_place().copy()


class InequalityQP(QP):
    """Equality- and inequality-constrained QP (module docstring), by ``backend``.

    Args:
        H_pattern: (n, n) array whose non-zeros mark the entries of H that may be non-zero
            (used by the "osqp" backend's sparse set-up; its diagonal is always included).
        C_pattern: (n_eq, n) pattern of the equality matrix C.
        G_pattern: (n_in, n) pattern of the inequality matrix G.
        groups: constraint-group name of each inequality row (``QPInfeasible``).
        backend: "active-set" (default) or "osqp".
        warm_start: "osqp" only: start each solve from the previous active set and ADMM
            iterate; False makes each ADMM run start from x = y = 0 and the initial rho.

    Attributes:
        backend: the solver in use.
        last_corrections: "osqp" only: active-set corrections of the exact stage in the latest solve.

    Raises:
        DimensionError: a pattern is not 2-D, H_pattern is not square, or the patterns
            disagree on n.
        ValueError: unknown backend, or ``groups`` of the wrong length.
    """

    def __init__(
        self,
        H_pattern: np.ndarray,
        C_pattern: np.ndarray,
        G_pattern: np.ndarray,
        *,
        groups: Sequence[str] | None = None,
        backend: str = "active-set",
        warm_start: bool = True,
    ) -> None:
        H_mask = np.asarray(H_pattern) != 0
        if H_mask.ndim != 2 or H_mask.shape[0] != H_mask.shape[1]:
            raise DimensionError(f"H_pattern must be a square (n, n) array, got shape {H_mask.shape}")
        n = H_mask.shape[0]
        C_mask = np.asarray(C_pattern) != 0
        G_mask = np.asarray(G_pattern) != 0
        _check_shape("C_pattern", C_mask.shape, (None, n))
        _check_shape("G_pattern", G_mask.shape, (None, n))
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        super().__init__(n, C_mask.shape[0], G_mask.shape[0], groups=groups)
        self.backend = backend
        self.compiled = backend == "active-set"
        self.warm_start = bool(warm_start)
        self.last_corrections = 0
        self._osqp = _OsqpStage(self, H_mask, C_mask, G_mask) if backend == "osqp" else None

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

        Args:
            H: Hessian, shape (n, n), symmetric positive definite.
            g: linear term, shape (n,).
            C: equality matrix, shape (n_eq, n), full row rank.
            d: equality right-hand side, shape (n_eq,).
            G: inequality matrix, shape (n_in, n). ("osqp": entries outside G_pattern are
                ignored by ADMM, not checked; the exact stage uses the full arrays.)
            upper: upper bounds of G x, shape (n_in,); +inf for none.
            lower: lower bounds of G x, shape (n_in,); None for -inf on every row.

        Returns:
            The minimiser x, shape (n,) (a fresh array).

        Raises:
            DimensionError: an argument has the wrong shape.
            QPInfeasible: the constraints are infeasible.
            SolverError: invalid data; with "osqp" also OSQP's status when ADMM gave no usable
                iterate, or "active set not verified" when its exact stage found no KKT point
                (``.iterations`` is the ADMM iteration count; the warm-start state is dropped).
        """
        self._load(H, g, C, d, G, upper, lower)
        return self.solve_in_place().copy()

    @property
    def last_status(self) -> str:
        """``QP.last_status``; "osqp": OSQP's status of the latest ADMM run, or "solved (active set reused)"."""
        return super().last_status if self._osqp is None else self._osqp.status

    def solve_in_place(self) -> np.ndarray:
        """``QP.solve_in_place`` by the selected backend."""
        if self._osqp is None:
            return super().solve_in_place()
        return self._osqp.solve()

    def reset(self) -> None:
        """Drop the warm-start state ("osqp": set OSQP up anew, bit-identical to a fresh solver)."""
        if self._osqp is not None:
            self._osqp.setup()


class _OsqpStage:
    """The "osqp" backend of ``InequalityQP``: OSQP set up once, then the exact active-set stage.

    Each solve copies the pattern entries of the loaded problem into preallocated CSC data
    arrays (upper triangle of H for P, [C; G] for A), calls ``update``, runs ADMM (warm
    started from the previous solution when ``warm_start``), seeds the active set with OSQP's
    polishing rule (row i upper-active if u_i - (G x)_i < y_i, lower-active if
    (G x)_i - l_i < -y_i) and corrects it one row at a time (add the most violated row, else
    drop the row whose multiplier has the wrong sign the most) until the working set's exact
    KKT point passes the KKT check (tolerance ``KKT_TOLERANCE``), within 2 n_in + 2
    corrections. With warm starting, the previous active set is corrected first (at most n_in
    rows) and ADMM runs only if that fails. No setting depends on wall-clock time.
    """

    def __init__(self, qp: InequalityQP, H_mask: np.ndarray, C_mask: np.ndarray, G_mask: np.ndarray) -> None:
        self.qp = qp
        n, n_eq, n_in = qp.n, qp.n_eq, qp.n_in
        m = n_eq + n_in
        self.max_corrections = 2 * n_in + 2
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
        self._Px = np.zeros(self._P_index.size)
        self._Ax = np.zeros(self._A_index.size)
        self._A_dense = np.zeros((m, n))
        self._lower = np.zeros(m)
        self._upper = np.zeros(m)
        self._x = np.zeros(n)
        self._y = np.zeros(m)
        self._ws_kkt = np.zeros((n + m, n + m))
        self._ws_sol = np.zeros(n + m)
        self._ws_x = np.zeros(n)
        self._ws_info = np.zeros(3)
        self._side = np.zeros(n_in, dtype=np.int64)
        self.status = ""
        self.setup()

    def setup(self) -> None:
        qp = self.qp
        self._solver = osqp.OSQP()
        self._solver.setup(
            self._P0, np.zeros(qp.n), self._A0, self._l0, self._u0, warm_starting=qp.warm_start, **OSQP_SETTINGS
        )
        self._has_previous = False

    def solve(self) -> np.ndarray:
        qp = self.qp
        n_eq = qp.n_eq
        header = qp._header
        header[qk.HDR_SOLVES] += 1
        H, g, C, d, G = qp.H, qp.g, qp.C, qp.d, qp.G
        lo = self._lower[n_eq:]
        up = self._upper[n_eq:]
        lo[:] = np.maximum(qp.lower, -_OSQP_INFINITY)
        up[:] = np.minimum(qp.upper, _OSQP_INFINITY)
        self.status = ""
        if qp.warm_start and self._has_previous:
            side = self._side
            side[:] = qp.active
            corrections = self._correct_active_set(H, g, C, d, G, lo, up, side, qp.n_in)
            if corrections >= 0:
                return self._finish(side, "solved (active set reused)", 0, corrections)
        H.take(self._P_index, out=self._Px)
        self._A_dense[:n_eq] = C
        self._A_dense[n_eq:] = G
        self._A_dense.take(self._A_index, out=self._Ax)
        self._lower[:n_eq] = d
        self._upper[:n_eq] = d
        solver = self._solver
        solver.update(q=g, l=self._lower, u=self._upper, Px=self._Px, Ax=self._Ax)
        if qp.warm_start and self._has_previous:
            solver.warm_start(x=self._x, y=self._y)
        elif not qp.warm_start:
            solver.update_settings(rho=OSQP_SETTINGS["rho"])
        result = solver.solve(raise_error=False)
        iterations = int(result.info.iter)
        self._record(iterations)
        if result.info.status_val == osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE:
            self.setup()
            y_in = np.asarray(result.prim_inf_cert[n_eq:], dtype=np.float64)
            scale = max(np.abs(y_in).max(initial=0.0), 1e-300)
            y_in = y_in / scale
            qp._raise_infeasible(int(np.argmax(np.abs(y_in))), result.prim_inf_cert[:n_eq] / scale, y_in)
        if result.info.status_val not in _SEED_STATUSES:
            self.setup()
            raise SolverError(result.info.status, iterations)
        z = G @ result.x
        y_in = result.y[n_eq:]
        side = self._side
        side[:] = 0
        side[up - z < y_in] = 1
        side[z - lo < -y_in] = -1
        corrections = self._correct_active_set(H, g, C, d, G, lo, up, side, self.max_corrections)
        if corrections >= 0:
            return self._finish(side, result.info.status, iterations, corrections)
        self.setup()
        if corrections == -1:
            detail = (
                f"working set {np.flatnonzero(side).tolist()}: KKT matrix singular "
                f"(smallest relative pivot {self._ws_info[0]:.3g})"
            )
        else:
            detail = f"no KKT point after {self.max_corrections} active-set corrections of the ADMM iterate"
        raise SolverError("active set not verified", iterations, f"{detail} (OSQP status {result.info.status!r})")

    def _record(self, iterations: int) -> None:
        header = self.qp._header
        header[qk.HDR_ITER] = iterations
        header[qk.HDR_ITER_MAX] = max(header[qk.HDR_ITER_MAX], iterations)
        header[qk.HDR_STATUS] = qk.QP_ITERATION_BOUND  # until a KKT point is verified

    def _finish(self, side, status: str, iterations: int, corrections: int) -> np.ndarray:
        qp = self.qp
        self._record(iterations)
        qp._header[qk.HDR_STATUS] = qk.QP_OK
        qp._header[qk.HDR_MULTIPLIERS] = 1  # complete from the exact stage's KKT solve
        self.status = status
        qp.last_corrections = corrections
        qp.active[:] = side
        np.copyto(qp.x, self._ws_x)
        np.copyto(self._x, self._ws_x)
        np.copyto(self._y, qp._multipliers)
        self._has_previous = True
        return qp.x

    def _correct_active_set(self, H, g, C, d, G, lo, up, side, max_corrections) -> int:
        """Primal-dual corrections of working set ``side`` (in place); corrections used, -1 singular, -2 budget."""
        kkt, sol, x, y, info = self._ws_kkt, self._ws_sol, self._ws_x, self.qp._multipliers, self._ws_info
        for corrections in range(max_corrections + 1):
            working_set_solve(H, g, C, d, G, lo, up, side, KKT_TOLERANCE, kkt, sol, x, y, info)
            if not info[0] >= PIVOT_MIN:  # 0 for non-finite data or solutions
                return -1
            add_row, drop_row = int(info[1]), int(info[2])
            if add_row >= 0:
                side[add_row] = 1 if float(G[add_row] @ self._ws_x) > up[add_row] else -1
            elif drop_row >= 0:
                side[drop_row] = 0
            else:
                return corrections
        return -2


def _indptr(cols: np.ndarray, n: int) -> np.ndarray:
    """CSC column pointers for entries sorted by column."""
    return np.concatenate([[0], np.cumsum(np.bincount(cols, minlength=n))])


def _check_shape(name: str, shape: tuple[int, ...], expected: tuple[int | None, ...]) -> None:
    """Raise ``DimensionError`` unless ``shape`` matches ``expected`` (None: any size)."""
    if len(shape) != len(expected) or any(s is not None and s != a for s, a in zip(expected, shape, strict=True)):
        entries = ", ".join("k" if s is None else str(s) for s in expected)
        text = f"({entries}{',' if len(expected) == 1 else ''})"
        raise DimensionError(f"{name} must have shape {text}, got shape {shape}")


def _check_count(name: str, value: int, minimum: int) -> None:
    if not isinstance(value, (int, np.integer)) or isinstance(value, bool) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


def run_control_step(step, python_qp: InequalityQP | None, *args) -> None:
    """One control step of a controller's kernel ``step(stage, *args)``.

    With the compiled QP backend (``python_qp`` None) the kernel does everything in one call
    (``STAGE_ALL``). On the "osqp" backend it stops once it has loaded its inequality QP
    (``STAGE_LOAD``), ``python_qp`` solves it in Python, and a second call finishes from its
    solution (``STAGE_FINISH``).
    """
    if python_qp is None:
        step(STAGE_ALL, *args)
        return
    step(STAGE_LOAD, *args)
    python_qp.solve_in_place()
    step(STAGE_FINISH, *args)
