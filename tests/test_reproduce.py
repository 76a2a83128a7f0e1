"""The reproduction harness: metrics, Pareto fronts, caching, backends, interruption."""

import filecmp
import math

import numpy as np
import pytest

from eval.analysis import Point, aggregate, pareto_optimal
from eval.grid import RunSpec, build_grid
from eval.metrics import UNSTABLE_STATE_COST, score_run, snap_cost, state_cost
from eval.report import write_report
from eval.runner import read_results_csv, read_run, run_grid
from viscobal.cli import main

SMALL = [
    RunSpec("soft", "tsid-flex-k", 2, 0, 0.3),
    RunSpec("medium-noisy", "tsid-adm", 3, 1, 0.3),
    RunSpec("stiff-noisy", "adm-ctrl", 0, 2, 0.3),
    RunSpec("soft", "tsid-rigid", 6, 0, 0.3),
]


def test_costs_are_rms_values_over_time():
    dt, n = 1e-3, 6000
    t = np.arange(n) * dt
    com = np.stack([0.01 * np.sin(2 * np.pi * t), np.zeros(n)], axis=1)
    assert state_cost(com, np.zeros(2), dt) == pytest.approx(0.01 / math.sqrt(2), rel=1e-6)
    jerk = np.stack([t, 2 * t], axis=1)  # constant snap (1, 2), zero at the last sample
    assert snap_cost(jerk, dt) == pytest.approx(math.sqrt(5 * (n - 1) / n), rel=1e-9)
    far = com + np.array([1.0, 0.0])
    scores = score_run(far, jerk, np.zeros(2), dt, True)
    assert not scores.stable and f"> {UNSTABLE_STATE_COST}" in scores.reason


def test_pareto_front_and_seed_aggregation():
    def point(ctrl, gain, state, snap, stable_seeds=1):
        return Point("c", ctrl, gain, 1.0, 1, stable_seeds, state, snap, 0.0, 0.0, 0.0)

    pts = [point("a", 0, 1.0, 5.0), point("a", 1, 2.0, 2.0), point("b", 0, 3.0, 1.0), point("b", 1, 2.5, 2.5)]
    assert pareto_optimal(pts) == {("c", "a", 0), ("c", "a", 1), ("c", "b", 0)}
    rows = [
        {"scenario": "s", "controller": "x", "gain_index": 0, "w_u": 1.0, "stable": st, "state_cost": sc,
         "snap_cost": 10 * sc, "peak_jerk": 1.0} for st, sc in ((True, 1.0), (True, 3.0))
    ]  # fmt: skip
    (p,) = aggregate(rows)
    assert p.stable and p.state_cost == 2.0 and p.snap_cost == 20.0 and p.state_cost_std == 1.0
    rows[1]["stable"] = False
    (p,) = aggregate(rows)
    assert not p.stable and p.stable_seeds == 1 and math.isnan(p.state_cost)


def test_wilson_interval_and_the_counting_rule():
    from eval.analysis import counts_as_stable, wilson_interval

    low, high = wilson_interval(15, 20)  # textbook value: [0.531, 0.888]
    assert low == pytest.approx(0.5313, abs=1e-4) and high == pytest.approx(0.8881, abs=1e-4)
    assert wilson_interval(14, 20)[0] < 0.5 < wilson_interval(15, 20)[0]
    assert wilson_interval(20, 20) == (pytest.approx(0.8389, abs=1e-4), 1.0)
    assert [counts_as_stable(k, 20) for k in (14, 15)] == [False, True]
    assert counts_as_stable(1, 1) and not counts_as_stable(0, 1) and counts_as_stable(2, 2)
    assert not counts_as_stable(1, 2) and counts_as_stable(4, 5) and not counts_as_stable(3, 5)


def test_grid_sizes():
    assert len(build_grid((0,), include_figure8=False)) == 132
    assert len(build_grid()) == 66 + 20 * 66 + 20 * 22  # 20 noise seeds per noisy point
    assert len(build_grid(quick=True)) == 60


def test_dask_backend_gives_the_same_bits_as_local(tmp_path):
    pytest.importorskip("distributed")
    local = run_grid(SMALL, tmp_path / "local", jobs=2, backend="local", progress=False)
    dask = run_grid(SMALL, tmp_path / "dask", jobs=2, backend="dask", progress=False)
    assert local.rows == dask.rows and local.executed == dask.executed == len(SMALL)
    assert filecmp.cmp(tmp_path / "local" / "results.csv", tmp_path / "dask" / "results.csv", shallow=False)
    for spec in SMALL:
        _, a = read_run(tmp_path / "local", spec)
        _, b = read_run(tmp_path / "dask", spec)
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])


