"""From result rows to the paper's comparison: per-point aggregates, Pareto fronts, stability table.

A *point* is one controller at one gain set in one cell (scenario). Noiseless cells have one
run per point; noisy cells one run per noise seed (20 by default). ``stable_seeds`` says for how
many seeds it was stable, ``stable_interval`` gives the 95 % Wilson score interval of that
fraction. The counting rule (``STABILITY_RULE``): a point is stable when at least 3/4 of its
seeds are (its one run for a noiseless point; 15 of 20 by default). With 20 seeds 15/20 is also
the smallest count whose 95 % interval lies above 1/2. Counting "stable for every seed" instead
would let one seed -- one rounding-sensitive trajectory -- flip a cell. The costs of a stable point
are the means over its stable seeds (with their standard deviations). Pareto optimality (docs/model.md
§6.5): a stable point is optimal unless another stable point of any controller in the same
cell has both a strictly lower state cost and a strictly lower snap cost.

Learned agents (rows with ``policy_kind`` "agent") aggregate the same way: a point is one agent
(algorithm x training seed, ``gain_index`` holding the training seed) in one cell, counted stable
by the same rule over its noise seeds, and the Pareto fronts include them. The stability table
(the paper's comparison) counts the controllers only. ``agent_summaries`` sums an algorithm's
points up over its training seeds: the stable fraction over all its runs, how many seeds the
rule counts stable, and each cost's mean over those seeds with a 95 % Student-t interval over
the per-seed means.
"""

from __future__ import annotations

import math
from collections import defaultdict
from dataclasses import dataclass

import numpy as np
import scipy.stats

from eval.grid import AGENT_KIND, CONTROLLER_KIND, CONTROLLER_ORDER

#: How a point's runs become a verdict (module docstring), as the report states it.
STABILITY_RULE = (
    "a point is stable when at least 3/4 of its seeds are stable (its one run for a noiseless point, "
    "15 of 20 for a noisy one)"
)
STABLE_SHARE = 0.75
_Z95 = 1.959963984540054  # two-sided 95 % normal quantile


def wilson_interval(successes: int, trials: int) -> tuple[float, float]:
    """95 % Wilson score interval of a binomial proportion (0, 1 for no trials)."""
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    z2 = _Z95 * _Z95
    centre = (p + z2 / (2 * trials)) / (1 + z2 / trials)
    half = _Z95 * math.sqrt(p * (1 - p) / trials + z2 / (4 * trials * trials)) / (1 + z2 / trials)
    return max(0.0, centre - half), min(1.0, centre + half)


def counts_as_stable(stable_seeds: int, seeds: int) -> bool:
    """``STABILITY_RULE``: at least ``STABLE_SHARE`` of the seeds stable."""
    return seeds > 0 and stable_seeds >= math.ceil(STABLE_SHARE * seeds)


@dataclass(frozen=True)
class Point:
    """One controller x gain set in one cell, aggregated over seeds."""

    scenario: str
    controller: str
    gain_index: int
    w_u: float
    seeds: int
    stable_seeds: int
    state_cost: float  # mean over the stable seeds [m] (NaN unless the point is stable)
    snap_cost: float  # mean over seeds [m/s^4]
    state_cost_std: float
    snap_cost_std: float
    peak_jerk: float  # mean over seeds [m/s^3]
    kind: str = CONTROLLER_KIND  # "controller" or "agent" (then controller = algorithm, gain_index = training seed)

    @property
    def stable_interval(self) -> tuple[float, float]:
        """95 % Wilson interval of the stable fraction of the seeds."""
        return wilson_interval(self.stable_seeds, self.seeds)

    @property
    def stable(self) -> bool:
        """The verdict of ``STABILITY_RULE``."""
        return counts_as_stable(self.stable_seeds, self.seeds)


