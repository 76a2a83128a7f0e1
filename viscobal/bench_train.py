"""The ``train`` benchmark suite: SB3 PPO's cost per env step, on our env and on Hopper-v5.

Every line uses the shipped PPO settings of ``VisoElasticBalance-v0`` (``train/hyperparams/
ppo.yml``: VecNormalize, 256 steps per env per rollout, 10 epochs of 256-sample minibatches,
256x256 MLPs; torch as ``viscobal train`` sets it: one thread, no distribution argument
checks) with n_envs = 8 on the env's default settings (one 1 ms control step per env step), so
the Hopper-v5 lines differ from ours only by the env and its vectorisation: ours run on the
batched env as ``viscobal train`` does for one run (``SB3VecEnv`` with ``step_info="ends"``,
recording SB3's Monitor statistics itself, its robots stepped on ``train.run.auto_env_threads``
threads, the line's ``env_threads`` field: one, as 8 robots of 1 ms a step are too little work
to share), Hopper on SB3's
``DummyVecEnv`` of ``Monitor``-ed envs (one thread: MuJoCo steps one env at a time there).
``*_rollout_step_n8`` times ``model.collect_rollouts`` over one rollout (8 x 256 env steps,
policy forward included, no update); ``*_learn_step_n8`` times a whole ``model.learn`` of one
rollout (collection plus the PPO update). Each run is one rollout, divided by its env steps; every model is warmed up by
one ``learn`` first. ``ppo_policy_overhead_step_n8`` is the floor all share: the same rollout
collection on an env that costs nothing (a fixed observation, never done).

The lines that are compared are measured **interleaved**: the three rollout lines' models are
built first and then take turns, one rollout each per round (floor, ours, Hopper, floor, ...),
and likewise the two learn lines, so that a slow spell of the machine (the floor has been seen
to move between 75 and 125 us per step from one run to the next) falls on all of them alike
instead of on whichever line happened to run then. Each Hopper line carries ``x_ours``, its
median over our line's: the ratio the issue's acceptance asks about. The Hopper rollout line also
carries ``x_free_env``, its median over the floor's: the ``x_ours`` an env that cost nothing would
score in the same run, the ceiling of ``x_ours`` (SB3's own work per step is in both lines).
Each ratio also comes round by round, ``x_ours_paired`` and ``x_free_env_paired``: the median of
the rounds' ratios and its distribution-free confidence interval (``viscobal.bench_stats``), so
that a verdict such as "Hopper costs at least 3x ours in this run" can be read beyond the
machine's noise (it holds so only if the interval's ``low`` is above 3).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

from viscobal.bench_stats import paired_ratio
from viscobal_env.errors import ConfigError

N_ENVS = 8


def _viscobal_vec_env():
    """8 robots of ``VisoElasticBalance-v0`` on the batched env, seeded 0..7, as ``viscobal train`` runs them."""
    from agents.sb3_vec_env import SB3VecEnv

    venv = SB3VecEnv(N_ENVS, step_info="ends", monitor=True, threads=_env_threads())
    venv.seed(0)
    return venv


def _null_vec_env():
    """8 envs of a free env with our spaces: what SB3 itself costs per env step."""
    import numpy as np
    from stable_baselines3.common.vec_env import VecEnv

    from agents.sb3_vec_env import SB3VecEnv

    spaces = SB3VecEnv(1)

    class NullVecEnv(VecEnv):
        def __init__(self):
            super().__init__(N_ENVS, spaces.observation_space, spaces.action_space)
            self._obs = np.zeros((N_ENVS, *spaces.observation_space.shape), dtype=np.float32)
            self._rewards = np.zeros(N_ENVS, dtype=np.float32)
            self._dones = np.zeros(N_ENVS, dtype=bool)

        def reset(self):
            return self._obs.copy()

        def step_async(self, actions):
            pass

        def step_wait(self):
            return self._obs.copy(), self._rewards.copy(), self._dones.copy(), [{} for _ in range(N_ENVS)]

        def close(self):
            pass

        def get_attr(self, attr_name, indices=None):
            return [None] * N_ENVS

        def set_attr(self, attr_name, value, indices=None):
            pass

        def env_method(self, method_name, *args, indices=None, **kwargs):
            return [None] * N_ENVS

        def env_is_wrapped(self, wrapper_class, indices=None):
            return [False] * N_ENVS

    spaces.close()
    return NullVecEnv()


def _hopper_vec_env():
    """8 Monitor-ed Hopper-v5 envs in a DummyVecEnv, seeded 0..7."""
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv

    return make_vec_env(_make_hopper, n_envs=N_ENVS, seed=0, vec_env_cls=DummyVecEnv)


def _make_hopper():
    import gymnasium as gym

    try:
        return gym.make("Hopper-v5")
    except (ImportError, gym.error.DependencyNotInstalled) as exc:
        raise ConfigError(f'the hopper_ppo lines need MuJoCo: pip install -e ".[bench]" ({exc})') from exc


def _ppo(make_vec_env: Callable):
    """PPO with the shipped settings on the 8 envs of ``make_vec_env()``, warmed up by one learn()."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecNormalize

    from train.hyperparameters import ALGORITHMS, load_hyperparams
    from train.run import configure_torch

    configure_torch(1)
    hp = load_hyperparams(ALGORITHMS["ppo"])
    venv = make_vec_env()
    if hp.normalize is not None:
        venv = VecNormalize(venv, **hp.normalize)
    model = PPO(env=venv, seed=0, device="cpu", verbose=0, **hp.model_kwargs)
    model.learn(model.n_steps * N_ENVS)
    return model


