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

The mapping is one compiled function, ``action_command``, on a packed configuration
(``ActionMap.packed``, ``A_*`` offsets) and a per-episode state row (``AS_*`` offsets: the
filtered action, tau_0, q_0, K_p, K_d), so that the env's compiled step (one robot or a batch,
``viscobal_env.env_core``) and ``ActionMap.command`` run the same arithmetic.
"""

from __future__ import annotations

import math

import numpy as np

from viscobal_env import validation
from viscobal_env.errors import ConfigError
from viscobal_env.jit import kernel
from viscobal_env.layout import TORQUE_LIMITS

ACTION_MODES = ("torque", "torque_offset", "joint_targets")
SMOOTHING = ("none", "lowpass", "rate")
#: Joint-target range at a = +-1 (rhip [rad], rknee [m], lhip [rad], lknee [m]).
DEFAULT_TARGET_RANGE = (0.2, 0.05, 0.2, 0.05)
#: Defaults of the other action settings (``ActionMap`` and the env's arguments of the same meaning).
DEFAULT_ACTION_SCALE = 0.1  # share of the torque limits
DEFAULT_SMOOTHING_HZ = 20.0  # [Hz]
DEFAULT_RATE_LIMIT = 20.0  # [1/s]
JOINT_PD_KP_SCALE = 1.0e4  # [1/s^2] K_p = scale diag(M0)_j
JOINT_PD_KD_SCALE = 200.0  # [1/s] K_d = scale diag(M0)_j

#: ``ActionMap.packed``: mode and smoothing (indices in ACTION_MODES, SMOOTHING), the low-pass
#: gain 1 - exp(-2 pi f dt), action_scale, rate_limit * dt, target_range (4), 1 / limits (4).
A_MODE, A_SMOOTHING, A_LOWPASS_GAIN, A_SCALE, A_RATE_STEP, A_TARGET_RANGE, A_INV_LIMITS = 0, 1, 2, 3, 4, 5, 9
ACTION_PARAMS_SIZE = 13
#: Per-episode state row: filtered action (4), tau_0 (4), q_0 (4), K_p (4), K_d (4).
AS_FILTERED, AS_TAU0, AS_Q0, AS_KP, AS_KD = 0, 4, 8, 12, 16
ACTION_STATE_SIZE = 20


@kernel
def action_command(params, state, action, q_joints, v_joints, out):
    """Write this 1 ms step's command in limit units (u / limits) into ``out`` (module docstring).

    ``action`` is the held action (finite), ``state`` the episode's row (its filtered action is
    updated), ``q_joints``/``v_joints`` the true joint positions and velocities (read by
    "joint_targets" only).
    """
    mode = params[A_MODE]
    smoothing = params[A_SMOOTHING]
    for j in range(4):
        a = action[j]
        if smoothing == 1.0:
            c = min(max(a, -1.0), 1.0)
            f = state[AS_FILTERED + j]
            a = f + params[A_LOWPASS_GAIN] * (c - f)
            state[AS_FILTERED + j] = a
        elif smoothing == 2.0:
            c = min(max(a, -1.0), 1.0)
            a = min(max(state[AS_FILTERED + j] + c * params[A_RATE_STEP], -1.0), 1.0)
            state[AS_FILTERED + j] = a
        if mode == 0.0:
            out[j] = a
        elif mode == 1.0:
            out[j] = state[AS_TAU0 + j] * params[A_INV_LIMITS + j] + params[A_SCALE] * a
        else:
            target = state[AS_Q0 + j] + a * params[A_TARGET_RANGE + j]
            u = state[AS_TAU0 + j] + state[AS_KP + j] * (target - q_joints[j]) - state[AS_KD + j] * v_joints[j]
            out[j] = u * params[A_INV_LIMITS + j]


def reset_action_state(state: np.ndarray, tau0: np.ndarray, q_joints: np.ndarray, inertia_diag: np.ndarray) -> None:
    """Start an episode in a state row: a_f = 0, static torques tau_0, posture q_0 and the joint PD gains."""
    state[AS_FILTERED : AS_FILTERED + 4] = 0.0
    state[AS_TAU0 : AS_TAU0 + 4] = tau0
    state[AS_Q0 : AS_Q0 + 4] = q_joints
    state[AS_KP : AS_KP + 4] = JOINT_PD_KP_SCALE * inertia_diag
    state[AS_KD : AS_KD + 4] = JOINT_PD_KD_SCALE * inertia_diag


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
        action_scale: float = DEFAULT_ACTION_SCALE,
        target_range=DEFAULT_TARGET_RANGE,
        smoothing: str = "none",
        smoothing_hz: float = DEFAULT_SMOOTHING_HZ,
        rate_limit: float = DEFAULT_RATE_LIMIT,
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
        packed = np.zeros(ACTION_PARAMS_SIZE)
        packed[A_MODE] = ACTION_MODES.index(self.mode)
        packed[A_SMOOTHING] = SMOOTHING.index(self.smoothing)
        packed[A_LOWPASS_GAIN] = 1.0 - math.exp(-2.0 * math.pi * self.smoothing_hz * dt)
        packed[A_SCALE] = self.action_scale
        packed[A_RATE_STEP] = self.rate_limit * dt
        packed[A_TARGET_RANGE : A_TARGET_RANGE + 4] = self.target_range
        packed[A_INV_LIMITS : A_INV_LIMITS + 4] = 1.0 / TORQUE_LIMITS
        self.packed = packed
        self._state = np.zeros(ACTION_STATE_SIZE)
        self._out = np.zeros(4)
        self._zeros = np.zeros(4)

    def reset(self, tau0: np.ndarray, q_joints: np.ndarray, inertia_diag: np.ndarray) -> None:
        """Start an episode: static torques tau_0, reset posture q_0 and diag(M0) of the joints."""
        reset_action_state(self._state, tau0, q_joints, inertia_diag)

    def kernel_arguments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(parameters, state, output buffer) of ``action_command``.

        For a caller that runs ``command`` in its own compiled loop (``agents.residual``): the same
        state as ``command``'s, advanced alike.
        """
        return self.packed, self._state, self._out

    def command(self, action: np.ndarray, q_joints: np.ndarray | None, v_joints: np.ndarray | None) -> np.ndarray:
        """This 1 ms step's command in limit units (u / limits), from the held (finite) ``action``.

        ``q_joints``, ``v_joints`` (the true joint states) are read in "joint_targets" mode only
        and may be None otherwise. Returns this map's output buffer (overwritten by the next call).
        """
        action = np.ascontiguousarray(action, dtype=np.float64)
        q = self._zeros if q_joints is None else np.ascontiguousarray(q_joints, dtype=np.float64)
        v = self._zeros if v_joints is None else np.ascontiguousarray(v_joints, dtype=np.float64)
        action_command(self.packed, self._state, action, q, v, self._out)
        return self._out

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
