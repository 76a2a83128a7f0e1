"""Tests of controllers.qp against hand-computed forms and independent dense reference solvers.

The reference for the inequality QP enumerates every active set of the (at most 6) cone
rows and keeps the one whose KKT point is primal feasible and dual feasible; for a strictly
convex QP that point is the unique optimum, found with plain dense linear algebra. Both
backends ("active-set", the default, and "osqp") are checked against it and each other.
"""

from itertools import combinations

import numpy as np
import pytest
import scipy.linalg

import controllers.qp as qp_module
from controllers.qp import EqualityQP, InequalityQP, QPInfeasible, SolverError, friction_cone_rows, stack_tasks

N, N_EQ, N_IN = 15, 11, 6  # x = (v' in R^7, f in R^4, tau in R^4); dynamics + contact rows; cones
FORCES = slice(7, 11)
MU, F_MIN = 0.3, 10.0


# ---------------------------------------------------------------------------------------------
# Problem generators and the dense reference


def _cone_matrix() -> tuple[np.ndarray, np.ndarray]:
    G4, upper = friction_cone_rows(MU, F_MIN)
    G = np.zeros((N_IN, N))
    G[:, FORCES] = G4
    return G, upper


def _controller_like_problem(rng, force_weight=None):
    """A random strictly convex TSID-shaped QP with a known strictly feasible point.

    Equalities: rigid contact Jc v' = d_c (4 rows) and dynamics M v' - Jc^T f - S^T tau = d_M
    (7 rows), with M SPD and inertia-like. Tasks: a CoM-like task on v', a posture task on the
    joint accelerations and a force task whose target often leaves the friction cone, so
    the cone rows are active in some instances and inactive in others.
    """
    M = np.diag([47.2, 47.2, 1.9, 0.33, 1.75, 0.33, 1.75])
    L = 0.3 * rng.normal(size=(7, 7))
    M = M + L @ L.T
    Jc = rng.normal(size=(4, 7))
    S = np.hstack([np.zeros((4, 3)), np.eye(4)])
    C = np.zeros((N_EQ, N))
    C[:4, :7] = Jc
    C[4:, :7] = M
    C[4:, 7:11] = -Jc.T
    C[4:, 11:] = -S.T

    x_feasible = np.zeros(N)
    x_feasible[:7] = rng.normal(size=7)
    fz = rng.uniform(30.0, 400.0, size=2)
    fy = MU * fz * rng.uniform(-0.8, 0.8, size=2)
    x_feasible[FORCES] = (fy[0], fz[0], fy[1], fz[1])
    x_feasible[11:] = 50.0 * rng.normal(size=4)
    d = C @ x_feasible

    A_com = np.zeros((2, N))
    A_com[:, :7] = rng.normal(size=(2, 7))
    A_post = np.zeros((4, N))
    A_post[:, 3:7] = np.eye(4)
    A_force = np.zeros((4, N))
    A_force[:, FORCES] = np.eye(4)
    f_target = rng.uniform(
        [-150.0, -100.0, -150.0, -100.0], [150.0, 300.0, 150.0, 300.0]
    )  # (f_y^L, f_z^L, f_y^R, f_z^R)
    w_f = rng.uniform(0.05, 1.0) if force_weight is None else force_weight
    H, g = stack_tasks(
        [
            (A_com, rng.normal(size=2), 1.0),
            (A_post, rng.normal(size=4), rng.uniform(0.05, 0.5)),
            (A_force, f_target, w_f),
        ]
    )
    G, upper = _cone_matrix()
    return H, g, C, d, G, upper


def _reference_qp(H, g, C, d, G, upper, tol=1e-10):
    """Exact minimiser of 1/2 x'Hx + g'x s.t. Cx = d, Gx <= upper, by active-set enumeration."""
    n, n_eq = H.shape[0], C.shape[0]
    best, best_cost = None, np.inf
    scale = 1.0 + np.abs(upper).max() + np.abs(d).max(initial=0.0)
    for k in range(G.shape[0] + 1):
        for active in combinations(range(G.shape[0]), k):
            E = np.vstack([C, G[list(active)]])
            if E.shape[0] and np.linalg.matrix_rank(E) < E.shape[0]:  # numpy < 2.1: no rank of an empty matrix
                continue
            m = E.shape[0]
            kkt = np.block([[H, E.T], [E, np.zeros((m, m))]])
            sol = np.linalg.solve(kkt, np.concatenate([-g, d, upper[list(active)]]))
            x, y_active = sol[:n], sol[n + n_eq :]
            x_scale = scale * (1.0 + np.abs(x).max())
            if np.all(G @ x <= upper + tol * x_scale) and np.all(y_active >= -tol * x_scale):
                cost = 0.5 * x @ H @ x + g @ x
                if cost < best_cost:
                    best, best_cost = x, cost
    assert best is not None, "reference found no KKT point"
    return best


