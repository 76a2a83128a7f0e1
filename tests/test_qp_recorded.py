"""Every QP the four controllers solve in short closed-loop runs of the seven study conditions,
checked against an independent extended-precision reference (tests/test_qp_reference.py).

Recorded: soft / medium / stiff, noiseless and noisy (EKF, 30 Hz torque filter, published
Coulomb friction), and soft-noisy without Coulomb friction; every controller (TSID-Rigid also
in its paper form, which has friction cones); plus longer runs of the cells where the former
OSQP backend failed ("active set not verified"): stiff-noisy TSID-Flex-K and TSID-Adm, and
medium-noisy TSID-Flex-K, run until they diverge. A step is recorded every ``EVERY`` steps
and whenever an inequality QP's active set changed (where active-set methods can go wrong).

Each instance must be, per its status:

- solved: x agrees with the long-double reference to 1e-6 relative (max norm), or, where the
  problem itself is too ill-conditioned for that, to 10x its first-order sensitivity
  ``kappa`` (the relative change of the exact minimiser when every data entry is perturbed by
  one float64 rounding): on stiff ground the tasks' rows reach 1e5 against a posture weight of
  0.09, the reduced Hessians a condition number of 1e11, and a one-ulp change of H moves the
  minimiser by up to ~1e-5 relative, so no float64 solver can agree better than that. The
  reference's own error is 2^11 times smaller (long double). The factor 10 covers the O(n)
  roundings per entry of the solver's own (backward-stable) elimination. Feasibility is
  confirmed by an LP (below) and the solution's KKT conditions are checked in float64.
- infeasible (``QPInfeasible``): the LP certifies it (maximal common slack t < 0) and the
  certificate is a Farkas certificate.
- "not positive definite": the reduced Hessian is singular to rounding (smallest/largest
  eigenvalue below 1e-12, in long double), which happens only after the run has diverged.

The LP: maximise t <= 1 subject to C x = d and G_i x + t |G_i| <= u_i (t: the distance, in x
units, by which every row can be strictly satisfied), by HiGHS.
"""

import collections

import numpy as np
import pytest
from scipy.optimize import linprog
from test_qp_reference import eqp_ld, kkt_point, kkt_sensitivity, kkt_violations, qr_ld, reference

from controllers.common import MU
from controllers.errors import ControllerFailure
from controllers.qp import InequalityQP, QPInfeasible
from controllers.registry import make_controller
from eval.grid import estimator_for
from viscobal_env.scenarios import scenario
from viscobal_env.sensors import exact_measurement
from viscobal_env.sim import Simulator

quadprog = pytest.importorskip("quadprog")

CONDITIONS = ("soft", "medium", "stiff", "soft-noisy", "medium-noisy", "stiff-noisy", "soft-noisy-no-coulomb")
CONTROLLERS = (("tsid-rigid", {}), ("tsid-rigid", {"paper_form": True}), ("adm-ctrl", {}), ("tsid-adm", {}),
               ("tsid-flex-k", {}))  # fmt: skip
DURATION = 0.8  # [s] per condition and controller
#: (condition, controller, gain set, duration [s]): where the OSQP backend failed, until divergence.
HARD_RUNS = (("stiff-noisy", "tsid-flex-k", 0, 3.0), ("stiff-noisy", "tsid-flex-k", 6, 2.0),
             ("stiff-noisy", "tsid-adm", 3, 3.0), ("medium-noisy", "tsid-flex-k", 0, 3.0))  # fmt: skip
EVERY = 25
REL_TOL = 1e-6
KAPPA_FACTOR = 10.0
FALLING = 0.2  # [m] CoM displacement from its start beyond which the robot has fallen


def _snapshot(qp, label, step, displacement, status):
    problem = {"H": qp.H.copy(), "g": qp.g.copy(), "C": qp.C.copy(), "d": qp.d.copy()}
    if qp.n_in:
        problem.update(G=qp.G.copy(), lower=qp.lower.copy(), upper=qp.upper.copy())
    return {**label, "step": step, "status": status, "x": qp.x.copy(), "active": qp.active.copy(),
            "multipliers": qp.multipliers.copy(), "displacement": displacement, **problem}  # fmt: skip


