"""The paper's model-based controllers behind Stable-Baselines3's ``predict`` contract.

``ControllerPolicy`` decodes each observation of ``VisoElasticBalance-v0`` (by the env's
``observation_structure``) into a ``Measurement``, runs one controller per sub-environment and
returns actions in [-1, 1] (torque / limit, clipped). It is stateful: ``episode_start[i]``
(which SB3's ``evaluate_policy`` sets after every ``done``) resets sub-env i's controller and
its EKF from that observation. One instance must not serve two concurrent evaluations.
``deterministic`` is accepted and ignored: the controllers are deterministic.

When a controller fails (``ControllerFailure``: its QP has no solution, or its momentum EKF's
step fails numerically, ``EstimatorFailure``), ``predict``
does not raise: it returns an all-NaN action for that sub-env, the env's give-up signal (the
env then terminates the episode with ``info["termination_reason"]`` = "policy-failed: ..."),
and records why in ``failures[i]`` until that sub-env's next episode start.

Example:
    >>> import gymnasium as gym, viscobal_env
    >>> from stable_baselines3.common.evaluation import evaluate_policy
    >>> env = gym.make("VisoElasticBalance-v0")
    >>> policy = ControllerPolicy("tsid-adm", gain_index=2)
    >>> evaluate_policy(policy, env, n_eval_episodes=1)  # doctest: +SKIP
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from controllers.errors import ControllerFailure
from controllers.registry import check_controller_name, make_controller
from viscobal_env.config import CONTROL_PERIOD, STIFFNESS_PRESETS
from viscobal_env.errors import ConfigError
from viscobal_env.jit import kernel
from viscobal_env.layout import OBS_SIZE, OBSERVATION_STRUCTURE, TORQUE_LIMITS
from viscobal_env.model import BipedModel
from viscobal_env.sensors import Measurement

#: The torque limits' reciprocals: a controller's action is clip(tau * INV_LIMITS, -1, 1) (``unit_action``).
INV_LIMITS = 1.0 / TORQUE_LIMITS
_GIVE_UP = np.full(4, np.nan, dtype=np.float32)  # the env's "cannot act" action (handed out as copies)


_S = OBSERVATION_STRUCTURE
# where each measured quantity starts in the observation (base pose: y, z, theta)
_POSE, _JOINT_POS = _S["base_pose"].start, _S["joint_pos"].start
_BASE_VEL, _JOINT_VEL = _S["base_vel"].start, _S["joint_vel"].start
_FORCES, _RATES = _S["contact_forces"].start, _S["contact_force_rates"].start
#: The entries of ``measurement_vector``'s output: q (8), v (7), f (4), df (4).
MEASUREMENT_SIZE = 23


@kernel(inline="always")
def clip_unit(x):
    """One number clipped to [-1, 1], NaN kept: ``np.clip(x, -1, 1)``'s value (for the compiled 1 kHz loops)."""
    if np.isnan(x):
        return x
    return min(max(x, -1.0), 1.0)


@kernel
def unit_action(tau, inv_limits):
    """A controller's torques [N m, N] as a float32 action: ``np.clip(tau * inv_limits, -1, 1)``, cast.

    The same operations as NumPy's (product, clip keeping NaN, round to the nearest float32),
    so the same bits, in one compiled call instead of three NumPy ones every millisecond.
    """
    out = np.empty(tau.shape[0], dtype=np.float32)
    for j in range(tau.shape[0]):
        out[j] = np.float32(clip_unit(tau[j] * inv_limits[j]))
    return out


