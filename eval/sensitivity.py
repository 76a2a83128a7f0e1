"""Sensitivity of the stability counts to the model parameters that are not public.

The HRP-2 link inertias and COM positions are proposals (docs/model.md §1.4). Each variant
below changes one of them (keeping the total mass; the leg-COM variants keep the CoM height at
about 0.53 m, 4.15264 a + 3.49524 b = 0.929); the simulator and the controller both use the
variant, since the study assumes a perfect model. For each variant the stable gain sets of
the given controllers are counted on the given noiseless cells.
"""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

from controllers.registry import gain_sets, make_controller
from eval.episode import run_episode
from eval.metrics import score_run
from eval.runner import atomic_write, process_pool
from viscobal_env.config import CONTROL_PERIOD
from viscobal_env.model import BipedModel
from viscobal_env.robot import BipedParams
from viscobal_env.scenarios import scenario
from viscobal_env.sim import Simulator

#: Variant name -> BipedParams field overrides.
VARIANTS: dict[str, dict[str, float]] = {
    "proposal (docs/model.md §1.4)": {},
    "base inertia 0.9 kg m^2": {"base_inertia": 0.9},
    "base inertia 1.4 kg m^2": {"base_inertia": 1.4},
    "upper-body COM 2 cm forward (+y)": {"base_com_y": 0.02},
    "knee lateral offset 0.035 m": {"knee_y": 0.035},
    "thigh COM 0.15 m, shank COM 0.087 m deep": {"thigh_com_z": -0.15, "shank_com_z": -0.0874},
    "thigh COM 0.09 m, shank COM 0.159 m deep": {"thigh_com_z": -0.09, "shank_com_z": -0.1588},
}


def _run(args) -> tuple[str, str, str, int, bool]:
    variant, cell, controller, gain_index = args
    params = replace(BipedParams(), **VARIANTS[variant])
    sc = scenario(cell)
    sim = Simulator(sc.sim_config(), model=BipedModel(params))
    ctrl = make_controller(controller, gain_index=gain_index, alpha=sc.alpha, model=sim.model)
    traj = run_episode(sim, ctrl, 6.0)
    n = traj.n_steps
    scores = score_run(
        traj.signals["com"][:n], traj.signals["com_jerk"][:n], ctrl.com_ref, CONTROL_PERIOD, traj.outcome == "completed"
    )
    return variant, cell, controller, gain_index, scores.stable


def run_sensitivity(out_dir: str | Path, *, cells=("soft", "medium"), controllers=("tsid-rigid",), jobs=None) -> dict:
    """Stable gain sets per variant x cell x controller; also written to ``sensitivity.json``."""
    tasks = [
        (variant, cell, ctrl, i)
        for variant in VARIANTS
        for cell in cells
        for ctrl in controllers
        for i in range(len(gain_sets(ctrl, scenario(cell).alpha)))
    ]
    with process_pool(jobs or os.cpu_count() or 1) as pool:
        results = list(pool.map(_run, tasks))
    table: dict = {}
    for variant, cell, ctrl, gain_index, stable in results:
        entry = table.setdefault(variant, {}).setdefault(cell, {}).setdefault(ctrl, {"stable": [], "unstable": []})
        entry["stable" if stable else "unstable"].append(gain_index)
    path = Path(out_dir) / "sensitivity.json"
    atomic_write(path, lambda fh: fh.write((json.dumps(table, indent=2) + "\n").encode()))
    return table


def sensitivity_lines(table: dict) -> list[str]:
    """Markdown rows summarising ``run_sensitivity``'s table."""
    cells = sorted({c for v in table.values() for c in v})
    lines = ["| variant | " + " | ".join(f"{c}: stable sets" for c in cells) + " |", "|---|" + "---|" * len(cells)]
    for variant, by_cell in table.items():
        row = []
        for cell in cells:
            parts = [f"{ctrl} {len(e['stable'])}/{len(e['stable']) + len(e['unstable'])} {sorted(e['stable'])}"
                     for ctrl, e in by_cell.get(cell, {}).items()]  # fmt: skip
            row.append("; ".join(parts))
        lines.append(f"| {variant} | " + " | ".join(row) + " |")
    lines.append("")
    for cell in cells:
        ctrls = sorted({ctrl for by_cell in table.values() for ctrl in by_cell.get(cell, {})})
        for ctrl in ctrls:
            counts = [len(by_cell[cell][ctrl]["stable"]) for by_cell in table.values() if ctrl in by_cell.get(cell, {})]
            lines.append(
                f"- {ctrl} on {cell} ground: {min(counts)} to {max(counts)} stable gain sets across the variants, "
                "i.e. the count is not determined by the public data to better than this range."
            )
    return lines
