"""The subcommands of ``viscobal``, one module each; a new command is a module plus one line here."""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from viscobal_env.errors import ConfigError


@dataclass(frozen=True)
class Command:
    """One subcommand: its name, one-line help, its arguments and what it runs.

    ``run(args)`` returns the exit status; it raises ``ConfigError``/``ValueError`` for bad
    arguments (``viscobal.cli.main`` prints them without a traceback).
    """

    name: str
    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


def check_writable_dir(flag: str, path: Path) -> None:
    """Create directory ``path`` and check a file can be written there, or raise ``ConfigError``."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".viscobal-write-check-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"{flag} must be a directory viscobal can write, got {str(path)!r}: {exc}") from None


def _commands() -> tuple[Command, ...]:
    from viscobal.commands import bench, generalise, reproduce, simulate, train, tune

    return (reproduce.COMMAND, simulate.COMMAND, tune.COMMAND, bench.COMMAND, train.COMMAND, generalise.COMMAND)


COMMANDS: tuple[Command, ...] = _commands()