def _rel_err(x, x_ref):
    return np.abs(x - x_ref).max() / np.abs(x_ref).max()


def _check_multipliers(qp, problem, x):
    """Stationarity H x + g + C^T y_eq + G^T y_in = 0, and y_in >= 0, zero off the active rows."""
    H, g, C, _, G, _ = problem
    y_eq, y_in = qp.multipliers[: qp.n_eq], qp.multipliers[qp.n_eq :]
    stationarity = H @ x + g + C.T @ y_eq + G.T @ y_in
    assert np.abs(stationarity).max() < 1e-8 * (1.0 + np.abs(g).max())
    assert np.all(y_in >= -1e-9 * (1.0 + np.abs(qp.multipliers).max()))
    assert np.all(y_in[qp.active == 0] == 0.0)


def _solve(qp, problem):
    H, g, C, d, G, upper = problem
    return qp.solve(H, g, C, d, G, upper)


def _slowly_varying_sequence(rng, steps=60):
    """One controller-like problem whose data drift by about 0.1 % per step."""
    H, g, C, d, G, upper = _controller_like_problem(rng)
    dg, dd = rng.normal(size=N), rng.normal(size=N_EQ)
    sequence = []
    for t in range(steps):
        s = np.sin(0.05 * t)
        g_t = g + 1e-3 * np.abs(g).max() * s * dg
        d_t = d + 1e-3 * np.abs(d).max() * s * dd
        sequence.append((H * (1.0 + 1e-3 * s), g_t, C, d_t, G, upper))
    return sequence


def _pattern_qp(problem, warm_start=True, backend="active-set"):
    H, _, C, _, G, _ = problem
    return InequalityQP(H != 0, C != 0, G != 0, warm_start=warm_start, backend=backend)


# ---------------------------------------------------------------------------------------------
# stack_tasks and friction_cone_rows


def test_stack_tasks_matches_hand_computation():
    A1, b1, w1 = np.array([[1.0, 2.0]]), np.array([3.0]), 2.0
    A2, b2, w2 = np.array([[0.0, 1.0], [1.0, 0.0]]), np.array([1.0, -1.0]), np.array([1.0, 3.0])
    H, g = stack_tasks([(A1, b1, w1), (A2, b2, w2)])
    # H = 4 [1 2; 2 4] + [0 0; 0 1] + 9 [1 0; 0 0] + 1e-8 I, g = -(12, 24) - (0, 1) + (9, 0)
    np.testing.assert_allclose(H, [[13.0 + 1e-8, 8.0], [8.0, 17.0 + 1e-8]], rtol=0, atol=1e-14)
    np.testing.assert_allclose(g, [-3.0, -25.0], rtol=0, atol=1e-14)

    # Same minimiser as the weighted least-squares problem itself (regularisation switched off).
    H0, g0 = stack_tasks([(A1, b1, w1), (A2, b2, w2)], regularization=0.0)
    rows = np.vstack([w1 * A1, w2[:, None] * A2])
    rhs = np.concatenate([w1 * b1, w2 * b2])
    np.testing.assert_allclose(np.linalg.solve(H0, -g0), np.linalg.lstsq(rows, rhs, rcond=None)[0], rtol=1e-12)


def test_stack_tasks_rejects_bad_shapes():
    with pytest.raises(ValueError, match="empty"):
        stack_tasks([])
    with pytest.raises(ValueError, match=r"tasks\[1\] b must have shape \(3,\), got shape \(2,\)"):
        stack_tasks([(np.eye(2), np.zeros(2), 1.0), (np.ones((3, 2)), np.zeros(2), 1.0)])
    with pytest.raises(ValueError, match=r"tasks\[0\] weight must have shape \(2,\)"):
        stack_tasks([(np.eye(2), np.zeros(2), np.ones(3))])
    with pytest.raises(ValueError, match="regularization"):
        stack_tasks([(np.eye(2), np.zeros(2), 1.0)], regularization=-1.0)


