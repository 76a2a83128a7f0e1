"""The ``train`` benchmark suite: SB3 PPO's cost per env step, on our env and on Hopper-v5.

Every line uses the shipped PPO settings of ``VisoElasticBalance-v0`` (``train/hyperparams/
ppo.yml``: VecNormalize, 1024 steps per env per rollout, 10 epochs of 256-sample minibatches,
gSDE, 256x256 ReLU MLPs) with n_envs = 8 in a ``DummyVecEnv``, torch on one thread, so the
Hopper-v5 lines differ from ours only by the env. ``*_rollout_step_n8`` times
``model.collect_rollouts`` over one rollout (8 x 1024 env steps, policy forward included,
no update); ``*_learn_step_n8`` times a whole ``model.learn`` of one rollout (collection plus
the PPO update). Each run is one rollout, divided by its 8192 env steps; the model is warmed
up by one ``learn`` first.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from viscobal_env.errors import ConfigError

N_ENVS = 8


def _make_viscobal():
    import gymnasium as gym

    import viscobal_env  # noqa: F401  (registers the ids)

    return gym.make("VisoElasticBalance-v0")


def _make_hopper():
    import gymnasium as gym

    try:
        return gym.make("Hopper-v5")
    except (ImportError, gym.error.DependencyNotInstalled) as exc:
        raise ConfigError(f'the hopper_ppo lines need MuJoCo: pip install -e ".[bench]" ({exc})') from exc


def _ppo(make_env: Callable):
    """PPO with the shipped settings on 8 envs of ``make_env``, warmed up by one learn()."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    from train.hyperparameters import ALGORITHMS, load_hyperparams

    torch.set_num_threads(1)
    hp = load_hyperparams(ALGORITHMS["ppo"])
    venv = make_vec_env(make_env, n_envs=N_ENVS, seed=0, vec_env_cls=DummyVecEnv)
    if hp.normalize is not None:
        venv = VecNormalize(venv, **hp.normalize)
    model = PPO(env=venv, seed=0, device="cpu", verbose=0, **hp.model_kwargs)
    model.learn(model.n_steps * N_ENVS)
    return model


def _rollout_times(make_env: Callable, runs: int) -> list[float]:
    from stable_baselines3.common.callbacks import CallbackList

    model = _ppo(make_env)
    callback = CallbackList([])
    callback.init_callback(model)
    steps = model.n_steps * N_ENVS
    out = []
    for _ in range(max(3, runs // 6)):
        t0 = time.perf_counter()
        model.collect_rollouts(model.env, callback, model.rollout_buffer, n_rollout_steps=model.n_steps)
        out.append((time.perf_counter() - t0) / steps)
    model.env.close()
    return out


def _learn_times(make_env: Callable, runs: int) -> list[float]:
    model = _ppo(make_env)
    steps = model.n_steps * N_ENVS
    out = []
    for _ in range(max(3, runs // 20)):
        t0 = time.perf_counter()
        model.learn(steps, reset_num_timesteps=False)
        out.append((time.perf_counter() - t0) / steps)
    model.env.close()
    return out


def bench_ppo_rollout_step_n8(runs: int) -> list[float]:
    """PPO rollout collection on ``VisoElasticBalance-v0``, per env step (shipped settings, 8 envs)."""
    return _rollout_times(_make_viscobal, runs)


def bench_ppo_learn_step_n8(runs: int) -> list[float]:
    """A whole PPO ``learn`` of one rollout on ``VisoElasticBalance-v0``, per env step."""
    return _learn_times(_make_viscobal, runs)


def bench_hopper_ppo_rollout_step_n8(runs: int) -> list[float]:
    """The same PPO rollout collection on Gymnasium's Hopper-v5, per env step (needs the bench extra)."""
    return _rollout_times(_make_hopper, runs)


def bench_hopper_ppo_learn_step_n8(runs: int) -> list[float]:
    """The same whole PPO ``learn`` on Hopper-v5, per env step (needs the bench extra)."""
    return _learn_times(_make_hopper, runs)


TRAIN_SUITE: dict[str, Callable[[int], list[float]]] = {
    "ppo_rollout_step_n8": bench_ppo_rollout_step_n8,
    "ppo_learn_step_n8": bench_ppo_learn_step_n8,
    "hopper_ppo_rollout_step_n8": bench_hopper_ppo_rollout_step_n8,
    "hopper_ppo_learn_step_n8": bench_hopper_ppo_learn_step_n8,
}