def _run(condition, name, options, gain_index, duration):
    """Snapshots of the QPs of one closed-loop run (the run stops at a failure or divergence)."""
    sc = scenario(condition)
    sim = Simulator(sc.sim_config())
    ctrl = make_controller(name, gain_index=gain_index, alpha=sc.alpha, model=sim.model,
                           estimator=estimator_for(sc), **options)  # fmt: skip
    sensors, rng = sc.sensors(sim.model), np.random.default_rng(11)

    def measure():
        if sensors is None:
            return exact_measurement(sim.time, sim.q, sim.v, sim.f, sim.df)
        return sensors.measure(sim.time, sim.q, sim.v, sim.f, sim.df, rng)

    label = {"condition": condition, "controller": name + ("-paper" if options else "")}
    sim.reset()
    ctrl.reset(measure())
    com0 = sim.report[0:2].copy()
    previous = {role: None for role in ctrl.qps}
    records = []
    for step in range(int(round(duration / 1e-3))):
        try:
            tau = ctrl.compute(measure())
        except ControllerFailure as failure:
            displacement = float(np.abs(sim.report[0:2] - com0).max())
            for role, qp in ctrl.qps.items():
                if qp.last_status != "solved":
                    records.append(_snapshot(qp, {**label, "role": role}, step, displacement, qp.last_status))
            assert records and records[-1]["status"] != "solved", failure
            break
        for role, qp in ctrl.qps.items():
            changed = qp.n_in and previous[role] is not None and not np.array_equal(previous[role], qp.active)
            if step % EVERY == 0 or changed:
                displacement = float(np.abs(sim.report[0:2] - com0).max())
                records.append(_snapshot(qp, {**label, "role": role}, step, displacement, "solved"))
            previous[role] = qp.active.copy()
        if not sim.step(tau):
            break
    return records


@pytest.fixture(scope="module")
def instances():
    records = []
    for condition in CONDITIONS:
        for name, options in CONTROLLERS:
            records += _run(condition, name, options, 0 if name == "adm-ctrl" else 3, DURATION)
    for condition, name, gain_index, duration in HARD_RUNS:
        records += _run(condition, name, {}, gain_index, duration)
    return records


def _lp_slack(r):
    """max t <= 1 s.t. C x = d, G_i x + t |G_i| <= u_i (finite bounds, both sides as rows).

    Rows are normalised (the diverged states reach entries of 1e14); HiGHS runs without presolve.
    """
    G, lower, upper = r["G"], r["lower"], r["upper"]
    rows, bounds = [], []
    for i in range(G.shape[0]):
        norm = np.linalg.norm(G[i])
        if np.isfinite(upper[i]):
            rows.append(np.append(G[i] / norm, 1.0)), bounds.append(upper[i] / norm)
        if np.isfinite(lower[i]):
            rows.append(np.append(-G[i] / norm, 1.0)), bounds.append(-lower[i] / norm)
    n, m = G.shape[1], r["C"].shape[0]
    norms = np.linalg.norm(r["C"], axis=1) if m else np.zeros(0)
    C = np.hstack([r["C"] / norms[:, None], np.zeros((m, 1))]) if m else None
    res = linprog(np.append(np.zeros(n), -1.0), A_ub=np.array(rows), b_ub=np.array(bounds), A_eq=C,
                  b_eq=r["d"] / norms if m else None, bounds=[(None, None)] * n + [(None, 1.0)], method="highs",
                  options={"presolve": False})  # fmt: skip
    assert res.status == 0, res.message
    return -res.fun


def _check_solved(r):
    """How the solution agrees with the reference: "exact", "conditioning" or "active set undetermined"."""
    H, g, C, d, x = r["H"], r["g"], r["C"], r["d"], r["x"]
    if "G" not in r:
        G = np.zeros((0, H.shape[0]))
        lower = upper = np.zeros(0)
        sides = np.zeros(0, dtype=int)
        x_ref = eqp_ld(H, g, C, d)[0]
    else:
        G, lower, upper = r["G"], r["lower"], r["upper"]
        # quadprog (Goldfarb-Idnani, full space) proposes the working set; the reference verifies it.
        guess = None
        try:
            finite = np.isfinite(upper)
            A = np.vstack([C, -G[finite]]).T
            _, _, _, _, _, iact = quadprog.solve_qp(H, -g, np.ascontiguousarray(A), np.concatenate([d, -upper[finite]]),
                                                    C.shape[0])  # fmt: skip
            guess = np.zeros(G.shape[0], dtype=int)
            guess[np.flatnonzero(finite)[[i - 1 - C.shape[0] for i in iact if i > C.shape[0]]]] = 1
        except ValueError:  # quadprog gave up (e.g. H not positive definite to its test)
            pass
        found = reference(H, g, C, d, G, lower, upper, guess=guess)
        assert found is not None, "no working set passes the long-double KKT check"
        x_ref, _, y_in_ref, sides = found
        # the solver's own KKT conditions, in float64
        y = r["multipliers"][C.shape[0] :]
        assert np.all(G @ x <= upper + 1e-9 * (np.abs(upper) + np.abs(G) @ np.abs(x)))
        assert np.all(y[r["active"] == 0] == 0.0) and np.all(y * r["active"] >= 0.0)
    err = _rel(x, x_ref)
    if err <= REL_TOL:
        return "exact"
    dx, d_lam = kkt_sensitivity(H, g, C, d, G, lower, upper, sides)
    if err <= KAPPA_FACTOR * dx:
        return "conditioning"
    # Otherwise the active set must be undetermined at float64 precision: a multiplier of the
    # reference's working set within its rounding uncertainty of zero (a one-ulp change of the
    # data can flip its sign), and the solver's answer the exact KKT point of its own working
    # set up to the same uncertainty: the optimum of a problem within rounding of the data.
    undetermined = np.abs(y_in_ref.astype(float)) <= KAPPA_FACTOR * d_lam
    where = f"error {err:.2e}, kappa {dx:.2e} ({r['controller']}, {r['condition']}, step {r['step']})"
    assert np.any(undetermined[sides != 0]), where
    x_own, _, y_own = kkt_point(H, g, C, d, G, lower, upper, r["active"])
    dx_own, d_lam_own = kkt_sensitivity(H, g, C, d, G, lower, upper, r["active"])
    primal, _ = kkt_violations(G, lower, upper, r["active"], x_own, y_own)
    assert primal <= 1e-9 and np.all(y_own.astype(float) * r["active"] >= -KAPPA_FACTOR * d_lam_own)
    assert _rel(x, x_own) <= max(REL_TOL, KAPPA_FACTOR * dx_own)
    return "active set undetermined"