def test_friction_cone_rows_layout():
    G, upper = friction_cone_rows(mu=0.3, f_min=10.0)
    foot = [[1.0, -0.3], [-1.0, -0.3], [0.0, -1.0]]
    np.testing.assert_array_equal(G[:3, :2], foot)
    np.testing.assert_array_equal(G[3:, 2:], foot)
    np.testing.assert_array_equal(G[:3, 2:], 0.0)
    np.testing.assert_array_equal(G[3:, :2], 0.0)
    np.testing.assert_array_equal(upper, [0.0, 0.0, -10.0, 0.0, 0.0, -10.0])
    # Inside both cones / left foot slipping / right foot below f_min.
    assert np.all(G @ [5.0, 100.0, -5.0, 100.0] <= upper)
    assert np.flatnonzero(G @ [40.0, 100.0, 0.0, 100.0] > upper).tolist() == [0]
    assert np.flatnonzero(G @ [0.0, 100.0, 0.0, 5.0] > upper).tolist() == [5]
    with pytest.raises(ValueError, match="mu"):
        friction_cone_rows(mu=0.0)


# ---------------------------------------------------------------------------------------------
# EqualityQP


def test_equality_qp_matches_null_space_solution():
    rng = np.random.default_rng(0)
    qp = EqualityQP(N, N_EQ)
    for _ in range(50):
        H, g, C, d, _, _ = _controller_like_problem(rng)
        x = qp.solve(H, g, C, d)
        # Null-space method: x = x_p + Z z with C Z = 0, z minimising the reduced quadratic.
        Z = scipy.linalg.null_space(C)
        x_p = np.linalg.lstsq(C, d, rcond=None)[0]
        z = np.linalg.solve(Z.T @ H @ Z, -Z.T @ (g + H @ x_p))
        x_ref = x_p + Z @ z
        assert _rel_err(x, x_ref) < 1e-9
        np.testing.assert_allclose(C @ x, d, rtol=0, atol=1e-9 * np.abs(d).max())
        stationarity = H @ x + g + C.T @ qp.multipliers
        assert np.abs(stationarity).max() < 1e-9 * np.abs(g).max()


def test_equality_qp_rank_deficient_constraints_raise():
    # (The status was "kkt singular" when a KKT LU detected this; the elimination of C now does.)
    rng = np.random.default_rng(1)
    H, g, C, d, _, _ = _controller_like_problem(rng)
    C[10] = C[3]  # duplicate a contact row: C loses full row rank
    d[10] = d[3]
    with pytest.raises(SolverError, match="rank-deficient equalities") as info:
        EqualityQP(N, N_EQ).solve(H, g, C, d)
    assert info.value.status == "rank-deficient equalities"
    assert info.value.iterations == 0


def test_equality_qp_rejects_bad_sizes():
    with pytest.raises(ValueError, match="n must be an integer >= 1"):
        EqualityQP(0, 3)
    with pytest.raises(ValueError, match="n_eq must be an integer >= 0"):
        EqualityQP(4, -1)


# ---------------------------------------------------------------------------------------------
# InequalityQP


@pytest.mark.parametrize("backend", ["active-set", "osqp"])
def test_inequality_qp_matches_dense_reference(backend):
    rng = np.random.default_rng(2)
    G, _ = _cone_matrix()
    qp = None
    errors, n_active = [], []
    for _ in range(200):
        problem = _controller_like_problem(rng)
        if qp is None:
            qp = _pattern_qp(problem, backend=backend)
        x_ref = _reference_qp(*problem)
        x = _solve(qp, problem)
        errors.append(_rel_err(x, x_ref))
        _check_multipliers(qp, problem, x)
        upper = problem[5]
        n_active.append(int(np.sum(G @ x_ref >= upper - 1e-8 * (1.0 + np.abs(x_ref).max()))))
    assert max(errors) < 1e-6, f"max relative error {max(errors):.3g}"
    n_active = np.array(n_active)
    # The instances cover inactive cones, one active cone row, and several active rows.
    assert np.sum(n_active == 0) >= 20
    assert np.sum(n_active == 1) >= 20
    assert np.sum(n_active >= 2) >= 20


