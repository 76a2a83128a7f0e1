"""REPORT.md: the reproduced stability table beside the paper's, Pareto fronts, deviations.

With learned agents in the results (``viscobal reproduce --agents``) it also has the section
"Learned agents vs the paper's controllers" and the Pareto fronts include the agents.
"""

from __future__ import annotations

import math
from pathlib import Path

from eval.analysis import (
    PAPER_STABILITY,
    STABILITY_RULE,
    Point,
    agent_summaries,
    best_controller,
    dominating_controllers,
    pareto_optimal,
    stability_table,
)
from eval.grid import (
    AGENT_KIND,
    CONTROLLER_KIND,
    CONTROLLER_LABELS,
    CONTROLLER_ORDER,
    FIGURE6_CELLS,
    FIGURE8_CELL,
    agent_label,
)
from eval.runner import atomic_write

#: Deviations investigated so far (evidence in README and the tests named here).
KNOWN_DEVIATIONS = [
    (
        "Where TSID-Rigid's count differs by one from the paper's, its failing sets fail by divergence "
        "(legs folding, knees running away), as the published runs crashed in quadprog; the boundary "
        "between stable and unstable gain sets depends on the inertial parameters that are not public "
        "(docs/model.md §1.4), see the sensitivity section below when present."
    ),
    (
        "TSID-Flex-K's snap costs on soft noiseless ground are 1.7-4.8x its linear-model expectation "
        "(the state costs agree within 2 %): the contact damping B adds -B p'' to the force derivative "
        "the controller models, so the jump of the commanded snap at t = 0 becomes a one-sample snap "
        "impulse (test_flex_k_costs_follow_the_linear_model_on_soft_ground; with B = 0 both costs agree "
        "within 7 %)."
    ),
]


def plural(n: int, noun: str, nouns: str | None = None) -> str:
    """``n`` and the noun, singular for 1: ``plural(2, "count")`` is "2 counts"."""
    return f"{n} {noun if n == 1 else (nouns or noun + 's')}"


def point_label(p: Point) -> str:
    """A point's name: "TSID-Adm #6" (controller, gain set) or "PPO seed 0" (agent, training seed)."""
    if p.kind == AGENT_KIND:
        return f"{agent_label(p.controller)} seed {p.gain_index}"
    return f"{CONTROLLER_LABELS[p.controller]} #{p.gain_index}"


def paper_sets(controller: str) -> int:
    """How many gain sets the paper's counts are out of: 7, or 1 for Adm-Ctrl."""
    return 1 if controller == "adm-ctrl" else 7


def _stability_rows(points: list[Point]) -> tuple[list[str], list[str]]:
    """The stability table's lines and the summary lines of the deviations section.

    A count is compared with the paper's (✓/✗) only when it is over all the gain sets the
    paper's count is over; a count over a subset (quick mode) says "subset: not compared", and
    the summary says how many counts were compared and how many were not.
    """
    table = stability_table(points)
    lines = [
        "| cell | " + " | ".join(CONTROLLER_LABELS[c] for c in CONTROLLER_ORDER) + " |",
        "|---|" + "---|" * len(CONTROLLER_ORDER),
    ]
    mismatches, compared, subsets = [], 0, 0
    for cell in list(FIGURE6_CELLS) + [FIGURE8_CELL]:
        cells = []
        for ctrl in CONTROLLER_ORDER:
            entry = table.get((cell, ctrl))
            if entry is None:
                cells.append("–")
                continue
            paper = PAPER_STABILITY.get((cell, ctrl))
            text = f"{entry['stable']}/{entry['sets']}"
            if entry["some_seed"] != entry["stable"]:
                text += f" ({entry['some_seed']} for some seed)"
            if paper is not None and entry["sets"] != paper_sets(ctrl):
                subsets += 1
                text += f" · paper {paper.text} (subset: not compared)"
            elif paper is not None:
                compared += 1
                ok = paper.agrees(entry["stable"])
                text += f" · paper {paper.text} {'✓' if ok else '✗'}"
                if not ok:
                    mismatches.append(
                        f"{cell} / {CONTROLLER_LABELS[ctrl]}: {entry['stable']} stable vs paper {paper.text}"
                    )
            cells.append(text)
        lines.append(f"| {cell} | " + " | ".join(cells) + " |")
    summary = [f"- Stability count differs: {m}." for m in mismatches]
    if compared and not mismatches:
        scope = f" among the {plural(compared, 'count')} compared" if subsets else ""
        summary.append(f"- No stability count differs{scope}.")
    if subsets:
        summary.append(
            f"- Not compared with the paper: {plural(subsets, 'count')} over a subset of the gain sets (quick mode)."
        )
    return lines, summary