def test_interrupted_sweep_resumes_to_the_same_results(tmp_path):
    straight = run_grid(SMALL, tmp_path / "straight", jobs=1, progress=False)
    done = []

    def interrupt(spec):
        done.append(spec)
        if len(done) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_grid(SMALL, tmp_path / "resumed", jobs=1, progress=False, on_result=interrupt)
    cache = tmp_path / "resumed" / "runs"
    assert sorted(p.name for p in cache.iterdir()) == sorted(f"{s.run_id}.npz" for s in done)  # no temp files
    assert not (tmp_path / "resumed" / "results.csv").exists()
    resumed = run_grid(SMALL, tmp_path / "resumed", jobs=2, progress=False)
    assert resumed.rows == straight.rows
    assert (resumed.executed, resumed.reused, resumed.invalid) == (len(SMALL) - 2, 2, {})
    assert filecmp.cmp(tmp_path / "straight" / "results.csv", tmp_path / "resumed" / "results.csv", shallow=False)
    assert read_results_csv(tmp_path / "resumed" / "results.csv")[0]["controller"] == "tsid-flex-k"


def test_bad_backend_arguments(tmp_path):
    with pytest.raises(ValueError, match="backend must be one of"):
        run_grid(SMALL, tmp_path, backend="ray")
    with pytest.raises(ValueError, match="only meaningful with --backend dask"):
        run_grid(SMALL, tmp_path, address="tcp://127.0.0.1:8786")
    with pytest.raises(ValueError, match="jobs must be an integer >= 1"):
        run_grid(SMALL, tmp_path, jobs=0)


def test_reproduce_quick_writes_results_figures_and_report(tmp_path, capsys):
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--jobs", "2"]) == 0
    rows = read_results_csv(tmp_path / "results.csv")
    assert len(rows) == 60
    expected = {"controller", "gain_index", "w_u", "alpha", "noisy", "coulomb", "seed", "stable", "state_cost",
                "snap_cost", "peak_jerk"}  # fmt: skip
    assert expected <= set(rows[0])
    assert (tmp_path / "figures" / "figure6.png").stat().st_size > 20_000
    report = (tmp_path / "REPORT.md").read_text()
    assert "| soft |" in report and "Pareto-optimal points" in report
    assert "executed all 60 runs" in report and "none came from the cache" in report and "the rest" not in report
    # quick mode counts 3 of 7 gain sets: those are not compared; Adm-Ctrl's single set is
    assert "| soft | 1/3 · paper 1/7 (subset: not compared) | 1/1 · paper 1/1 ✓ |" in report
    assert "- No stability count differs among the 6 counts compared." in report
    assert "- Not compared with the paper: 18 counts over a subset of the gain sets (quick mode)." in report
    out = capsys.readouterr().out
    assert "60 runs (60 new)" in out
    assert main(["reproduce", "--quick", "--out", str(tmp_path), "--jobs", "2"]) == 0
    assert "60 runs (0 new)" in capsys.readouterr().out  # the cache is reused
    assert "executed no run (" in (tmp_path / "REPORT.md").read_text()
    assert "all 60 came from the cache." in (tmp_path / "REPORT.md").read_text()


def _points(cell, controller, stable, sets):
    return [Point(cell, controller, i, 1.0, 1, int(i < stable), 0.01, 1.0, 0.0, 0.0, 1.0) for i in sets]


def test_report_compares_only_counts_over_all_gain_sets(tmp_path):
    subset = _points("soft", "tsid-rigid", 1, (0, 3, 6)) + _points("soft", "adm-ctrl", 1, (0,))
    text = write_report(tmp_path / "quick.md", subset, figures=[], missing=[], header=[]).read_text()
    assert "| soft | 1/3 · paper 1/7 (subset: not compared) | 1/1 · paper 1/1 ✓ |" in text
    assert "- No stability count differs among the 1 count compared." in text
    assert "- Not compared with the paper: 1 count over a subset of the gain sets (quick mode)." in text

    full = _points("soft", "tsid-rigid", 1, range(7)) + _points("stiff", "tsid-rigid", 7, range(7))
    text = write_report(tmp_path / "full.md", full, figures=[], missing=[], header=[]).read_text()
    assert "1/7 · paper 1/7 ✓" in text and "7/7 · paper 7/7 ✓" in text
    assert "subset: not compared" not in text and "Not compared with the paper" not in text
    assert "- No stability count differs.\n" in text

    wrong = _points("soft", "tsid-rigid", 3, range(7)) + subset[3:]
    text = write_report(tmp_path / "wrong.md", wrong, figures=[], missing=[], header=[]).read_text()
    assert "3/7 · paper 1/7 ✗" in text
    assert "- Stability count differs: soft / TSID-Rigid: 3 stable vs paper 1/7." in text
    assert "No stability count differs" not in text
