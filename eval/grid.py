"""The paper's comparison grid (docs/model.md §6) as a list of independent, deterministic runs.

A run is a ``RunSpec``: controller x gain set x scenario x seed, 6 s from the paper's initial
state. ``execute(spec)`` is a pure function of the spec (all noise from
``numpy.random.default_rng(seed)``), so a run gives the same bits wherever it executes.

Grid: every controller at every gain set (7 each, 1 for Adm-Ctrl) on soft, medium and stiff
ground (alpha = 0.01, 0.1, 1), noiseless (one run) and noisy (one run per seed, the same seeds
for every controller), plus soft-noisy without Coulomb friction (Figure 8). Noiseless runs
have no randomness and use seed 0.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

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


def execute(spec: RunSpec) -> dict:
    """Run one spec; returns {"row": scalar results, "arrays": logs for the figures}.

    Rows carry the costs and the stability verdict of ``eval.metrics`` plus the fraction of
    contact time spent on the friction cone (slipping: |f_y| = mu f_z). Arrays (float64):
    t, com, com_vel, com_acc, com_jerk, f, and f_des for controllers that distribute forces.
    """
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
