"""One training run of ``viscobal train``: settings, seeding, the SB3 loop, the run directory.

A run is (algorithm, seed) in ``<out>/<algo>/seed-<seed>/``::

    card.json                  what was run and how to reproduce it (``write_card``)
    model.zip                  the model at the end of the latest segment
    vecnormalize.pkl           its VecNormalize statistics (when the entry normalises)
    eval.jsonl                 one line per evaluation (``train.callbacks``): the learning curve
    checkpoints/               model_<N>_steps.zip, model_vecnormalize_<N>_steps.pkl, and for
                               SAC the newest model_replay_buffer_<N>_steps.pkl
    deployment.jsonl, deployed/  a residual run (>= 2 evaluation episodes): the validated
                               deployment applied as the evaluations come, its verdicts and the
                               policy it deploys (``train.validated_deployment``; ``deployed/``
                               is absent while the base controller alone is deployed)
    logs/from-<N>/             SB3's progress.csv and the training envs' monitor files
                               (episode return, length, state and snap cost) of the segment
                               that started at step N: monitor.csv for the batched env, one
                               <i>.monitor.csv per env otherwise
    tb/                        TensorBoard events, when tensorboard is installed

Seeding, all from the run seed s: SB3's ``set_random_seed(s)`` (Python, NumPy, torch) before
the model is built, and training env i of segment k (k = 0 for a fresh run, +1 per
``--resume``) resets first with seed ``s * 2**32 + k * 2**16 + i``, so runs of different seeds
never share an env stream (SB3's default, seed + i, makes seeds 0 and 1 share 7 of 8 streams
when n_envs = 8); a resumed segment reseeds the global generators from (s, k).
Evaluation episodes use their own fixed seeds (``train.callbacks.EVAL_SEED_BASE``) and the
training env's kwargs, or those kwargs updated by ``eval_env_kwargs`` (``--eval-env-kwargs``):
a policy trained in one setting and deployed in another (e.g. a residual trained under the
CoM-error gate and deployed under the predicted-fall gate, ``gate_predictor``) gets its learning
curve in the setting it is deployed in. Same
settings and seed on the same machine and versions give a bit-identical run (``torch`` with
one thread); a resumed run is not bit-identical to an uninterrupted one (a PPO rollout cut by
the checkpoint restarts, the generators restart).

Vectorisation (``vec_env``): "auto" (default) trains ``VisoElasticBalance-v0`` on the batched
env (``agents.sb3_vec_env.SB3VecEnv``, which records SB3's Monitor statistics itself: one
compiled call steps every robot, robot i the single env reset with seed base + i, as
``DummyVecEnv``'s env i) and every other env id, or an entry with an ``env_wrapper``, on a
``DummyVecEnv``. Measured on this project's 2-core machines with the shipped PPO settings
(n_envs 8), rollout collection per env step: ~60 us batched (``viscobal bench train``), ~110 us
DummyVecEnv, ~420 us SubprocVecEnv (whose pipe round trip per step costs more than the env
step it would parallelise); "batched", "dummy" and "subproc" force one. The batched env steps
its robots on ``env_threads`` threads (``--env-threads``; by default ``auto_env_threads``: one
for less than ``MIN_THREADED_ROBOT_MS`` of physics per step, else the CPUs the process may use
divided by the runs at once), with the same results on any number.
"""

from __future__ import annotations

import functools
import json
import os
import platform
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agents.run_files import (
    CARD_FILE,
    CHECKPOINT_PREFIX,
    CHECKPOINTS_DIR,
    MODEL_FILE,
    VECNORMALIZE_FILE,
    checkpoint_files,
    checkpoint_steps,
)
from train.hyperparameters import ALGORITHMS, Algorithm, Hyperparams, describe, load_hyperparams
from train.validated_deployment import DEFAULT_ALPHA, DeploymentTracker, check_rule, tracker_settings
from viscobal_env import RESIDUAL_ENV_ID
from viscobal_env.errors import ConfigError

