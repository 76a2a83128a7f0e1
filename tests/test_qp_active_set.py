"""The compiled dual active-set solver (controllers.active_set) on degenerate, infeasible and invalid problems.

References: the enumeration of every working set (``test_qp._reference_qp``) for feasible
problems, and an LP (maximal common slack) for feasibility.
"""

import itertools

import numpy as np
import pytest
from scipy.optimize import linprog

from controllers import active_set as qk
from controllers.qp import EqualityQP, InequalityQP, QPInfeasible, SolverError


def _random_qp(rng, n=6, m=2, k=8, curvature=1.0):
    A = rng.normal(size=(n, n))
    H = A @ A.T * curvature + 1e-8 * np.eye(n)
    g = rng.normal(size=n)
    C = rng.normal(size=(m, n))
    x0 = rng.normal(size=n)
    G = rng.normal(size=(k, n))
    upper = G @ x0 + rng.uniform(0.0, 1.0, size=k)  # x0 is feasible
    return H, g, C, C @ x0, G, upper


def _qp_for(H, C, G, **kwargs):
    return InequalityQP(np.ones_like(H), np.ones_like(C), np.ones_like(G), **kwargs)


def _enumerated(H, g, C, d, G, lower, upper):
    """Exact minimiser by enumeration of working sets (rows at a bound), float64 KKT solves."""
    n, m = H.shape[0], C.shape[0]
    best, best_cost = None, np.inf
    bounds = [(i, s, b) for i in range(G.shape[0]) for s, b in ((1, upper[i]), (-1, lower[i])) if np.isfinite(b)]
    for k in range(min(len(bounds), n - m) + 1):
        for chosen in itertools.combinations(bounds, k):
            rows = [i for i, _, _ in chosen]
            if len(set(rows)) < len(rows):
                continue
            E = np.vstack([C, G[rows]])
            if np.linalg.matrix_rank(E) < E.shape[0]:
                continue
            K = np.block([[H, E.T], [E, np.zeros((E.shape[0], E.shape[0]))]])
            sol = np.linalg.solve(K, np.concatenate([-g, d, [b for _, _, b in chosen]]))
            x, y = sol[:n], sol[n + m :]
            scale = 1.0 + np.abs(x).max()
            ok = np.all(G @ x <= upper + 1e-9 * scale) and np.all(G @ x >= lower - 1e-9 * scale)
            if ok and all(s * yi >= -1e-9 * scale for (_, s, _), yi in zip(chosen, y, strict=True)):
                cost = 0.5 * x @ H @ x + g @ x
                if cost < best_cost:
                    best, best_cost = x, cost
    return best


def _feasible(C, d, G, lower, upper):
    """Largest common slack t <= 1 of the rows (LP): the constraints are feasible iff t >= 0."""
    rows, rhs = [], []
    for i in range(G.shape[0]):
        if np.isfinite(upper[i]):
            rows.append(np.append(G[i], 1.0)), rhs.append(upper[i])
        if np.isfinite(lower[i]):
            rows.append(np.append(-G[i], 1.0)), rhs.append(-lower[i])
    n = G.shape[1]
    A_eq, b_eq = (np.hstack([C, np.zeros((C.shape[0], 1))]), d) if C.shape[0] else (None, None)
    bounds = [(None, None)] * n + [(None, 1.0)]
    res = linprog(np.append(np.zeros(n), -1.0), A_ub=np.array(rows), b_ub=rhs, A_eq=A_eq, b_eq=b_eq, bounds=bounds)
    return -res.fun


def test_random_problems_match_the_enumeration_and_the_kkt_conditions():
    rng = np.random.default_rng(0)
    for _ in range(300):
        H, g, C, d, G, upper = _random_qp(rng, curvature=10.0 ** rng.uniform(-6, 2))
        qp = _qp_for(H, C, G)
        x = qp.solve(H, g, C, d, G, upper)
        x_ref = _enumerated(H, g, C, d, G, np.full(8, -np.inf), upper)
        assert np.abs(x - x_ref).max() <= 1e-7 * (1.0 + np.abs(x_ref).max())
        y_eq, y_in = qp.multipliers[:2], qp.multipliers[2:]
        stationarity = H @ x + g + C.T @ y_eq + G.T @ y_in
        assert np.abs(stationarity).max() <= 1e-9 * (np.abs(H).max() * np.abs(x).max() + np.abs(g).max())
        assert np.all(y_in >= 0.0) and np.all(y_in[qp.active == 0] == 0.0)
        assert qp.iterations <= qp.iteration_bound


