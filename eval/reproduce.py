"""``viscobal reproduce``: rerun the paper's whole comparison, then draw and report it."""

from __future__ import annotations

import json
import time
from pathlib import Path

from eval.analysis import aggregate
from eval.figures import make_figures
from eval.grid import DEFAULT_SEEDS, build_grid
from eval.report import write_report
from eval.runner import atomic_write, run_grid
from eval.sensitivity import run_sensitivity, sensitivity_lines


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
) -> dict:
    """Run the grid (cached runs are skipped), then write results.csv, figures/ and REPORT.md.

    With ``sensitivity``, also run ``eval.sensitivity`` (TSID-Rigid on soft and medium ground
    for each model-parameter variant) and add it to the report; an existing
    ``sensitivity.json`` in ``out`` is reported either way.

    Returns:
        {"runs": number of runs, "new_runs": runs executed now, "wall_s": seconds, "report": path,
        "figures": written figure paths, "missing": figures without data}.
    """
    out = Path(out)
    specs = build_grid(tuple(range(seeds)), quick=quick)
    cached_before = sum((out / "runs" / f"{s.run_id}.npz").exists() for s in specs)
    t0 = time.perf_counter()
    rows = run_grid(specs, out, jobs=jobs, backend=backend, address=address, progress=progress)
    wall = time.perf_counter() - t0
    points = aggregate(rows)
    figures, missing = make_figures(out, points)
    timing = {
        "runs": len(specs),
        "new_runs": len(specs) - cached_before,
        "wall_s": wall,
        "backend": backend,
        "jobs": jobs,
    }
    atomic_write(out / "timing.json", lambda fh: fh.write((json.dumps(timing, indent=2) + "\n").encode()))
    subset = "quick subset: gain sets 0, 3, 6, one seed" if quick else f"{seeds} seeds per noisy cell"
    header = [
        f"{len(specs)} runs ({subset}), "
        f"6 s each from the paper's initial state; results in `results.csv`, per-run logs in `runs/`.",
        f"This invocation executed {timing['new_runs']} runs in {wall:.1f} s ({backend} backend); "
        "the rest were cached.",
    ]
    table = run_sensitivity(out, jobs=jobs) if sensitivity else None
    if table is None and (out / "sensitivity.json").exists():
        table = json.loads((out / "sensitivity.json").read_text())
    report = write_report(
        out / "REPORT.md", points, figures=[str(f) for f in figures], missing=missing, header=header,
        sensitivity=sensitivity_lines(table) if table else None,
    )  # fmt: skip
    return {**timing, "report": report, "figures": figures, "missing": missing}