def _rel(x, x_ref):
    x_ref = np.asarray(x_ref, dtype=float)
    return float(np.abs(x - x_ref).max() / np.abs(x_ref).max())


def test_recorded_instances_match_the_extended_precision_reference(instances):
    assert len(instances) >= 2000, len(instances)
    covered = {(r["controller"], r["condition"]) for r in instances}
    for condition in CONDITIONS:
        for name, options in CONTROLLERS:
            assert (name + ("-paper" if options else ""), condition) in covered
    counts = collections.Counter()
    limited = []
    for r in instances:
        counts[r["status"]] += 1
        if r["status"] == "solved":
            verdict = _check_solved(r)
            counts[verdict] += 1
            if verdict != "exact":
                limited.append((r["controller"], r["condition"], r["step"], verdict, round(r["displacement"], 2)))
            if "G" in r:
                assert _lp_slack(r) > 0.0  # strictly feasible, as a solved instance must be feasible
        elif r["status"] == "infeasible":
            assert _lp_slack(r) < -1e-9
        else:
            # the only other failure: a reduced Hessian singular to rounding, in a diverged state
            assert r["status"] == "not positive definite", r["status"]
            assert r["displacement"] > FALLING, r["displacement"]
            Q, _ = qr_ld(r["C"].T)
            Z = Q[:, r["C"].shape[0] :]
            eig = np.linalg.eigvalsh((Z.T @ r["H"].astype(np.longdouble) @ Z).astype(float))
            assert eig.min() <= 1e-12 * eig.max(), eig
    assert counts["solved"] >= 2000
    # conditioning-limited instances are rare, and only where the robot was already falling (its
    # CoM more than FALLING m from the start; balancing runs stay within centimetres)
    assert counts["solved"] - counts["exact"] <= 0.01 * counts["solved"], counts
    assert all(displacement > FALLING for *_, displacement in limited), limited
    print(dict(counts), limited)


def _infeasible_variant(r):
    """The left foot's rows 0 and 1 bounded below instead of above, so that they cap the normal
    component that row 2 bounds from below: the cone rows satisfy s_0 + s_1 = 2 mu s_2 (force
    or force acceleration), so s_0, s_1 >= mu u_2 + margin and s_2 <= u_2 cannot all hold."""
    upper = r["upper"].copy()
    lower = np.full(upper.shape, -np.inf)
    upper[:2] = np.inf
    lower[:2] = MU * upper[2] + 0.01 * (abs(upper[2]) + 1.0)
    return {**r, "lower": lower, "upper": upper}


def test_infeasible_variants_of_recorded_instances_are_certified(instances):
    """Recorded force-distribution and TSID-Flex-K instances made infeasible (the closed loop
    itself never produced an infeasible QP): the solver raises QPInfeasible naming the left-foot
    group, its certificate is a Farkas certificate, and the LP agrees."""
    picked = collections.defaultdict(list)
    for r in instances:
        name = r["controller"]
        if r["status"] == "solved" and "G" in r and name in ("adm-ctrl", "tsid-flex-k", "tsid-rigid-paper"):
            if len(picked[name]) < 15:
                picked[name].append(r)
    assert len(picked) == 3
    for records in picked.values():
        for r in records:
            v = _infeasible_variant(r)
            assert _lp_slack(v) < -1e-9
            qp = InequalityQP(np.ones_like(v["H"]), np.ones_like(v["C"]), np.ones_like(v["G"]),
                              groups=["left"] * 3 + ["right"] * 3)  # fmt: skip
            with pytest.raises(QPInfeasible, match="^qp-infeasible: left") as info:
                qp.solve(v["H"], v["g"], v["C"], v["d"], v["G"], v["upper"], lower=v["lower"])
            y_eq, y_in = info.value.certificate
            assert set(info.value.groups) == {"left"}
            bound = np.where(y_in > 0, v["upper"], np.where(y_in < 0, v["lower"], 0.0))
            assert v["d"] @ y_eq + bound @ y_in < 0
            residual = v["C"].T @ y_eq + v["G"].T @ y_in
            scale = np.abs(v["C"]).max(initial=0.0) * np.abs(y_eq).max(initial=0.0) + np.abs(v["G"]).max()
            assert np.abs(residual).max() <= 1e-9 * scale
