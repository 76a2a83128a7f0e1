"""Learned agents on the paper's grid: specs, one run through the runner, the cache, the report section."""

import json
import math
import shutil

import pytest

import eval.reproduce as reproduce_module
from agents.loader import shipped_agents
from eval.analysis import Point, agent_summaries, aggregate, pareto_optimal, stability_table
from eval.figures import axis_limits, figure6
from eval.grid import (
    AGENT_KIND,
    CONTROLLER_KIND,
    DEFAULT_SEEDS,
    FIGURE6_CELLS,
    FIGURE8_CELL,
    AgentSpec,
    RunSpec,
    build_agent_grid,
    build_grid,
)
from eval.report import write_report
from eval.runner import COLUMNS, VERSION_MISMATCH, CacheError, read_results_csv, read_run, run_grid
from viscobal.cli import main

pytest.importorskip("stable_baselines3")
SHIPPED = shipped_agents()


@pytest.fixture
def agent_copy(tmp_path):
    """A temporary copy of the first shipped agent's run directory, as (algorithm, seed, dir)."""
    algorithm, seed, run_dir = SHIPPED[0]
    copy = tmp_path / "agents" / algorithm / f"seed-{seed}"
    shutil.copytree(run_dir, copy)
    return algorithm, seed, copy


def test_agent_specs_cover_every_shipped_agent_cell_and_noise_seed():
    assert SHIPPED, "no shipped agent"
    specs = build_agent_grid(SHIPPED)
    cells = (*FIGURE6_CELLS, FIGURE8_CELL)
    noisy = [c for c in cells if "noisy" in c]
    assert len(specs) == len(SHIPPED) * (len(cells) - len(noisy) + len(noisy) * len(DEFAULT_SEEDS))
    assert len(set(specs)) == len(specs) and all(isinstance(s, AgentSpec) for s in specs)
    for algorithm, seed, run_dir in SHIPPED:
        mine = [s for s in specs if (s.algorithm, s.training_seed, s.run_dir) == (algorithm, seed, str(run_dir))]
        controllers = {(s.scenario, s.seed) for s in build_grid() if s.controller == "tsid-adm" and s.gain_index == 0}
        assert {(s.scenario, s.seed) for s in mine} == controllers  # the controllers' cells and noise seeds
    assert len({s.run_id for s in specs} | {s.run_id for s in build_grid()}) == len(specs) + len(build_grid())


def test_one_agent_run_writes_a_row_with_the_columns_and_its_cache_follows_the_agent_files(tmp_path, agent_copy):
    algorithm, seed, run_dir = agent_copy
    agent = AgentSpec("medium-noisy", algorithm, seed, 3, 0.5, run_dir=str(run_dir))
    specs = [RunSpec("soft", "tsid-flex-k", 2, 0, 0.3), agent]
    out = tmp_path / "out"
    first = run_grid(specs, out, jobs=1, progress=False)
    assert (first.executed, first.reused) == (2, 0)
    csv_bytes = (out / "results.csv").read_bytes()
    rows = read_results_csv(out / "results.csv")
    assert all(set(row) == set(COLUMNS) for row in rows)
    controller, row = rows
    assert controller["policy_kind"] == CONTROLLER_KIND and controller["controller"] == "tsid-flex-k"
    assert row["policy_kind"] == AGENT_KIND and (row["controller"], row["gain_index"]) == (algorithm, seed)
    assert (row["scenario"], row["seed"], row["duration"], row["noisy"], row["coulomb"]) == (
        "medium-noisy", 3, 0.5, True, True
    )  # fmt: skip
    assert row["outcome"] in ("completed", "fell", "diverged", "policy-failed")
    if row["outcome"] == "completed":
        assert math.isfinite(row["state_cost"]) and math.isfinite(row["snap_cost"])
        assert row["stable"] == (row["state_cost"] <= 0.07)
    assert math.isnan(row["w_u"]) and 0.4 < row["com_ref_z"] < 0.7
    cached, arrays = read_run(out, agent)
    assert len(arrays["t"]) == len(arrays["com"]) == 51  # reset + 50 policy steps of 10 ms
    assert cached["com_ref_y"] == arrays["com"][0, 0]  # c* = the true initial CoM

    again = run_grid(specs, out, jobs=1, progress=False)
    assert (again.executed, again.reused, again.invalid) == (0, 2, {})

    model = run_dir / "model.zip"
    original = model.read_bytes()
    model.write_bytes(original + b"retrained")  # another model: the entry no longer matches
    with pytest.raises(CacheError, match=VERSION_MISMATCH):
        read_run(out, agent)
    model.write_bytes(original)
    assert read_run(out, agent)[0] == cached  # the same files again: valid again

    card = json.loads((run_dir / "card.json").read_text())
    (run_dir / "card.json").write_text(json.dumps({**card, "note": "retrained"}, indent=2))
    rerun = run_grid(specs, out, jobs=1, progress=False)
    assert (rerun.executed, rerun.reused, rerun.invalid) == (1, 1, {VERSION_MISMATCH: 1})
    assert (out / "results.csv").read_bytes() == csv_bytes  # the same agent behaviour, recomputed