@kernel
def measurement_vector(obs, out):
    """A measurement's arrays from one observation (float32 or float64), into ``out`` (``MEASUREMENT_SIZE``).

    out = (q, v, f, df): q = (base y, base z, cos theta, sin theta, the 4 joints) [m, -, rad, m]
    with theta widened to float64 first, v = (the base velocity in its frame, the 4 joint
    velocities), f the contact forces [N] and df their rates [N/s], as the observation holds
    them (``viscobal_env.layout``). numba's ``math.cos``/``math.sin`` are Python's, bit for bit
    (``tests/test_residual_period.py``). Returns False, and writes nothing, for an infinite base
    angle (whose cosine Python's ``math`` refuses).
    """
    theta = np.float64(obs[_POSE + 2])
    if np.isinf(theta):
        return False
    out[0] = np.float64(obs[_POSE])
    out[1] = np.float64(obs[_POSE + 1])
    out[2] = math.cos(theta)
    out[3] = math.sin(theta)
    for j in range(4):
        out[4 + j] = np.float64(obs[_JOINT_POS + j])
        out[11 + j] = np.float64(obs[_JOINT_VEL + j])
        out[15 + j] = np.float64(obs[_FORCES + j])
        out[19 + j] = np.float64(obs[_RATES + j])
    for j in range(3):
        out[8 + j] = np.float64(obs[_BASE_VEL + j])
    return True


def measurement_from_observation(obs: np.ndarray, t: float) -> Measurement:
    """Rebuild the controller's ``Measurement`` from one observation vector, shape (23,).

    Its q, v, f and df are views of one fresh array (``measurement_vector``), shared with
    nothing else. Raises ``ValueError`` for another shape or an infinite base angle.
    """
    obs = np.asarray(obs, dtype=np.float64)
    if obs.shape != (OBS_SIZE,):
        raise ValueError(f"observation must have shape ({OBS_SIZE},), got {obs.shape}")
    m = np.empty(MEASUREMENT_SIZE)
    if not measurement_vector(obs, m):
        raise ValueError(f"observation[{_POSE + 2}] (the base angle [rad]) must not be infinite, got {obs[_POSE + 2]}")
    return Measurement(t=t, q=m[0:8], v=m[8:15], f=m[15:19], df=m[19:23])


def alpha_from_observation(obs: np.ndarray) -> float:
    """The nominal stiffness alpha of an observation's log10_stiffness entry.

    The entry is float32, so 10**entry misses the alpha it encodes by up to ~1e-7 relative;
    an alpha within 1e-6 of one of the paper's grounds is that ground's exactly, so the
    controller gets the packaged gains rather than gains designed for a rounded alpha.
    """
    alpha = float(10.0 ** float(obs[OBSERVATION_STRUCTURE["log10_stiffness"]][0]))
    for ground in STIFFNESS_PRESETS.values():
        if abs(alpha - ground) <= 1e-6 * ground:
            return ground
    return alpha


def _check_schedule(gain_index) -> tuple[tuple[float, int], ...]:
    """``gain_index`` as a schedule ((alpha_max, index), ...); a plain index covers every alpha."""
    if isinstance(gain_index, (int, np.integer)) and not isinstance(gain_index, bool):
        return ((math.inf, int(gain_index)),)
    expected = "an integer or ((alpha_max, gain_index), ...) with increasing alpha_max > 0"
    try:
        pairs = tuple((float(a), i) for a, i in gain_index)
    except (TypeError, ValueError):
        raise ConfigError(f"gain_index must be {expected}, got {gain_index!r}") from None
    bounds = [a for a, _ in pairs]
    ok = pairs and all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for _, i in pairs)
    if not ok or any(a <= 0 for a in bounds) or bounds != sorted(set(bounds)):
        raise ConfigError(f"gain_index must be {expected}, got {gain_index!r}")
    return tuple((a, int(i)) for a, i in pairs)


