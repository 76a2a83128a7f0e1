"""Stiffness generalisation and mismatch, beyond the paper: every policy on grounds of 0.003 <= alpha <= 3.

Conditions. The ground stiffness multiplier alpha (K = alpha 2e5 N/m) takes the values of
``ALPHAS``, two of them outside the learned agents' training range [0.01, 1] (``TRAINING_RANGE``)
and three on the paper's grounds (0.01, 0.1, 1). Each alpha is run noiseless (exact state, no
torque filter, no joint Coulomb friction: one deterministic run, seed 0) and noisy (published
sensor noise + momentum EKF + 30 Hz torque filter + the published Coulomb friction, as the
paper's ``<ground>-noisy`` scenarios: ``Scenario(name, alpha, noisy=True, coulomb=True)``; one run
per noise seed 0 .. N-1, the same seeds for every policy). Episodes last 6 s from the study's
initial state.

Controllers. Each of the four runs at its best gain set (``BEST_GAIN_INDEX``), by this rule:
the gain set (index into the study's sets, ordered by w_u) counted stable in the most of the six
Figure-6 cells of the reproduced grid (``eval.analysis.counts_as_stable``: at least 3/4 of a noisy
cell's 20 seeds), ties broken by the lowest mean state cost over the noiseless Figure-6 cells it
is stable in. ``best_gain_index(rows)`` applies the rule to the rows of a ``viscobal reproduce``
``results.csv``; on the grid of docs/REPORT.md it gives

- TSID-Rigid #1 (w_u = 10^-1.83): stable in 6 of 6 cells, tied with #0 (mean noiseless state
  cost 5.4 mm vs 7.3 mm);
- Adm-Ctrl #0 (its only, hand-tuned, set): 6 of 6;
- TSID-Adm #6 (w_u = 1e-12): 5 of 6 (all but stiff-noisy), tied with #5 (0.53 mm vs 0.78 mm);
- TSID-Flex-K #4 (w_u = 1e-10): 5 of 6 (all but stiff-noisy), tied with #3 (1.33 mm vs 1.89 mm).

The index is fixed over alpha: at every alpha the controller runs the set of the same w_u
designed for its nominal alpha by the study's LQR code (``controllers.registry.gain_sets``; an
alpha the gain file lacks is designed once per process, ~0.5 s, and cached). Runs are those of
``eval.grid.execute``: ``eval.episode.run_episode`` without a fall criterion, the estimator of
the condition (``eval.grid.estimator_for``), scored by ``eval.metrics.score_run``.

Mismatch. A robot never knows its ground exactly: the controllers are also designed for a
nominal alpha_nom = 0.5 alpha and 2 alpha (``MISMATCH_FACTORS``; ``make_controller(alpha=alpha_nom)``)
while the simulated ground, and the sensor model, stay at alpha. Only TSID-Adm and TSID-Flex-K
(``MISMATCH_CONTROLLERS``) use the nominal stiffness: TSID-Rigid and Adm-Ctrl get no contact
model and the same gains at every alpha (to 1e-14, the Riccati solve's rounding), so a wrong
nominal stiffness changes nothing for them (``tests/test_generalisation.py`` checks both).

Agents. Every shipped agent (``agents.loader.shipped_agents()``: any algorithm, any training
seed) runs through ``eval.agent_episode.run_agent_episode`` under the same conditions and seeds
(the seed is the env's reset seed, so its noise realisation differs from a controller's). The
env ends an episode on a fall, which includes a CoM below 0.25 m (``FallCriteria``); on the
softest ground, alpha = 0.003 (K = 600 N/m), the static sink of the feet (m g / 2K = 0.39 m)
puts the CoM at 0.14 m at the start, so every agent episode there ends at its first step: that
is the env's rule, not a verdict on the policy. Rows carry the initial CoM height ``com_z0``
and the tables mark such cells (``STARTS_FALLEN_MARK``). The controllers' runs have no fall
criterion, as in the grid.

Scores. A run is stable when it completes its 6 s with a state cost <= 0.07 m
(``eval.metrics``); costs are given over the stable runs only. A policy counts as stable at an
alpha when at least 3/4 of its runs there are (``eval.analysis.counts_as_stable``), all runs of
all training seeds pooled for an agent algorithm.

Every run is a pure function of its ``GenSpec`` (noise from ``numpy.random.default_rng(seed)``
or the env's reset seed; deterministic policies), so the same seeds give the same rows, in the
order of ``build_specs``, whatever ``jobs`` is.
"""

from __future__ import annotations