def _seed_rows(points: list[Point]) -> list[str]:
    """Per noisy cell and controller, every gain set's stable seeds with their interval."""
    lines = ["| cell | controller | per gain set: stable seeds [95 % interval] |", "|---|---|---|"]
    for cell in list(FIGURE6_CELLS) + [FIGURE8_CELL]:
        for ctrl in CONTROLLER_ORDER:
            sets = sorted(
                (p for p in points if p.scenario == cell and p.controller == ctrl), key=lambda p: p.gain_index
            )
            if not sets or sets[0].seeds == 1:
                continue
            parts = []
            for p in sets:
                low, high = p.stable_interval
                text = f"#{p.gain_index} {p.stable_seeds}/{p.seeds} [{low:.2f}, {high:.2f}]"
                parts.append(f"**{text}**" if p.stable else text)
            lines.append(f"| {cell} | {CONTROLLER_LABELS[ctrl]} | {' · '.join(parts)} |")
    return lines


def _figure8_lines(points: list[Point]) -> list[str]:
    table = stability_table(points)
    with_c, without_c = table.get(("soft-noisy", "tsid-rigid")), table.get((FIGURE8_CELL, "tsid-rigid"))
    if with_c is None or without_c is None:
        return ["Figure 8 cell not run."]
    mark = "✓" if without_c["stable"] < with_c["stable"] else "✗"
    lines = [
        f"- TSID-Rigid stable sets without / with Coulomb friction: {without_c['stable']} / {with_c['stable']} "
        f"(paper: fewer without, Coulomb 'helps stabilizing'): {mark}",
    ]
    for ctrl in ("tsid-adm", "tsid-flex-k"):
        pairs = {}
        for p in points:
            if p.controller == ctrl and p.scenario in ("soft-noisy", FIGURE8_CELL) and p.stable:
                pairs.setdefault(p.gain_index, {})[p.scenario] = p.snap_cost
        better = sum(1 for v in pairs.values() if len(v) == 2 and v[FIGURE8_CELL] < v["soft-noisy"])
        total = sum(1 for v in pairs.values() if len(v) == 2)
        lines.append(
            f"- {CONTROLLER_LABELS[ctrl]}: lower snap cost without Coulomb friction for {better} of {total} gain sets "
            "(paper: Coulomb friction causes most of their degradation)"
        )
    return lines


AGENT_DIFFERENCES = (
    "Two differences from the controllers' runs (eval/agent_episode.py): (1) the noise realisation of "
    "a seed differs: an agent's episode runs in its Gymnasium env, which draws the sensor noise from "
    "its own generator seeded with the seed number, so noise seed k of an agent and noise seed k of a "
    "controller are different draws of the same noise model; (2) the CoM reference c* of the state "
    "cost is the true CoM at the start, where a controller takes its first (noisy) measurement (the "
    "same in the noiseless cells)."
)


def _interval(stat: tuple[float, float, float], digits: str = ".3g") -> str:
    mean, low, high = stat
    if math.isnan(mean):
        return "–"
    if math.isnan(low):
        return f"{mean:{digits}} (one seed: no interval)"
    return f"{mean:{digits}} [{low:{digits}}, {high:{digits}}]"


def _ratio(agent: float, controller: float) -> str:
    return f"{agent / controller:.3g}x" if math.isfinite(agent) and controller > 0 else "–"