def _interleaved(makers: dict[str, Callable], time_one: Callable, rounds: int) -> dict[str, list[float]]:
    """Per name, ``rounds`` timings of ``time_one(model)`` on PPO over ``makers[name]()``, taken in turns."""
    models = {name: _ppo(make) for name, make in makers.items()}
    out: dict[str, list[float]] = {name: [] for name in makers}
    for _ in range(rounds):
        for name, model in models.items():
            out[name].append(time_one(model))
    for model in models.values():
        model.env.close()
    return out


def _rollout_time(model) -> float:
    """Seconds per env step of one ``collect_rollouts`` of ``model`` (no update)."""
    from stable_baselines3.common.callbacks import CallbackList

    callback = CallbackList([])
    callback.init_callback(model)
    t0 = time.perf_counter()
    model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=model.n_steps)
    return (time.perf_counter() - t0) / (model.n_steps * N_ENVS)


def _learn_time(model) -> float:
    """Seconds per env step of one whole ``learn`` of one rollout of ``model`` (collection and update)."""
    steps = model.n_steps * N_ENVS
    t0 = time.perf_counter()
    model.learn(steps, reset_num_timesteps=False)
    return (time.perf_counter() - t0) / steps


def bench_ppo_rollouts(runs: int) -> dict:
    """PPO rollout collection per env step on the free env, ``VisoElasticBalance-v0`` and Hopper-v5, interleaved.

    The Hopper-v5 line needs the bench extra (MuJoCo); without it this raises ConfigError.
    """
    makers = {
        "ppo_policy_overhead_step_n8": _null_vec_env,
        "ppo_rollout_step_n8": _viscobal_vec_env,
        "hopper_ppo_rollout_step_n8": _hopper_vec_env,
    }
    times = _interleaved(makers, _rollout_time, max(3, runs // 6))
    hopper = "hopper_ppo_rollout_step_n8"
    lines = _with_ratios(times, hopper, {"x_ours": "ppo_rollout_step_n8", "x_free_env": "ppo_policy_overhead_step_n8"})
    return {**lines, "ppo_rollout_step_n8": (times["ppo_rollout_step_n8"], _threads_field())}


def _env_threads() -> int:
    """The threads our lines' batched env steps its robots on: ``viscobal train``'s default for one run."""
    from train.run import auto_env_threads

    return auto_env_threads(N_ENVS)


def _threads_field() -> dict:
    """The ``env_threads`` field of our lines."""
    return {"env_threads": _env_threads()}


def bench_ppo_learns(runs: int) -> dict:
    """A whole PPO ``learn`` of one rollout per env step on ``VisoElasticBalance-v0`` and Hopper-v5, interleaved."""
    makers = {"ppo_learn_step_n8": _viscobal_vec_env, "hopper_ppo_learn_step_n8": _hopper_vec_env}
    times = _interleaved(makers, _learn_time, max(6, runs // 10))
    lines = _with_ratios(times, "hopper_ppo_learn_step_n8", {"x_ours": "ppo_learn_step_n8"})
    return {**lines, "ppo_learn_step_n8": (times["ppo_learn_step_n8"], _threads_field())}


def _with_ratios(times: dict[str, list[float]], hopper: str, over: dict[str, str]) -> dict:
    """``times`` with the Hopper line's extra fields, per field of ``over`` (name: line).

    The field is the Hopper median over that line's median; ``<field>_paired`` the round-by-round
    ratios' median and interval (``viscobal.bench_stats``).
    """
    hopper_median = statistics.median(times[hopper])
    fields = {}
    for field, line in over.items():
        fields[field] = round(hopper_median / statistics.median(times[line]), 3)
        fields[f"{field}_paired"] = paired_ratio(times[hopper], times[line])
    return {**times, hopper: (times[hopper], fields)}


#: Each entry gives several lines, measured together (module docstring); their names are its keys.
TRAIN_SUITE: dict[str, Callable[[int], dict]] = {
    "ppo_rollouts": bench_ppo_rollouts,
    "ppo_learns": bench_ppo_learns,
}
