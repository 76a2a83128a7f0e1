"""``viscobal reproduce``: rerun the paper's whole comparison, then draw and report it."""

from __future__ import annotations

import importlib.util
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from eval.analysis import aggregate
from eval.figures import TRAJECTORY_FIGURES, make_figures
from eval.grid import DEFAULT_SEEDS, build_agent_grid, build_grid
from eval.report import plural, write_report
from eval.runner import Interrupted, Sweep, atomic_write, discard_invalid, run_grid
from eval.sensitivity import run_sensitivity, sensitivity_lines
from viscobal_env.errors import ConfigError


def check_writable(out: Path) -> None:
    """Create ``out`` and ``out/runs`` and write and remove a probe file in each.

    Raises:
        ConfigError: naming ``--out``, the directory and the OS error.
    """
    for directory in (out, out / "runs"):
        try:
            directory.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=directory, prefix=".viscobal-probe-") as probe:
                probe.write(b"probe")
                probe.flush()
        except OSError as exc:
            raise ConfigError(
                f"--out must be a directory that can be created and written; {directory} is not: {exc}"
            ) from exc


def provenance(sweep: Sweep, wall: float, backend: str) -> str:
    """The report's sentence on how many runs this invocation executed and how many came from the cache."""
    total = sweep.executed + sweep.reused
    where = f"{wall:.1f} s, {backend} backend"
    if sweep.reused == 0:
        text = f"This invocation executed all {total} runs ({where}); none came from the cache."
    elif sweep.executed == 0:
        text = f"This invocation executed no run ({where}); all {total} came from the cache."
    else:
        text = f"This invocation executed {sweep.executed} of the {total} runs ({where}); "
        text += f"the other {sweep.reused} came from the cache."
    n_invalid = sum(sweep.invalid.values())
    if n_invalid:
        reasons = ", ".join(f"{n} {reason}" for reason, n in sorted(sweep.invalid.items()))
        text += f" It recomputed {plural(n_invalid, 'invalid cache entry', 'invalid cache entries')} ({reasons})."
    return text


def find_agents(root: str | Path | None = None) -> list[tuple[str, int, Path]]:
    """The trained agents to score: ``agents.loader.shipped_agents(root)`` (default the shipped ones).

    Raises:
        ConfigError: the RL extra is not installed, or there is no agent under ``root``.
    """
    from agents.loader import SHIPPED_DIR, shipped_agents

    if importlib.util.find_spec("stable_baselines3") is None:
        raise ConfigError('--agents needs Stable-Baselines3 to load the agents: pip install -e ".[rl]"')
    root = Path(root) if root is not None else SHIPPED_DIR
    found = shipped_agents(root)
    if not found:
        raise ConfigError(
            f"--agents: no trained agent under {root} (expected <algorithm>/seed-<n>/ with model.zip and card.json)"
        )
    return found