EVAL_LOG = "eval.jsonl"
VEC_ENVS = ("auto", "batched", "dummy", "subproc")
#: Env ids the batched env serves (``SB3VecEnv``): the base env under both spellings.
BATCHED_ENV_IDS = ("VisoElasticBalance-v0", "ViscoElasticBalance-v0")
#: Largest run seed: s * 2**32 + k * 2**16 + i must stay below the evaluation seeds (2**62).
MAX_SEED = 2**30 - 1
#: Most training envs and resumed segments a run may have (each indexes 16 bits of the env seed).
MAX_ENVS = MAX_SEGMENTS = 2**16 - 1
#: Defaults of a fresh run (a resumed run takes its card's).
DEFAULT_EVAL_FREQ = 100_000
DEFAULT_EVAL_EPISODES = 5
DEFAULT_CHECKPOINT_FREQ = 500_000
#: The settings a resumed run must share with its card (those left out are taken from it): what
#: decides the trained weights, the learning curve and the validated deployment's verdicts.
RESUME_SETTINGS = (
    "env_kwargs", "eval_env_kwargs", "n_envs", "hyperparams_file", "params", "eval_freq", "eval_episodes",
    "deploy_alpha", "deploy_validation_episodes",
)  # fmt: skip
#: The settings a resumed run takes from its card when left out, and may change: how it runs
#: (checkpoints, vectorisation, threads), not what it computes.
RESUME_DEFAULTS = ("checkpoint_freq", "vec_env", "torch_threads", "env_threads")


def configure_torch(threads: int) -> None:
    """A training process's torch settings: ``threads`` intra-op threads, no argument checks in distributions.

    SB3 builds a ``torch.distributions.Normal`` from its own network's outputs at every policy
    call and scores its own samples; torch's default argument validation re-checks both each
    time (a few tensor reductions and a device sync): with them on, ``viscobal bench train``'s
    ``ppo_policy_overhead_step_n8`` (n_envs = 8, our 256x256 networks) measured 52.6 us per env
    step, with them off 45.1 us (one idle run each, same session). Turning them off changes no
    number: they only raise errors on invalid arguments.
    """
    import torch

    torch.set_num_threads(threads)
    torch.distributions.Distribution.set_default_validate_args(False)


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity mask, which follows ``taskset`` and Slurm)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity mask on this platform (macOS, Windows)
        return os.cpu_count() or 1


#: The least physics per batched step, in robot-milliseconds (n_envs x policy_period), worth
#: spreading over threads by default: a step of 32 holds ~150 us of compiled work, of which a
#: second thread saves far more than the pool's hand-off costs (2-11 us a step on the project's
#: 2-core machines: the batch step alone on 1 and 2 threads, against half the 1-thread time,
#: docs/performance.md). Below it the hand-off and the waking of the pool's threads eat the gain: n_envs 8
#: at 1 ms per step (8) ran PPO's rollouts no faster on 2 threads (-1.4 us per env step, paired
#: median over 40 interleaved rounds), n_envs 8 at 10 ms (80, the shipped PPO entry) 1-15 %
#: faster, and 32 robots at 1 ms stepped 1.05-1.4x faster (``viscobal bench env``).
MIN_THREADED_ROBOT_MS = 32


