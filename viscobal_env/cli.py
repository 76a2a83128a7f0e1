"""The ``viscobal`` command line: ``reproduce``, ``simulate``, ``tune`` and ``bench``."""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from controllers.registry import CONTROLLERS, ESTIMATORS
from viscobal_env.errors import ConfigError

CONTROLLER_CHOICES = ("joint-pd", *CONTROLLERS)
NOISE_CHOICES = ("off", "published", "paper")
#: Longest ``simulate --duration`` [s]: the 1 kHz log of 600 s takes about 0.3 GB.
MAX_SIMULATE_DURATION = 600.0
#: Controllers that accept ``--paper-form``.
PAPER_FORM_CONTROLLERS = ("tsid-rigid",)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="viscobal", description="Balance control on visco-elastic ground.")
    sub = parser.add_subparsers(dest="command", required=True)

    rep = sub.add_parser("reproduce", help="rerun the paper's comparison; write results.csv, figures, REPORT.md")
    rep.add_argument("--out", default="results", help="output directory (default results); cached runs are reused")
    rep.add_argument("--quick", action="store_true", help="a small subset (gain sets 0, 3, 6; one seed) for CI")
    rep.add_argument("--seeds", type=int, default=5, help="noise seeds per noisy cell (default 5)")
    rep.add_argument("--jobs", type=int, default=None, help="worker processes (default: all CPUs)")
    rep.add_argument("--backend", default="local", choices=("local", "dask"), help="where runs execute (default local)")
    rep.add_argument("--address", default=None, help="Dask scheduler tcp://HOST:PORT (default: a local cluster)")
    rep.add_argument(
        "--sensitivity", action="store_true", help="also rerun TSID-Rigid over the model-parameter variants"
    )

    sim = sub.add_parser("simulate", help="run one episode and write its trajectory and a plot")
    sim.add_argument(
        "--stiffness",
        default="stiff",
        help="soft|medium|stiff or a multiplier alpha > 0 (K = alpha 2e5 N/m); default stiff",
    )
    sim.add_argument(
        "--controller", default="joint-pd", choices=CONTROLLER_CHOICES, help="controller (default joint-pd)"
    )
    sim.add_argument(
        "--gains",
        type=int,
        default=None,
        metavar="INDEX",
        help="gain set index of a model-based controller, 0 = largest w_u (default 0)",
    )
    sim.add_argument(
        "--paper-form", action="store_true", help="TSID-Rigid as the paper writes it (momentum task, friction cones)"
    )
    sim.add_argument(
        "--estimator",
        default=None,
        choices=ESTIMATORS,
        help="state estimate of a model-based controller (default: ekf with --noise, kinematic without)",
    )
    sim.add_argument(
        "--duration", type=float, default=6.0, help=f"episode length [s], at most {MAX_SIMULATE_DURATION:g} (default 6)"
    )
    sim.add_argument(
        "--noise",
        default="off",
        choices=NOISE_CHOICES,
        help="sensor noise: published code values, paper Table 3, or off",
    )
    sim.add_argument("--seed", type=int, default=0, help="seed of the noise generator (default 0)")
    sim.add_argument(
        "--torque-filter",
        type=float,
        default=None,
        metavar="HZ",
        help="torque low-pass cut-off [Hz] (default off; the paper's noisy runs use 30)",
    )
    sim.add_argument(
        "--coulomb",
        default="off",
        choices=("off", "published", "intended"),
        help="joint Coulomb friction (default off)",
    )
    sim.add_argument("--format", default="npz", choices=("npz", "csv"), help="trajectory file format (default npz)")
    sim.add_argument("--out", default="runs/simulate", help="output directory (default runs/simulate)")

    tune = sub.add_parser("tune", help="LQR gain tuning: print the gain tables and write a gain file")
    where = tune.add_mutually_exclusive_group()
    where.add_argument("--out", default="gains.json", help="gain file to write (default gains.json here)")
    where.add_argument(
        "--update-package",
        action="store_true",
        help="overwrite the packaged controllers/data/gains.json, which the controllers load",
    )

    bench = sub.add_parser("bench", help="run benchmarks; one line per benchmark")
    bench.add_argument("suite", choices=("sim", "controllers", "grid", "env"), help="benchmark suite")
    bench.add_argument("--json", action="store_true", help="print one JSON object per line")
    bench.add_argument("--runs", type=int, default=60, help="repetitions per benchmark (default 60)")
    return parser


def _simulate(args: argparse.Namespace) -> int:
    from controllers.joint_pd import StandingJointPD
    from viscobal_env.config import SimConfig, parse_stiffness
    from viscobal_env.episode import FallCriteria, plot_trajectory, run_episode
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


def check_writable_dir(flag: str, path: Path) -> None:
    """Create directory ``path`` and check a file can be written there, or raise ``ConfigError``."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".viscobal-write-check-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"{flag} must be a directory viscobal can write, got {str(path)!r}: {exc}") from None


def _reproduce(args: argparse.Namespace) -> int:
    from eval.reproduce import reproduce

    if args.seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {args.seeds}")
    result = reproduce(
        args.out, quick=args.quick, seeds=args.seeds, jobs=args.jobs, backend=args.backend, address=args.address,
        sensitivity=args.sensitivity,
    )  # fmt: skip
    print(f"{result['runs']} runs ({result['new_runs']} new) in {result['wall_s']:.1f} s; wrote {result['report']}")
    for missing in result["missing"]:
        print(f"not drawn: {missing}")
    return 0


def _tune(args: argparse.Namespace) -> int:
    from controllers.lqr_tuning import format_tables, write_gain_file
    from controllers.registry import GAIN_FILE

    target = GAIN_FILE if args.update_package else Path(args.out)
    check_writable_dir("--out", target.parent)
    print(format_tables())
    path = write_gain_file(target)
    print(f"wrote {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``viscobal`` console script."""
    args = _build_parser().parse_args(argv)
    try:
        if args.command == "simulate":
            return _simulate(args)
        if args.command == "reproduce":
            return _reproduce(args)
        if args.command == "tune":
            return _tune(args)
        if args.command == "bench":
            from viscobal_env.bench import run_suite

            if args.runs < 1:
                raise ConfigError(f"--runs must be >= 1, got {args.runs}")
            run_suite(args.suite, runs=args.runs, as_json=args.json)
            return 0
    except (ConfigError, ValueError) as exc:
        print(f"viscobal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        # the reader of our output went away (e.g. ``| head -1``): stop quietly, as Unix tools do
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 141
    except OSError as exc:
        print(f"viscobal {args.command}: error: {exc}", file=sys.stderr)
        return 1
    return 1


if __name__ == "__main__":
    sys.exit(main())