@pytest.mark.parametrize("backend", ["active-set", "osqp"])
def test_inequality_qp_matches_reference_with_controller_weights(backend):
    # TSID weights (force task 1e-4, so w^2 = 1e-8 equals the regularisation): curvatures of
    # 1e-8 along the force distribution, where ADMM's answer alone was off by up to 82 %.
    rng = np.random.default_rng(3)
    qp = None
    for _ in range(30):
        problem = _controller_like_problem(rng, force_weight=1e-4)
        if qp is None:
            qp = _pattern_qp(problem, backend=backend)
        x = _solve(qp, problem)
        assert _rel_err(x, _reference_qp(*problem)) < 1e-6
        _check_multipliers(qp, problem, x)


def test_force_distribution_without_equalities():
    # Adm-Ctrl's force QP: min ||X f - rate||^2 + 1e-8 ||f||^2 subject to the cones, no
    # equality rows; the split of f along the null space of X (3 x 4) rests on the 1e-8 term.
    rng = np.random.default_rng(11)
    G, upper = friction_cone_rows(MU, F_MIN)
    no_C, no_d = np.zeros((0, 4)), np.zeros(0)
    qp = InequalityQP(np.ones((4, 4)), no_C, G)
    n_active = 0
    for _ in range(50):
        X = np.zeros((3, 4))
        X[0, 0] = X[0, 2] = X[1, 1] = X[1, 3] = 1.0
        com = np.array([0.02 * rng.normal(), 0.53])
        feet_y = np.array([-0.095, 0.095]) + 0.01 * rng.normal(size=2)
        X[2] = (com[1], feet_y[0] - com[0], com[1], feet_y[1] - com[0])  # feet at height 0
        rate = np.array([60.0 * rng.normal(), 463.0 + 150.0 * rng.normal(), 30.0 * rng.normal()])
        H, g = stack_tasks([(X, rate, 1.0)])
        x = qp.solve(H, g, no_C, no_d, G, upper)
        assert _rel_err(x, _reference_qp(H, g, no_C, no_d, G, upper)) < 1e-6
        n_active += bool(np.any(qp.active))
    assert 5 <= n_active <= 45


def test_exact_stage_repairs_a_poor_admm_active_set(monkeypatch):
    # "osqp" backend: ADMM stopped after 25 iterations at a loose tolerance: its active set is
    # often wrong, and the corrections of the exact stage must still reach the reference optimum.
    loose = dict(qp_module.OSQP_SETTINGS, eps_abs=1e-3, eps_rel=1e-3, max_iter=25)
    monkeypatch.setattr(qp_module, "OSQP_SETTINGS", loose)
    rng = np.random.default_rng(10)
    qp, corrections, statuses = None, 0, set()
    for _ in range(40):
        problem = _controller_like_problem(rng, force_weight=1e-4)
        if qp is None:
            qp = _pattern_qp(problem, warm_start=False, backend="osqp")
        x = _solve(qp, problem)
        assert _rel_err(x, _reference_qp(*problem)) < 1e-6
        _check_multipliers(qp, problem, x)
        corrections += qp.last_corrections
        statuses.add(qp.last_status)
    assert corrections > 0
    assert "maximum iterations reached" in statuses


@pytest.mark.parametrize("backend", ["active-set", "osqp"])
def test_infeasible_problem_raises_qp_infeasible_with_a_certificate(backend):
    rng = np.random.default_rng(4)
    H, g, C, d, G, upper = _controller_like_problem(rng)
    C_bad = C.copy()
    C_bad[0] = 0.0
    C_bad[0, 8] = 1.0  # f_z^L = 0, against the cone row -f_z^L <= -10
    d_bad = d.copy()
    d_bad[0] = 0.0
    groups = ["left cone"] * 3 + ["right cone"] * 3
    qp = InequalityQP(H != 0, (C != 0) | (C_bad != 0), G != 0, groups=groups, backend=backend)
    with pytest.raises(QPInfeasible, match="^qp-infeasible: left cone") as info:
        qp.solve(H, g, C_bad, d_bad, G, upper)
    error = info.value
    assert isinstance(error, SolverError) and error.status == "infeasible"
    assert error.group == "left cone" and 2 in error.rows
    # Farkas: C^T y_eq + G^T y_in = 0 with y_in >= 0 and d^T y_eq + u^T y_in < 0.
    y_eq, y_in = error.certificate
    scale = np.abs(C_bad).max() * np.abs(y_eq).max() + np.abs(G).max()
    tol = 1e-9 if backend == "active-set" else 1e-4  # ADMM's certificate is approximate
    assert np.abs(C_bad.T @ y_eq + G.T @ y_in).max() <= tol * scale
    assert np.all(y_in >= -tol) and d_bad @ y_eq + upper @ y_in < 0
    # The failure leaves nothing behind: a feasible problem still solves exactly.
    x = qp.solve(H, g, C, d, G, upper)
    assert _rel_err(x, _reference_qp(H, g, C, d, G, upper)) < 1e-6


