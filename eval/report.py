"""REPORT.md: the reproduced stability table beside the paper's, Pareto fronts, deviations."""

from __future__ import annotations

from pathlib import Path

from eval.analysis import PAPER_STABILITY, STABILITY_RULE, Point, pareto_optimal, stability_table
from eval.grid import CONTROLLER_ORDER, FIGURE6_CELLS, FIGURE8_CELL
from eval.runner import atomic_write

LABELS = {"tsid-rigid": "TSID-Rigid", "adm-ctrl": "Adm-Ctrl", "tsid-adm": "TSID-Adm", "tsid-flex-k": "TSID-Flex-K"}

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
        "| cell | " + " | ".join(LABELS[c] for c in CONTROLLER_ORDER) + " |",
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
                    mismatches.append(f"{cell} / {LABELS[ctrl]}: {entry['stable']} stable vs paper {paper.text}")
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
            lines.append(f"| {cell} | {LABELS[ctrl]} | {' · '.join(parts)} |")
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
            f"- {LABELS[ctrl]}: lower snap cost without Coulomb friction for {better} of {total} gain sets "
            "(paper: Coulomb friction causes most of their degradation)"
        )
    return lines


def write_report(
    path: str | Path, points: list[Point], *, figures: list[str], missing: list[str], header: list[str],
    sensitivity: list[str] | None = None,
) -> Path:  # fmt: skip
    """Write REPORT.md next to the results."""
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
        text = ", ".join(f"{LABELS[p.controller]} #{p.gain_index}" for p in members)
        lines.append(f"- **{cell}** ({len(members)}): {text}")
    medium_noisy = [
        p for p in points if p.scenario == "medium-noisy" and (p.scenario, p.controller, p.gain_index) in optimal
    ]
    if medium_noisy:
        counts = {c: sum(p.controller == c for p in medium_noisy) for c in CONTROLLER_ORDER}
        text = ", ".join(f"{n} {LABELS[c]}" for c, n in counts.items() if n)
        table = stability_table(points)
        full = all(e["sets"] == paper_sets(ctrl) for (cell, ctrl), e in table.items() if cell == "medium-noisy")
        note = "" if full else " (a front over a subset of the gain sets: not compared)"
        lines += ["", f"Paper, medium noisy: 7 Pareto-optimal points, 4 TSID-Rigid + 3 TSID-Adm; here: {text}{note}."]
    lines += ["", "## Figure 8: soft noisy ground without Coulomb friction", "", *_figure8_lines(points), ""]
    lines += ["## Deviations from the paper", ""]
    lines += summary
    lines += [f"- {d}" for d in KNOWN_DEVIATIONS]
    if sensitivity:
        lines += ["", "## Sensitivity to the proposed model parameters", "", *sensitivity]
    lines += ["", "## Figures", ""] + [f"- [{Path(f).name}](figures/{Path(f).name})" for f in figures]
    if missing:
        lines += ["", "Not drawn (their runs are not in these results):", ""] + [f"- {m}" for m in missing]
    text = "\n".join(lines) + "\n"
    atomic_write(Path(path), lambda fh: fh.write(text.encode()))
    return Path(path)