def _agent_rows(cell, algorithm, training_seed, outcomes, state=0.01, snap=1000.0):
    """Synthetic rows of one agent in one cell: ``outcomes`` lists each noise seed's stability."""
    return [
        {"scenario": cell, "controller": algorithm, "gain_index": training_seed, "w_u": math.nan, "stable": ok,
         "state_cost": state * (1 + 0.01 * k) if ok else math.nan, "snap_cost": snap if ok else math.nan,
         "peak_jerk": math.nan, "policy_kind": AGENT_KIND}
        for k, ok in enumerate(outcomes)
    ]  # fmt: skip


def _controller_rows(cell, controller, gain, state, snap):
    return [
        {"scenario": cell, "controller": controller, "gain_index": gain, "w_u": 1e-6, "stable": True,
         "state_cost": state, "snap_cost": snap, "peak_jerk": 1.0, "policy_kind": CONTROLLER_KIND}
    ]  # fmt: skip


def test_agent_points_aggregate_and_join_the_front_but_not_the_stability_table():
    rows = _controller_rows("soft", "tsid-adm", 6, 0.002, 50.0) + _controller_rows("soft", "tsid-rigid", 0, 0.01, 9e3)
    rows += _agent_rows("soft", "ppo", 0, [True], state=0.005, snap=2e4)  # dominated by tsid-adm #6
    rows += _agent_rows("soft", "ppo", 1, [True], state=0.001, snap=3e4)  # lowest state cost: on the front
    points = aggregate(rows)
    assert [p.kind for p in points] == [CONTROLLER_KIND] * 2 + [AGENT_KIND] * 2
    assert pareto_optimal(points) == {("soft", "tsid-adm", 6), ("soft", "ppo", 1)}
    assert set(stability_table(points)) == {("soft", "tsid-adm"), ("soft", "tsid-rigid")}


def test_report_section_renders_from_synthetic_rows(tmp_path):
    rows = _controller_rows("medium-noisy", "tsid-adm", 6, 0.002, 500.0)
    rows += _controller_rows("medium-noisy", "tsid-rigid", 3, 0.001, 4000.0)
    rows += _agent_rows("medium-noisy", "ppo", 0, [True] * 20, state=0.002, snap=2e4)
    rows += _agent_rows("medium-noisy", "ppo", 1, [True] * 16 + [False] * 4, state=0.003, snap=4e4)
    rows += _agent_rows("medium-noisy", "ppo", 2, [True] * 10 + [False] * 10)  # not counted stable
    points = aggregate(rows)
    (summary,) = agent_summaries(points)
    assert (summary.stable_runs, summary.runs, len(summary.stable_points)) == (46, 60, 2)
    mean, low, high = summary.snap_cost
    assert mean == 3e4 and high - mean == pytest.approx(12.706 * 1e4, rel=1e-4)  # t(0.975, 1) s / sqrt(2), s = 1.41e4
    text = write_report(tmp_path / "REPORT.md", points, figures=[], missing=[], header=[]).read_text()
    section = text.split("## Learned agents vs the paper's controllers")[1]
    assert "| medium-noisy | PPO | 46/60 [" in section and "| 2/3 |" in section
    assert "TSID-Rigid #3 (0.001 m, 4e+03 m/s^4)" in section  # the lowest state cost among stable controllers
    assert "7.5x" in section  # snap: mean 3e4 over the best controller's 4e3
    assert "Student-t" in section and "noise realisation" in section and "true CoM at the start" in section
    for seed in (0, 1, 2):
        assert f"| medium-noisy | PPO seed {seed} |" in section  # every training seed listed
    assert "| medium-noisy | PPO seed 2 | 10/20 | – (not counted stable) |" in section
    assert (
        "- **PPO**: every training seed stable in 0 of 1 cells (none), some of its seeds in 1 more (medium-noisy);"
        in section
    )
    assert "2 of 2 stable controller points" in section  # seed 1: 0.003 m and 4e4 are above both
    # the paper's comparisons count controllers only
    assert "here: 1 TSID-Rigid, 1 TSID-Adm (" in text and "(the front of the controllers alone)." in text


