"""The ``viscobal`` console script: builds the parser from ``viscobal.commands`` and runs one."""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Sequence

from viscobal.commands import COMMANDS
from viscobal_env.errors import ConfigError


def build_parser() -> argparse.ArgumentParser:
    """The parser with one subparser per command of ``COMMANDS``."""
    parser = argparse.ArgumentParser(prog="viscobal", description="Balance control on visco-elastic ground.")
    sub = parser.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.add_arguments(sub.add_parser(command.name, help=command.help, description=command.help))
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``viscobal`` console script; returns the exit status.

    Exit status: 0 done, 2 a bad argument or configuration (the message says which), 1 an
    operating-system error (e.g. a file that cannot be written), 141 the output pipe closed
    (e.g. ``| head -1``), which ends the command quietly as Unix tools do.
    """
    args = build_parser().parse_args(argv)
    command = next(c for c in COMMANDS if c.name == args.command)
    try:
        return command.run(args)
    except (ConfigError, ValueError) as exc:
        print(f"viscobal {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # no second BrokenPipeError when Python flushes at exit
        return 141
    except OSError as exc:
        print(f"viscobal {args.command}: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