def _agent_goal_lines(summaries: list, optimal: set) -> list[str]:
    """Per algorithm, over the six Figure-6 cells: where every seed is stable and where a seed is on the front.

    For residual PPO (ungated and gated) this is the goal beyond the paper: stable in all six
    cells (20 noise seeds where noisy) and Pareto-optimal in at least four.
    """
    lines = ["Over the six Figure-6 cells:", ""]
    for algorithm in sorted({s.algorithm for s in summaries}):
        mine = [s for s in summaries if s.algorithm == algorithm and s.scenario in FIGURE6_CELLS]
        all_stable = [s.scenario for s in mine if len(s.stable_points) == len(s.points)]
        some_stable = [s.scenario for s in mine if s.stable_points and s.scenario not in all_stable]
        on_front = [
            s.scenario for s in mine if any((p.scenario, p.controller, p.gain_index) in optimal for p in s.points)
        ]
        text = (
            f"- **{agent_label(algorithm)}**: every training seed stable in {len(all_stable)} of {len(mine)} cells"
            f" ({', '.join(all_stable) or 'none'}), some of its seeds in {len(some_stable)} more"
            f" ({', '.join(some_stable) or 'none'}); a seed on the Pareto front in {len(on_front)} of {len(mine)}"
            f" ({', '.join(on_front) or 'none'})."
        )
        if algorithm.startswith("residual-ppo"):  # the ungated and the gated residual
            met = len(all_stable) == len(FIGURE6_CELLS) and len(on_front) >= 4
            text += " The goal beyond the paper (stable in all six cells and on the front in at least four) is " + (
                "met." if met else "not met."
            )
        lines.append(text)
    return lines