def auto_env_threads(n_envs: int, policy_period: int = 1, concurrent_runs: int = 1) -> int:
    """The batched env's threads by default: 1 below ``MIN_THREADED_ROBOT_MS``, else the CPUs a run may use.

    ``n_envs`` robots stepped ``policy_period`` ms each per env step; ``concurrent_runs`` runs
    share the CPUs this process may use; at most ``n_envs`` threads and numba's pool
    (``viscobal_env.thread_pool.pool_size``); 1 if numba's pool would run on its slow
    "workqueue" layer (``thread_pool.fast_layer_available``). The env's threads work only while it steps, and torch
    (one thread by default) only between steps, so a run uses its share of the CPUs for both.
    """
    from viscobal_env import thread_pool

    if n_envs * policy_period < MIN_THREADED_ROBOT_MS or not thread_pool.fast_layer_available():
        return 1
    return max(1, min(n_envs, thread_pool.pool_size(), usable_cpus() // max(1, concurrent_runs)))


def env_seed_base(seed: int, segment: int) -> int:
    """Reset seed of training env 0 of ``segment`` of run ``seed`` (env i adds i)."""
    return seed * 2**32 + segment * 2**16


@dataclass(frozen=True)
class RunConfig:
    """What ``viscobal train`` was asked for one seed; None means "the file's value" (or the card's with resume).

    Attributes:
        algo: a key of ``train.hyperparameters.ALGORITHMS``.
        seed: the run seed, in [0, MAX_SEED].
        out: the output directory; the run lives in ``out/<algo>/seed-<seed>``.
        timesteps: total environment steps of the run (a resumed run continues up to it; None
            resumes up to the card's target).
        env_kwargs: keyword arguments of ``gym.make(env_id, ...)``, ``max_episode_steps`` included.
        eval_env_kwargs: keys of ``env_kwargs`` replaced (or added) in the evaluation env only;
            None or {}: evaluate in the training env.
        n_envs: training envs.
        hyperparams: a zoo-format YAML file; None for the shipped one.
        params: entry keys overridden (``--params``).
        eval_freq, eval_episodes: evaluation every eval_freq total steps (0: start and end only)
            on eval_episodes episodes; None: ``DEFAULT_EVAL_FREQ``, ``DEFAULT_EVAL_EPISODES``.
        deploy_alpha, deploy_validation_episodes: the validated deployment's alpha and
            validation split (a residual run with >= 2 evaluation episodes only); None: the
            defaults of ``train.validated_deployment`` (0.05, 70 % of the episodes).
        checkpoint_freq: checkpoint every so many total steps (0: only at the end); None:
            ``DEFAULT_CHECKPOINT_FREQ``.
        vec_env: "auto", "batched", "dummy" or "subproc" (module docstring); None: "auto".
        torch_threads: ``torch.set_num_threads`` of the run; None: 1.
        env_threads: the batched env's ``threads`` (robots stepped at once; the same results
            with any number); None: ``auto_env_threads`` for ``concurrent_runs`` runs at once and
            the env kwargs' ``policy_period``.
            Other vectorisations step on one thread.
        concurrent_runs: how many runs share the machine (``--jobs``), for the default env_threads.
        progress_bar: SB3's progress bar (tqdm + rich).
        resume: continue from the newest checkpoint of the run directory.
    """

    algo: str
    seed: int
    out: Path
    timesteps: int | None = None
    env_kwargs: dict[str, Any] | None = None
    eval_env_kwargs: dict[str, Any] | None = None
    n_envs: int | None = None
    hyperparams: Path | None = None
    params: dict[str, Any] | None = None
    eval_freq: int | None = None
    eval_episodes: int | None = None
    deploy_alpha: float | None = None
    deploy_validation_episodes: int | None = None
    checkpoint_freq: int | None = None
    vec_env: str | None = None
    torch_threads: int | None = None
    env_threads: int | None = None
    concurrent_runs: int = 1
    progress_bar: bool = False
    resume: bool = False

    @property
    def run_dir(self) -> Path:
        """``out/<algo>/seed-<seed>``."""
        return Path(self.out) / self.algo / f"seed-{self.seed}"


@dataclass
class Plan:
    """A ``RunConfig`` resolved against its hyperparameter file (and, with resume, its card)."""

    config: RunConfig
    algorithm: Algorithm
    hyperparams: Hyperparams
    hyperparams_file: Path | None  # as given (None: shipped), for the card and the command
    env_kwargs: dict[str, Any]
    eval_overrides: dict[str, Any]  # keys of env_kwargs replaced in the evaluation env ({}: none)
    params: dict[str, Any]
    n_envs: int
    timesteps: int
    eval_freq: int
    eval_episodes: int
    checkpoint_freq: int
    vec_env: str
    torch_threads: int
    env_threads: int
    deployment: dict[str, Any] | None = None  # the validated deployment's settings (tracker_settings), if it applies
    card: dict[str, Any] | None = None  # the card of the run being resumed
    checkpoint: Path | None = None  # its newest checkpoint
    segment: int = 0
    command: list[str] = field(default_factory=list)

    @property
    def env_id(self) -> str:
        """The env id the algorithm trains in."""
        return self.algorithm.env_id

    @property
    def eval_env_kwargs(self) -> dict[str, Any]:
        """The evaluation env's kwargs: the training env's, updated by ``eval_overrides``."""
        return {**self.env_kwargs, **self.eval_overrides}


def _newest_checkpoint(run_dir: Path) -> Path | None:
    models = sorted((run_dir / CHECKPOINTS_DIR).glob(f"{CHECKPOINT_PREFIX}_*_steps.zip"), key=checkpoint_steps)
    return models[-1] if models else None


def _resumed_settings(config: RunConfig) -> tuple[dict[str, Any], Path, int]:
    """(card, newest checkpoint, next segment) of the run to resume, or ConfigError."""
    card_path = config.run_dir / CARD_FILE
    if not card_path.is_file():
        raise ConfigError(f"--resume: {str(config.run_dir)!r} holds no run (no {CARD_FILE}); drop --resume to start it")
    card = json.loads(card_path.read_text())
    checkpoint = _newest_checkpoint(config.run_dir)
    if checkpoint is None:
        raise ConfigError(f"--resume: {str(config.run_dir / CHECKPOINTS_DIR)!r} holds no checkpoint to continue from")
    segment = len(card.get("segments", []))
    if segment > MAX_SEGMENTS:
        raise ConfigError(f"--resume: the run already has {segment} segments (at most {MAX_SEGMENTS})")
    return card, checkpoint, segment


def plan(config: RunConfig) -> Plan:
    """Resolve and check ``config`` before anything runs; ConfigError names what is wrong.

    Checks: the algorithm, the seed range, the hyperparameter file and entry (with ``params``),
    n_envs, the evaluation, checkpoint and deployment settings, and for a fresh run that the run
    directory holds no run yet, for ``resume`` that it holds one whose card agrees with every
    ``RESUME_SETTINGS`` entry given (settings not given come from the card, ``_apply_card``).
    """
    if config.algo not in ALGORITHMS:
        raise ConfigError(f"unknown algorithm {config.algo!r}; valid: {sorted(ALGORITHMS)}")
    if not 0 <= config.seed <= MAX_SEED:
        raise ConfigError(f"seed must be in [0, {MAX_SEED}], got {config.seed}")
    algorithm = ALGORITHMS[config.algo]
    given = {
        "env_kwargs": config.env_kwargs,
        "eval_env_kwargs": config.eval_env_kwargs or None,
        "n_envs": config.n_envs,
        "hyperparams_file": None if config.hyperparams is None else str(Path(config.hyperparams).resolve()),
        "params": config.params,
        "eval_freq": config.eval_freq,
        "eval_episodes": config.eval_episodes,
        "deploy_alpha": config.deploy_alpha,
        "deploy_validation_episodes": config.deploy_validation_episodes,
    }
    runs = {
        "checkpoint_freq": config.checkpoint_freq, "vec_env": config.vec_env, "torch_threads": config.torch_threads,
        "env_threads": config.env_threads,
    }  # fmt: skip
    card, checkpoint, segment = _apply_card(config, given, runs)
    hyperparams_file = None if given["hyperparams_file"] is None else Path(given["hyperparams_file"])
    params = dict(given["params"] or {})
    hp = load_hyperparams(algorithm, hyperparams_file, params)
    if card is not None and card["hyperparams"]["entry"] != hp.entry:
        old = card["hyperparams"]["entry"]
        changed = sorted(k for k in {*old, *hp.entry} if old.get(k) != hp.entry.get(k))
        raise ConfigError(f"--resume: the entry of {hp.path} changed since the run started (keys {changed})")
    env_kwargs = dict(hp.env_kwargs if given["env_kwargs"] is None else given["env_kwargs"])
    n_envs = hp.n_envs if given["n_envs"] is None else given["n_envs"]
    if not 1 <= n_envs <= MAX_ENVS:
        raise ConfigError(f"n_envs must be in [1, {MAX_ENVS}], got {n_envs}")
    if config.timesteps is not None:
        timesteps = config.timesteps
    else:
        timesteps = hp.n_timesteps if card is None else card["target_timesteps"]
    if timesteps < 1:
        raise ConfigError(f"timesteps must be >= 1, got {timesteps}")
    eval_episodes = _at_least("eval_episodes", given["eval_episodes"], DEFAULT_EVAL_EPISODES, 1)
    vec_env = "auto" if runs["vec_env"] is None else runs["vec_env"]
    if vec_env not in VEC_ENVS:
        raise ConfigError(f"vec_env must be one of {list(VEC_ENVS)}, got {vec_env!r}")
    kind = _vec_env_kind(vec_env, algorithm.env_id, hp)
    env_threads = _env_threads(config, kind, n_envs, env_kwargs.get("policy_period", 1), runs["env_threads"])
    return Plan(
        config=config,
        algorithm=algorithm,
        hyperparams=hp,
        hyperparams_file=hyperparams_file,
        env_kwargs=env_kwargs,
        eval_overrides=dict(given["eval_env_kwargs"] or {}),
        params=params,
        n_envs=n_envs,
        timesteps=timesteps,
        eval_freq=_at_least("eval_freq", given["eval_freq"], DEFAULT_EVAL_FREQ, 0, " total env steps"),
        eval_episodes=eval_episodes,
        checkpoint_freq=_at_least(
            "checkpoint_freq", runs["checkpoint_freq"], DEFAULT_CHECKPOINT_FREQ, 0, " total env steps"
        ),
        vec_env=vec_env,
        torch_threads=_at_least("torch_threads", runs["torch_threads"], 1, 1),
        env_threads=env_threads,
        deployment=_deployment_settings(
            algorithm.env_id, eval_episodes, given["deploy_alpha"], given["deploy_validation_episodes"]
        ),
        card=card,
        checkpoint=checkpoint,
        segment=segment,
    )


def _env_threads(config: RunConfig, kind: str, n_envs: int, policy_period: Any, resolved: int | None) -> int:
    """The run's env threads: the one given (checked), else the card's (if still valid), else ``auto_env_threads``.

    ``kind`` is the vectorisation (``vec_env_kind``); ``policy_period`` the env kwargs' (the
    env checks it: anything but an int counts as 1 here); ``resolved`` the given value or, when
    resuming without one, the card's. Only the batched env uses threads: another vectorisation
    runs on 1, and refuses a given value above 1.
    """
    from viscobal_env import thread_pool

    given = config.env_threads
    if kind != "batched":
        if given is not None and given != 1:
            raise ConfigError(
                f"env_threads must be 1 with vec_env {kind!r} (only the batched env steps its robots on several "
                f"threads), got {given}"
            )
        return 1
    high = min(n_envs, thread_pool.pool_size())
    if given is not None and not 1 <= given <= high:
        raise ConfigError(
            f"env_threads must be in [1, {high}] (at most n_envs = {n_envs} and numba's pool of "
            f"{thread_pool.pool_size()} threads, NUMBA_NUM_THREADS), got {given}"
        )
    if resolved is not None and 1 <= resolved <= high:  # given, or the card's if this machine can run it
        return resolved
    if not isinstance(policy_period, int) or isinstance(policy_period, bool) or policy_period < 1:
        policy_period = 1
    return auto_env_threads(n_envs, policy_period, config.concurrent_runs)


def _apply_card(config: RunConfig, given: dict[str, Any], runs: dict[str, Any]) -> tuple:
    """(card, newest checkpoint, segment) of a resumed run, ``given`` and ``runs`` completed from its card.

    A fresh run gets (None, None, 0) and must not find a run in its directory. A resumed run's
    ``RESUME_SETTINGS`` left out (None in ``given``) are its card's and those given must equal
    them; its ``RESUME_DEFAULTS`` left out (None in ``runs``) are its card's.
    """
    if not config.resume:
        if (config.run_dir / CARD_FILE).exists():
            raise ConfigError(
                f"{str(config.run_dir)!r} already holds a run: pass --resume to continue it, or choose another --out"
            )
        return None, None, 0
    card, checkpoint, segment = _resumed_settings(config)
    for key in RESUME_SETTINGS:
        recorded = _recorded_setting(card, key)
        if given[key] is None:
            given[key] = recorded
        elif given[key] != recorded:
            raise ConfigError(
                f"--resume: {key} = {given[key]!r} differs from the run's card ({recorded!r}); "
                "leave it out to keep the run's value"
            )
    for key in RESUME_DEFAULTS:
        if runs[key] is None:
            runs[key] = _recorded_setting(card, key)
    return card, checkpoint, segment


def _at_least(name: str, value: int | None, default: int, minimum: int, unit: str = "") -> int:
    """``value`` (``default`` when None), which must be >= ``minimum``."""
    resolved = default if value is None else value
    if resolved < minimum:
        raise ConfigError(f"{name} must be >= {minimum}{unit}, got {resolved}")
    return resolved


def _recorded_setting(card: dict[str, Any], key: str) -> Any:
    """Setting ``key`` of a run's card; cards written before a setting was recorded give its value in effect."""
    settings = card["settings"]
    if key in settings or key == "eval_env_kwargs":  # cards before eval_env_kwargs existed: no override
        return settings.get(key)
    if key in ("eval_freq", "eval_episodes"):
        return card["eval"]["freq" if key == "eval_freq" else "episodes"]
    if key in ("vec_env", "torch_threads", "env_threads"):  # the card's top level: vectorisation, threads
        return card.get(key)  # (env_threads: None in cards written before it was recorded, the default then)
    if key == "checkpoint_freq":  # not recorded before: the run's command line has it
        argv = card["argv"]
        return int(argv[argv.index("--checkpoint-freq") + 1]) if "--checkpoint-freq" in argv else None
    deployment = card.get("deployment")  # deploy_alpha, deploy_validation_episodes
    if deployment is None:
        return None
    return deployment["alpha" if key == "deploy_alpha" else "validation_episodes"]


def _deployment_settings(env_id: str, eval_episodes: int, alpha: float | None, validation_episodes: int | None):
    """The validated deployment's settings (``tracker_settings``) for a residual run with >= 2 evaluation episodes.

    None for any other run, which may not set them. Raises ConfigError for alpha outside (0, 1)
    or a validation split outside [1, eval_episodes - 1].
    """
    if env_id != RESIDUAL_ENV_ID or eval_episodes < 2:
        given = [name for name, value in (("deploy_alpha", alpha), ("deploy_validation_episodes", validation_episodes))
                 if value is not None]  # fmt: skip
        if given:
            raise ConfigError(
                f"{', '.join(given)} must be left out: the validated deployment applies to residual runs "
                f"({RESIDUAL_ENV_ID}) with eval_episodes >= 2, got {env_id} with eval_episodes {eval_episodes}"
            )
        return None
    check_rule(eval_episodes, validation_episodes, alpha, prefix="deploy_")
    return tracker_settings(eval_episodes, validation_episodes, DEFAULT_ALPHA if alpha is None else alpha)


def check_env_kwargs(env_id: str, env_kwargs: dict[str, Any], flag: str = "--env-kwargs", callbacks=()) -> None:
    """Build (and close) the env once, so that bad env kwargs fail before training.

    Each of ``callbacks`` (the hyperparameter entry's) with a ``check_env(env)`` method checks
    itself against that env too (``callbacks.RandomizationSchedule``: its changes).

    Raises:
        ConfigError: prefixed by ``flag`` (the option the kwargs came from), naming the argument.
    """
    try:
        env = make_env(env_id, **env_kwargs)
    except ConfigError as exc:
        raise ConfigError(f"{flag}: {exc}") from None
    try:
        for callback in callbacks:
            if hasattr(callback, "check_env"):
                callback.check_env(env)
    finally:
        env.close()


def make_env(env_id: str, **env_kwargs):
    """``gym.make(env_id, **env_kwargs)`` with the viscobal ids registered (also in a fresh subprocess).

    ``max_episode_steps`` among the kwargs sets the time limit. An argument the env does not
    take raises ``ConfigError`` naming it.
    """
    import gymnasium as gym

    import viscobal_env  # noqa: F401  (registers the ids)

    try:
        return gym.make(env_id, **env_kwargs)
    except TypeError as exc:
        raise ConfigError(f"{env_id} does not take these arguments: {exc}") from None


def vec_env_kind(plan: Plan) -> str:
    """What ``plan.vec_env`` means for this env id and entry: "batched", "dummy" or "subproc"."""
    return _vec_env_kind(plan.vec_env, plan.env_id, plan.hyperparams)


def _vec_env_kind(vec_env: str, env_id: str, hp: Hyperparams) -> str:
    batchable = env_id in BATCHED_ENV_IDS and hp.env_wrapper is None
    if vec_env == "auto":
        return "batched" if batchable else "dummy"
    if vec_env == "batched" and not batchable:
        raise ConfigError(
            f"vec_env='batched' serves {list(BATCHED_ENV_IDS)} without an env_wrapper; {env_id} "
            f"(env_wrapper {hp.env_wrapper!r}) needs 'dummy' or 'subproc'"
        )
    return vec_env


def _vec_env(plan: Plan, monitor_dir: Path):
    """The training VecEnv (Monitor on each env, the entry's wrapper), not yet normalised."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    hp = plan.hyperparams
    kind = vec_env_kind(plan)
    if kind == "batched":
        from agents.sb3_vec_env import SB3VecEnv
        from viscobal_env import MAX_EPISODE_STEPS

        env_kwargs = dict(plan.env_kwargs)
        limit = env_kwargs.pop("max_episode_steps", MAX_EPISODE_STEPS)
        info_keywords = tuple(hp.monitor_kwargs.get("info_keywords", ()))
        try:
            venv = SB3VecEnv(
                plan.n_envs, max_episode_steps=limit, step_info="ends", monitor=True,
                monitor_filename=str(monitor_dir / "monitor.csv"), monitor_info_keywords=info_keywords,
                threads=plan.env_threads, **env_kwargs,
            )  # fmt: skip
        except TypeError as exc:
            raise ConfigError(f"--env-kwargs: {plan.env_id} does not take these arguments: {exc}") from None
        venv.seed(env_seed_base(plan.config.seed, plan.segment))
        return venv
    return make_vec_env(
        functools.partial(make_env, plan.env_id),
        n_envs=plan.n_envs,
        seed=env_seed_base(plan.config.seed, plan.segment),
        env_kwargs=plan.env_kwargs,
        monitor_dir=str(monitor_dir),
        monitor_kwargs=hp.monitor_kwargs,
        wrapper_class=hp.env_wrapper,
        vec_env_cls=SubprocVecEnv if kind == "subproc" else DummyVecEnv,
    )


def tensorboard_available() -> bool:
    """True when the ``tensorboard`` package SB3's TensorBoard output needs is importable."""
    import importlib.util

    return importlib.util.find_spec("tensorboard") is not None


def _logger(run_dir: Path, segment_dir: Path):
    from stable_baselines3.common.logger import Logger, make_output_format

    formats = [make_output_format("csv", str(segment_dir))]
    if tensorboard_available():
        formats.append(make_output_format("tensorboard", str(run_dir / "tb")))
    return Logger(folder=str(segment_dir), output_formats=formats)


def versions() -> dict[str, str]:
    """Versions of Python and of the packages that decide a run's numbers."""
    import gymnasium
    import numpy
    import stable_baselines3
    import torch

    import viscobal_env

    return {
        "python": platform.python_version(),
        "viscobal": viscobal_env.__version__,
        "torch": torch.__version__,
        "stable_baselines3": stable_baselines3.__version__,
        "gymnasium": gymnasium.__version__,
        "numpy": numpy.__version__,
    }


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=2) + "\n")
    os.replace(tmp, path)