def test_degenerate_rows_duplicated_parallel_and_dependent():
    """Duplicate rows, a parallel row and a row through the same vertex (four rows tight at the
    optimum, two would do): the optimum is exact and the multipliers satisfy the KKT conditions."""
    rng = np.random.default_rng(1)
    n = 4
    H = np.eye(n)
    g = np.array([-10.0, -5.0, 0.0, 0.0])  # unconstrained minimum (10, 5, 0, 0)
    G = np.array(
        [
            [1.0, 0.0, 0.0, 0.0],  # x0 <= 1
            [1.0, 0.0, 0.0, 0.0],  # duplicate
            [2.0, 0.0, 0.0, 0.0],  # parallel, same half-space (2 x0 <= 2)
            [0.0, 1.0, 0.0, 0.0],  # x1 <= 1
            [1.0, 1.0, 0.0, 0.0],  # x0 + x1 <= 2: dependent, tight at the same vertex
        ]
    )
    upper = np.array([1.0, 1.0, 2.0, 1.0, 2.0])
    no_C, no_d = np.zeros((0, n)), np.zeros(0)
    qp = _qp_for(H, no_C, G)
    for _ in range(50):
        Q = np.linalg.qr(rng.normal(size=(n, n)))[0]  # a random rotation of the variables
        scale = rng.uniform(0.1, 10.0, size=5)  # and positive multiples of the rows
        Hr, gr, Gr, ur = Q @ H @ Q.T, Q @ g, (G @ Q.T) * scale[:, None], upper * scale
        x = qp.solve(Hr, gr, no_C, no_d, Gr, ur)
        np.testing.assert_allclose(Q.T @ x, [1.0, 1.0, 0.0, 0.0], atol=1e-12)
        y = qp.multipliers
        np.testing.assert_allclose(Hr @ x + gr + Gr.T @ y, 0.0, atol=1e-11)
        assert np.all(y >= 0.0) and np.linalg.matrix_rank(Gr[qp.active != 0]) == np.count_nonzero(qp.active)


def test_two_sided_and_equal_bounds():
    rng = np.random.default_rng(2)
    for _ in range(100):
        H, g, C, d, G, upper = _random_qp(rng)
        x_free = _qp_for(H, C, G).solve(H, g, C, d, G, np.full(8, np.inf))
        lower = G @ x_free + rng.uniform(-0.5, 0.5, size=8)
        upper = lower + np.where(rng.uniform(size=8) < 0.2, 0.0, rng.uniform(0.0, 1.0, size=8))  # some l = u
        if _feasible(C, d, G, lower, upper) < 1e-9 and np.any(lower == upper):
            continue  # the LP cannot certify equal bounds strictly; those cases are covered below
        qp = _qp_for(H, C, G)
        try:
            x = qp.solve(H, g, C, d, G, upper, lower=lower)
        except QPInfeasible:
            assert _feasible(C, d, G, lower, upper) < 1e-9
            continue
        x_ref = _enumerated(H, g, C, d, G, lower, upper)
        assert np.abs(x - x_ref).max() <= 1e-7 * (1.0 + np.abs(x_ref).max())
    # a row held at one value by equal bounds acts as an equality
    H, g, C, d, G, _ = _random_qp(rng)
    value = G[0] @ rng.normal(size=6)
    lower, upper = np.full(8, -np.inf), np.full(8, np.inf)
    lower[0] = upper[0] = value
    x = _qp_for(H, C, G).solve(H, g, C, d, G, upper, lower=lower)
    x_eq = EqualityQP(6, 3).solve(H, g, np.vstack([C, G[:1]]), np.append(d, value))
    np.testing.assert_allclose(x, x_eq, rtol=0, atol=1e-9 * np.abs(x_eq).max())


def test_infeasible_problems_are_certified_and_name_their_group():
    rng = np.random.default_rng(3)
    groups = ["first"] * 4 + ["second"] * 4
    seen = 0
    for _ in range(200):
        H, g, C, d, G, upper = _random_qp(rng)
        upper = upper - rng.uniform(0.0, 3.0, size=8)  # often infeasible now
        t = _feasible(C, d, G, np.full(8, -np.inf), upper)
        qp = _qp_for(H, C, G, groups=groups)
        if t > 1e-9:
            qp.solve(H, g, C, d, G, upper)
            continue
        if t > -1e-9:
            continue  # too close to call for the LP
        seen += 1
        with pytest.raises(QPInfeasible) as info:
            qp.solve(H, g, C, d, G, upper)
        error = info.value
        assert str(error).startswith(f"qp-infeasible: {error.group}") and error.group in groups
        y_eq, y_in = error.certificate
        assert np.all(y_in >= 0.0) and np.abs(y_in).max() == 1.0
        assert np.abs(C.T @ y_eq + G.T @ y_in).max() <= 1e-9 * (1.0 + np.abs(y_eq).max())
        assert d @ y_eq + upper @ y_in < 0.0
        assert set(error.groups) == {groups[i] for i in error.rows}
    assert seen >= 30