def aggregate(rows) -> list[Point]:
    """Points of every (scenario, controller, gain set) in ``rows``, in first-seen order.

    An agent's rows (``policy_kind`` "agent") give one point per (scenario, algorithm, training seed).
    """
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for row in rows:
        groups[(row["scenario"], row["controller"], row["gain_index"])].append(row)
    points = []
    for (scn, ctrl, gain), runs in groups.items():
        stable = [r for r in runs if r["stable"]]
        verdict = counts_as_stable(len(stable), len(runs))

        def stat(key, fn, runs=stable, ok=verdict):
            return float(fn([r[key] for r in runs])) if ok else float("nan")

        points.append(
            Point(
                scenario=scn,
                controller=ctrl,
                gain_index=gain,
                w_u=float(runs[0]["w_u"]),
                seeds=len(runs),
                stable_seeds=len(stable),
                state_cost=stat("state_cost", np.mean),
                snap_cost=stat("snap_cost", np.mean),
                state_cost_std=stat("state_cost", np.std),
                snap_cost_std=stat("snap_cost", np.std),
                peak_jerk=stat("peak_jerk", np.mean),
                kind=runs[0].get("policy_kind", CONTROLLER_KIND),
            )
        )
    return points


def pareto_optimal(points: list[Point]) -> set[tuple[str, str, int]]:
    """Keys (scenario, controller, gain_index) of the Pareto-optimal points, per cell."""
    optimal = set()
    by_cell: dict[str, list[Point]] = defaultdict(list)
    for p in points:
        if p.stable:
            by_cell[p.scenario].append(p)
    for cell_points in by_cell.values():
        for p in cell_points:
            dominated = any(
                o.state_cost < p.state_cost and o.snap_cost < p.snap_cost for o in cell_points if o is not p
            )
            if not dominated:
                optimal.add((p.scenario, p.controller, p.gain_index))
    return optimal


@dataclass(frozen=True)
class PaperCount:
    """The paper's statement about a cell x controller, as a range of stable gain sets."""

    text: str
    low: int
    high: int

    def agrees(self, count: int) -> bool:
        """Whether a measured count of stable gain sets is consistent with the statement."""
        return self.low <= count <= self.high


def _pc(text, low, high=None):
    return PaperCount(text, low, low if high is None else high)


#: docs/model.md §7, read as ranges of stable gain sets (out of 7, Adm-Ctrl out of 1).
PAPER_STABILITY: dict[tuple[str, str], PaperCount] = {
    ("soft", "tsid-rigid"): _pc("1/7", 1),
    ("soft", "adm-ctrl"): _pc("1/1", 1),
    ("soft", "tsid-adm"): _pc("7/7 (implied)", 7),
    ("soft", "tsid-flex-k"): _pc("7/7 (implied)", 7),
    ("medium", "tsid-rigid"): _pc("5/7", 5),
    ("medium", "adm-ctrl"): _pc("1/1", 1),
    ("medium", "tsid-adm"): _pc("good (7/7)", 7),
    ("medium", "tsid-flex-k"): _pc("good (7/7)", 7),
    ("stiff", "tsid-rigid"): _pc("7/7", 7),
    ("stiff", "adm-ctrl"): _pc("1/1", 1),
    ("stiff", "tsid-adm"): _pc("3/7 (4 unstable)", 3),
    ("stiff", "tsid-flex-k"): _pc("5/7 (2 unstable)", 5),
    ("soft-noisy", "tsid-rigid"): _pc("3/7", 3),
    ("soft-noisy", "adm-ctrl"): _pc("1/1", 1),
    ("soft-noisy", "tsid-adm"): _pc("stable, count not given (>= 5)", 5, 7),
    ("soft-noisy", "tsid-flex-k"): _pc("stable, count not given (>= 5)", 5, 7),
    ("medium-noisy", "tsid-rigid"): _pc("most (4-7)", 4, 7),
    ("medium-noisy", "adm-ctrl"): _pc("1/1", 1),
    ("medium-noisy", "tsid-adm"): _pc("unstable for low gains (1-6)", 1, 6),
    ("medium-noisy", "tsid-flex-k"): _pc("0/7", 0),
    ("stiff-noisy", "tsid-rigid"): _pc("stable (6-7)", 6, 7),
    ("stiff-noisy", "adm-ctrl"): _pc("1/1", 1),
    ("stiff-noisy", "tsid-adm"): _pc("0/7", 0),
    ("stiff-noisy", "tsid-flex-k"): _pc("0/7", 0),
}
#: Figure 8 is relative: without Coulomb friction TSID-Rigid has fewer stable sets than with it,
#: and TSID-Adm / TSID-Flex-K do better (lower snap); ``eval.report`` checks it against the
#: measured soft-noisy cell.