import csv
import functools
import io
import math
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controllers.registry import CONTROLLERS, make_controller
from eval.analysis import counts_as_stable
from eval.episode import run_episode
from eval.grid import CONTROLLER_LABELS, CONTROLLER_ORDER, FIGURE6_CELLS, agent_label, estimator_for
from eval.metrics import UNSTABLE_STATE_COST, score_run
from eval.runner import atomic_write, process_pool, read_typed_csv
from viscobal_env.errors import ConfigError
from viscobal_env.falls import FallCriteria
from viscobal_env.scenarios import Scenario
from viscobal_env.sim import Simulator

#: Ground stiffness multipliers of the sweep [-] (K = alpha 2e5 N/m).
ALPHAS = (0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
#: The learned agents' training range of alpha (log-uniform), ``train/hyperparams``.
TRAINING_RANGE = (0.01, 1.0)
#: Nominal / true stiffness of the mismatched controllers.
MISMATCH_FACTORS = (0.5, 2.0)
#: The controllers that use the nominal stiffness (module docstring).
MISMATCH_CONTROLLERS = ("tsid-adm", "tsid-flex-k")
#: Each controller's gain set (module docstring for the rule and the evidence).
BEST_GAIN_INDEX = {"tsid-rigid": 1, "adm-ctrl": 0, "tsid-adm": 6, "tsid-flex-k": 4}
DEFAULT_SEEDS = 10  # noise seeds per noisy condition
DURATION = 6.0  # [s]
CONTROLLER, AGENT = "controller", "agent"
COLUMNS = (
    "policy_kind", "policy", "gain_index", "training_seed", "alpha_nominal", "alpha", "noisy", "seed",
    "outcome", "stable", "state_cost", "snap_cost", "reason", "duration", "com_z0",
)  # fmt: skip
#: Marks a table cell whose agent runs all start below the env's fall height (module docstring).
STARTS_FALLEN_MARK = "†"


@dataclass(frozen=True, order=True)
class GenSpec:
    """One run of the sweep.

    Attributes:
        policy_kind: "controller" or "agent".
        policy: the controller's registered name, or the agent's algorithm.
        index: the controller's gain set, or the agent's training seed.
        alpha: the simulated ground's stiffness multiplier.
        alpha_nominal: the stiffness multiplier the controller is designed for (alpha for agents).
        noisy: the noisy condition (noise + EKF + torque filter + Coulomb) or the noiseless one.
        seed: noise seed (0 for noiseless runs).
        duration: episode length [s].
        run_dir: an agent's run directory (``agents.loader.load_agent``); "" for controllers.
    """

    policy_kind: str
    policy: str
    index: int
    alpha: float
    alpha_nominal: float
    noisy: bool
    seed: int = 0
    duration: float = DURATION
    run_dir: str = ""

    @property
    def label(self) -> str:
        """A short name for progress lines."""
        nominal = "" if self.alpha_nominal == self.alpha else f" nom {self.alpha_nominal:g}"
        return f"{self.policy}#{self.index} a={self.alpha:g}{nominal}{' noisy' if self.noisy else ''} s{self.seed}"


def condition(alpha: float, noisy: bool) -> Scenario:
    """The sweep's condition at ``alpha``: noiseless, or noisy as the paper's ``<ground>-noisy``."""
    return Scenario(f"alpha={alpha:g}{'-noisy' if noisy else ''}", float(alpha), noisy=noisy, coulomb=noisy)


def _check_seeds(seeds: Sequence[int]) -> tuple[int, ...]:
    seeds = tuple(seeds)
    if not seeds or any(isinstance(s, bool) or not isinstance(s, int | np.integer) or s < 0 for s in seeds):
        raise ConfigError(f"seeds must be a non-empty sequence of integers >= 0, got {seeds!r}")
    if len(set(seeds)) != len(seeds):
        raise ConfigError(f"seeds must be distinct, got {seeds!r}")
    return tuple(int(s) for s in seeds)


def build_specs(
    seeds: Sequence[int] = tuple(range(DEFAULT_SEEDS)),
    *,
    alphas: Sequence[float] = ALPHAS,
    agents: Iterable[tuple[str, int, Path | str]] | None = None,
    duration: float = DURATION,
    controllers: Sequence[str] = CONTROLLER_ORDER,
) -> list[GenSpec]:
    """Every run of the sweep: controllers at their best gain set, mismatched controllers, agents.

    Args:
        seeds: noise seeds of each noisy condition (noiseless conditions run seed 0 once).
        alphas: true stiffness multipliers.
        agents: (algorithm, training seed, run directory) of the agents; None: the shipped ones
            (``agents.loader.shipped_agents()``).
        duration: episode length [s].
        controllers: the controllers to run (registered names).
    """
    seeds = _check_seeds(seeds)
    alphas = tuple(float(a) for a in alphas)
    if not alphas or any(not (math.isfinite(a) and a > 0) for a in alphas) or len(set(alphas)) != len(alphas):
        raise ConfigError(f"alphas must be distinct finite numbers > 0, got {alphas!r}")
    if not (isinstance(duration, int | float) and 0 < duration <= DURATION):
        raise ConfigError(f"duration must be in (0, {DURATION:g}] s (the env's episode), got {duration!r}")
    for name in controllers:
        if name not in CONTROLLERS:
            raise ConfigError(f"controller must be one of {sorted(CONTROLLERS)}, got {name!r}")
    if agents is None:
        from agents.loader import shipped_agents

        agents = shipped_agents()
    conditions = [
        (alpha, noisy, seed) for alpha in alphas for noisy in (False, True) for seed in (seeds if noisy else (0,))
    ]
    specs = []
    for name in controllers:
        specs += [
            GenSpec(CONTROLLER, name, BEST_GAIN_INDEX[name], a, a, noisy, seed, duration)
            for a, noisy, seed in conditions
        ]
    for name in (c for c in controllers if c in MISMATCH_CONTROLLERS):
        for factor in MISMATCH_FACTORS:
            specs += [
                GenSpec(CONTROLLER, name, BEST_GAIN_INDEX[name], a, a * factor, noisy, seed, duration)
                for a, noisy, seed in conditions
            ]
    for algorithm, training_seed, run_dir in agents:
        specs += [
            GenSpec(AGENT, str(algorithm), int(training_seed), a, a, noisy, seed, duration, str(run_dir))
            for a, noisy, seed in conditions
        ]
    return specs


def _row(spec: GenSpec, outcome: str, stable: bool, state: float, snap: float, reason: str, com_z0: float) -> dict:
    is_ctrl = spec.policy_kind == CONTROLLER
    return {
        "policy_kind": spec.policy_kind,
        "policy": spec.policy,
        "gain_index": spec.index if is_ctrl else None,
        "training_seed": None if is_ctrl else spec.index,
        "alpha_nominal": spec.alpha_nominal,
        "alpha": spec.alpha,
        "noisy": spec.noisy,
        "seed": spec.seed,
        "outcome": outcome,
        "stable": bool(stable),
        "state_cost": float(state),
        "snap_cost": float(snap),
        "reason": reason,
        "duration": spec.duration,
        "com_z0": float(com_z0),
    }


def _run_controller(spec: GenSpec) -> dict:
    sc = condition(spec.alpha, spec.noisy)
    sim = Simulator(sc.sim_config())
    ctrl = make_controller(
        spec.policy, gain_index=spec.index, alpha=spec.alpha_nominal, model=sim.model, estimator=estimator_for(sc)
    )
    traj = run_episode(sim, ctrl, spec.duration, sensors=sc.sensors(sim.model), rng=np.random.default_rng(spec.seed))
    n = traj.n_steps
    scores = score_run(
        traj.signals["com"][:n], traj.signals["com_jerk"][:n], ctrl.com_ref, sim.config.control_period,
        traj.outcome == "completed", traj.reason,
    )  # fmt: skip
    com_z0 = float(traj.signals["com"][0, 1])
    return _row(spec, traj.outcome, scores.stable, scores.state_cost, scores.snap_cost, scores.reason, com_z0)


@functools.lru_cache(maxsize=16)
def _agent(run_dir: str):
    """The agent of ``run_dir``, loaded once per process (torch on one thread: the machine is shared)."""
    import torch

    from agents.loader import load_agent

    torch.set_num_threads(1)
    return load_agent(run_dir)


def _run_agent(spec: GenSpec) -> dict:
    from eval.agent_episode import run_agent_episode

    episode = run_agent_episode(_agent(spec.run_dir), condition(spec.alpha, spec.noisy), spec.seed, spec.duration)
    com_z0 = float(episode.com[0, 1])
    return _row(spec, episode.outcome, episode.stable, episode.state_cost, episode.snap_cost, episode.reason, com_z0)


def execute(spec: GenSpec) -> dict:
    """Run one spec; returns its row (the keys of ``COLUMNS``)."""
    if spec.policy_kind == CONTROLLER:
        return _run_controller(spec)
    if spec.policy_kind == AGENT:
        return _run_agent(spec)
    raise ConfigError(f"policy_kind must be {CONTROLLER!r} or {AGENT!r}, got {spec.policy_kind!r}")


def run_specs(
    specs: Sequence[GenSpec], *, jobs: int = 1, progress: bool = True, on_row: Callable[[dict], None] | None = None
) -> list[dict]:
    """Execute every spec (``jobs`` processes; 1 runs here) and return the rows in spec order."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 1:
        raise ConfigError(f"jobs must be an integer >= 1, got {jobs!r}")
    start, rows = time.perf_counter(), []

    def advance(spec: GenSpec, row: dict) -> None:
        rows.append(row)
        if on_row is not None:
            on_row(row)
        if progress:
            rate = (time.perf_counter() - start) / len(rows)
            print(f"\r{len(rows)}/{len(specs)} runs, {rate:.2f} s/run  {spec.label[:48]:<48}", end="", file=sys.stderr)

    try:
        if jobs == 1:
            for spec in specs:
                advance(spec, execute(spec))
        else:
            with process_pool(jobs) as pool:
                for spec, row in zip(specs, pool.map(execute, specs, chunksize=4), strict=True):
                    advance(spec, row)
    finally:
        if progress and rows:
            print(file=sys.stderr)
    return rows


# -- rows on disk ------------------------------------------------------------------------------------------------


def write_rows(path: str | Path, rows: Sequence[dict]) -> Path:
    """``generalisation.csv``: one row per run, floats with full precision, "" for a missing index."""

    def cell(value):
        if value is None:
            return ""
        if isinstance(value, float):
            return repr(value) if math.isfinite(value) else str(value)
        return value

    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in rows:
        writer.writerow([cell(row[c]) for c in COLUMNS])
    atomic_write(Path(path), lambda fh: fh.write(text.getvalue().encode()))
    return Path(path)


def read_rows(path: str | Path) -> list[dict]:
    """The rows of ``generalisation.csv`` with their types restored."""
    return read_typed_csv(
        path,
        ints={"gain_index", "training_seed", "seed"},
        bools={"noisy", "stable"},
        strings={"policy_kind", "policy", "outcome", "reason"},
    )


# -- the best gain set rule --------------------------------------------------------------------------------------


def best_gain_index(grid_rows: Iterable[dict]) -> dict[str, int]:
    """The module docstring's rule applied to the rows of a ``viscobal reproduce`` results.csv.

    Per controller: the gain set counted stable in the most Figure-6 cells, ties broken by the
    lowest mean state cost over the noiseless Figure-6 cells it is stable in, then by index.
    """
    runs: dict[tuple[str, int, str], list[dict]] = defaultdict(list)
    for row in grid_rows:
        if row["scenario"] in FIGURE6_CELLS and row.get("policy_kind", CONTROLLER) == CONTROLLER:
            runs[(row["controller"], int(row["gain_index"]), row["scenario"])].append(row)
    score: dict[str, dict[int, tuple[int, list[float]]]] = defaultdict(dict)
    for (ctrl, gain, cell), cell_runs in runs.items():
        n_cells, costs = score[ctrl].get(gain, (0, []))
        if counts_as_stable(sum(r["stable"] for r in cell_runs), len(cell_runs)):
            n_cells += 1
            if "-noisy" not in cell:
                costs = [*costs, statistics.fmean(r["state_cost"] for r in cell_runs)]
        score[ctrl][gain] = (n_cells, costs)

    def key(item):
        gain, (n_cells, costs) = item
        return (-n_cells, statistics.fmean(costs) if costs else math.inf, gain)

    return {ctrl: min(by_gain.items(), key=key)[0] for ctrl, by_gain in score.items()}


# -- summaries ---------------------------------------------------------------------------------------------------


def nominal_factor(row: dict) -> float:
    """alpha_nominal / alpha, rounded to 6 digits (1 for a controller that knows its ground, and for agents)."""
    return round(row["alpha_nominal"] / row["alpha"], 6)


@dataclass(frozen=True)
class Cell:
    """The runs of one policy at one alpha and one condition."""

    runs: int
    stable: int
    state_cost: float  # median over the stable runs [m] (NaN when none)
    snap_cost: float  # median over the stable runs [m/s^4] (NaN when none)
    starts_fallen: bool  # every run starts with the CoM below the env's fall height (agents only)

    @property
    def fraction(self) -> float:
        """Stable runs / runs."""
        return self.stable / self.runs if self.runs else math.nan

    @property
    def counted_stable(self) -> bool:
        """At least 3/4 of the runs stable (``eval.analysis.counts_as_stable``)."""
        return counts_as_stable(self.stable, self.runs)


def make_cell(rows: Sequence[dict]) -> Cell:
    """Aggregate the rows of one policy x alpha x condition."""
    stable = [r for r in rows if r["stable"]]
    fall_height = FallCriteria().min_com_height

    def median(key):
        return statistics.median(r[key] for r in stable) if stable else math.nan

    starts_fallen = bool(rows) and all(
        r["policy_kind"] == AGENT and r["com_z0"] < fall_height and not r["stable"] for r in rows
    )
    return Cell(len(rows), len(stable), median("state_cost"), median("snap_cost"), starts_fallen)


def policy_key(row: dict, *, pool_agents: bool = True) -> tuple:
    """(kind, policy, index, nominal factor); an agent's index is None when its training seeds are pooled."""
    if row["policy_kind"] == CONTROLLER:
        return (CONTROLLER, row["policy"], row["gain_index"], nominal_factor(row))
    return (AGENT, row["policy"], None if pool_agents else row["training_seed"], 1.0)


def policy_label(key: tuple, rows: Sequence[dict] = ()) -> str:
    """A table label of a ``policy_key``: "TSID-Adm #6", "TSID-Adm #6, nominal 0.5 alpha", "PPO (3 seeds)"."""
    kind, name, index, factor = key
    if kind == CONTROLLER:
        label = f"{CONTROLLER_LABELS.get(name, name)} #{index}"
        return label if factor == 1.0 else f"{label}, nominal {factor:g} α"
    label = agent_label(name)
    if index is not None:
        return f"{label} seed {index}"
    n_seeds = len({r["training_seed"] for r in rows if r["policy_kind"] == AGENT and r["policy"] == name})
    return f"{label} ({n_seeds} training seed{'s' if n_seeds != 1 else ''})"


def group(rows: Iterable[dict], *, pool_agents: bool = True) -> dict[tuple, dict[tuple[bool, float], list[dict]]]:
    """policy_key -> (noisy, alpha) -> rows, in first-seen order."""
    out: dict[tuple, dict[tuple[bool, float], list[dict]]] = {}
    for row in rows:
        by_cond = out.setdefault(policy_key(row, pool_agents=pool_agents), {})
        by_cond.setdefault((row["noisy"], row["alpha"]), []).append(row)
    return out


def stable_alphas(by_cond: dict[tuple[bool, float], list[dict]], noisy: bool) -> list[float]:
    """The alphas where a policy counts as stable in the given condition, ascending."""
    return sorted(a for (n, a), rows in by_cond.items() if n == noisy and make_cell(rows).counted_stable)


def describe_range(stable: Sequence[float], swept: Sequence[float]) -> str:
    """The stable alphas as ranges of the swept ones: "0.01–1", "0.01–0.1, 3", "all (0.003–3)" or "none"."""
    swept = sorted(swept)
    if not stable:
        return "none"
    runs, current = [], []
    for a in swept:
        if a in stable:
            current.append(a)
        elif current:
            runs.append(current)
            current = []
    if current:
        runs.append(current)
    text = ", ".join(f"{r[0]:g}" if len(r) == 1 else f"{r[0]:g}–{r[-1]:g}" for r in runs)
    return f"all ({text})" if len(stable) == len(swept) else text


# -- markdown ----------------------------------------------------------------------------------------------------


def _cost(value: float, unit: str) -> str:
    if not math.isfinite(value):
        return "–"
    if unit == "mm":
        return f"{value * 1e3:.2g} mm" if value < 1e-3 else f"{value * 1e3:.3g} mm"
    return f"{value:.1e}"


def format_cell(cell: Cell) -> str:
    """Stable runs / runs, and the median state and snap costs of the stable runs: "10/10 · 1.2 mm · 3.4e+02"."""
    head = f"{cell.stable}/{cell.runs}"
    if cell.starts_fallen:
        return f"{head} {STARTS_FALLEN_MARK}"
    if not cell.stable:
        return head
    return f"{head} · {_cost(cell.state_cost, 'mm')} · {_cost(cell.snap_cost, 'snap')}"


def _table(groups: dict[tuple, dict], rows: Sequence[dict], alphas: Sequence[float], noisy: bool) -> list[str]:
    lines = [
        "| policy | " + " | ".join(f"α = {a:g}" for a in alphas) + " |",
        "|---|" + "---|" * len(alphas),
    ]
    for key, by_cond in groups.items():
        cells = [format_cell(make_cell(by_cond[(noisy, a)])) if (noisy, a) in by_cond else "–" for a in alphas]
        lines.append(f"| {policy_label(key, rows)} | " + " | ".join(cells) + " |")
    return lines


def _seeds_text(rows: Sequence[dict]) -> str:
    noisy = sorted({r["seed"] for r in rows if r["noisy"]})
    return f"{len(noisy)} noise seed{'s' if len(noisy) != 1 else ''}" if noisy else "no noisy runs"


def report_lines(rows: Sequence[dict], *, figure_dir: str = "figures") -> list[str]:
    """The section "Stiffness generalisation and mismatch" as markdown lines (for REPORT.md).

    Args:
        rows: the rows of ``generalisation.csv`` (``run_specs`` or ``read_rows``).
        figure_dir: where the figures are, relative to the markdown file.
    """
    rows = list(rows)
    alphas = sorted({r["alpha"] for r in rows})
    nominal = [r for r in rows if nominal_factor(r) == 1.0]
    durations = sorted({r["duration"] for r in rows})
    lines = [
        "## Stiffness generalisation and mismatch",
        "",
        f"{len(rows)} runs of {'/'.join(f'{d:g}' for d in durations)} s from the study's initial state, at "
        f"α ∈ {{{', '.join(f'{a:g}' for a in alphas)}}} (K = α 2e5 N/m; the agents were trained on "
        f"α ∈ [{TRAINING_RANGE[0]:g}, {TRAINING_RANGE[1]:g}]), noiseless (one run) and noisy (published noise + EKF "
        f"+ 30 Hz torque filter + Coulomb friction, as the paper's noisy grounds; {_seeds_text(rows)}). "
        f"Controllers at their best gain set: the set stable in the most Figure-6 cells of the reproduced grid, "
        f"ties broken by the lowest mean noiseless state cost (eval/generalisation.py). A run is stable when it "
        f"completes with a state cost <= {UNSTABLE_STATE_COST} m; a policy counts as stable at an α when >= 3/4 "
        f"of its runs there are. Cells: stable runs / runs · median state cost · median snap cost [m/s^4] of the "
        f"stable runs. {STARTS_FALLEN_MARK}: the CoM starts below the env's fall height of "
        f"{FallCriteria().min_com_height} m (static sink on the softest ground), so every agent episode ends at "
        "its first step by the env's rule, not by the policy; the controllers' runs have no fall criterion.",
        "",
        f"![stiffness generalisation]({figure_dir}/generalisation.png)",
        "",
    ]
    groups = group(nominal)
    lines += ["Stable range (α where >= 3/4 of the runs are stable):", ""]
    for key, by_cond in groups.items():
        quiet = describe_range(stable_alphas(by_cond, False), alphas)
        loud = describe_range(stable_alphas(by_cond, True), alphas)
        fallen = [a for (n, a), rs in by_cond.items() if not n and make_cell(rs).starts_fallen]
        note = f" ({STARTS_FALLEN_MARK} at α = {', '.join(f'{a:g}' for a in fallen)})" if fallen else ""
        lines.append(f"- **{policy_label(key, nominal)}**: noiseless {quiet}; noisy {loud}{note}")
    lines.append("")
    tables = {**groups, **{k: v for k, v in group(nominal, pool_agents=False).items() if k[0] == AGENT}}
    for noisy in (False, True):
        title = f"Noisy ({_seeds_text(rows)} per α)" if noisy else "Noiseless (one run per α)"
        lines += [f"**{title}**", "", *_table(tables, nominal, alphas, noisy), ""]
    mismatch = [r for r in rows if r["policy_kind"] == CONTROLLER and r["policy"] in {
        x["policy"] for x in rows if nominal_factor(x) != 1.0}]  # fmt: skip
    if mismatch:
        mgroups = dict(sorted(group(mismatch).items(), key=lambda kv: (CONTROLLER_ORDER.index(kv[0][1]), kv[0][3])))
        lines += [
            "### Mismatched nominal stiffness",
            "",
            "The controllers that model the contact (TSID-Adm, TSID-Flex-K) designed for a nominal α_nom = "
            f"{' or '.join(f'{f:g}' for f in MISMATCH_FACTORS)} × the true α, on ground of the true α (columns). "
            "TSID-Rigid and Adm-Ctrl use no contact model and the same gains at every α: a wrong nominal "
            "stiffness changes nothing for them.",
            "",
            f"![mismatch]({figure_dir}/generalisation_mismatch.png)",
            "",
        ]
        for key, by_cond in mgroups.items():
            quiet = describe_range(stable_alphas(by_cond, False), alphas)
            loud = describe_range(stable_alphas(by_cond, True), alphas)
            lines.append(f"- **{policy_label(key)}**: noiseless {quiet}; noisy {loud}")
        lines.append("")
        for noisy in (False, True):
            title = f"Noisy ({_seeds_text(rows)} per α)" if noisy else "Noiseless"
            lines += [f"**{title}, mismatch**", "", *_table(mgroups, mismatch, alphas, noisy), ""]
    return lines


# -- figures -----------------------------------------------------------------------------------------------------

_COLORS = {"tsid-rigid": "tab:blue", "adm-ctrl": "tab:green", "tsid-adm": "tab:red", "tsid-flex-k": "tab:purple"}
_AGENT_COLORS = ("tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
_FACTOR_STYLES = {1.0: "-", 0.5: "--", 2.0: ":"}


def _series(by_cond: dict, alphas: Sequence[float], noisy: bool) -> np.ndarray:
    """(fraction, state, snap) x alphas of one policy's rows."""
    out = np.full((3, len(alphas)), np.nan)
    for j, a in enumerate(alphas):
        if (noisy, a) in by_cond:
            cell = make_cell(by_cond[(noisy, a)])
            out[:, j] = (cell.fraction, cell.state_cost, cell.snap_cost)
    return out


def _agent_band(per_seed: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean, min and max over training seeds of their series, ignoring NaN (no stable run)."""
    stack = np.stack(per_seed)
    mean, low, high = (np.full(stack.shape[1:], np.nan) for _ in range(3))
    for idx in np.ndindex(stack.shape[1:]):
        values = stack[(slice(None), *idx)]
        values = values[np.isfinite(values)]
        if values.size:
            mean[idx], low[idx], high[idx] = values.mean(), values.min(), values.max()
    return mean, low, high


def _axes(alphas: Sequence[float], *, training_range: bool = True):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 2, figsize=(11, 10), sharex=True)
    for col, title in enumerate(("noiseless", "noisy (noise + EKF + 30 Hz filter + Coulomb)")):
        axes[0, col].set_title(title, fontsize=10)
        for row, ylabel in enumerate(("stable fraction", "median state cost [m]", "median snap cost [m/s^4]")):
            ax = axes[row, col]
            ax.set_xscale("log")
            if training_range:
                ax.axvspan(*TRAINING_RANGE, color="0.9", zorder=0)
            ax.grid(True, which="both", alpha=0.3)
            if row:
                ax.set_yscale("log")
            else:
                ax.set_ylim(-0.05, 1.05)
            if col == 0:
                ax.set_ylabel(ylabel)
        axes[2, col].set_xlabel("ground stiffness multiplier α (K = α 2e5 N/m)")
        axes[2, col].set_xticks(list(alphas), [f"{a:g}" for a in alphas])
        axes[2, col].set_xticks([], minor=True)
    return fig, axes, plt


def _save(fig, plt, path: Path, note: str, *, training_range: bool = True) -> Path:
    from matplotlib.patches import Patch

    handles, _ = fig.axes[0].get_legend_handles_labels()
    if training_range:
        label = f"agents' training range α ∈ [{TRAINING_RANGE[0]:g}, {TRAINING_RANGE[1]:g}]"
        handles.append(Patch(color="0.9", label=label))
    fig.legend(handles=handles, loc="lower center", bbox_to_anchor=(0.5, 0.025), ncol=3, fontsize=8)
    fig.text(0.01, 0.005, note, fontsize=7, color="0.3")
    fig.tight_layout(rect=(0, 0.11, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")  # the legend's rows grow with the number of agents
    plt.close(fig)
    return path


def plot_generalisation(rows: Sequence[dict], path: str | Path) -> Path:
    """Stable fraction and median costs of the stable runs against alpha, per policy, noiseless and noisy.

    Controllers at their nominal stiffness, one line each; agents as the mean over training seeds
    with their min-max band. Grey: the agents' training range.
    """
    rows = [r for r in rows if nominal_factor(r) == 1.0]
    alphas = sorted({r["alpha"] for r in rows})
    fig, axes, plt = _axes(alphas)
    per_seed, pooled = group(rows, pool_agents=False), group(rows)
    agent_names = list(dict.fromkeys(k[1] for k in per_seed if k[0] == AGENT))
    for col, noisy in enumerate((False, True)):
        for key, by_cond in per_seed.items():
            if key[0] != CONTROLLER:
                continue
            series = _series(by_cond, alphas, noisy)
            for row in range(3):
                axes[row, col].plot(
                    alphas, series[row], marker="o", ms=4, color=_COLORS.get(key[1]), label=policy_label(key)
                )
        for i, name in enumerate(agent_names):
            seeds = [_series(bc, alphas, noisy) for k, bc in per_seed.items() if k[0] == AGENT and k[1] == name]
            mean, low, high = _agent_band(seeds)
            color = _AGENT_COLORS[i % len(_AGENT_COLORS)]
            label = policy_label((AGENT, name, None, 1.0), rows) + ", mean and min–max"
            for row in range(3):
                axes[row, col].plot(alphas, mean[row], marker="s", ms=4, color=color, label=label)
                axes[row, col].fill_between(alphas, low[row], high[row], color=color, alpha=0.2, lw=0)
            by_cond = pooled[(AGENT, name, None, 1.0)]
            fallen = [a for (n, a), rs in by_cond.items() if n == noisy and make_cell(rs).starts_fallen]
            if fallen:
                label = (
                    f"{policy_label((AGENT, name, None, 1.0), rows)}: {STARTS_FALLEN_MARK} starts below the fall height"
                )
                axes[0, col].plot(fallen, [0.0] * len(fallen), "x", ms=9, mew=2, color=color, ls="", label=label)
    note = (
        "costs: medians over the stable runs (no point: none stable); "
        f"agents at α with the CoM starting below {FallCriteria().min_com_height} m end at once (env's fall rule)"
    )
    return _save(fig, plt, Path(path), note)


def plot_mismatch(rows: Sequence[dict], path: str | Path) -> Path:
    """The mismatched controllers against the true alpha: nominal (solid), 0.5 alpha (dashed), 2 alpha (dotted)."""
    names = {r["policy"] for r in rows if nominal_factor(r) != 1.0}
    rows = [r for r in rows if r["policy_kind"] == CONTROLLER and r["policy"] in names]
    alphas = sorted({r["alpha"] for r in rows})
    fig, axes, plt = _axes(alphas, training_range=False)
    for col, noisy in enumerate((False, True)):
        for key, by_cond in group(rows).items():
            series = _series(by_cond, alphas, noisy)
            for row in range(3):
                axes[row, col].plot(
                    alphas, series[row], marker="o", ms=4, color=_COLORS.get(key[1]),
                    ls=_FACTOR_STYLES.get(key[3], "-."), label=policy_label(key),
                )  # fmt: skip
    note = "α: the true ground; the controller is designed for its nominal α; costs: medians over the stable runs"
    return _save(fig, plt, Path(path), note, training_range=False)


# -- the whole sweep ---------------------------------------------------------------------------------------------


def generalise(
    out_dir: str | Path,
    *,
    seeds: int = DEFAULT_SEEDS,
    jobs: int = 1,
    alphas: Sequence[float] = ALPHAS,
    duration: float = DURATION,
    agents: Iterable[tuple[str, int, Path | str]] | None = None,
    progress: bool = True,
) -> dict:
    """Run the sweep; write ``generalisation.csv``, ``figures/generalisation*.png`` and ``GENERALISATION.md``.

    Returns:
        {"runs", "wall_s", "csv", "figures", "markdown", "rows"}.
    """
    if isinstance(seeds, bool) or not isinstance(seeds, int) or seeds < 1:
        raise ConfigError(f"seeds must be an integer >= 1 (noise seeds per noisy condition), got {seeds!r}")
    out = Path(out_dir)
    specs = build_specs(tuple(range(seeds)), alphas=alphas, agents=agents, duration=duration)
    start = time.perf_counter()
    rows = run_specs(specs, jobs=jobs, progress=progress)
    wall = time.perf_counter() - start
    agent_dirs = sorted({_shown(s.run_dir) for s in specs if s.policy_kind == AGENT})
    note = (
        f"`viscobal generalise --seeds {seeds} --jobs {jobs}`: {len(rows)} runs in {wall:.0f} s "
        f"({jobs} process{'es' if jobs != 1 else ''}). Agents: "
        + (", ".join(f"`{d}`" for d in agent_dirs) if agent_dirs else "none")
        + "."
    )
    return {"runs": len(rows), "wall_s": wall, "rows": rows, **write_outputs(out, rows, note)}


def _shown(path: str | Path) -> str:
    """``path`` relative to the working directory when inside it (no machine-specific prefix in reports)."""
    try:
        return str(Path(path).resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(path)


def write_outputs(out_dir: str | Path, rows: Sequence[dict], note: str = "") -> dict[str, Path | list[Path]]:
    """Write ``generalisation.csv``, the figures and ``GENERALISATION.md`` (``note`` under its title) from rows."""
    out = Path(out_dir)
    csv_path = write_rows(out / "generalisation.csv", rows)
    figures = [plot_generalisation(rows, out / "figures" / "generalisation.png")]
    if any(nominal_factor(r) != 1.0 for r in rows):
        figures.append(plot_mismatch(rows, out / "figures" / "generalisation_mismatch.png"))
    header = ["# viscobal: stiffness generalisation and mismatch", ""]
    header += [f"{note} Rows in `generalisation.csv`." if note else "Rows in `generalisation.csv`.", ""]
    md = out / "GENERALISATION.md"
    text = "\n".join(header + report_lines(rows)) + "\n"
    atomic_write(md, lambda fh: fh.write(text.encode()))
    return {"csv": csv_path, "figures": figures, "markdown": md}
