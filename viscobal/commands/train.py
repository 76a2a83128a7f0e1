"""``viscobal train ALGO``: train PPO, SAC or residual PPO with Stable-Baselines3, one run per seed.

Each seed is a run directory ``OUT/ALGO/seed-SEED`` (layout in ``train.run``); ``--jobs N``
runs up to N seeds at once, each as its own ``viscobal train`` process logging to the run's
``train.log``. Everything is checked before the first run starts: the options, the
hyperparameter entry with ``--params``, the env kwargs (by building the env once), the run
directories (a fresh run must not overwrite one; ``--resume`` needs one).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import json
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from train.arguments import count, parse_kwargs
from train.hyperparameters import ALGORITHMS
from viscobal.commands import Command, check_writable_dir
from viscobal_env.errors import ConfigError


def _existing_file(text: str) -> Path:
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text!r}")
    return path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``viscobal train``."""
    parser.add_argument(
        "algo",
        choices=tuple(ALGORITHMS),
        help="ppo / sac on VisoElasticBalance-v0; residual-ppo: PPO on VisoElasticBalanceResidual-v0 (a residual "
        "on TSID-Adm)",
    )
    parser.add_argument(
        "--env-kwargs",
        nargs="+",
        action="extend",
        metavar="KEY=VALUE",
        help="env keyword arguments: KEY=VALUE with VALUE in JSON (e.g. stiffness_range=[0.1,1] "
        "max_episode_steps=2000) or one JSON object; replaces the file's env_kwargs (rl-zoo3's rule)",
    )
    parser.add_argument(
        "--eval-env-kwargs",
        nargs="+",
        action="extend",
        metavar="KEY=VALUE",
        help="evaluate in the training env with these keys replaced, same syntax (e.g. "
        "gate_predictor='\"tsid-adm-hard\"': train under one gate, get the learning curve under the one deployed)",
    )
    parser.add_argument(
        "--params",
        nargs="+",
        action="extend",
        metavar="KEY=VALUE",
        help="override hyperparameter entry keys, same syntax (e.g. n_steps=512 learning_rate='\"lin_1e-4\"')",
    )
    parser.add_argument("--timesteps", type=count(1), help="total env steps per run (default: the file's n_timesteps)")
    parser.add_argument("--seeds", type=count(0), nargs="+", default=[0], help="run seeds, one run each (default 0)")
    parser.add_argument("--jobs", type=count(1), default=1, help="seeds run at once, one process each (default 1)")
    parser.add_argument("--n-envs", type=count(1), help="training envs per run (default: the file's n_envs)")
    parser.add_argument(
        "--out", default="runs/train", help="output directory; runs go to OUT/ALGO/seed-SEED (default runs/train)"
    )
    parser.add_argument(
        "--hyperparams",
        type=_existing_file,
        metavar="FILE",
        help="rl-zoo3 YAML hyperparameter file (default: the shipped train/hyperparams/ppo.yml or sac.yml)",
    )
    parser.add_argument(
        "--resume",
        action="store_true",
        help="continue each run from its newest checkpoint (model, VecNormalize statistics, replay buffer, "
        "timestep count) up to --timesteps; settings left out are taken from its card.json (those that decide "
        "the results must not differ from it; --checkpoint-freq, --vec-env, --torch-threads and --env-threads may)",
    )
    parser.add_argument(
        "--eval-freq",
        type=count(0),
        help="evaluate every so many total env steps, and at the start and end (0: start and end only; default "
        "100000, with --resume the card's)",
    )
    parser.add_argument(
        "--eval-episodes",
        type=count(1),
        help="episodes per evaluation, fixed seeds (default 5, with --resume the card's)",
    )
    parser.add_argument(
        "--deploy-alpha",
        type=float,
        metavar="ALPHA",
        help="residual-ppo: the validated deployment's level, in (0, 1): an evaluation is accepted only if its "
        "paired 1 - ALPHA bootstrap return interval on the validation episodes lies above 0 (default 0.05, with "
        "--resume the card's; e.g. 0.05 / the number of evaluations for Bonferroni's correction)",
    )
    parser.add_argument(
        "--deploy-validation-episodes",
        type=count(1),
        metavar="N",
        help="residual-ppo: the first N evaluation episodes validate, the rest test the deployed policy "
        "(default 70 %% of --eval-episodes, with --resume the card's)",
    )
    parser.add_argument(
        "--checkpoint-freq",
        type=count(0),
        help="checkpoint every so many total env steps, and at the end (0: end only; default 500000, with --resume "
        "the card's)",
    )
    parser.add_argument(
        "--vec-env",
        choices=("auto", "batched", "dummy", "subproc"),
        help="auto (default; with --resume the card's): the batched env (one compiled call steps every robot) for "
        "VisoElasticBalance-v0, SB3's DummyVecEnv for the residual env; or force batched, dummy or SubprocVecEnv "
        "(slower on 2 cores, measured)",
    )
    parser.add_argument(
        "--torch-threads",
        type=count(1),
        help="torch threads per run (default 1, with --resume the card's: on 2 shared cores torch's default thread "
        "count made PPO 2.4-10x slower, its threads waiting on each other)",
    )
    parser.add_argument(
        "--env-threads",
        type=count(1),
        help="threads the batched env steps its robots on (the same results with any number; default: 1 when a "
        "step holds less than 32 robot-milliseconds of physics (n_envs x policy_period) or numba has no TBB/OpenMP, "
        "else the CPUs this process may use divided by the runs at once (--jobs), at most --n-envs; with --resume "
        "the card's; 1 for the other vectorisations)",
    )
    parser.add_argument(
        "--progress-bar",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="SB3's progress bar (needs tqdm and rich; default: on for one job on a terminal)",
    )
    parser.epilog = (
        "Each run writes model.zip, vecnormalize.pkl, card.json (settings, versions, the command that reruns it), "
        "eval.jsonl (mean reward, state cost [m], snap cost [m/s^4], fall rate, episode length per evaluation), "
        "checkpoints/ and logs/ (SB3 progress.csv, monitor files); TensorBoard events in tb/ when tensorboard is "
        "installed (the rl extra), otherwise CSV and JSON lines only."
    )