def write_card(plan: Plan, *, status: str, timesteps_done: int, segments: list[dict[str, Any]]) -> dict[str, Any]:
    """Write ``card.json`` of the run (atomically) and return it.

    The card holds the algorithm and SB3 class, the hyperparameters (file, its sha256, the entry
    with the overrides, and the resolved constructor arguments), the env id and kwargs, the seed
    and env seeding rule, target and reached timesteps, the wall time over all segments, the
    package versions, the status ("running", "complete", "interrupted"), one record per
    segment, and ``command``: the ``viscobal train`` command line that reruns it from scratch.
    """
    hp = plan.hyperparams
    card = {
        "algorithm": plan.algorithm.name,
        "sb3_class": plan.algorithm.sb3_class,
        "env_id": plan.env_id,
        "env_kwargs": plan.env_kwargs,
        "run_dir": str(plan.config.run_dir.resolve()),
        "seed": plan.config.seed,
        "env_seeds": "training env i of segment k resets first with seed * 2**32 + k * 2**16 + i",
        "n_envs": plan.n_envs,
        "normalize": hp.normalize,
        "hyperparams": {
            "file": str(hp.path),
            "shipped": plan.hyperparams_file is None,
            "sha256": hp.sha256,
            "entry": hp.entry,
            "resolved": describe(hp.model_kwargs),
        },
        "settings": {
            "env_kwargs": plan.env_kwargs,
            "eval_env_kwargs": plan.eval_overrides or None,
            "n_envs": plan.n_envs,
            "hyperparams_file": None if plan.hyperparams_file is None else str(plan.hyperparams_file),
            "params": plan.params,
            "eval_freq": plan.eval_freq,
            "eval_episodes": plan.eval_episodes,
            "deploy_alpha": None if plan.deployment is None else plan.deployment["alpha"],
            "deploy_validation_episodes": None if plan.deployment is None else plan.deployment["validation_episodes"],
            "checkpoint_freq": plan.checkpoint_freq,
        },
        "target_timesteps": plan.timesteps,
        "total_timesteps": int(timesteps_done),
        "wall_time_s": round(sum(s["wall_time_s"] for s in segments), 3),
        "status": status,
        "segments": segments,
        "eval": {
            "freq": plan.eval_freq,
            "episodes": plan.eval_episodes,
            "log": EVAL_LOG,
            "env_kwargs": plan.eval_env_kwargs,
        },
        "deployment": plan.deployment,
        "vec_env": vec_env_kind(plan),
        "torch_threads": plan.torch_threads,
        "env_threads": plan.env_threads,
        "tensorboard": tensorboard_available(),
        "versions": versions(),
        "command": shlex.join(plan.command),
        "argv": plan.command,
    }
    _write_json(plan.config.run_dir / CARD_FILE, card)
    return card


