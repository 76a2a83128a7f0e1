"""Learning curves: every seed drawn, the mean with a 95 % t-interval."""

import json

import numpy as np
import pytest

from eval.learning_curves import (
    PANELS,
    learning_curve_figure,
    mean_and_interval,
    plot_learning_curves,
    plot_shipped_learning_curves,
    steps_tick_label,
)


def test_the_interval_is_the_t_interval_of_the_mean():
    values = np.array([[1.0, 2.0], [3.0, np.nan], [5.0, 4.0]])
    mean, low, high = mean_and_interval(values)
    assert mean.tolist() == [3.0, 3.0]
    half = 4.302652729911275 * 2.0 / np.sqrt(3)  # t_0.975(2) * s / sqrt(n) for (1, 3, 5)
    assert low[0] == pytest.approx(3.0 - half) and high[0] == pytest.approx(3.0 + half)
    assert high[1] - low[1] == pytest.approx(2 * 12.706204736174707 * np.sqrt(2.0) / np.sqrt(2))


def _two_seed_logs(tmp_path):
    dirs = []
    for seed in range(2):
        run = tmp_path / f"seed-{seed}"
        run.mkdir()
        rows = [
            {"timesteps": t, "mean_state_cost_m": 0.01 / (1 + t) + seed * 1e-3, "mean_snap_cost_m_s4": 100.0 + t,
             "fall_rate": 1.0 / (1 + t), "mean_reward": 10.0 * t} for t in range(4)
        ]  # fmt: skip
        (run / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
        dirs.append(run)
    return dirs


def test_a_figure_is_drawn_from_eval_logs(tmp_path):
    dirs = _two_seed_logs(tmp_path)
    out = plot_learning_curves({"ppo": dirs}, tmp_path / "curves.png", title="t")
    assert out.stat().st_size > 10_000
    base = {"fall_rate": 0.5, "mean_reward": 12.0, "mean_state_cost_m": None}
    without = plot_learning_curves({"ppo": dirs}, tmp_path / "without_base.png").read_bytes()
    with_base = plot_learning_curves({"ppo": dirs}, tmp_path / "with_base.png", reference=base).read_bytes()
    assert with_base != without


def test_one_legend_names_every_run_and_the_reference(tmp_path):
    dirs = _two_seed_logs(tmp_path)
    base = {"fall_rate": 0.5, "mean_reward": 12.0, "mean_state_cost_m": None}
    fig = learning_curve_figure({"ppo": dirs, "sac": dirs[:1]}, reference=base, reference_label="TSID-Adm")
    assert len(fig.axes) == len(PANELS) and [ax.get_legend() for ax in fig.axes] == [None] * len(PANELS)
    assert len(fig.legends) == 1  # below the panels, not over one
    assert [t.get_text() for t in fig.legends[0].get_texts()] == ["ppo (2 seeds)", "sac (1 seed)", "TSID-Adm"]
    dashed = [line for ax in fig.axes for line in ax.get_lines() if line.get_linestyle() == "--"]
    assert sorted(line.get_ydata()[0] for line in dashed) == [0.5, 12.0]  # the state cost has no reference


def test_one_figure_per_shipped_algorithm_with_every_seed(tmp_path):
    agents = []
    for algorithm in ("ppo", "residual-ppo"):
        for seed in range(3):
            run = tmp_path / algorithm / f"seed-{seed}"
            run.mkdir(parents=True)
            rows = [{"timesteps": t, "mean_state_cost_m": 0.01, "mean_snap_cost_m_s4": 100.0, "fall_rate": 0.5,
                     "mean_reward": 1.0} for t in (0, 10)]  # fmt: skip
            (run / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
            agents.append((algorithm, seed, run))
    paths = plot_shipped_learning_curves(tmp_path / "figures", agents)
    assert [p.name for p in paths] == ["learning_curves_ppo.png", "learning_curves_residual_ppo.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


def test_timestep_ticks_are_short():
    ticks = [steps_tick_label(v) for v in (0, 50_000, 250_000, 1_000_000, 1_500_000)]
    assert ticks == ["0", "50k", "250k", "1M", "1.5M"]