class ControllerPolicy:
    """One of the four controllers at a gain set, as an SB3-style policy.

    Args:
        controller: "tsid-rigid", "adm-ctrl", "tsid-adm" or "tsid-flex-k".
        gain_index: the gain set (0 = largest w_u), or a schedule over the episode's nominal
            stiffness: ((alpha_max_1, index_1), (alpha_max_2, index_2), ...), increasing
            alpha_max, the first whose alpha_max exceeds alpha applying (the last covers the rest).
        estimator: "kinematic" (estimates = measurements, the noiseless study) or "ekf" (the
            momentum EKF, the noisy study); observations do not say whether the env is noisy,
            so choose the one matching the env's noise setting.
        alpha: the nominal ground stiffness the controller is tuned for; None reads it from
            each episode's first observation (log10_stiffness).

    The controller is (re)built at each episode start (``episode_start[i]``, or the first
    observation a sub-env sends), so the gains and the nominal stiffness follow the episode's
    ground when ``alpha`` is None.
    """

    def __init__(
        self, controller: str, gain_index: int = 0, *, estimator: str = "kinematic", alpha: float | None = None
    ):
        check_controller_name(controller)
        self.controller = controller
        self.gain_index = gain_index
        self._schedule = _check_schedule(gain_index)
        self.estimator = estimator
        self.alpha = alpha
        for index in {i for _, i in self._schedule}:  # validates every index the schedule can pick
            make_controller(controller, gain_index=index, alpha=alpha or 1.0, estimator=estimator)
        self._controllers: list[Any] = []
        self._steps: list[int] = []
        self.failures: list[str | None] = []
        self._model = BipedModel()

    def gain_for(self, alpha: float) -> int:
        """The gain set used on ground of nominal stiffness ``alpha``."""
        for alpha_max, index in self._schedule[:-1]:
            if alpha < alpha_max:
                return index
        return self._schedule[-1][1]

    def config(self) -> dict[str, Any]:
        """A JSON-serialisable description (recorded by the residual env at reset)."""
        return {
            "controller": self.controller,
            "gain_index": self.gain_index if isinstance(self.gain_index, int) else [list(p) for p in self._schedule],
            "estimator": self.estimator,
            "alpha": self.alpha,
        }

    def _start(self, i: int, obs: np.ndarray) -> None:
        alpha = self.alpha if self.alpha is not None else alpha_from_observation(obs)
        ctrl = make_controller(
            self.controller, gain_index=self.gain_for(alpha), alpha=alpha, model=self._model, estimator=self.estimator
        )
        ctrl.reset(measurement_from_observation(obs, 0.0))
        self._controllers[i] = ctrl
        self._steps[i] = 0
        self.failures[i] = None

    def torques(self, i: int, obs: np.ndarray) -> np.ndarray:
        """Joint torques of sub-env i for this observation [N m, N] (unclipped)."""
        meas = measurement_from_observation(obs, self._steps[i] * CONTROL_PERIOD)
        self._steps[i] += 1
        return self._controllers[i].compute(meas)

    def com_offset(self, i: int = 0) -> np.ndarray:
        """c_hat - c* [m] (y, z) of sub-env i: its controller's estimated CoM at the latest step from its reference."""
        ctrl = self._controllers[i]
        return ctrl.estimator.latest.com - ctrl.com_ref

    def com_velocity(self, i: int = 0) -> np.ndarray:
        """c_hat' [m/s] (y, z) of sub-env i: its controller's estimated CoM velocity at the latest step (a copy)."""
        return self._controllers[i].estimator.latest.com_vel.copy()

    def com_error(self, i: int = 0) -> float:
        """|c_hat - c*| [m] of sub-env i: the norm of ``com_offset``."""
        error = self.com_offset(i)
        return math.hypot(error[0], error[1])

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """SB3's ``predict``: actions in [-1, 1] for a single or batched observation.

        Returns:
            (actions, None): shape (4,) for one observation, (n_envs, 4) for a batch.
        """
        if isinstance(observation, tuple) and len(observation) == 2 and isinstance(observation[1], dict):
            raise ValueError(
                "predict() got an (observation, info) tuple: pass only the observation, e.g. "
                "obs, info = env.reset(); policy.predict(obs)"
            )
        obs = np.asarray(observation, dtype=np.float64)
        single = obs.ndim == 1
        batch = obs[None, :] if single else obs
        if batch.ndim != 2 or batch.shape[1] != OBS_SIZE:
            raise ValueError(f"observation must have shape ({OBS_SIZE},) or (n_envs, {OBS_SIZE}), got {obs.shape}")
        n = batch.shape[0]
        if len(self._controllers) != n:
            self._serve(n)
        starts = np.zeros(n, dtype=bool) if episode_start is None else np.asarray(episode_start, dtype=bool).reshape(n)
        actions = np.empty((n, 4), dtype=np.float32)
        for i in range(n):
            actions[i] = self._act(i, batch[i], bool(starts[i]))
        return (actions[0] if single else actions), None

    def act(self, observation: np.ndarray, episode_start: bool = False) -> np.ndarray:
        """``predict`` for a single env: ``predict(observation, episode_start=[episode_start])[0]``.

        The same float32 (4,) action, without ``predict``'s batch handling, for a loop that
        asks for one action every millisecond (the residual env): 19 against 24 us a call when
        it was added (TSID-Adm on a repeated observation, idle machine). ``observation`` must be
        one observation, shape (23,). Like a change of batch size in ``predict``, calling it on a
        policy that served a batch of several envs forgets them: every sub-env starts again at
        its next observation.
        """
        obs = np.asarray(observation, dtype=np.float64)
        if obs.shape != (OBS_SIZE,):
            raise ValueError(f"observation must have shape ({OBS_SIZE},) (one env), got {obs.shape}")
        if len(self._controllers) != 1:
            self._serve(1)
        return self._act(0, obs, bool(episode_start))

    def compiled_steps(self) -> tuple[tuple, tuple[np.ndarray, ...], np.ndarray] | None:
        """The arrays to run sub-env 0's next control steps in a caller's compiled loop, or None.

        (estimator arguments, controller arrays, CoM reference): the estimator's
        ``kernel_arguments`` (model parameters, terms buffer, estimate vector, filter workspace:
        empty for the kinematic estimator, the momentum EKF's otherwise) followed by the number
        of control steps served so far (the next step's measurement time is that times
        ``CONTROL_PERIOD``), ``TsidAdm.kernel_arguments``, and the controller's c* [m] (2,) (what
        ``com_offset`` subtracts); for ``agents.residual``'s compiled period. Only for one
        sub-env served, TSID-Adm on the compiled QP, started and not failed; the caller then
        books the steps with ``count_steps`` (and a failed one with ``fail_step``), so that this
        policy ends as if ``act`` had run each of them.
        """
        if self.controller != "tsid-adm" or len(self._controllers) != 1:
            return None
        ctrl = self._controllers[0]
        if ctrl is None or self.failures[0] is not None:
            return None
        arrays = ctrl.kernel_arguments()
        estimator = ctrl.estimator.kernel_arguments()
        if arrays is None or estimator is None:
            return None
        return (*estimator, self._steps[0]), arrays, ctrl.com_ref

    def count_steps(self, n: int, ang_mom: float, theta: float, estimates: int | None = None) -> None:
        """Book ``n`` control steps run compiled (``compiled_steps``), the last estimate's scalars.

        ``estimates``: the estimator updates they ran, ``n`` by default; ``n + 1`` when the next
        step's estimate ran before its QP failed (that step is then booked by ``fail_step``).
        """
        self._steps[0] += n
        self._controllers[0].estimator.record(n if estimates is None else estimates, ang_mom, theta)

    def fail_step(self, failed: int) -> np.ndarray:
        """Book a compiled control step whose QP ``failed`` (1 force, 2 whole-body): the give-up action.

        What ``act`` does when the controller raises: the failure recorded in ``failures[0]``
        with the step's time, and the all-NaN action.
        """
        t = self._steps[0] * CONTROL_PERIOD
        self._steps[0] += 1
        try:
            self._controllers[0].raise_failure(failed)
        except ControllerFailure as exc:
            self._record_failure(0, t, exc)
        return _GIVE_UP.copy()

    def _record_failure(self, i: int, t: float, exc: ControllerFailure) -> None:
        """Sub-env i's controller failed at time ``t`` [s]: ``failures[i]`` says so until its next episode."""
        self.failures[i] = f"{self.controller} failed at t = {t:.3f} s: {exc}"

    def _serve(self, n: int) -> None:
        """Forget every sub-env and serve ``n`` new ones (each starts at its first observation)."""
        self._controllers = [None] * n
        self._steps = [0] * n
        self.failures = [None] * n

    def _act(self, i: int, obs: np.ndarray, start: bool) -> np.ndarray:
        """Sub-env i's action, or all-NaN (the give-up signal) once its controller failed."""
        t = 0.0
        try:
            if start or self._controllers[i] is None:
                self._start(i, obs)
            elif self.failures[i] is not None:
                return _GIVE_UP.copy()
            t = self._steps[i] * CONTROL_PERIOD
            return unit_action(self.torques(i, obs), INV_LIMITS)
        except ControllerFailure as exc:
            self._record_failure(i, t, exc)
            return _GIVE_UP.copy()