def _build_model(plan: Plan, venv):
    """A new model (seeded from the run seed) or the newest checkpoint's (resume), on ``venv``."""
    import numpy as np
    from stable_baselines3.common.utils import set_random_seed
    from stable_baselines3.common.vec_env import VecNormalize

    algorithm = plan.algorithm.sb3()
    hp = plan.hyperparams
    base = env_seed_base(plan.config.seed, plan.segment)
    if plan.checkpoint is None:
        if hp.normalize is not None:
            venv = VecNormalize(venv, **hp.normalize)
        # seed=: SB3 calls set_random_seed(seed) (Python, NumPy, torch) before building the policy
        model = algorithm(env=venv, seed=plan.config.seed, device="cpu", verbose=0, **hp.model_kwargs)
    else:
        _, stats, buffer = checkpoint_files(plan.checkpoint.parent, checkpoint_steps(plan.checkpoint))
        if hp.normalize is not None:
            if not stats.is_file():
                raise ConfigError(f"--resume: {str(stats)!r} (the statistics of {plan.checkpoint.name}) is missing")
            venv = VecNormalize.load(str(stats), venv)
        model = algorithm.load(plan.checkpoint, env=venv, device="cpu")
        if hasattr(model, "replay_buffer") and buffer.is_file():
            model.load_replay_buffer(buffer)
        generators = int(np.random.SeedSequence([plan.config.seed, plan.segment]).generate_state(1)[0])  # 32 bits
        set_random_seed(generators)
        model.action_space.seed(generators)
    venv.seed(base)  # replaces the seed + i that SB3's constructor/load set (module docstring)
    return model, venv


