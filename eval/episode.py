"""The controller-driven episode: run a controller on the simulator, log it at the control rate.

Logging follows the published analysis (docs/model.md §6.3): sample i is taken at the start of
control step i, before the simulator advances; sample 0 is the initial state. A run of N steps
therefore has N + 1 state samples and N commands. The CoM acceleration, jerk and snap at
sample i > 0 are the simulator's finite differences over step i - 1; at sample 0 the
acceleration is sum(f)/m + g and the jerk and snap are 0 (f' starts at 0).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from controllers.errors import ControllerFailure, QPInfeasible
from viscobal_env import kernels as k
from viscobal_env.falls import FallCriteria
from viscobal_env.sensors import SensorModel, exact_measurement
from viscobal_env.sim import Simulator
from viscobal_env.validation import check_positive

#: CoM distance from its start beyond which a run has left the physics of balancing [m]: the
#: CoM of a standing robot moves by centimetres, a fallen one by its height (~0.5 m).
LOST_COM_DISTANCE = 1.0

#: Logged signals: name -> (columns, unit). Columns are (y, z) for CoM signals and
#: (L y, L z, R y, R z) for forces; see ``viscobal_env.robot`` for q and v.
SIGNALS: dict[str, tuple[tuple[str, ...], str]] = {
    "q": (("base_y", "base_z", "cos_theta", "sin_theta", "rhip", "rknee", "lhip", "lknee"), "m, rad"),
    "v": (("base_vx", "base_vy", "base_omega", "rhip", "rknee", "lhip", "lknee"), "m/s, rad/s"),
    "f": (("Ly", "Lz", "Ry", "Rz"), "N"),
    "df": (("Ly", "Lz", "Ry", "Rz"), "N/s"),
    "com": (("y", "z"), "m"),
    "com_vel": (("y", "z"), "m/s"),
    "com_acc": (("y", "z"), "m/s^2"),
    "com_jerk": (("y", "z"), "m/s^3"),
    "com_snap": (("y", "z"), "m/s^4"),
    "ang_mom": (("x",), "kg m^2/s"),
    "in_contact": (("L", "R"), "-"),
}


@dataclass
class Trajectory:
    """One episode's log (arrays of N + 1 samples, ``tau`` and ``controller_log`` of N) and how it ended."""

    t: np.ndarray
    signals: dict[str, np.ndarray]
    tau: np.ndarray
    controller_log: dict[str, np.ndarray]
    #: "completed", "fell", "diverged" (simulator), "qp-infeasible" (the controller's constraints
    #: had no solution; the reason names the group) or "controller-failed" (any other failure)
    outcome: str
    reason: str
    metadata: dict = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        """Control steps simulated."""
        return int(self.tau.shape[0])

    def save(self, path: str | Path) -> Path:
        """Write the log as ``.npz`` (arrays + JSON metadata) or ``.csv`` (one column per signal)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {**self.metadata, "outcome": self.outcome, "reason": self.reason, "n_steps": self.n_steps}
        if path.suffix == ".npz":
            np.savez(path, t=self.t, tau=self.tau, metadata=json.dumps(meta), **self.signals)
        elif path.suffix == ".csv":
            columns, header = [self.t[:, None]], ["t[s]"]
            for name, (cols, unit) in SIGNALS.items():
                columns.append(self.signals[name].reshape(len(self.t), -1))
                header += [f"{name}.{c}[{unit}]" for c in cols]
            tau = np.full((len(self.t), 4), np.nan)
            tau[: self.n_steps] = self.tau
            columns.append(tau)
            header += [f"tau.{c}[N m, N]" for c in ("rhip", "rknee", "lhip", "lknee")]
            comment = "# " + json.dumps(meta) + "\n# tau at the last sample is empty: no command follows it\n"
            with path.open("w") as fh:
                fh.write(comment)
                np.savetxt(fh, np.hstack(columns), delimiter=",", header=",".join(header), comments="")
        else:
            raise ValueError(f"trajectory path must end in .npz or .csv, got {str(path)!r}")
        return path


def run_episode(
    sim: Simulator,
    controller,
    duration: float = 6.0,
    *,
    q0: np.ndarray | None = None,
    v0: np.ndarray | None = None,
    sensors: SensorModel | None = None,
    rng: np.random.Generator | None = None,
    fall: FallCriteria | None = None,
    controller_signals: tuple[str, ...] = (),
) -> Trajectory:
    """Reset ``sim`` (default: the study's initial state) and run ``controller`` for ``duration``.

    Args:
        sim: the simulator (reset here).
        controller: any ``controllers.Controller``; it sees noisy measurements if ``sensors``.
        duration: episode length [s]; rounded to whole control periods.
        q0: initial configuration (default: ``study_initial_state``).
        v0: initial velocity (default: ``study_initial_state``).
        sensors: noise model; None gives the controller the exact state.
        rng: generator for the sensor noise (required with ``sensors``).
        fall: stop early on a fall; None runs to the end or to divergence.
        controller_signals: names of controller attributes (arrays) to log after each
            ``compute``, e.g. ``("f_des",)`` for the desired forces of Adm-Ctrl and TSID-Adm;
            they appear in ``Trajectory.controller_log`` with one row per control step.

    Returns:
        The ``Trajectory``; ``outcome`` says whether it completed, fell, diverged, or ended
        because the controller's QP had no solution ("qp-infeasible", the reason naming the
        constraint group) or the controller failed otherwise ("controller-failed"). A failure
        other than infeasibility while the robot has already fallen (``FallCriteria``, the
        default criteria when ``fall`` is None) is the fall's: the outcome is "fell"; one while
        the CoM is more than ``LOST_COM_DISTANCE`` from its start (launched into the air by the
        controllers' unbounded torques, where no contact force trips the simulator's divergence
        check) is "diverged"; the reason gives both.
    """
    check_positive("duration", duration, "[s]")
    if sensors is not None and rng is None:
        raise ValueError("rng (a numpy.random.Generator) is required when sensors are given")
    n = int(round(duration / sim.config.control_period))
    sim.reset(q0, v0)
    t = np.zeros(n + 1)
    logs = {name: np.zeros((n + 1, len(cols))) for name, (cols, _) in SIGNALS.items()}
    tau_log = np.zeros((n, 4))
    ctrl_logs = {name: None for name in controller_signals}
    outcome, reason = "completed", ""
    rep = sim.report

    def record(i: int) -> None:
        t[i] = sim.time
        logs["q"][i] = sim.q
        logs["v"][i] = sim.v
        logs["f"][i] = sim.f
        logs["df"][i] = sim.df
        logs["com"][i] = rep[k.R_COM : k.R_COM + 2]
        logs["com_vel"][i] = rep[k.R_VCOM : k.R_VCOM + 2]
        logs["com_acc"][i] = rep[k.R_ACOM : k.R_ACOM + 2]
        logs["com_jerk"][i] = rep[k.R_JCOM : k.R_JCOM + 2]
        logs["com_snap"][i] = rep[k.R_SCOM : k.R_SCOM + 2]
        logs["ang_mom"][i, 0] = rep[k.R_L]
        logs["in_contact"][i] = sim.in_contact

    def measure():
        if sensors is None:
            return exact_measurement(sim.time, sim.q, sim.v, sim.f, sim.df)
        return sensors.measure(sim.time, sim.q, sim.v, sim.f, sim.df, rng)

    record(0)
    controller.reset(measure())
    last = n
    for i in range(n):
        try:
            tau = np.asarray(controller.compute(measure()), dtype=np.float64)
        except ControllerFailure as exc:
            fallen = (fall or FallCriteria()).why_fallen(sim.q, float(sim.terms.com[1]))
            away = float(np.linalg.norm(sim.terms.com - logs["com"][0]))  # [m] from the start
            if isinstance(exc, QPInfeasible):
                outcome, reason = "qp-infeasible", f"{exc} at t = {sim.time:.4f} s"
            elif fallen:  # the robot was already lost; its QP data then stopped making sense
                outcome, reason = "fell", f"{fallen}; then at t = {sim.time:.4f} s: {exc}"
            elif away > LOST_COM_DISTANCE:  # launched off the ground by unbounded torques
                outcome = "diverged"
                reason = f"the CoM is {away:.3g} m from its start; then at t = {sim.time:.4f} s: {exc}"
            else:
                outcome, reason = "controller-failed", f"{exc} at t = {sim.time:.4f} s"
            last = i
            break
        if tau.shape != (4,) or not np.all(np.isfinite(tau)):
            outcome, reason, last = (
                "diverged",
                f"controller returned invalid torques {tau!r} at t = {sim.time:.4f} s",
                i,
            )
            break
        tau_log[i] = tau
        for name in controller_signals:
            value = np.asarray(getattr(controller, name), dtype=np.float64)
            if ctrl_logs[name] is None:
                ctrl_logs[name] = np.zeros((n, *value.shape))
            ctrl_logs[name][i] = value
        ok = sim.step(tau)
        record(i + 1)
        if not ok:
            outcome, reason, last = "diverged", sim.divergence_reason, i + 1
            break
        why = fall.why_fallen(sim.q, rep[k.R_COM + 1]) if fall is not None else ""
        if why:
            outcome, reason, last = "fell", f"{why} at t = {sim.time:.3f} s", i + 1
            break
    n_samples = last + 1
    return Trajectory(
        t=t[:n_samples],
        signals={name: arr[:n_samples] for name, arr in logs.items()},
        tau=tau_log[: min(last, n)],
        controller_log={k: v[: min(last, n)] for k, v in ctrl_logs.items() if v is not None},
        outcome=outcome,
        reason=reason,
        metadata={
            "sim_config": sim.config.to_dict(),
            "controller": getattr(controller, "name", type(controller).__name__),
            "duration_requested": duration,
            "noisy": sensors is not None,
        },
    )


def plot_trajectory(traj: Trajectory, path: str | Path, title: str = "") -> Path:
    """PNG with the CoM (y, z) and the contact forces over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(8, 8), sharex=True)
    com = traj.signals["com"]
    axes[0].plot(traj.t, com[:, 0] - com[0, 0], label="CoM y - y(0)")
    axes[0].set_ylabel("[m]")
    axes[0].legend(loc="upper right")
    axes[1].plot(traj.t, com[:, 1], color="tab:orange", label="CoM z")
    axes[1].set_ylabel("[m]")
    axes[1].legend(loc="upper right")
    f = traj.signals["f"]
    for col, name in enumerate(("left f_y", "left f_z", "right f_y", "right f_z")):
        axes[2].plot(traj.t, f[:, col], label=name)
    axes[2].set_ylabel("contact force [N]")
    axes[2].set_xlabel("time [s]")
    axes[2].legend(loc="upper right", ncol=2)
    fig.suptitle(f"{title} ({traj.outcome}{': ' + traj.reason if traj.reason else ''})", fontsize=9)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
