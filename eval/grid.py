"""The paper's comparison grid (docs/model.md §6) as a list of independent, deterministic runs.

A run is a ``RunSpec``: controller x gain set x scenario x seed, 6 s from the paper's initial
state. ``execute(spec)`` is a pure function of the spec (all noise from
``numpy.random.default_rng(seed)``), so a run gives the same bits wherever it executes.

Grid: every controller at every gain set (7 each, 1 for Adm-Ctrl) on soft, medium and stiff
ground (alpha = 0.01, 0.1, 1), noiseless (one run) and noisy (one run per seed, the same seeds
for every controller), plus soft-noisy without Coulomb friction (Figure 8). Noiseless runs
have no randomness and use seed 0.

Learned agents (``AgentSpec``, ``build_agent_grid``): every trained agent (an algorithm and a
training seed, e.g. the shipped ``agents/trained/<algorithm>/seed-<n>/``) runs the same cells with
the same noise seeds, through ``eval.agent_episode.run_agent_episode`` in the env it was trained
in. Its row has the controllers' columns: ``controller`` is the algorithm key ("ppo", "sac",
"residual-ppo"), ``gain_index`` the training seed, ``policy_kind`` "agent" (the controllers':
"controller"); ``w_u``, ``peak_jerk`` and ``slip_fraction`` are NaN (not measured: the env logs
only at policy steps), ``com_ref`` is the true initial CoM.
"""

from __future__ import annotations

import hashlib
import math
import os
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from controllers.registry import CONTROLLERS, gain_sets, make_controller
from eval.episode import run_episode
from eval.metrics import score_run
from viscobal_env.scenarios import Scenario, scenario
from viscobal_env.sim import Simulator

GROUNDS = ("soft", "medium", "stiff")
#: The six Figure-6 cells and the Figure-8 cell, as scenario names.
FIGURE6_CELLS = tuple(f"{g}{n}" for n in ("", "-noisy") for g in GROUNDS)
FIGURE8_CELL = "soft-noisy-no-coulomb"
CONTROLLER_ORDER = tuple(CONTROLLERS)  # the registry order: tsid-rigid, adm-ctrl, tsid-adm, tsid-flex-k
DEFAULT_SEEDS = tuple(range(20))  # noise seeds per noisy point
#: Friction coefficient of the cone monitor (docs/model.md §2.3); f_min is not used there.
MONITOR_MU = 0.3
#: The ``policy_kind`` column: a model-based controller of the paper, or a learned agent.
CONTROLLER_KIND, AGENT_KIND = "controller", "agent"
#: The files of a trained agent whose bytes determine its runs (``agents.loader``'s names).
AGENT_FILES = ("card.json", "model.zip", "vecnormalize.pkl")


def estimator_for(sc: Scenario) -> str:
    """The controllers' estimator in a condition of the study: the EKF with noise, else exact states."""
    return "ekf" if sc.noisy else "kinematic"


@dataclass(frozen=True, order=True)
class RunSpec:
    """One simulation of the grid."""

    scenario: str
    controller: str
    gain_index: int
    seed: int = 0
    duration: float = 6.0  # [s]
    gain_scale: float = 1.0  # [-] every gain multiplied by this (1 = the designed gains)

    @property
    def run_id(self) -> str:
        """A file-system-safe unique name."""
        run_id = f"{self.scenario}__{self.controller}__g{self.gain_index}__s{self.seed}__T{self.duration:g}"
        return run_id if self.gain_scale == 1.0 else f"{run_id}__x{self.gain_scale!r}"


def build_grid(
    seeds=DEFAULT_SEEDS, *, quick: bool = False, include_figure8: bool = True, gain_scale: float = 1.0
) -> list[RunSpec]:
    """All runs of the study (``quick``: gain sets 0, 3 and 6 only, one seed, no Figure 8)."""
    seeds = tuple(seeds)[:1] if quick else tuple(seeds)
    cells = list(FIGURE6_CELLS) + ([FIGURE8_CELL] if include_figure8 and not quick else [])
    specs = []
    for cell in cells:
        sc = scenario(cell)
        for name in CONTROLLER_ORDER:
            n_sets = len(gain_sets(name, sc.alpha))
            indices = [i for i in range(n_sets) if not quick or i in (0, 3, 6)]
            for gain_index in indices:
                for seed in seeds if sc.noisy else (0,):
                    specs.append(RunSpec(cell, name, gain_index, seed, gain_scale=gain_scale))
    return specs


