"""How ``VisoElasticBalance-v0`` turns an agent's action into joint torques, every 1 ms.

The agent's action a in [-1, 1]^4 is held for the policy period; each 1 ms control step the
inner loop maps it to a torque command u, given to the simulator as u / limits (the env's
compiled step clips that to [-1, 1], i.e. to the torque limits, and flags it):

=================  ====================================================================
``action_mode``    torque command u [N m, N, N m, N]
=================  ====================================================================
``"torque"``       u = a * limits (limits 300 N m hips, 1500 N knees): the raw torques
``"torque_offset"``u = tau_0 + a * action_scale * limits, tau_0 the static torques that
                   balance gravity on the pre-loaded springs at reset, so a = 0 stands
``"joint_targets"``u = tau_0 + K_p (q_0 + a * target_range - q) - K_d q', a 1 kHz joint PD
                   towards targets about the reset posture q_0 (K_p = 1e4 diag(M0),
                   K_d = 200 diag(M0): the stiff joint PD of the published Adm-Ctrl,
                   ~100 rad/s, critically damped); q, q' are the true joint states
=================  ====================================================================

Optional smoothing acts on the held action before the mapping, at 1 kHz:
``"lowpass"`` (first order, ``smoothing_hz`` cut-off: a_f += (1 - exp(-2 pi f dt)) (a - a_f))
and ``"rate"`` (the action is a rate: a_f = clip(a_f + a * rate_limit * dt, -1, 1), so a = 0
holds the command and the command moves at most ``rate_limit`` action units per second).
Both start from a_f = 0 at reset, the standing command of the offset and target modes.
"""

from __future__ import annotations

import math

import numpy as np

from viscobal_env import validation
from viscobal_env.errors import ConfigError
from viscobal_env.layout import TORQUE_LIMITS

ACTION_MODES = ("torque", "torque_offset", "joint_targets")
SMOOTHING = ("none", "lowpass", "rate")
#: Joint-target range at a = +-1 (rhip [rad], rknee [m], lhip [rad], lknee [m]).
DEFAULT_TARGET_RANGE = (0.2, 0.05, 0.2, 0.05)
JOINT_PD_KP_SCALE = 1.0e4  # [1/s^2] K_p = scale diag(M0)_j
JOINT_PD_KD_SCALE = 200.0  # [1/s] K_d = scale diag(M0)_j


class ActionMap:
    """The inner loop of one env: action parametrisation and smoothing (module docstring).

    Args:
        mode: one of ``ACTION_MODES``.
        action_scale: the share of the torque limits a = +-1 adds to tau_0 in "torque_offset",
            in (0, 1].
        target_range: joint-target offsets at a = +-1 for "joint_targets" [rad, m, rad, m].
        smoothing: one of ``SMOOTHING``.
        smoothing_hz: low-pass cut-off [Hz] for "lowpass".
        rate_limit: action units per second at a = +-1 for "rate" [1/s].
        dt: the inner-loop period [s].
    """

    def __init__(
        self,
        mode: str = "torque",
        *,
        action_scale: float = 0.1,
        target_range=DEFAULT_TARGET_RANGE,
        smoothing: str = "none",
        smoothing_hz: float = 20.0,
        rate_limit: float = 20.0,
        dt: float = 1e-3,
    ) -> None:
        self.mode = validation.choice("action_mode", mode, ACTION_MODES)
        self.action_scale = validation.real("action_scale", action_scale, "(share of the torque limits)", 1e-6, 1.0)
        self.target_range = validation.as_vector("target_range", target_range, 4, "rad, m, rad, m")
        if np.any(self.target_range <= 0) or np.any(self.target_range > 1.0):
            raise ConfigError(f"target_range entries must be in (0, 1] [rad, m], got {target_range!r}")
        self.smoothing = validation.choice("action_smoothing", smoothing, SMOOTHING)
        self.smoothing_hz = validation.real("smoothing_hz", smoothing_hz, "[Hz]", 1e-3, 1e3)
        self.rate_limit = validation.real("rate_limit", rate_limit, "[1/s] (action units per second)", 1e-3, 1e6)
        self.dt = dt
        self._alpha = 1.0 - math.exp(-2.0 * math.pi * self.smoothing_hz * dt)
        self._inv_limits = 1.0 / TORQUE_LIMITS
        self._filtered = np.zeros(4)
        self._tau0 = np.zeros(4)
        self._q0 = np.zeros(4)
        self._kp = np.zeros(4)
        self._kd = np.zeros(4)
        self._out = np.zeros(4)

    def reset(self, tau0: np.ndarray, q_joints: np.ndarray, inertia_diag: np.ndarray) -> None:
        """Start an episode: static torques tau_0, reset posture q_0 and diag(M0) of the joints."""
        self._filtered[:] = 0.0
        self._tau0[:] = tau0
        self._q0[:] = q_joints
        self._kp[:] = JOINT_PD_KP_SCALE * inertia_diag
        self._kd[:] = JOINT_PD_KD_SCALE * inertia_diag

    def command(self, action: np.ndarray, q_joints: np.ndarray, v_joints: np.ndarray) -> np.ndarray:
        """This 1 ms step's command in limit units (u / limits), from the held ``action``."""
        a = self._smooth(action)
        out = self._out
        if self.mode == "torque":
            out[:] = a
        elif self.mode == "torque_offset":
            out[:] = self._tau0 * self._inv_limits + self.action_scale * a
        else:
            target = self._q0 + a * self.target_range
            out[:] = (self._tau0 + self._kp * (target - q_joints) - self._kd * v_joints) * self._inv_limits
        return out

    def _smooth(self, action: np.ndarray) -> np.ndarray:
        if self.smoothing == "none":
            return action
        f = self._filtered
        if self.smoothing == "lowpass":
            f += self._alpha * (np.clip(action, -1.0, 1.0) - f)
        else:
            np.clip(f + np.clip(action, -1.0, 1.0) * (self.rate_limit * self.dt), -1.0, 1.0, out=f)
        return f

    def config(self) -> dict:
        """A JSON-serialisable description."""
        return {
            "action_mode": self.mode,
            "action_scale": self.action_scale,
            "target_range": self.target_range.tolist(),
            "action_smoothing": self.smoothing,
            "smoothing_hz": self.smoothing_hz,
            "rate_limit": self.rate_limit,
        }
