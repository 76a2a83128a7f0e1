"""Trained Stable-Baselines3 agents behind the same ``predict`` contract as ``ControllerPolicy``.

``load_agent(path)`` reads a run directory written by ``viscobal train`` (or one model file of
it: the final ``model.zip`` or a checkpoint ``checkpoints/model_<N>_steps.zip``) and returns a
``LearnedPolicy``: the SB3 model, the frozen observation-normalisation statistics saved next to
it (``vecnormalize.pkl`` / ``model_vecnormalize_<N>_steps.pkl``) and the run's ``card.json``
(algorithm, env id, env kwargs). ``predict`` takes **raw** env observations -- shape (23,) or
(n, 23) -- normalises them as SB3's ``VecNormalize.normalize_obs`` does with ``training=False``
(``clip((obs - mean) / sqrt(var + epsilon), -clip_obs, clip_obs)`` as float32), and returns the
model's actions, (4,) or (n, 4), so evaluation code can feed it the observations of a plain
``gym.make(policy.env_id, **policy.env_kwargs)``, exactly as it feeds a controller policy:

    >>> import gymnasium as gym, viscobal_env
    >>> from stable_baselines3.common.evaluation import evaluate_policy
    >>> policy = load_agent("runs/train/ppo/seed-0")  # doctest: +SKIP
    >>> env = gym.make(policy.env_id, **policy.env_kwargs)  # doctest: +SKIP
    >>> evaluate_policy(policy, env, n_eval_episodes=5)  # doctest: +SKIP

A residual agent's ``env_id`` is ``VisoElasticBalanceResidual-v0``: its actions are residuals,
to be fed to that env (which runs the base controller). The loaded model is for inference:
its learning-rate and clip-range schedules are replaced by constants on load and a SAC model
gets an empty one-transition replay buffer (continue training with ``viscobal train --resume``).
"""

from __future__ import annotations

import json
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from agents.run_files import CARD_FILE, MODEL_FILE, VECNORMALIZE_FILE, statistics_file
from viscobal_env.errors import ConfigError

#: SB3 algorithm classes a card may name.
ALGORITHM_CLASSES = ("PPO", "SAC")


class ObservationNormalizer:
    """Frozen observation normalisation: SB3's ``VecNormalize.normalize_obs`` math on a snapshot.

    Args:
        mean, var: the running mean and variance of the observations (``obs_rms``), copied.
        epsilon: added to the variance before the square root.
        clip_obs: the normalised observation is clipped to [-clip_obs, clip_obs].
    """

    def __init__(self, mean: np.ndarray, var: np.ndarray, epsilon: float, clip_obs: float) -> None:
        self.mean = np.array(mean, dtype=np.float64)
        self.var = np.array(var, dtype=np.float64)
        self.epsilon = float(epsilon)
        self.clip_obs = float(clip_obs)

    @classmethod
    def from_vecnormalize(cls, vec_normalize) -> ObservationNormalizer | None:
        """A snapshot of a ``VecNormalize``'s observation statistics; None if it does not normalise observations."""
        if vec_normalize is None or not vec_normalize.norm_obs:
            return None
        rms = vec_normalize.obs_rms
        return cls(rms.mean, rms.var, vec_normalize.epsilon, vec_normalize.clip_obs)

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """The normalised observation(s), float32, same shape as ``obs``."""
        normalized = np.clip((obs - self.mean) / np.sqrt(self.var + self.epsilon), -self.clip_obs, self.clip_obs)
        return normalized.astype(np.float32)


