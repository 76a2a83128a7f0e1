"""``viscobal reproduce``: rerun the paper's comparison, then draw and report it."""

from __future__ import annotations

import argparse

from eval.grid import DEFAULT_SEEDS
from viscobal.commands import Command
from viscobal_env.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``viscobal reproduce``."""
    parser.add_argument("--out", default="results", help="output directory (default results); cached runs are reused")
    parser.add_argument("--quick", action="store_true", help="a small subset (gain sets 0, 3, 6; one seed) for CI")
    parser.add_argument(
        "--seeds",
        type=int,
        default=len(DEFAULT_SEEDS),
        help=f"noise seeds per noisy point (default {len(DEFAULT_SEEDS)})",
    )
    parser.add_argument(
        "--gain-scale",
        type=float,
        default=1.0,
        metavar="FACTOR",
        help="multiply every gain by FACTOR > 0: a rounding probe, e.g. 1.000000000001, whose results.csv and "
        "REPORT.md compare with the default run's (the per-run time-series figures need the default gains)",
    )
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (default: all CPUs)")
    parser.add_argument(
        "--backend", default="local", choices=("local", "dask"), help="where runs execute (default local)"
    )
    parser.add_argument("--address", default=None, help="Dask scheduler tcp://HOST:PORT (default: a local cluster)")
    parser.add_argument(
        "--sensitivity", action="store_true", help="also rerun TSID-Rigid over the model-parameter variants"
    )
    parser.add_argument(
        "--agents",
        action="store_true",
        help="also score every shipped learned agent (agents/trained/<algorithm>/seed-<n>) on the same cells and "
        "noise seeds: rows with policy_kind=agent, points in Figure 6, a report section, their learning curves "
        "(needs the rl extra)",
    )
    parser.add_argument(
        "--generalisation",
        action="store_true",
        help="also run the stiffness sweep of `viscobal generalise` (alpha 0.003-3, noiseless and noisy, the "
        "controllers with a wrong nominal stiffness; the agents too with --agents) and add it to the report",
    )


def run(args: argparse.Namespace) -> int:
    """Run the grid (cached runs are reused) and write the results, figures and report."""
    from eval.reproduce import reproduce

    if args.seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {args.seeds}")
    result = reproduce(
        args.out, quick=args.quick, seeds=args.seeds, jobs=args.jobs, backend=args.backend, address=args.address,
        sensitivity=args.sensitivity, gain_scale=args.gain_scale, agents=args.agents,
        generalisation=args.generalisation,
    )  # fmt: skip
    print(f"{result['runs']} runs ({result['new_runs']} new) in {result['wall_s']:.1f} s; wrote {result['report']}")
    for missing in result["missing"]:
        print(f"not drawn: {missing}")
    return 0


COMMAND = Command(
    "reproduce", "rerun the paper's comparison; write results.csv, figures, REPORT.md", add_arguments, run
)
