"""The paper's figures, drawn from the results files only (``results.csv`` and the run cache).

Never re-simulates: every function reads rows or cached logs and draws. A figure whose runs are
not in the results (e.g. after ``--quick``) is skipped and reported as missing. Learned agents
in the results (``viscobal reproduce --agents``) appear in Figures 6 and 8 with a marker per
algorithm, one point per training seed, on the same Pareto fronts.
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from eval.analysis import Point, pareto_optimal  # noqa: E402
from eval.grid import AGENT_KIND, CONTROLLER_LABELS, FIGURE6_CELLS, FIGURE8_CELL, RunSpec, agent_label  # noqa: E402
from eval.runner import cache_path, read_run  # noqa: E402
from viscobal_env.config import CONTROL_PERIOD  # noqa: E402
from viscobal_env.costs import snap_from_jerk  # noqa: E402

MARKERS = {"tsid-rigid": "s", "adm-ctrl": "o", "tsid-adm": "*", "tsid-flex-k": "v"}
STATE_LIMITS = (4e-4, 0.07)  # [m] Figure 6 x axis
SNAP_LIMITS = (7.0, 1.3e5)  # [m/s^4] Figure 6 y axis
SNAP_CLIP = 1e5
#: Learned agents' markers, per algorithm (another algorithm gets AGENT_MARKER).
AGENT_MARKERS = {"ppo": "P", "sac": "X", "residual-ppo": "D", "residual-ppo-gated": "d"}
AGENT_MARKER = "h"


def _marker(p: Point) -> str:
    if p.kind == AGENT_KIND:
        return AGENT_MARKERS.get(p.controller, AGENT_MARKER)
    return MARKERS[p.controller]


def axis_limits(points: list[Point]) -> tuple[tuple[float, float], tuple[float, float], float]:
    """(state limits, snap limits, snap clip) of the Pareto panels.

    Figure 6's axes, widened (to the next decade of snap, or below the smallest state cost) only
    when a stable agent point would fall outside them, so every agent point is drawn where it is.
    """
    agents = [p for p in points if p.kind == AGENT_KIND and p.stable and math.isfinite(p.snap_cost)]
    state, snap, clip = STATE_LIMITS, SNAP_LIMITS, SNAP_CLIP
    if agents and max(p.snap_cost for p in agents) > SNAP_CLIP:
        clip = 10.0 ** math.ceil(math.log10(max(p.snap_cost for p in agents)))
        snap = (SNAP_LIMITS[0], 1.3 * clip)
    if agents and min(p.state_cost for p in agents) < STATE_LIMITS[0]:
        state = (min(p.state_cost for p in agents) / 1.5, STATE_LIMITS[1])
    return state, snap, clip


def plot_pareto(points: list[Point], cell: str, ax) -> None:
    """One Figure-6 panel: state cost vs snap cost, log axes, Pareto points red (agents' included)."""
    optimal = pareto_optimal(points)
    state_limits, snap_limits, snap_clip = axis_limits(points)
    for p in points:
        if p.scenario != cell or not p.stable or p.state_cost > state_limits[1]:
            continue
        red = (p.scenario, p.controller, p.gain_index) in optimal
        ax.scatter(
            p.state_cost, min(p.snap_cost, snap_clip), marker=_marker(p),
            s=60 if p.controller == "tsid-adm" or p.kind == AGENT_KIND else 36,
            color="tab:red" if red else "tab:blue", edgecolors="k", linewidths=0.4, zorder=3,
        )  # fmt: skip
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlim(*state_limits)
    ax.set_ylim(*snap_limits)
    ax.set_title(cell, fontsize=9)
    ax.grid(True, which="both", alpha=0.3)


def _legend(fig, points: list[Point]) -> None:
    handles = [
        plt.Line2D([], [], marker=m, linestyle="", color="gray", markeredgecolor="k", label=CONTROLLER_LABELS[c])
        for c, m in MARKERS.items()
    ]
    algorithms = sorted({p.controller for p in points if p.kind == AGENT_KIND})
    handles += [
        plt.Line2D(
            [], [], marker=AGENT_MARKERS.get(a, AGENT_MARKER), linestyle="", color="gray", markeredgecolor="k",
            label=f"{agent_label(a)} (per training seed)",
        )
        for a in algorithms
    ]  # fmt: skip
    handles += [
        plt.Line2D([], [], marker="o", linestyle="", color="tab:red", label="Pareto-optimal"),
        plt.Line2D([], [], marker="o", linestyle="", color="tab:blue", label="dominated"),
    ]
    rows = math.ceil(len(handles) / 8)  # the paper's six entries on one row, and up to two agents'
    fig.legend(handles=handles, loc="lower center", ncol=math.ceil(len(handles) / rows), fontsize=8)


def figure6(points: list[Point], path: Path) -> Path:
    """Figure 6: six panels (soft/medium/stiff x noiseless/noisy)."""
    fig, axes = plt.subplots(2, 3, figsize=(12, 7.5), sharex=True, sharey=True)
    for ax, cell in zip(axes.flat, FIGURE6_CELLS, strict=False):
        plot_pareto(points, cell, ax)
    for ax in axes[1]:
        ax.set_xlabel("state cost [m]")
    for ax in axes[:, 0]:
        ax.set_ylabel("snap cost [m/s$^4$]")
    _legend(fig, points)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figure8(points: list[Point], path: Path) -> Path:
    """Figure 8: soft, noisy, without Coulomb friction, beside soft-noisy with it."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5), sharey=True)
    plot_pareto(points, FIGURE8_CELL, axes[0])
    plot_pareto(points, "soft-noisy", axes[1])
    for ax in axes:
        ax.set_xlabel("state cost [m]")
    axes[0].set_ylabel("snap cost [m/s$^4$]")
    _legend(fig, points)
    fig.tight_layout(rect=(0, 0.1, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _com_panels(out_dir: Path, cases: list[tuple[str, RunSpec]], path: Path, title: str) -> Path:
    """CoM y deviation, velocity, jerk and snap over time for each (label, run)."""
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    for label, spec in cases:
        row, arrays = read_run(out_dir, spec)
        t, com = arrays["t"], arrays["com"]
        n = len(t) - 1
        jerk = arrays["com_jerk"][:n]
        axes[0].plot(t, com[:, 0] - row["com_ref_y"], label=label)
        axes[1].plot(t, arrays["com_vel"][:, 0])
        axes[2].plot(t[:n], jerk[:, 0])
        axes[3].plot(t[:n], snap_from_jerk(jerk, CONTROL_PERIOD)[:, 0])
    for ax, name in zip(axes, ("c_y - c*_y [m]", "c'_y [m/s]", "c'''_y [m/s^3]", "c''''_y [m/s^4]"), strict=False):
        ax.set_ylabel(name, fontsize=8)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[3].set_xlabel("time [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _force_panels(
    out_dir: Path, cases: list[tuple[str, RunSpec]], path: Path, title: str, desired: bool = False
) -> Path:
    """Normal and tangential force of the left foot for each run (and f_des if ``desired``)."""
    fig, axes = plt.subplots(len(cases), 1, figsize=(8, 2.8 * len(cases)), sharex=True, squeeze=False)
    for ax, (label, spec) in zip(axes[:, 0], cases, strict=False):
        _, arrays = read_run(out_dir, spec)
        t, f = arrays["t"], arrays["f"]
        ax.plot(t, f[:, 1], label="left f_z")
        ax.plot(t, f[:, 0], label="left f_y")
        if desired and "f_des" in arrays:
            n = len(arrays["f_des"])
            ax.plot(t[:n], arrays["f_des"][:, 1], "--", label="left f_z desired")
            ax.plot(t[:n], arrays["f_des"][:, 0], "--", label="left f_y desired")
        ax.set_ylabel("force [N]", fontsize=8)
        ax.set_title(label, fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _spec(scn: str, ctrl: str, gain: int) -> RunSpec:
    return RunSpec(scn, ctrl, gain, 0)


#: Figures 2-5, 7, 9-11: (file, title, kind, cases).
TRAJECTORY_FIGURES = [
    ("figure2.png", "Test A: TSID-Rigid, noiseless (w_u = 10^-1.5)", "com",
     [("stiff", _spec("stiff", "tsid-rigid", 0)), ("soft", _spec("soft", "tsid-rigid", 0))]),
    ("figure3.png", "Test B: TSID-Flex-K, soft contacts (w_u = 1e-8)", "com",
     [("noiseless", _spec("soft", "tsid-flex-k", 2)), ("noisy, seed 0", _spec("soft-noisy", "tsid-flex-k", 2))]),
    ("figure4.png", "Test B: TSID-Adm, medium contacts (w_u = 1e-8)", "com",
     [("noiseless", _spec("medium", "tsid-adm", 2)), ("noisy, seed 0", _spec("medium-noisy", "tsid-adm", 2))]),
    ("figure5.png", "Test C: Adm-Ctrl, noisy simulations (seed 0)", "com",
     [(g, _spec(f"{g}-noisy", "adm-ctrl", 0)) for g in ("soft", "medium", "stiff")]),
    ("figure7.png", "TSID-Adm, soft, noiseless, w_u = 1e-6: force tracking", "force-desired",
     [("TSID-Adm", _spec("soft", "tsid-adm", 0))]),
    ("figure9.png", "Medium contacts, noisy (seed 0), w_u: TSID-Rigid 10^-2.83, TSID-Adm 1e-10", "force",
     [("TSID-Rigid", _spec("medium-noisy", "tsid-rigid", 4)), ("TSID-Adm", _spec("medium-noisy", "tsid-adm", 4))]),
    ("figure10.png", "TSID-Rigid, stiff contacts, noiseless (w_u = 10^-2.5)", "force",
     [("TSID-Rigid", _spec("stiff", "tsid-rigid", 3))]),
    ("figure11.png", "Stiff contacts, noisy (seed 0)", "force",
     [("TSID-Rigid (w_u = 10^-2.5)", _spec("stiff-noisy", "tsid-rigid", 3)),
      ("Adm-Ctrl", _spec("stiff-noisy", "adm-ctrl", 0))]),
]  # fmt: skip


def make_figures(out_dir: str | Path, points: list[Point]) -> tuple[list[Path], list[str]]:
    """Draw every figure whose data is in ``out_dir``; returns (written paths, missing figures)."""
    out_dir = Path(out_dir)
    fig_dir = out_dir / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    written, missing = [], []
    cells = {p.scenario for p in points}
    if set(FIGURE6_CELLS) <= cells:
        written.append(figure6(points, fig_dir / "figure6.png"))
    else:
        missing.append("figure6.png (needs all six cells)")
    if {FIGURE8_CELL, "soft-noisy"} <= cells:
        written.append(figure8(points, fig_dir / "figure8.png"))
    else:
        missing.append("figure8.png (needs soft-noisy-no-coulomb)")
    for name, title, kind, cases in TRAJECTORY_FIGURES:
        absent = [spec.run_id for _, spec in cases if not cache_path(out_dir, spec).exists()]
        if absent:
            missing.append(f"{name} (runs not in the results: {', '.join(absent)})")
            continue
        if kind == "com":
            written.append(_com_panels(out_dir, cases, fig_dir / name, title))
        else:
            written.append(_force_panels(out_dir, cases, fig_dir / name, title, desired=kind == "force-desired"))
    return written, missing