class LearnedPolicy:
    """An SB3 model plus its frozen observation normalisation, with ``ControllerPolicy``'s ``predict``.

    Args:
        model: a Stable-Baselines3 algorithm (PPO, SAC) or anything with its ``predict``.
        normalizer: the frozen observation statistics, or None when the agent was trained on raw
            observations.
        env_id: the Gymnasium id the agent acts in.
        env_kwargs: the keyword arguments of ``gym.make(env_id, ...)`` it was trained with.
        card: the run's card (``card.json``), {} if there is none.
    """

    def __init__(
        self,
        model,
        normalizer: ObservationNormalizer | None,
        *,
        env_id: str,
        env_kwargs: dict[str, Any] | None = None,
        card: dict[str, Any] | None = None,
    ) -> None:
        self.model = model
        self.normalizer = normalizer
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs or {})
        self.card = dict(card or {})
        self._obs_shape = tuple(model.observation_space.shape)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's ``predict`` on raw observations: (action, state) for one (23,) or a batch (n, 23).

        ``deterministic`` defaults to True (the policy's mean action), as evaluation wants;
        ``state`` and ``episode_start`` are passed to the model (an MLP policy ignores them).
        """
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "predict() got an (observation, info) tuple: pass only the observation, e.g. "
                "obs, info = env.reset(); policy.predict(obs)"
            )
        obs = np.asarray(observation, dtype=np.float32)
        if obs.ndim not in (1, 2) or obs.shape[-1:] != self._obs_shape:
            size = self._obs_shape[0]
            raise ValueError(f"observation must have shape ({size},) or (n_envs, {size}), got {obs.shape}")
        if self.normalizer is not None:
            obs = self.normalizer(obs)
        return self.model.predict(obs, state=state, episode_start=episode_start, deterministic=deterministic)


def _model_files(path: Path) -> tuple[Path, Path, Path | None]:
    """(model zip, its VecNormalize pickle, the run's card or None) for a run dir or a model file."""
    if path.is_dir():
        return path / MODEL_FILE, path / VECNORMALIZE_FILE, path / CARD_FILE
    if not path.is_file():
        raise ConfigError(
            f"no trained agent at {str(path)!r}: give a run directory of `viscobal train` or a model .zip"
        )
    stats = statistics_file(path)
    cards = [d / CARD_FILE for d in (path.parent, path.parent.parent) if (d / CARD_FILE).is_file()]
    return path, stats, cards[0] if cards else None


def _read_card(path: Path | None, model_path: Path) -> dict[str, Any]:
    if path is None or not path.is_file():
        raise ConfigError(
            f"{str(model_path)!r} has no {CARD_FILE} beside it (or in the parent directory): load_agent needs the "
            "card of a `viscobal train` run to know the algorithm, env id and env kwargs"
        )
    card = json.loads(path.read_text())
    if card.get("sb3_class") not in ALGORITHM_CLASSES:
        raise ConfigError(
            f"{str(path)!r}: sb3_class must be one of {list(ALGORITHM_CLASSES)}, got {card.get('sb3_class')!r}"
        )
    return card


def load_agent(path: str | Path) -> LearnedPolicy:
    """The trained agent of a ``viscobal train`` run directory or of one of its model files.

    Args:
        path: a run directory (``<out>/<algo>/seed-<seed>``: ``model.zip``, ``vecnormalize.pkl``,
            ``card.json``), its ``model.zip``, or a checkpoint ``checkpoints/model_<N>_steps.zip``
            (normalisation statistics of the same step count, card of the run).

    Raises:
        ConfigError: no model, no card, or a card that says the run normalised observations
            while its statistics file is missing.
    """
    import stable_baselines3

    model_path, stats_path, card_path = _model_files(Path(path))
    if not model_path.is_file():
        raise ConfigError(f"no model file {str(model_path)!r} (has the run finished or saved a checkpoint?)")
    card = _read_card(card_path, model_path)
    algorithm = getattr(stable_baselines3, card["sb3_class"])
    # inference only: constant schedules, and no room reserved for SAC's replay buffer (300k transitions)
    inference = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0, "clip_range": lambda _: 0.0, "buffer_size": 1}
    model = algorithm.load(model_path, device="cpu", custom_objects=inference, print_system_info=False)
    normalizer = None
    if card.get("normalize") is not None:
        if not stats_path.is_file():
            raise ConfigError(f"the run normalised observations but {str(stats_path)!r} is missing")
        with stats_path.open("rb") as f:
            normalizer = ObservationNormalizer.from_vecnormalize(pickle.load(f))
    return LearnedPolicy(model, normalizer, env_id=card["env_id"], env_kwargs=card.get("env_kwargs"), card=card)


#: Where the repository ships its trained agents: ``trained/<algorithm>/seed-<seed>/``.
SHIPPED_DIR = Path(__file__).parent / "trained"


def shipped_agents(root: str | Path = SHIPPED_DIR) -> list[tuple[str, int, Path]]:
    """(algorithm, training seed, run directory) of every run under ``root`` with a model and a card.

    Sorted by algorithm, then seed, so that every caller lists the same agents in the same order.
    """
    out = []
    for run in Path(root).glob("*/seed-*"):
        seed = run.name.removeprefix("seed-")
        if seed.isdigit() and (run / MODEL_FILE).is_file() and (run / CARD_FILE).is_file():
            out.append((run.parent.name, int(seed), run))
    return sorted(out)
