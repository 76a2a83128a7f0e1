"""``VisoElasticBalanceResidual-v0``: learn a residual torque on top of a model-based controller.

``ResidualControllerWrapper`` runs a base controller (default TSID-Adm, gain set 2) through
``ControllerPolicy`` on every observation and applies

    action_env = clip(a_base + scale * a_residual, -1, 1)

where a_base = tau_base / limit and a_residual in [-1, 1] is the agent's action; the residual
torque is therefore at most ``scale`` times the torque limits (default 0.05: 15 N m at the
hips, 75 N at the knees). ``info["base_controller"]`` at reset records the base configuration
(JSON-serialisable) and each step's ``info["base_action"]`` the base action.

If the base controller fails (its QP has no solution), the episode terminates at that step
without stepping the robot: ``info["termination_reason"]`` = "controller-failed: ..." names the
failure, the reward is 0. Nothing is raised, so a training run survives it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agents.controller_policy import ControllerPolicy
from viscobal_env.biped_env import VisoElasticBalanceEnv, as_action
from viscobal_env.errors import ConfigError
from viscobal_env.validation import is_real, mapping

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
        config = {**DEFAULT_BASE, **mapping("base_controller", base_controller, DEFAULT_BASE)}
        if not is_real(residual_scale) or not 0.0 < residual_scale <= 1.0:
            raise ConfigError(
                f"residual_scale must be a finite number in (0, 1] (share of the torque limits), got {residual_scale!r}"
            )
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
        action = as_action(action)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite (4 residual torques in [-1, 1]), got {action.tolist()}")
        base, _ = self.base.predict(self._obs, episode_start=np.array([self._first]))
        self._first = False
        # a failed base controller returns all-NaN, which the env takes as its give-up signal
        total = np.clip(base + self.residual_scale * np.clip(action, -1.0, 1.0), -1.0, 1.0)
        obs, reward, terminated, truncated, info = self.env.step(total)
        self._obs = obs
        info = {**info, "base_action": base, "residual_clipped": bool(np.any(np.abs(action) > 1.0))}
        failure = self.base.failures[0]
        if failure is not None:
            info["termination_reason"] = f"controller-failed: base controller {failure}"
        return obs, reward, terminated, truncated, info


class VisoElasticBalanceResidualEnv(gym.Env):
    """The registered residual env: ``VisoElasticBalance-v0`` inside ``ResidualControllerWrapper``.

    A plain ``gym.Env`` that owns the wrapped env (so that it is its own ``unwrapped``, as
    Gymnasium's checker expects of a registered env). Keyword arguments: ``base_controller``,
    ``residual_scale`` (see the wrapper) and every ``VisoElasticBalanceEnv`` argument.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(self, base_controller: dict[str, Any] | None = None, residual_scale: float = 0.05, **env_kwargs):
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