def reproduce(
    out: str | Path = "results",
    *,
    quick: bool = False,
    seeds: int = len(DEFAULT_SEEDS),
    jobs: int | None = None,
    backend: str = "local",
    address: str | None = None,
    progress: bool = True,
    sensitivity: bool = False,
    gain_scale: float = 1.0,
    agents: bool = False,
    agents_root: str | Path | None = None,
    generalisation: bool = False,
) -> dict:
    """Run the grid (valid cached runs are reused), then write results.csv, figures/ and REPORT.md.

    ``out`` is checked for writability before any run starts. Cache entries that a figure would
    read but the grid does not contain (runs of the full grid, in quick mode) are removed when
    invalid, so the figure is reported missing instead of drawn from stale data. With
    ``sensitivity``, also run ``eval.sensitivity`` (TSID-Rigid on soft and medium ground for each
    model-parameter variant) and add it to the report; an existing ``sensitivity.json`` in ``out``
    is reported either way. ``gain_scale`` multiplies every gain (``RunSpec.gain_scale``): a
    probe that no verdict hinges on rounding; ``seeds`` noise seeds per noisy point. With
    ``agents``, every trained agent under ``agents_root`` (default ``agents/trained/``) also runs
    the grid's cells with the same noise seeds (``eval.grid.build_agent_grid``), into the same
    results, Figure 6 and a report section of their own, and their learning curves are drawn
    from the training logs shipped with them (``figures/learning_curves_<algorithm>.png``).
    With ``generalisation``, also run the stiffness sweep of ``eval.generalisation`` (every
    controller at its best gain set, the controllers with a mismatched nominal stiffness, and the
    agents when ``agents``; ``seeds`` noise seeds capped at its default of 10) into ``out`` and add
    its section to the report.

    Returns:
        {"runs": number of runs, "new_runs": runs executed now, "reused": valid cache entries
        reused, "invalid": invalid cache entries recomputed, per reason, "wall_s": seconds,
        "backend", "jobs", "agent_runs": runs of learned agents (included in "runs"), "report":
        path, "figures": written figure paths, "missing": figures without data}.

    Raises:
        ConfigError: ``out`` cannot be created or written, a bad backend argument, an unreachable
            ``address``, or ``agents`` without Stable-Baselines3 or without any trained agent.
        SystemExit: SIGINT or SIGTERM stopped the sweep (code 128 + signal number), after a
            one-line note on stderr; finished runs stay cached for the next invocation.
    """
    out = Path(out)
    check_writable(out)
    found = find_agents(agents_root) if agents else []
    specs = build_grid(tuple(range(seeds)), quick=quick, gain_scale=gain_scale)
    n_controller_runs = len(specs)
    if agents:
        specs = [*specs, *build_agent_grid(found, tuple(range(seeds)), quick=quick)]
    t0 = time.perf_counter()
    try:
        sweep = run_grid(specs, out, jobs=jobs, backend=backend, address=address, progress=progress)
    except Interrupted as exc:
        print(
            f"viscobal reproduce: stopped by {exc}; finished runs are cached in {out / 'runs'}, rerun to resume",
            file=sys.stderr,
        )
        raise SystemExit(128 + exc.signum) from None
    wall = time.perf_counter() - t0
    grid = set(specs)
    for _, _, _, cases in TRAJECTORY_FIGURES:
        for _, spec in cases:
            if spec not in grid:
                discard_invalid(out, spec)
    points = aggregate(sweep.rows)
    figures, missing = make_figures(out, points)
    if agents:
        from eval.learning_curves import plot_shipped_learning_curves

        figures += plot_shipped_learning_curves(out / "figures", found)
    sweep_lines = None
    if generalisation:
        from eval import generalisation as stiffness_sweep

        seeds_swept = min(seeds, stiffness_sweep.DEFAULT_SEEDS)
        swept = stiffness_sweep.generalise(
            out, seeds=seeds_swept, jobs=jobs or os.cpu_count() or 1, agents=found, progress=progress
        )
        figures += swept["figures"]
        sweep_lines = stiffness_sweep.report_lines(swept["rows"])
    timing = {
        "runs": len(specs),
        "new_runs": sweep.executed,
        "reused": sweep.reused,
        "invalid": sweep.invalid,
        "wall_s": wall,
        "backend": backend,
        "jobs": jobs,
        "agent_runs": len(specs) - n_controller_runs,
    }
    atomic_write(out / "timing.json", lambda fh: fh.write((json.dumps(timing, indent=2) + "\n").encode()))
    subset = "quick subset: gain sets 0, 3, 6, one seed" if quick else f"{seeds} seeds per noisy cell"
    header = [
        f"{len(specs)} runs ({subset}), "
        f"6 s each from the paper's initial state; results in `results.csv`, per-run logs in `runs/`.",
        provenance(sweep, wall, backend),
    ]
    if agents:
        names = ", ".join(f"{algorithm} seed {seed}" for algorithm, seed, _ in found)
        header.insert(
            1,
            f"Of these, {len(specs) - n_controller_runs} are runs of {plural(len(found), 'learned agent')} "
            f"({names}; `policy_kind` = agent in `results.csv`, `gain_index` = the training seed).",
        )
    table = run_sensitivity(out, jobs=jobs) if sensitivity else None
    if table is None and (out / "sensitivity.json").exists():
        table = json.loads((out / "sensitivity.json").read_text())
    report = write_report(
        out / "REPORT.md", points, figures=[str(f) for f in figures], missing=missing, header=header,
        sensitivity=sensitivity_lines(table) if table else None, generalisation=sweep_lines,
    )  # fmt: skip
    return {**timing, "report": report, "figures": figures, "missing": missing}
