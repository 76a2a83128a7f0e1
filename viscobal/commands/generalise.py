"""``viscobal generalise``: every policy on grounds of alpha 0.003-3, and the controllers with a wrong stiffness."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from viscobal.commands import Command, check_writable_dir
from viscobal_env.errors import ConfigError

#: Mirrors ``eval.generalisation`` (not imported here, so that ``viscobal --help`` stays fast).
DEFAULT_SEEDS = 10
ALPHAS = (0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
MAX_DURATION = 6.0


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``viscobal generalise``."""
    parser.add_argument(
        "--out", default="results/generalisation", help="output directory (default results/generalisation)"
    )
    parser.add_argument(
        "--seeds", type=int, default=DEFAULT_SEEDS, help=f"noise seeds per noisy condition (default {DEFAULT_SEEDS})"
    )
    parser.add_argument("--jobs", type=int, default=1, help="worker processes (default 1)")
    parser.add_argument(
        "--alphas",
        type=float,
        nargs="+",
        default=list(ALPHAS),
        metavar="ALPHA",
        help=f"ground stiffness multipliers (default {' '.join(f'{a:g}' for a in ALPHAS)})",
    )
    parser.add_argument(
        "--duration", type=float, default=MAX_DURATION, help=f"episode length [s], at most {MAX_DURATION:g} (default 6)"
    )
    parser.add_argument(
        "--agents",
        default=None,
        metavar="DIR",
        help="directory of trained agents, DIR/<algorithm>/seed-<seed>/ (default: the shipped agents/trained)",
    )


def check_args(args: argparse.Namespace) -> None:
    """Reject bad options before anything runs (``ConfigError`` naming the option)."""
    if args.seeds < 1:
        raise ConfigError(f"--seeds must be an integer >= 1 (noise seeds per noisy condition), got {args.seeds}")
    if args.jobs < 1:
        raise ConfigError(f"--jobs must be an integer >= 1, got {args.jobs}")
    if not 0.0 < args.duration <= MAX_DURATION:
        raise ConfigError(f"--duration must be in (0, {MAX_DURATION:g}] s, got {args.duration:g}")
    bad = [a for a in args.alphas if not (math.isfinite(a) and a > 0)]
    if bad or len(set(args.alphas)) != len(args.alphas):
        raise ConfigError(f"--alphas must be distinct finite numbers > 0, got {args.alphas}")
    if args.agents is not None and not Path(args.agents).is_dir():
        raise ConfigError(f"--agents must be a directory of trained agents, got {args.agents!r}")
    check_writable_dir("--out", Path(args.out))


def run(args: argparse.Namespace) -> int:
    """Run the sweep and write generalisation.csv, the figures and GENERALISATION.md."""
    check_args(args)
    from agents.loader import shipped_agents
    from eval.generalisation import generalise

    agents = shipped_agents() if args.agents is None else shipped_agents(args.agents)
    result = generalise(
        args.out, seeds=args.seeds, jobs=args.jobs, alphas=args.alphas, duration=args.duration, agents=agents
    )
    print(f"{result['runs']} runs ({len(agents)} agents) in {result['wall_s']:.1f} s; wrote {result['csv']}, "
          f"{', '.join(str(p) for p in result['figures'])} and {result['markdown']}")  # fmt: skip
    return 0


COMMAND = Command(
    "generalise",
    "every policy on grounds of alpha 0.003-3, noiseless and noisy, and the controllers with a wrong stiffness",
    add_arguments,
    run,
)