def execute(spec: RunSpec | AgentSpec) -> dict:
    """Run one spec; returns {"row": scalar results, "arrays": logs for the figures}.

    An ``AgentSpec`` runs through ``execute_agent``.

    Rows carry the costs and the stability verdict of ``eval.metrics`` plus the fraction of
    contact time spent on the friction cone (slipping: |f_y| = mu f_z). Arrays (float64):
    t, com, com_vel, com_acc, com_jerk, f, and f_des for controllers that distribute forces.
    """
    if isinstance(spec, AgentSpec):
        return execute_agent(spec)
    if spec.controller not in CONTROLLERS:
        raise ValueError(f"controller must be one of {sorted(CONTROLLERS)}, got {spec.controller!r}")
    sc = scenario(spec.scenario)
    sim = Simulator(sc.sim_config())
    ctrl = make_controller(
        spec.controller,
        gain_index=spec.gain_index,
        alpha=sc.alpha,
        model=sim.model,
        estimator=estimator_for(sc),
        gain_scale=spec.gain_scale,
    )
    signals = ("f_des",) if hasattr(ctrl, "f_des") else ()
    traj = run_episode(
        sim,
        ctrl,
        spec.duration,
        sensors=sc.sensors(sim.model),
        rng=np.random.default_rng(spec.seed),
        controller_signals=signals,
    )
    n = traj.n_steps
    com_ref = ctrl.com_ref  # c* = the CoM at the first (noisy or exact) measurement
    scores = score_run(
        traj.signals["com"][:n], traj.signals["com_jerk"][:n], com_ref, sim.config.control_period,
        traj.outcome == "completed", traj.reason,
    )  # fmt: skip
    f = traj.signals["f"]
    contact = traj.signals["in_contact"].astype(bool)
    fy, fz = f[:, [0, 2]], f[:, [1, 3]]
    on_cone = contact & (fz > 0) & (np.abs(fy) >= MONITOR_MU * fz * (1 - 1e-9))
    slip_fraction = float(on_cone.sum() / max(contact.sum(), 1))
    gains = gain_sets(spec.controller, sc.alpha)[spec.gain_index]
    row = {
        **asdict(spec),
        "w_u": gains.w_u if gains.w_u is not None else float("nan"),
        "alpha": sc.alpha,
        "noisy": sc.noisy,
        "coulomb": sc.coulomb,
        "stable": scores.stable,
        "state_cost": scores.state_cost,
        "snap_cost": scores.snap_cost,
        "peak_jerk": scores.peak_jerk,
        "slip_fraction": slip_fraction,
        "outcome": traj.outcome,
        "reason": scores.reason,
        "com_ref_y": float(com_ref[0]),
        "com_ref_z": float(com_ref[1]),
        "policy_kind": CONTROLLER_KIND,
    }
    arrays = {
        "t": traj.t,
        "com": traj.signals["com"],
        "com_vel": traj.signals["com_vel"],
        "com_acc": traj.signals["com_acc"],
        "com_jerk": traj.signals["com_jerk"],
        "f": traj.signals["f"],
    }
    if "f_des" in traj.controller_log:
        arrays["f_des"] = traj.controller_log["f_des"]
    return {"row": row, "arrays": arrays}


#: Display names of the controllers, in tables and figures.
CONTROLLER_LABELS = {
    "tsid-rigid": "TSID-Rigid",
    "adm-ctrl": "Adm-Ctrl",
    "tsid-adm": "TSID-Adm",
    "tsid-flex-k": "TSID-Flex-K",
}
#: Display names of the trained agents' algorithms (``viscobal train ppo|sac|residual-ppo``; the
#: gated residual is ``viscobal train residual-ppo`` with the gate, agents/trained/README.md).
AGENT_LABELS = {"ppo": "PPO", "sac": "SAC", "residual-ppo": "Residual PPO", "residual-ppo-gated": "Gated residual PPO"}


def agent_label(algorithm: str) -> str:
    """The display name of an algorithm key ("ppo" -> "PPO"; an unknown key as it is)."""
    return AGENT_LABELS.get(algorithm, algorithm)


@dataclass(frozen=True, order=True)
class AgentSpec:
    """One episode of a trained agent under a condition of the grid.

    ``algorithm`` and ``training_seed`` name the agent (``agents/trained/<algorithm>/seed-<n>``),
    ``run_dir`` is the directory it is loaded from; ``seed`` is the noise seed.
    """

    scenario: str
    algorithm: str
    training_seed: int
    seed: int = 0
    duration: float = 6.0  # [s]
    run_dir: str = ""

    @property
    def run_id(self) -> str:
        """A file-system-safe unique name (distinct from every controller run's)."""
        return f"{self.scenario}__agent-{self.algorithm}__t{self.training_seed}__s{self.seed}__T{self.duration:g}"


