"""``viscobal bench``: run a benchmark suite, one line per benchmark."""

from __future__ import annotations

import argparse

from viscobal.commands import Command
from viscobal_env.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``viscobal bench``."""
    parser.add_argument("suite", choices=("sim", "controllers", "grid", "env", "train"), help="benchmark suite")
    parser.add_argument("--json", action="store_true", help="print one JSON object per line")
    parser.add_argument("--runs", type=int, default=60, help="repetitions per benchmark (default 60)")


def run(args: argparse.Namespace) -> int:
    """Run the suite and print its lines."""
    from viscobal.bench import run_suite

    if args.runs < 1:
        raise ConfigError(f"--runs must be >= 1, got {args.runs}")
    run_suite(args.suite, runs=args.runs, as_json=args.json)
    return 0


COMMAND = Command("bench", "run benchmarks; one line per benchmark", add_arguments, run)