def agent_section(points: list[Point], optimal: set) -> list[str]:
    """The section "Learned agents vs the paper's controllers" (every agent point of ``points``)."""
    summaries = agent_summaries(points)
    cells = [c for c in (*FIGURE6_CELLS, FIGURE8_CELL) if any(s.scenario == c for s in summaries)]
    order = {c: i for i, c in enumerate(cells)}
    summaries = sorted(summaries, key=lambda s: (order.get(s.scenario, len(order)), s.algorithm))
    lines = [
        "## Learned agents vs the paper's controllers",
        "",
        "Every trained agent (algorithm x training seed) ran the same cells with the same noise seed "
        "numbers as the controllers, 6 s from the paper's initial state, in the env it was trained in "
        "(its action mode and policy period), scored with the same state and snap costs over the 1 kHz "
        f"samples. A point is (cell, agent, training seed), counted stable by the same rule: {STABILITY_RULE}. "
        "Stable runs: over all training seeds x noise seeds, with the 95 % Wilson interval of the pooled "
        "fraction; seeds stable: training seeds counted stable by the rule. Costs: per training seed counted "
        "stable, the mean over its stable noise seeds (as for a controller's point); the table gives the "
        "mean over those seeds and a 95 % Student-t interval over the per-seed means (n - 1 degrees of "
        "freedom; with 3 seeds t = 4.30, so the interval is wide, and a lower bound below 0 is that of the "
        "symmetric interval, not a cost). Best controller: the cell's stable "
        "controller point with the lowest state cost; agent / controller: the ratio of the agent's mean "
        "cost to that point's. Pareto-optimal: on the cell's front over controllers and agents together. "
        "Every training seed is listed in the second table, none dropped.",
        "",
        f"{AGENT_DIFFERENCES}",
        "",
        "| cell | agent | stable runs [95 % interval] | seeds stable | state cost [m] | snap cost [m/s^4] "
        "| Pareto-optimal seeds | best controller (state, snap) | agent / controller: state, snap |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        low, high = s.stable_interval
        front = [p.gain_index for p in s.points if (p.scenario, p.controller, p.gain_index) in optimal]
        best = best_controller(points, s.scenario)
        if best is None:
            best_text, ratios = "none stable", "–"
        else:
            best_text = f"{point_label(best)} ({best.state_cost:.3g} m, {best.snap_cost:.3g} m/s^4)"
            ratios = f"{_ratio(s.state_cost[0], best.state_cost)}, {_ratio(s.snap_cost[0], best.snap_cost)}"
        lines.append(
            f"| {s.scenario} | {agent_label(s.algorithm)} | {s.stable_runs}/{s.runs} [{low:.2f}, {high:.2f}] "
            f"| {len(s.stable_points)}/{len(s.points)} | {_interval(s.state_cost)} | {_interval(s.snap_cost)} "
            f"| {', '.join(map(str, front)) or 'none'} | {best_text} | {ratios} |"
        )
    lines += ["", *_agent_goal_lines(summaries, optimal)]
    lines += [
        "",
        "Per training seed: stable noise seeds, the seed's costs (when counted stable), Pareto membership "
        "and the stable controller points that have both a lower state and a lower snap cost.",
        "",
        "| cell | agent | stable runs | state cost [m] | snap cost [m/s^4] | Pareto-optimal | dominated by |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in summaries:
        n_controllers = sum(1 for p in points if p.scenario == s.scenario and p.kind == CONTROLLER_KIND and p.stable)
        for p in s.points:
            if p.stable:
                costs = f"{p.state_cost:.3g} | {p.snap_cost:.3g}"
                dominating = dominating_controllers(points, p)
                names = ", ".join(point_label(d) for d in dominating[:4]) + (", ..." if len(dominating) > 4 else "")
                dominated = f"{len(dominating)} of {n_controllers} stable controller points" + (
                    f" ({names})" if dominating else ""
                )
                member = "yes" if (p.scenario, p.controller, p.gain_index) in optimal else "no"
            else:
                costs, dominated, member = "– (not counted stable) | –", "–", "no"
            lines.append(
                f"| {p.scenario} | {point_label(p)} | {p.stable_seeds}/{p.seeds} | {costs} | {member} | {dominated} |"
            )
    return lines


def write_report(
    path: str | Path, points: list[Point], *, figures: list[str], missing: list[str], header: list[str],
    sensitivity: list[str] | None = None, generalisation: list[str] | None = None,
) -> Path:  # fmt: skip
    """Write REPORT.md next to the results (``generalisation``: the lines of that sweep's section)."""
    stability, summary = _stability_rows(points)
    optimal = pareto_optimal(points)
    lines = ["# viscobal reproduction of Flayols et al. (2021), Figure 6 and Tests A-D", "", *header, ""]
    lines += [
        "## Stable gain sets per cell",
        "",
        f"A run is stable when it completes with finite logs and a state cost <= 0.07 m. Counting rule: "
        f'{STABILITY_RULE}. "(k for some seed)" counts the sets stable for at least one seed. ✓/✗ '
        "compare with the paper's statement (docs/model.md §7), which counts all 7 gain sets "
        "(Adm-Ctrl: 1); a count over a subset of them (quick mode) is not compared.",
        "",
        *stability,
        "",
        "## Stable seeds per gain set (noisy cells)",
        "",
        "Stable seeds / seeds and the 95 % Wilson interval of the stable fraction, per gain set "
        "(0 = largest w_u); bold = counted stable.",
        "",
        *_seed_rows(points),
        "",
        "## Pareto-optimal points per cell",
        "",
    ]
    for cell in list(FIGURE6_CELLS) + [FIGURE8_CELL]:
        members = sorted(
            (p for p in points if (p.scenario, p.controller, p.gain_index) in optimal), key=lambda p: p.state_cost
        )
        members = [p for p in members if p.scenario == cell]
        if not members:
            continue
        text = ", ".join(point_label(p) for p in members)
        lines.append(f"- **{cell}** ({len(members)}): {text}")
    controllers_only = [p for p in points if p.kind == CONTROLLER_KIND]
    controller_front = pareto_optimal(controllers_only) if len(controllers_only) < len(points) else optimal
    medium_noisy = [
        p
        for p in controllers_only
        if p.scenario == "medium-noisy" and (p.scenario, p.controller, p.gain_index) in controller_front
    ]
    if medium_noisy:
        counts = {c: sum(p.controller == c for p in medium_noisy) for c in CONTROLLER_ORDER}
        text = ", ".join(f"{n} {CONTROLLER_LABELS[c]}" for c, n in counts.items() if n)
        table = stability_table(points)
        full = all(e["sets"] == paper_sets(ctrl) for (cell, ctrl), e in table.items() if cell == "medium-noisy")
        note = "" if full else " (a front over a subset of the gain sets: not compared)"
        if controller_front is not optimal:
            note += " (the front of the controllers alone)"
        lines += ["", f"Paper, medium noisy: 7 Pareto-optimal points, 4 TSID-Rigid + 3 TSID-Adm; here: {text}{note}."]
    lines += ["", "## Figure 8: soft noisy ground without Coulomb friction", "", *_figure8_lines(points), ""]
    if any(p.kind == AGENT_KIND for p in points):
        lines += agent_section(points, optimal) + [""]
    lines += ["## Deviations from the paper", ""]
    lines += summary
    lines += [f"- {d}" for d in KNOWN_DEVIATIONS]
    if sensitivity:
        lines += ["", "## Sensitivity to the proposed model parameters", "", *sensitivity]
    if generalisation:
        lines += ["", *generalisation]
    lines += ["", "## Figures", ""] + [f"- [{Path(f).name}](figures/{Path(f).name})" for f in figures]
    if missing:
        lines += ["", "Not drawn (their runs are not in these results):", ""] + [f"- {m}" for m in missing]
    text = "\n".join(lines) + "\n"
    atomic_write(Path(path), lambda fh: fh.write(text.encode()))
    return Path(path)
