"""``viscobal simulate``: one episode under a controller, its trajectory and a plot."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from controllers.registry import CONTROLLERS, ESTIMATORS
from viscobal.commands import Command, check_writable_dir
from viscobal_env.errors import ConfigError

CONTROLLER_CHOICES = ("joint-pd", *CONTROLLERS)
NOISE_CHOICES = ("off", "published", "paper")
#: Longest ``simulate --duration`` [s]: the 1 kHz log of 600 s takes about 0.3 GB.
MAX_SIMULATE_DURATION = 600.0
#: Controllers that accept ``--paper-form``.
PAPER_FORM_CONTROLLERS = ("tsid-rigid",)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``viscobal simulate``."""
    parser.add_argument(
        "--stiffness",
        default="stiff",
        help="soft|medium|stiff or a multiplier alpha > 0 (K = alpha 2e5 N/m); default stiff",
    )
    parser.add_argument(
        "--controller", default="joint-pd", choices=CONTROLLER_CHOICES, help="controller (default joint-pd)"
    )
    parser.add_argument(
        "--gains",
        type=int,
        default=None,
        metavar="INDEX",
        help="gain set index of a model-based controller, 0 = largest w_u (default 0)",
    )
    parser.add_argument(
        "--paper-form", action="store_true", help="TSID-Rigid as the paper writes it (momentum task, friction cones)"
    )
    parser.add_argument(
        "--estimator",
        default=None,
        choices=ESTIMATORS,
        help="state estimate of a model-based controller (default: ekf with --noise, kinematic without)",
    )
    parser.add_argument(
        "--duration", type=float, default=6.0, help=f"episode length [s], at most {MAX_SIMULATE_DURATION:g} (default 6)"
    )
    parser.add_argument(
        "--noise",
        default="off",
        choices=NOISE_CHOICES,
        help="sensor noise: published code values, paper Table 3, or off",
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the noise generator (default 0)")
    parser.add_argument(
        "--torque-filter",
        type=float,
        default=None,
        metavar="HZ",
        help="torque low-pass cut-off [Hz] (default off; the paper's noisy runs use 30)",
    )
    parser.add_argument(
        "--coulomb",
        default="off",
        choices=("off", "published", "intended"),
        help="joint Coulomb friction (default off)",
    )
    parser.add_argument("--format", default="npz", choices=("npz", "csv"), help="trajectory file format (default npz)")
    parser.add_argument("--out", default="runs/simulate", help="output directory (default runs/simulate)")


def _check_simulate_args(args: argparse.Namespace) -> None:
    """Reject option combinations ``simulate`` cannot honour, before anything runs."""
    if not 0.0 < args.duration <= MAX_SIMULATE_DURATION:
        raise ConfigError(f"--duration must be in (0, {MAX_SIMULATE_DURATION:g}] s, got {args.duration:g}")
    if args.controller == "joint-pd":
        for flag, given in (("--gains", args.gains is not None), ("--estimator", args.estimator is not None)):
            if given:
                raise ConfigError(f"{flag} needs a model-based controller (one of {list(CONTROLLERS)}), got joint-pd")
    if args.paper_form and args.controller not in PAPER_FORM_CONTROLLERS:
        raise ConfigError(f"--paper-form needs --controller in {list(PAPER_FORM_CONTROLLERS)}, got {args.controller}")


def run(args: argparse.Namespace) -> int:
    """Run the episode, write its log and plot, print its outcome and costs."""
    from controllers.joint_pd import StandingJointPD
    from eval.episode import plot_trajectory, run_episode
    from viscobal_env.config import SimConfig, parse_stiffness
    from viscobal_env.falls import FallCriteria
    from viscobal_env.sensors import NoiseParams, SensorModel
    from viscobal_env.sim import Simulator

    _check_simulate_args(args)
    out = Path(args.out)
    check_writable_dir("--out", out)
    alpha = parse_stiffness(args.stiffness)
    config = SimConfig(
        stiffness_multiplier=alpha, torque_filter_cutoff_hz=args.torque_filter, joint_coulomb=args.coulomb
    )
    sim = Simulator(config)
    if args.controller == "joint-pd":
        controller = StandingJointPD(sim.model)
    else:
        from controllers.registry import make_controller

        options = {"paper_form": True} if args.paper_form else {}
        estimator = args.estimator or ("kinematic" if args.noise == "off" else "ekf")
        controller = make_controller(
            args.controller, gain_index=args.gains or 0, alpha=alpha, estimator=estimator, **options
        )
    sensors, rng = None, None
    if args.noise != "off":
        params = NoiseParams() if args.noise == "published" else NoiseParams.paper_table3()
        sensors = SensorModel(params, sim.model, config.stiffness)
        rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    traj = run_episode(sim, controller, args.duration, sensors=sensors, rng=rng, fall=FallCriteria())
    if traj.outcome == "completed":
        from eval.metrics import score_run

        n = traj.n_steps
        scores = score_run(
            traj.signals["com"][:n], traj.signals["com_jerk"][:n], traj.signals["com"][0], config.control_period, True
        )
        traj.metadata.update(
            {"state_cost": scores.state_cost, "snap_cost": scores.snap_cost, "peak_jerk": scores.peak_jerk}
        )
    wall = time.perf_counter() - t0
    traj.metadata.update({"stiffness_multiplier": alpha, "noise": args.noise, "seed": args.seed})
    data_path = traj.save(out / f"trajectory.{args.format}")
    plot_path = plot_trajectory(traj, out / "trajectory.png", title=f"{args.controller}, alpha = {alpha:g}")
    com = traj.signals["com"]
    print(
        f"{args.controller} on alpha = {alpha:g} (K = {config.stiffness:.4g} N/m): {traj.outcome} "
        f"after {traj.t[-1]:.3f} s{' (' + traj.reason + ')' if traj.reason else ''}; "
        f"CoM drift {abs(com[-1, 0] - com[0, 0]):.4f} m; simulated in {wall:.2f} s"
    )
    if "state_cost" in traj.metadata:
        meta = traj.metadata
        print(
            f"state cost {meta['state_cost']:.4g} m, snap cost {meta['snap_cost']:.4g} m/s^4, "
            f"peak jerk {meta['peak_jerk']:.4g} m/s^3"
        )
    print(f"wrote {data_path} and {plot_path}")
    return 0


COMMAND = Command("simulate", "run one episode and write its trajectory and a plot", add_arguments, run)
