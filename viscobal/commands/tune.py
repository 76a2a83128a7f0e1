"""``viscobal tune``: the paper's LQR gain tuning, printed and written to a gain file."""

from __future__ import annotations

import argparse
from pathlib import Path

from viscobal.commands import Command, check_writable_dir


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``viscobal tune``."""
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--out", default="gains.json", help="gain file to write (default gains.json here)")
    where.add_argument(
        "--update-package",
        action="store_true",
        help="overwrite the packaged controllers/data/gains.json, which the controllers load",
    )


def run(args: argparse.Namespace) -> int:
    """Print the gain tables and write the gain file (never the packaged one unless asked)."""
    from controllers.lqr_tuning import format_tables, write_gain_file
    from controllers.registry import GAIN_FILE

    target = GAIN_FILE if args.update_package else Path(args.out)
    check_writable_dir("--out", target.parent)
    print(format_tables())
    path = write_gain_file(target)
    print(f"wrote {path}")
    return 0


COMMAND = Command("tune", "LQR gain tuning: print the gain tables and write a gain file", add_arguments, run)
