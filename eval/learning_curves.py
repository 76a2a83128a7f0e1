"""Learning curves from training logs: timesteps vs the paper's costs, the fall rate and the return.

Each run directory of ``viscobal train`` holds ``eval.jsonl``: one row per evaluation (fixed
seeds, deterministic actions) with ``timesteps``, ``mean_state_cost_m`` and
``mean_snap_cost_m_s4`` (means over all the evaluation episodes, each episode's cost over the
steps it lasted: a fall counts with its cost up to the fall, so where most episodes fall these
panels describe the falls more than the standing), ``fall_rate`` and ``mean_reward`` (the mean
return). For
one algorithm, the runs of every training seed are drawn together: the mean over seeds and,
with two or more seeds, the 95 % t-interval of that mean at each evaluation step. Every seed
given is drawn; none is dropped. A ``reference`` (e.g. a residual's base controller alone on
the same evaluation episodes) is drawn as a dashed horizontal line in each panel it has a value for.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import FuncFormatter  # noqa: E402
from scipy import stats  # noqa: E402

from eval.grid import agent_label  # noqa: E402

#: (eval.jsonl key, axis label, log scale, upper bound of the quantity or None)
PANELS = (
    ("mean_state_cost_m", "state cost [m]\n(falls: to the fall)", True, None),
    ("mean_snap_cost_m_s4", "snap cost [m/s$^4$]\n(falls: to the fall)", True, None),
    ("fall_rate", "fall rate", False, 1.0),
    ("mean_reward", "mean return", False, None),
)


def steps_tick_label(steps: float, _position=None) -> str:
    """A timestep tick, short enough not to run into its neighbours: 0, 250k, 1.5M."""
    if steps >= 1e6:
        return f"{steps / 1e6:g}M"
    return f"{steps / 1e3:g}k" if steps else "0"


def read_eval_log(run_dir: str | Path) -> list[dict]:
    """The rows of ``run_dir/eval.jsonl``, in order."""
    path = Path(run_dir) / "eval.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def mean_and_interval(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per column of ``values`` (seeds x steps): mean, lower and upper 95 % t-interval of the mean.

    With one seed the interval is the value itself; NaN entries (no standing episode) are left out.
    """
    mean = np.nanmean(values, axis=0)
    counts = np.sum(np.isfinite(values), axis=0)
    half = np.zeros_like(mean)
    for j, n in enumerate(counts):
        if n >= 2:
            column = values[np.isfinite(values[:, j]), j]
            half[j] = stats.t.ppf(0.975, n - 1) * np.std(column, ddof=1) / math.sqrt(n)
    return mean, mean - half, mean + half


def learning_curve_figure(
    runs: dict[str, list[str | Path]],
    *,
    title: str = "",
    reference: dict[str, float] | None = None,
    reference_label: str = "base controller alone",
):
    """The figure of ``plot_learning_curves`` (its arguments but the path), not yet saved."""
    fig, axes = plt.subplots(1, len(PANELS), figsize=(4.0 * len(PANELS), 3.4))
    for label, dirs in runs.items():
        logs = [read_eval_log(d) for d in dirs]
        steps = min(len(log) for log in logs)  # seeds evaluated at the same step counts
        x = np.array([row["timesteps"] for row in logs[0][:steps]], dtype=float)
        for ax, (key, ylabel, log_scale, upper) in zip(axes, PANELS, strict=True):
            values = np.array([[np.nan if row[key] is None else row[key] for row in log[:steps]] for log in logs])
            mean, low, high = mean_and_interval(values.astype(float))
            ax.plot(x, mean, label=f"{label} ({len(dirs)} seed{'s' if len(dirs) > 1 else ''})")
            if len(dirs) > 1:  # the interval clipped to the quantity's range (costs > 0, rates in [0, 1])
                if log_scale:
                    low = np.maximum(low, 0.5 * np.nanmin(values))
                if upper is not None:
                    low, high = np.maximum(low, 0.0), np.minimum(high, upper)
                ax.fill_between(x, low, high, alpha=0.25)
            ax.set_xlabel("timesteps")
            ax.xaxis.set_major_formatter(FuncFormatter(steps_tick_label))
            ax.set_ylabel(ylabel)
            if log_scale:
                ax.set_yscale("log")
    reference_line = None
    for ax, (key, *_) in zip(axes, PANELS, strict=True):
        if reference is not None and reference.get(key) is not None:
            reference_line = ax.axhline(reference[key], color="black", linestyle="--", linewidth=1.0)
    handles, labels = axes[0].get_legend_handles_labels()
    if reference_line is not None:  # one legend, below the panels, with the reference's entry
        handles, labels = [*handles, reference_line], [*labels, reference_label]
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout(rect=(0.0, 0.08, 1.0, 1.0))  # room for the legend, which covered the first panel's data
    return fig


def plot_learning_curves(
    runs: dict[str, list[str | Path]],
    path: str | Path,
    *,
    title: str = "",
    reference: dict[str, float] | None = None,
    reference_label: str = "base controller alone",
) -> Path:
    """One figure: a column per quantity, a line (mean over seeds) and band (95 %) per algorithm.

    Args:
        runs: algorithm label -> its run directories (one per training seed).
        path: the PNG to write.
        title: figure title.
        reference: eval.jsonl key -> a value drawn as a dashed line (keys of ``PANELS``).
        reference_label: the legend entry of the reference.
    """
    fig = learning_curve_figure(runs, title=title, reference=reference, reference_label=reference_label)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


#: Figure titles of the shipped algorithms (``agents/trained/<algorithm>``).
ALGORITHM_TITLES = {
    "ppo": "PPO from scratch",
    "sac": "SAC from scratch",
    "residual-ppo": "residual PPO on TSID-Adm (step 0: the untrained residual)",
    "residual-ppo-gated": "gated residual PPO on TSID-Adm, on its hard conditions (step 0: the untrained residual)",
}


def plot_shipped_learning_curves(out_dir: str | Path, agents: list[tuple[str, int, Path]]) -> list[Path]:
    """``learning_curves_<algorithm>.png`` in ``out_dir`` for each algorithm of ``agents``, every seed drawn.

    Args:
        out_dir: the figure directory.
        agents: (algorithm, training seed, run directory), as ``agents.loader.shipped_agents()``.
    """
    by_algorithm: dict[str, list[Path]] = {}
    for algorithm, _, run_dir in agents:
        by_algorithm.setdefault(algorithm, []).append(run_dir)
    paths = []
    for algorithm, dirs in sorted(by_algorithm.items()):
        title = ALGORITHM_TITLES.get(algorithm, algorithm)
        name = f"learning_curves_{algorithm.replace('-', '_')}.png"
        label = agent_label(algorithm)
        paths.append(
            plot_learning_curves(
                {label: dirs}, Path(out_dir) / name, title=f"{title}: evaluation on the training distribution"
            )
        )
    return paths