def test_rows_fixed_by_the_equalities():
    """A bound on a variable the equalities fix has a zero reduced normal: satisfied, or infeasible at once."""
    H, g = np.diag([1.0, 2.0, 3.0]), np.array([1.0, 1.0, 1.0])
    C, d = np.array([[0.0, 1.0, 0.0]]), np.array([2.0])  # x1 = 2
    G = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    qp = _qp_for(H, C, G, groups=["fixed", "free"])
    x = qp.solve(H, g, C, d, G, np.array([3.0, -5.0]))
    np.testing.assert_allclose(x, [-5.0, 2.0, -1.0 / 3.0], atol=1e-14)
    with pytest.raises(QPInfeasible, match="qp-infeasible: fixed") as info:
        qp.solve(H, g, C, d, G, np.array([1.0, -5.0]))
    assert info.value.rows == (0,)


def test_all_variables_fixed_and_no_constraints():
    H, g = np.diag([2.0, 4.0]), np.array([2.0, -4.0])
    np.testing.assert_allclose(EqualityQP(2, 0).solve(H, g, np.zeros((0, 2)), np.zeros(0)), [-1.0, 1.0])
    C, d = np.eye(2), np.array([3.0, 4.0])
    qp = _qp_for(H, C, np.ones((1, 2)))
    np.testing.assert_allclose(qp.solve(H, g, C, d, np.ones((1, 2)), np.array([10.0])), [3.0, 4.0])
    with pytest.raises(QPInfeasible):
        qp.solve(H, g, C, d, np.ones((1, 2)), np.array([5.0]))


@pytest.mark.parametrize("where", ["H", "g", "C", "d", "G", "lower"])
def test_non_finite_data_is_rejected(where):
    rng = np.random.default_rng(4)
    H, g, C, d, G, upper = _random_qp(rng)
    lower = np.full(8, -np.inf)
    data = {"H": H, "g": g, "C": C, "d": d, "G": G, "lower": lower}
    data[where].flat[1] = np.nan if where == "lower" else np.inf
    qp = _qp_for(H, C, G)
    with pytest.raises(SolverError, match="non-finite data"):
        qp.solve(data["H"], data["g"], data["C"], data["d"], data["G"], upper, lower=data["lower"])


def test_invalid_problems_raise():
    rng = np.random.default_rng(5)
    H, g, C, d, G, upper = _random_qp(rng)
    qp = _qp_for(H, C, G)
    indefinite = H - 2.0 * np.linalg.eigvalsh(H).max() * np.outer(np.ones(6), np.ones(6)) / 6
    with pytest.raises(SolverError, match="not positive definite"):
        qp.solve(indefinite, g, C, d, G, upper)
    with pytest.raises(SolverError, match="rank-deficient equalities"):
        qp.solve(H, g, np.vstack([C[:1], C[:1]]), np.array([d[0], d[0]]), G, upper)
    with pytest.raises(ValueError, match="n_eq must be <= n"):
        InequalityQP(np.ones((2, 2)), np.ones((3, 2)), np.ones((1, 2)))
    with pytest.raises(ValueError, match="groups must be 1 strings"):
        InequalityQP(np.ones((2, 2)), np.ones((1, 2)), np.ones((1, 2)), groups=["a", "b"])
    with pytest.raises(ValueError, match="backend must be one of"):
        InequalityQP(np.ones((2, 2)), np.ones((1, 2)), np.ones((1, 2)), backend="quadprog")


def test_the_iteration_bound_is_enforced():
    rng = np.random.default_rng(6)
    H, g, C, d, G, upper = _random_qp(rng)
    qp = _qp_for(H, C, G)
    qp.solve(H, g, C, d, G, upper - 0.5)
    needed = qp.iterations
    # 4 free variables, 8 finite bounds: 5 (1 + 8 + 28 + 56 + 70) = 815 (16 if every row had both bounds)
    assert 0 < needed <= qk.iteration_bound(4, 8) == 815 < qp.iteration_bound == qk.iteration_bound(4, 16)
    qp.ints[qk.INT_HEADER, qk.HDR_BOUND] = needed - 1
    with pytest.raises(SolverError, match="iteration bound reached"):
        qp.solve(H, g, C, d, G, upper - 0.5)


def test_solves_do_not_depend_on_history_and_multipliers_are_computed_on_request():
    rng = np.random.default_rng(7)
    problems = [_random_qp(rng) for _ in range(20)]
    H, _, C, _, G, _ = problems[0]
    a, b = _qp_for(H, C, G), _qp_for(H, C, G)
    xs_a = [a.solve(*p).copy() for p in problems]
    xs_b = [b.solve(*p).copy() for p in reversed(problems)][::-1]
    for xa, xb in zip(xs_a, xs_b, strict=True):
        np.testing.assert_array_equal(xa, xb)
    y_first = a.multipliers.copy()
    np.testing.assert_array_equal(a.multipliers, y_first)  # a second read recomputes nothing
    assert a.solves == 20 and a.iterations_max >= a.iterations
    a.reset_stats()
    assert a.solves == 0 and a.iterations_max == 0