def test_the_residual_goal_is_judged_over_the_six_figure6_cells(tmp_path):
    rows = []
    for cell in ("soft", "medium", "stiff", "soft-noisy", "medium-noisy", "stiff-noisy"):
        n = 20 if cell.endswith("noisy") else 1
        rows += _controller_rows(cell, "tsid-adm", 6, 0.002, 500.0)
        for seed in range(3):
            rows += _agent_rows(cell, "residual-ppo", seed, [True] * n, state=0.001, snap=400.0 + seed)
    text = write_report(tmp_path / "REPORT.md", aggregate(rows), figures=[], missing=[], header=[]).read_text()
    assert "every training seed stable in 6 of 6 cells" in text and "front in 6 of 6" in text
    assert "(stable in all six cells and on the front in at least four) is met." in text


def test_figure6_draws_agents_beyond_the_paper_axes(tmp_path):
    points = []
    for cell in FIGURE6_CELLS:
        points.append(Point(cell, "tsid-adm", 0, 1e-6, 1, 1, 0.002, 100.0, 0.0, 0.0, 1.0))
        points.append(Point(cell, "ppo", 0, math.nan, 1, 1, 0.001, 4e5, 0.0, 0.0, math.nan, kind=AGENT_KIND))
    controllers_only = [p for p in points if p.kind == CONTROLLER_KIND]
    assert axis_limits(controllers_only) == ((4e-4, 0.07), (7.0, 1.3e5), 1e5)  # the paper's axes
    assert axis_limits(points)[1] == (7.0, pytest.approx(1.3e6))
    assert figure6(points, tmp_path / "figure6.png").stat().st_size > 20_000


class _Stop(Exception):
    pass


@pytest.mark.parametrize("with_agents", [False, True])
def test_reproduce_builds_agent_specs_only_with_agents(tmp_path, monkeypatch, agent_copy, with_agents):
    seen = []

    def capture(specs, out, **kwargs):
        seen.extend(specs)
        raise _Stop

    monkeypatch.setattr(reproduce_module, "run_grid", capture)
    with pytest.raises(_Stop):
        reproduce_module.reproduce(
            tmp_path / "out", quick=True, progress=False, agents=with_agents, agents_root=agent_copy[2].parents[1]
        )
    agent_specs = [s for s in seen if isinstance(s, AgentSpec)]
    assert len(seen) - len(agent_specs) == 60  # the quick grid either way
    assert len(agent_specs) == (6 if with_agents else 0)  # quick: six cells, one seed


def test_cli_passes_agents(tmp_path, monkeypatch):
    calls = []

    def fake(out, **kwargs):
        calls.append(kwargs)
        return {"runs": 0, "new_runs": 0, "wall_s": 0.0, "report": "r", "missing": []}

    monkeypatch.setattr(reproduce_module, "reproduce", fake)
    assert main(["reproduce", "--out", str(tmp_path)]) == 0
    assert main(["reproduce", "--out", str(tmp_path), "--agents"]) == 0
    assert [c["agents"] for c in calls] == [False, True]


def test_agents_without_any_trained_agent_is_a_config_error(tmp_path):
    with pytest.raises(ValueError, match="no trained agent under"):
        reproduce_module.reproduce(tmp_path / "out", quick=True, progress=False, agents=True, agents_root=tmp_path)