def train_argv(plan, *, resume: bool = False) -> list[str]:
    """The ``viscobal train`` command line of one planned run (every result-deciding setting spelled out)."""
    c = plan.config
    argv = ["viscobal", "train", c.algo, "--seeds", str(c.seed), "--timesteps", str(plan.timesteps)]
    argv += ["--n-envs", str(plan.n_envs)]
    if plan.env_kwargs or plan.hyperparams.env_kwargs:  # {} must be spelled out when it replaces the file's
        argv += ["--env-kwargs", json.dumps(plan.env_kwargs)]
    if plan.eval_overrides:
        argv += ["--eval-env-kwargs", json.dumps(plan.eval_overrides)]
    if plan.hyperparams_file is not None:
        argv += ["--hyperparams", str(plan.hyperparams_file)]
    if plan.params:
        argv += ["--params", json.dumps(plan.params)]
    argv += ["--eval-freq", str(plan.eval_freq), "--eval-episodes", str(plan.eval_episodes)]
    if plan.deployment is not None:
        argv += ["--deploy-alpha", repr(plan.deployment["alpha"])]
        argv += ["--deploy-validation-episodes", str(plan.deployment["validation_episodes"])]
    argv += ["--checkpoint-freq", str(plan.checkpoint_freq), "--vec-env", plan.vec_env]
    argv += ["--torch-threads", str(plan.torch_threads), "--env-threads", str(plan.env_threads), "--out", str(c.out)]
    return argv + (["--resume"] if resume else [])


def _progress_bar(args: argparse.Namespace) -> bool:
    available = all(importlib.util.find_spec(m) is not None for m in ("tqdm", "rich"))
    if args.progress_bar is None:
        return available and args.jobs == 1 and sys.stdout.isatty()
    if args.progress_bar and not available:
        raise ConfigError('--progress-bar needs tqdm and rich: pip install -e ".[rl]"')
    if args.progress_bar and args.jobs > 1:
        raise ConfigError("--progress-bar shows one run: it cannot be combined with --jobs > 1")
    return args.progress_bar


def _plans(args: argparse.Namespace) -> list:
    from train.run import RunConfig, check_env_kwargs, plan

    if len(set(args.seeds)) != len(args.seeds):
        raise ConfigError(f"--seeds lists a seed twice: {args.seeds}")
    out = Path(args.out)
    check_writable_dir("--out", out)
    env_kwargs = None if args.env_kwargs is None else parse_kwargs("--env-kwargs", args.env_kwargs)
    eval_env_kwargs = None if args.eval_env_kwargs is None else parse_kwargs("--eval-env-kwargs", args.eval_env_kwargs)
    params = None if args.params is None else parse_kwargs("--params", args.params)
    progress_bar = _progress_bar(args)
    plans = []
    for seed in args.seeds:
        config = RunConfig(
            algo=args.algo, seed=seed, out=out, timesteps=args.timesteps, env_kwargs=env_kwargs,
            eval_env_kwargs=eval_env_kwargs, n_envs=args.n_envs, hyperparams=args.hyperparams, params=params,
            eval_freq=args.eval_freq, eval_episodes=args.eval_episodes, deploy_alpha=args.deploy_alpha,
            deploy_validation_episodes=args.deploy_validation_episodes, checkpoint_freq=args.checkpoint_freq,
            vec_env=args.vec_env,
            torch_threads=args.torch_threads, env_threads=args.env_threads,
            concurrent_runs=min(args.jobs, len(args.seeds)), progress_bar=progress_bar, resume=args.resume,
        )  # fmt: skip
        p = plan(config)
        p.command = train_argv(p)
        plans.append(p)
    checked = []
    for p in plans:
        for flag, kwargs in (("--env-kwargs", p.env_kwargs), ("--eval-env-kwargs", p.eval_env_kwargs)):
            if (p.env_id, kwargs) not in checked:  # the training kwargs come first, with the callbacks to check
                callbacks = p.hyperparams.make_callbacks() if flag == "--env-kwargs" else ()
                check_env_kwargs(p.env_id, kwargs, flag, callbacks)
                checked.append((p.env_id, kwargs))
    return plans


