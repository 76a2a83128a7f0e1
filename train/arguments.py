"""Command-line argument parsing shared by ``viscobal train`` and the ``python -m train.*`` scripts."""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from typing import Any

from viscobal_env.errors import ConfigError


def count(minimum: int) -> Callable[[str], int]:
    """An argparse type: an integer >= ``minimum``, also written like 5e6 (not inf, not nan)."""

    def parse(text: str) -> int:
        try:
            value = float(text)
        except ValueError:
            value = math.nan
        if not math.isfinite(value) or value != int(value) or value < minimum:
            raise argparse.ArgumentTypeError(f"must be an integer >= {minimum}, got {text!r}")
        return int(value)

    return parse


def parse_kwargs(flag: str, tokens: list[str]) -> dict[str, Any]:
    """``{"k": v, ...}`` from JSON objects and KEY=VALUE tokens (VALUE parsed as JSON); later keys win.

    Raises:
        ConfigError: a token that is neither, or a VALUE that is not JSON, naming the key.
    """
    out: dict[str, Any] = {}
    for token in tokens:
        if token.lstrip().startswith("{"):
            try:
                value = json.loads(token)
            except json.JSONDecodeError as exc:
                raise ConfigError(f"{flag}: {token!r} is not a JSON object ({exc})") from None
            if not isinstance(value, dict):
                raise ConfigError(f"{flag}: {token!r} is not a JSON object")
            out.update(value)
            continue
        key, sep, text = token.partition("=")
        if not sep or not key.isidentifier():
            raise ConfigError(f"{flag}: expected KEY=VALUE (VALUE in JSON) or a JSON object, got {token!r}")
        try:
            out[key] = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ConfigError(
                f"{flag} {key}: {text!r} is not a JSON value ({exc.msg}); "
                f"write strings in JSON quotes, e.g. {key}='\"{text}\"'"
            ) from None
    return out


class KwargsAction(argparse.Action):
    """An ``nargs="+"`` option whose tokens become one dict through ``parse_kwargs``.

    A bad token is an argparse error (usage, the message naming the flag and key, exit 2), as a
    bad count is.
    """

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        """Store ``parse_kwargs(option_string, values)`` as the option's value."""
        try:
            setattr(namespace, self.dest, parse_kwargs(option_string, values))
        except ConfigError as exc:
            parser.error(str(exc))