def test_lower_bounds_are_honoured():
    rng = np.random.default_rng(5)
    H, g, C, d, G, upper = _controller_like_problem(rng)
    qp = InequalityQP(H != 0, C != 0, G != 0)
    x_free = qp.solve(H, g, C, d, G, np.full(N_IN, np.inf))
    # Two-sided bounds, written as upper-only rows for the reference: lower <= G x  <=>  -G x <= -lower.
    lower = G @ x_free + 1.0
    x = qp.solve(H, g, C, d, G, np.full(N_IN, np.inf), lower=lower)
    assert np.all(G @ x >= lower - 1e-7)
    assert _rel_err(x, _reference_qp(H, g, C, d, -G, -lower)) < 1e-6


def test_warm_start_cuts_iterations():
    # "osqp" only: the active-set backend starts every solve afresh (no warm start).
    sequence = _slowly_varying_sequence(np.random.default_rng(6))
    totals = {}
    for warm in (True, False):
        qp = _pattern_qp(sequence[0], warm_start=warm, backend="osqp")
        iterations = []
        for problem in sequence:
            _solve(qp, problem)
            iterations.append(qp.iterations)
        totals[warm] = sum(iterations)
    assert totals[True] < 0.7 * totals[False], totals


@pytest.mark.parametrize("backend", ["active-set", "osqp"])
def test_solves_are_deterministic(backend):
    sequence = _slowly_varying_sequence(np.random.default_rng(7))

    def run(qp):
        xs = [_solve(qp, problem) for problem in sequence]
        return np.array(xs), qp.iterations

    first_qp = _pattern_qp(sequence[0], backend=backend)
    xs_a, it_a = run(first_qp)
    xs_b, it_b = run(_pattern_qp(sequence[0], backend=backend))
    np.testing.assert_array_equal(xs_a, xs_b)
    assert it_a == it_b
    # reset() restores the state of a fresh solver, so the rerun is bit-identical too.
    first_qp.reset()
    xs_c, _ = run(first_qp)
    np.testing.assert_array_equal(xs_a, xs_c)


@pytest.mark.parametrize("backend", ["active-set", "osqp"])
def test_cold_solves_do_not_depend_on_history(backend):
    problem = _controller_like_problem(np.random.default_rng(8))
    other = _controller_like_problem(np.random.default_rng(9))
    qp = _pattern_qp(problem, warm_start=False, backend=backend)
    x_first = _solve(qp, problem)
    iterations_first = qp.iterations
    _solve(qp, other)
    np.testing.assert_array_equal(_solve(qp, problem), x_first)
    assert qp.iterations == iterations_first


def test_backends_agree():
    rng = np.random.default_rng(12)
    problem = _controller_like_problem(rng)
    qps = {backend: _pattern_qp(problem, backend=backend) for backend in ("active-set", "osqp")}
    for _ in range(100):
        problem = _controller_like_problem(rng, force_weight=10.0 ** rng.uniform(-4, 0))
        xs = {backend: _solve(qp, problem) for backend, qp in qps.items()}
        assert _rel_err(xs["osqp"], xs["active-set"]) < 1e-6
        np.testing.assert_array_equal(qps["osqp"].active, qps["active-set"].active)


def test_inequality_qp_rejects_bad_patterns():
    H, C, G = np.ones((N, N)), np.ones((N_EQ, N)), np.ones((N_IN, N))
    with pytest.raises(ValueError, match=r"H_pattern must be a square \(n, n\) array, got shape \(15, 14\)"):
        InequalityQP(np.ones((N, N - 1)), C, G)
    with pytest.raises(ValueError, match=r"C_pattern must have shape \(k, 15\), got shape \(11, 14\)"):
        InequalityQP(H, np.ones((N_EQ, N - 1)), G)
    with pytest.raises(ValueError, match=r"G_pattern must have shape \(k, 15\), got shape \(15,\)"):
        InequalityQP(H, C, np.ones(N))