def _summary(card: dict[str, Any]) -> str:
    line = f"{card['algorithm']} seed {card['seed']}: {card['total_timesteps']} steps, {card['wall_time_s']:.0f} s"
    line = f"{line}, {card['status']}"
    deployment = card.get("deployment")  # a residual run: the validated deployment's latest verdict
    log = Path(card["run_dir"]) / deployment["log"] if deployment else None
    lines = log.read_text().splitlines() if log is not None and log.is_file() else []
    if lines:
        steps = json.loads(lines[-1])["deployed_timesteps"]
        what = "the base alone" if steps is None else f"the policy of {steps} steps in {deployment['dir']}/"
        line = f"{line}; deployed: {what}"
    return line


@contextlib.contextmanager
def _sigterm_as_interrupt():
    """While inside, SIGTERM raises KeyboardInterrupt in the main thread (as Ctrl-C does); yields the signals seen.

    A run then saves a checkpoint and its card ("interrupted") on ``kill`` too, whatever the
    disposition of SIGINT it inherited (a shell's background job starts with SIGINT ignored).
    """
    terminated: list[int] = []

    def on_sigterm(signum, frame):
        terminated.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_sigterm)
    try:
        yield terminated
    finally:
        signal.signal(signal.SIGTERM, previous)


def _stopped(terminated: list[int], what: str) -> int:
    """The message and exit status of a run stopped by SIGTERM (128 + SIGTERM) or Ctrl-C (130)."""
    if terminated:
        print(f"viscobal train: stopped by SIGTERM; {what} saved a checkpoint; continue with --resume", file=sys.stderr)
        return 128 + signal.SIGTERM
    print(f"interrupted: {what} saved a checkpoint; continue with --resume", file=sys.stderr)
    return 130


def _run_parallel(plans: list, jobs: int) -> int:
    """Each plan as a ``viscobal train`` child process, ``jobs`` at a time; 0 if all succeed.

    Ctrl-C reaches the children from the terminal: they save a checkpoint and stop, and so does
    this process (exit status 130). A SIGTERM of this process is passed on to the running
    children, which take it as Ctrl-C (``_sigterm_as_interrupt``), so that a ``kill`` of the parent
    does not leave them training (exit status 128 + SIGTERM).
    """
    waiting = list(plans)
    running: dict[subprocess.Popen, Any] = {}
    failed = 0
    with _sigterm_as_interrupt() as terminated:
        try:
            while waiting or running:
                while waiting and len(running) < jobs:
                    p = waiting.pop(0)
                    p.config.run_dir.mkdir(parents=True, exist_ok=True)
                    log = (p.config.run_dir / "train.log").open("a")
                    argv = [sys.executable, "-m", "viscobal.cli", *train_argv(p, resume=p.config.resume)[1:]]
                    child = subprocess.Popen([*argv, "--no-progress-bar"], stdout=log, stderr=subprocess.STDOUT)
                    log.close()
                    running[child] = p
                    print(
                        f"started {p.config.algo} seed {p.config.seed} (pid {child.pid}): {p.config.run_dir}/train.log"
                    )
                child = _wait_any(running)
                p = running.pop(child)
                status = "done" if child.returncode == 0 else f"failed (exit status {child.returncode}, see train.log)"
                failed += child.returncode != 0
                print(f"{p.config.algo} seed {p.config.seed}: {status}", flush=True)
        except KeyboardInterrupt:  # after Ctrl-C the children got the terminal's SIGINT too; after SIGTERM, not
            signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the children are stopping: let them save their checkpoint
            if terminated:
                for child in running:
                    child.terminate()
            for child in running:
                child.wait()
            return _stopped(terminated, "runs")
    return 1 if failed else 0


def _wait_any(running: dict) -> subprocess.Popen:
    while True:
        for child in running:
            if child.poll() is not None:
                return child
        time.sleep(0.2)


def run(args: argparse.Namespace) -> int:
    """Plan every seed's run (all checks), then train them."""
    from train.run import configure_torch

    configure_torch(1)  # planning builds envs only; each run sets its own threads (train_run)
    plans = _plans(args)
    if args.jobs > 1 and len(plans) > 1:
        return _run_parallel(plans, args.jobs)
    from train.run import train_run

    with _sigterm_as_interrupt() as terminated:
        for p in plans:
            try:
                card = train_run(p)
            except KeyboardInterrupt:
                return _stopped(terminated, str(p.config.run_dir))
            print(f"{_summary(card)} -> {p.config.run_dir}", flush=True)
    return 0


COMMAND = Command("train", "train PPO, SAC or residual PPO (Stable-Baselines3) on the balance env", add_arguments, run)