def build_agent_grid(agents, seeds=DEFAULT_SEEDS, *, quick: bool = False, include_figure8: bool = True):
    """Runs of every agent in ``agents`` ((algorithm, training seed, run dir), e.g. ``shipped_agents()``).

    The cells and noise seeds of ``build_grid``: the six Figure-6 cells and the Figure-8 cell, one
    run per noiseless cell (seed 0) and one per noise seed in a noisy one (``quick``: one seed, no
    Figure 8).
    """
    seeds = tuple(seeds)[:1] if quick else tuple(seeds)
    cells = list(FIGURE6_CELLS) + ([FIGURE8_CELL] if include_figure8 and not quick else [])
    specs = []
    for cell in cells:
        noisy = scenario(cell).noisy
        for algorithm, training_seed, run_dir in agents:
            for seed in seeds if noisy else (0,):
                specs.append(AgentSpec(cell, algorithm, int(training_seed), seed, run_dir=str(run_dir)))
    return specs


_AGENT_HASHES: dict[tuple, str] = {}


def agent_files_hash(run_dir: str | Path) -> str:
    """sha256 (hex) of an agent's ``AGENT_FILES`` (each name, then its bytes or "absent").

    Memoised per process on the files' (size, mtime, inode), so a rewritten file is hashed anew.
    """
    paths = [Path(run_dir) / name for name in AGENT_FILES]
    key = (str(Path(run_dir).resolve()), *(_stat_key(p) for p in paths))
    if key not in _AGENT_HASHES:
        digest = hashlib.sha256()
        for path in paths:
            digest.update(path.name.encode() + b"\0")
            data = path.read_bytes() if path.is_file() else b"absent"
            digest.update(len(data).to_bytes(8, "little") + data)
        _AGENT_HASHES[key] = digest.hexdigest()
    return _AGENT_HASHES[key]


def _stat_key(path: Path) -> tuple:
    try:
        st = os.stat(path)
    except FileNotFoundError:
        return (None,)
    return (st.st_size, st.st_mtime_ns, st.st_ino)


#: The agents loaded in this (worker) process: run dir -> (files hash, policy, env).
_LOADED: dict[str, tuple] = {}


def loaded_agent(run_dir: str):
    """(policy, env) of the agent in ``run_dir``, loaded once per process (and anew when its files change).

    Loading takes ~100 ms and building its env some more, so a worker keeps every agent it has
    run (a few MB each). Torch runs on one thread: an episode is one batch-of-one forward pass per
    policy step, and the grid's workers already fill the CPUs.
    """
    import torch

    from agents.loader import load_agent
    from eval.agent_episode import make_agent_env

    digest = agent_files_hash(run_dir)
    cached = _LOADED.get(run_dir)
    if cached is None or cached[0] != digest:
        torch.set_num_threads(1)
        if cached is not None:
            cached[2].close()
        policy = load_agent(run_dir)
        _LOADED[run_dir] = (digest, policy, make_agent_env(policy))
    _, policy, env = _LOADED[run_dir]
    return policy, env


def execute_agent(spec: AgentSpec) -> dict:
    """Run one agent spec (``eval.agent_episode.run_agent_episode``); the row has ``execute``'s keys.

    Arrays: t and the true CoM at the policy steps.
    """
    from eval.agent_episode import run_agent_episode

    sc = scenario(spec.scenario)
    policy, env = loaded_agent(spec.run_dir)
    episode = run_agent_episode(policy, sc, spec.seed, spec.duration, env=env)
    com_ref = episode.com[0]  # c* = the true CoM after the reset
    row = {
        **asdict(spec),
        "controller": spec.algorithm,
        "gain_index": spec.training_seed,
        "gain_scale": 1.0,
        "w_u": math.nan,
        "alpha": sc.alpha,
        "noisy": sc.noisy,
        "coulomb": sc.coulomb,
        "stable": episode.stable,
        "state_cost": episode.state_cost,
        "snap_cost": episode.snap_cost,
        "peak_jerk": math.nan,
        "slip_fraction": math.nan,
        "outcome": episode.outcome,
        "reason": episode.reason,
        "com_ref_y": float(com_ref[0]),
        "com_ref_z": float(com_ref[1]),
        "policy_kind": AGENT_KIND,
        "agent_files_sha256": agent_files_hash(spec.run_dir),
    }
    return {"row": row, "arrays": {"t": episode.t, "com": episode.com}}