def _truncate_eval_log(path: Path, timesteps: int) -> None:
    """Drop the evaluations after ``timesteps`` (made after the checkpoint a resumed run restarts from)."""
    if path.is_file():
        rows = [line for line in path.read_text().splitlines() if json.loads(line)["timesteps"] <= timesteps]
        path.write_text("".join(f"{row}\n" for row in rows))


def train_run(plan: Plan) -> dict[str, Any]:
    """Train (or continue) one run as planned; returns its card.

    Raises:
        KeyboardInterrupt: after saving a checkpoint and the card (status "interrupted").
    """
    from train.callbacks import CostEvalCallback, RunCheckpointCallback

    configure_torch(plan.torch_threads)
    run_dir = plan.config.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    started = time.perf_counter()
    segments = list(plan.card["segments"]) if plan.card else []
    start_steps = checkpoint_steps(plan.checkpoint) if plan.checkpoint else 0
    if start_steps >= plan.timesteps:
        print(f"{run_dir}: already at {start_steps} >= {plan.timesteps} timesteps; nothing to do", flush=True)
        return plan.card
    _truncate_eval_log(run_dir / EVAL_LOG, start_steps if plan.checkpoint else -1)  # a fresh run: start anew
    segment_dir = run_dir / "logs" / f"from-{start_steps}"
    segment_dir.mkdir(parents=True, exist_ok=True)
    model, venv = _build_model(plan, _vec_env(plan, segment_dir))
    model.set_logger(_logger(run_dir, segment_dir))
    segment = {"start_timesteps": start_steps, "from_checkpoint": plan.checkpoint and plan.checkpoint.name}

    def record(status: str) -> dict[str, Any]:
        done = {**segment, "end_timesteps": int(model.num_timesteps), "wall_time_s": time.perf_counter() - started}
        return write_card(plan, status=status, timesteps_done=model.num_timesteps, segments=[*segments, done])

    checkpoints = RunCheckpointCallback(
        plan.checkpoint_freq, run_dir / CHECKPOINTS_DIR, on_save=functools.partial(record, "running")
    )
    make_eval_env = functools.partial(make_env, plan.env_id, **plan.eval_env_kwargs)
    record("running")
    tracker = None
    if plan.deployment is not None:

        def checkpoint_now() -> tuple[Path, Path]:
            path, stats, _ = checkpoint_files(run_dir / CHECKPOINTS_DIR, model.num_timesteps)
            if not path.is_file():
                checkpoints.save()
            return path, stats

        from eval.learning_curves import read_eval_log

        settings = plan.deployment
        tracker = DeploymentTracker(
            run_dir, make_eval_env, plan.eval_episodes, checkpoint_now, settings["validation_episodes"],
            settings["alpha"],
        )  # fmt: skip
        tracker.start(read_eval_log(run_dir) if (run_dir / EVAL_LOG).is_file() else [])
    evaluation = CostEvalCallback(
        make_eval_env,
        plan.env_id,
        plan.eval_env_kwargs,
        plan.eval_freq,
        plan.eval_episodes,
        run_dir / EVAL_LOG,
        wall_offset=sum(s["wall_time_s"] for s in segments),
        on_evaluation=None if tracker is None else tracker.observe,
    )
    try:
        model.learn(
            plan.timesteps - model.num_timesteps,
            callback=[*plan.hyperparams.make_callbacks(), checkpoints, evaluation],  # the file's first (zoo order)
            reset_num_timesteps=False,
            progress_bar=plan.config.progress_bar,
        )
    except KeyboardInterrupt:
        if getattr(checkpoints, "model", None) is not None:  # learn() got as far as starting the callbacks
            checkpoints.save()
        record("interrupted")
        raise
    finally:
        venv.close()
    checkpoints.save()
    model.save(run_dir / MODEL_FILE)
    vec_normalize = model.get_vec_normalize_env()
    if vec_normalize is not None:
        vec_normalize.save(str(run_dir / VECNORMALIZE_FILE))
    return record("complete")