def stability_table(points: list[Point]) -> dict[tuple[str, str], dict]:
    """Per (cell, controller): stable sets (all seeds), sets stable for some seed, total sets.

    Controllers only: agent points are left out (``agent_summaries`` sums them up).
    """
    table: dict[tuple[str, str], dict] = {}
    for p in points:
        if p.kind != CONTROLLER_KIND:
            continue
        entry = table.setdefault((p.scenario, p.controller), {"stable": 0, "some_seed": 0, "sets": 0, "unstable": []})
        entry["sets"] += 1
        entry["stable"] += p.stable
        entry["some_seed"] += p.stable_seeds > 0
        if not p.stable:
            entry["unstable"].append(p.gain_index)
    return table


def controller_rank(name: str) -> int:
    """Display order of the controllers (the paper's four only)."""
    return CONTROLLER_ORDER.index(name)


def t_interval(values) -> tuple[float, float, float]:
    """(mean, low, high): the 95 % Student-t interval of the mean of ``values`` (NaN bounds for < 2 values)."""
    values = np.asarray(list(values), dtype=float)
    if len(values) == 0:
        return math.nan, math.nan, math.nan
    mean = float(values.mean())
    if len(values) < 2:
        return mean, math.nan, math.nan
    half = float(scipy.stats.t.ppf(0.975, len(values) - 1) * values.std(ddof=1) / math.sqrt(len(values)))
    return mean, mean - half, mean + half


@dataclass(frozen=True)
class AgentSummary:
    """One algorithm in one cell, over its training seeds (``agent_summaries``)."""

    scenario: str
    algorithm: str
    points: tuple[Point, ...]  # one per training seed, in seed order
    stable_runs: int  # stable runs over every training seed x noise seed
    runs: int
    state_cost: tuple[float, float, float]  # [m] (mean, low, high) over the seeds counted stable
    snap_cost: tuple[float, float, float]  # [m/s^4] likewise

    @property
    def stable_points(self) -> list[Point]:
        """The training seeds counted stable by ``STABILITY_RULE``."""
        return [p for p in self.points if p.stable]

    @property
    def stable_interval(self) -> tuple[float, float]:
        """95 % Wilson interval of the stable fraction over all runs (seeds x noise seeds pooled)."""
        return wilson_interval(self.stable_runs, self.runs)


def agent_summaries(points: list[Point]) -> list[AgentSummary]:
    """Per (cell, algorithm) of the agent points, in first-seen order; every training seed is kept.

    The cost intervals are over the per-seed mean costs of the seeds counted stable (a seed's cost
    is the mean over its stable noise seeds, as for a controller's point), so with few seeds they
    are wide; fewer than two such seeds give NaN bounds.
    """
    groups: dict[tuple[str, str], list[Point]] = defaultdict(list)
    for p in points:
        if p.kind == AGENT_KIND:
            groups[(p.scenario, p.controller)].append(p)
    out = []
    for (cell, algorithm), seeds in groups.items():
        seeds = sorted(seeds, key=lambda p: p.gain_index)
        stable = [p for p in seeds if p.stable]
        out.append(
            AgentSummary(
                scenario=cell,
                algorithm=algorithm,
                points=tuple(seeds),
                stable_runs=sum(p.stable_seeds for p in seeds),
                runs=sum(p.seeds for p in seeds),
                state_cost=t_interval(p.state_cost for p in stable),
                snap_cost=t_interval(p.snap_cost for p in stable),
            )
        )
    return out


def best_controller(points: list[Point], cell: str) -> Point | None:
    """The cell's stable controller point with the lowest state cost (None if none is stable)."""
    stable = [p for p in points if p.scenario == cell and p.kind == CONTROLLER_KIND and p.stable]
    return min(stable, key=lambda p: p.state_cost) if stable else None


def dominating_controllers(points: list[Point], agent: Point) -> list[Point]:
    """The cell's stable controller points with both a strictly lower state and snap cost than ``agent``."""
    return [
        p
        for p in points
        if p.scenario == agent.scenario and p.kind == CONTROLLER_KIND and p.stable
        and p.state_cost < agent.state_cost and p.snap_cost < agent.snap_cost
    ]  # fmt: skip
