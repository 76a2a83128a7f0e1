"""``VisoElasticBalanceResidual-v0``: learn a residual torque on top of a model-based controller.

``ResidualControllerWrapper`` runs a base controller (default TSID-Adm, gain set 2) through
``agents.controller_policy.ControllerPolicy`` on every observation and applies

    action_env = clip(a_base + scale * a_residual, -1, 1)

where a_base = tau_base / limit and a_residual in [-1, 1] is the agent's action; the residual
torque is therefore at most ``scale`` times the torque limits (default 0.05: 15 N m at the
hips, 75 N at the knees). ``info["base_controller"]`` at reset records the base configuration
(JSON-serialisable) and each step's ``info["base_action"]`` the base action.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

DEFAULT_BASE = {"controller": "tsid-adm", "gain_index": 2, "estimator": "kinematic", "alpha": None}


class ResidualControllerWrapper(gym.Wrapper):
    """Adds a scaled residual action to a base controller's action (module docstring).

    Args:
        env: a ``VisoElasticBalance-v0`` env.
        base_controller: {"controller", "gain_index", "estimator", "alpha"} for
            ``ControllerPolicy``; missing keys take ``DEFAULT_BASE``.
        residual_scale: the residual's share of the torque limits, in (0, 1].
    """

    def __init__(self, env: gym.Env, base_controller: dict[str, Any] | None = None, residual_scale: float = 0.05):
        super().__init__(env)
        from agents.controller_policy import ControllerPolicy

        config = {**DEFAULT_BASE, **(base_controller or {})}
        unknown = sorted(set(config) - set(DEFAULT_BASE))
        if unknown:
            raise ValueError(f"unknown base_controller keys {unknown}; valid keys are {sorted(DEFAULT_BASE)}")
        if not (isinstance(residual_scale, (int, float)) and 0.0 < residual_scale <= 1.0):
            raise ValueError(f"residual_scale must be in (0, 1] (share of the torque limits), got {residual_scale!r}")
        self.base = ControllerPolicy(
            config["controller"], config["gain_index"], estimator=config["estimator"], alpha=config["alpha"]
        )
        self.base_config = self.base.config()
        self.residual_scale = float(residual_scale)
        self._obs = None

    def reset(self, **kwargs):
        """Reset the env and the base controller (and its EKF)."""
        obs, info = self.env.reset(**kwargs)
        self._obs = obs
        self._first = True
        info = {**info, "base_controller": dict(self.base_config), "residual_scale": self.residual_scale}
        return obs, info

    def step(self, action):
        """Step with clip(base action + scale * residual action, -1, 1)."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (4,):
            raise ValueError(f"action must have shape (4,) (residual in [-1, 1]), got shape {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action.tolist()}")
        base, _ = self.base.predict(self._obs, episode_start=np.array([self._first]))
        self._first = False
        total = np.clip(base + self.residual_scale * np.clip(action, -1.0, 1.0), -1.0, 1.0).astype(np.float32)
        obs, reward, terminated, truncated, info = self.env.step(total)
        self._obs = obs
        info = {**info, "base_action": base, "residual_clipped": bool(np.any(np.abs(action) > 1.0))}
        return obs, reward, terminated, truncated, info


class VisoElasticBalanceResidualEnv(gym.Env):
    """The registered residual env: ``VisoElasticBalance-v0`` inside ``ResidualControllerWrapper``.

    A plain ``gym.Env`` that owns the wrapped env (so that it is its own ``unwrapped``, as
    Gymnasium's checker expects of a registered env). Keyword arguments: ``base_controller``,
    ``residual_scale`` (see the wrapper) and every ``VisoElasticBalanceEnv`` argument.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(self, base_controller: dict[str, Any] | None = None, residual_scale: float = 0.05, **env_kwargs):
        from viscobal_env.biped_env import VisoElasticBalanceEnv

        self.inner = ResidualControllerWrapper(VisoElasticBalanceEnv(**env_kwargs), base_controller, residual_scale)
        base = self.inner.env
        self.action_space = base.action_space
        self.observation_space = base.observation_space
        self.metadata = base.metadata
        self.render_mode = base.render_mode
        self.observation_structure = base.observation_structure

    def reset(self, *, seed: int | None = None, options=None):
        """Reset the base env (seeded) and the base controller."""
        super().reset(seed=seed)
        if self.spec is not None and self.spec.max_episode_steps is not None:
            self.inner.env.spec = self.spec  # the base env reports the costs at the same limit
        return self.inner.reset(seed=seed, options=options)

    def step(self, action):
        """One control step with the residual action."""
        return self.inner.step(action)

    def render(self):
        """Render the base env."""
        return self.inner.env.render()

    def close(self) -> None:
        """Close the base env."""
        self.inner.close()
