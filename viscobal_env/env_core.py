"""The one implementation of ``VisoElasticBalance-v0``'s episodes, for one robot or a batch.

``RobotBatch`` holds the task's configuration (the env's constructor arguments, validated) and
N robots, each in one row of (N, ...) arrays: simulator parameters, state and model terms (the
``viscobal_env.kernels`` layouts, copied from a ``Simulator`` at reset), the env workspace
(push, running costs, noise, action-map state; ``env_kernels.W_*``), the observation and the
step results (``env_kernels.E_*``). An env step of any subset of the robots is ONE compiled call,
``env_kernels.env_batch_step``, which runs each robot's whole policy period (1 kHz inner loop,
physics, costs, checks, reward terms, observation) with no Python in between.

Everything that decides a robot's trajectory lives here or in that kernel: the reset (factors
drawn with the robot's own generator, the simulator, the initial state, the action map, the
first observation), the noise draws (11 standard normals from the robot's generator before each
step of a noisy episode), the give-up action, the termination reasons and the info. The single
env (``biped_env.VisoElasticBalanceEnv``) is a batch of one; the vector env
(``vector_env.VisoElasticBalanceVectorEnv``) a batch of N. A robot's observations, rewards,
terminations and info are therefore the same bits whichever of them runs it.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from viscobal_env import env_kernels as ek
from viscobal_env import kernels as k
from viscobal_env import thread_pool, validation
from viscobal_env.actions import (
    ACTION_STATE_SIZE,
    DEFAULT_ACTION_SCALE,
    DEFAULT_RATE_LIMIT,
    DEFAULT_SMOOTHING_HZ,
    DEFAULT_TARGET_RANGE,
    ActionMap,
    reset_action_state,
)
from viscobal_env.config import CONTROL_PERIOD, SimConfig
from viscobal_env.falls import FallCriteria
from viscobal_env.layout import OBS_HIGH, OBS_LOW, OBS_SIZE, OBSERVATION_STRUCTURE, TORQUE_LIMITS
from viscobal_env.model import BipedModel
from viscobal_env.randomization import EpisodeFactors, Randomization
from viscobal_env.rewards import INFO_KEYS as REWARD_INFO_KEYS
from viscobal_env.rewards import Reward
from viscobal_env.scenarios import NOISY_TORQUE_FILTER_HZ
from viscobal_env.sensors import NoiseParams
from viscobal_env.sim import Simulator, divergence_text, study_initial_configuration, study_initial_velocity

OBS_LOW64 = OBS_LOW.astype(np.float64)
OBS_HIGH64 = OBS_HIGH.astype(np.float64)
OBS_BOUNDS64 = np.stack([OBS_LOW64, OBS_HIGH64])
OBS_BOX32 = np.stack([OBS_LOW, OBS_HIGH]).astype(np.float32)
#: ``RobotBatch.draw_noise_ahead``'s draws for a noiseless episode: none.
_NO_NORMALS = np.zeros((0, ek.NORMALS_SIZE))
GIVE_UP_REASON = "policy-failed: the policy returned an all-NaN action (its signal that it cannot act)"
ENVELOPE_REASON = "the observation left its physical envelope (observation_space bounds)"
NOISY_ENVELOPE_REASON = "the measured (noisy) observation left its envelope (observation_space bounds)"
#: The keys of the state part of every info (reset and step), in order.
STATE_INFO_KEYS = (
    "com", "com_vel", "com_acc", "com_jerk", "com_snap", "com_ref", "contact_forces", "in_contact",
    "friction_cone_saturated", "time",
)  # fmt: skip
#: The keys a step adds to the state part.
STEP_INFO_KEYS = (
    *REWARD_INFO_KEYS, "action_clipped", "diverged", "fell", "termination_reason", "episode_state_cost",
    "episode_snap_cost", "episode_steps",
)  # fmt: skip
#: (name, offset, width) of the array-valued state entries read from a robot's ``E_*`` block.
_BLOCK_ENTRIES = (
    ("com", ek.E_COM, 2), ("com_vel", ek.E_VCOM, 2), ("com_acc", ek.E_ACOM, 2), ("com_jerk", ek.E_JCOM, 2),
    ("com_snap", ek.E_SNAP_Y, 2), ("contact_forces", ek.E_FORCES, 4),
)  # fmt: skip


def noise_parameters(scale: float, contact_stiffness: float) -> np.ndarray:
    """The noise row of ``env_kernels.env_noisy_observation`` for the published noise times ``scale``.

    The sigmas are ``NoiseParams.sigmas`` (those of ``sensors.SensorModel``), then the encoder
    and force quanta.
    """
    p = NoiseParams(scale=scale)
    validation.check_positive("contact_stiffness", contact_stiffness, "[N/m]")
    row = np.zeros(ek.NOISE_PARAMS_SIZE)
    row[ek.N_SIGMA : ek.N_SIGMA + 11] = p.sigmas(contact_stiffness)
    row[ek.N_ENCODER] = p.encoder_quantum
    row[ek.N_FORCE_QUANTUM : ek.N_FORCE_QUANTUM + 4] = [p.force_quantum_y, p.force_quantum_z] * 2
    return row


class TaskAttributes:
    """The task settings of an env built on a ``RobotBatch`` (``self.core``).

    Read-only, but for the randomisation, which ``set_randomization`` may change between episodes.
    """

    core: RobotBatch

    def set_randomization(self, **changes: Any) -> Randomization:
        """Change the domain randomisation from the next reset on (a curriculum); returns the new one.

        ``changes`` are fields of ``Randomization`` (``stiffness_range=(0.1, 1.0)``,
        ``noise_probability=0.5``, ``scenario=None``, ...); the other fields keep their values.
        They are checked as the constructor's arguments are (a ``ConfigError`` names the field,
        its range and unit, and the value, and leaves the randomisation as it was). Episodes
        under way keep their factors; a robot's next draw uses the new settings with its own
        generator, in the same order as ever. A batched env's robots share one randomisation.
        From SB3: ``vec_env.env_method("set_randomization", stiffness_range=(0.1, 1.0))``.
        """
        self.core.randomization = self.core.randomization.with_changes(**changes)
        return self.core.randomization

    randomization = property(lambda self: self.core.randomization, doc="The ``Randomization``.")
    reward = property(lambda self: self.core.reward, doc="The ``Reward``.")
    reward_weights = property(lambda self: self.core.reward.weights, doc="The reward weights.")
    actions = property(lambda self: self.core.actions_map, doc="The ``ActionMap`` of the inner loop.")
    policy_period = property(lambda self: self.core.policy_period, doc="Control steps per action.")
    episode_steps = property(lambda self: self.core.episode_steps, doc="Control steps per episode.")
    fall = property(lambda self: self.core.fall, doc="The ``FallCriteria``.")
    model = property(lambda self: self.core.model, doc="The ``BipedModel``.")
    control_period = property(lambda self: self.core.control_period, doc="The control period [s].")
    torque_limits = property(lambda self: self.core.torque_limits, doc="Torques at action +-1.")
    observation_structure = property(lambda self: dict(OBSERVATION_STRUCTURE), doc="Observation slices.")


class RobotBatch:
    """N robots of ``VisoElasticBalance-v0`` stepped by one compiled call (module docstring).

    Args:
        num_robots: N >= 1.
        reward, reward_weights, reward_widths: ``rewards.Reward``.
        action_mode, action_scale, target_range, action_smoothing, smoothing_hz, rate_limit:
            ``actions.ActionMap``.
        policy_period: control steps per action, in [1, 1000].
        episode_duration: the time limit [s].
        **randomization: the fields of ``randomization.Randomization`` (the ranges, probabilities,
            flags and ``scenario``); an unknown name is a ``TypeError``.

    Per robot i: ``reset_robot(i, rng, options)`` starts an episode; ``actions[i]`` holds the
    next action, ``run(mask)`` steps the robots of ``mask`` (their actions must be finite) and
    ``give_up(i)`` ends an episode on the all-NaN action. The results are in ``out[i]``
    (``env_kernels.E_*``) and ``obs32[i]``; ``step_result(i)`` returns them as the single env
    does (``step_outcome(i)`` without the info, ``step_info(i)`` the info alone),
    ``info_arrays`` as a vector env does.
    """

    def __init__(
        self,
        num_robots: int = 1,
        *,
        reward: str = "bounded",
        reward_weights: Mapping[str, float] | None = None,
        reward_widths: Mapping[str, float] | None = None,
        action_mode: str = "torque",
        action_scale: float = DEFAULT_ACTION_SCALE,
        target_range=DEFAULT_TARGET_RANGE,
        action_smoothing: str = "none",
        smoothing_hz: float = DEFAULT_SMOOTHING_HZ,
        rate_limit: float = DEFAULT_RATE_LIMIT,
        policy_period: int = 1,
        episode_duration: float = 6.0,
        **randomization,
    ) -> None:
        n = validation.integer("num_robots", num_robots, 1)
        self.num_robots = n
        #: ``run`` steps the robots on this many threads of numba's pool (the vector env's
        #: ``threads``, at most N and the pool's size); 1: on the calling thread. Same results.
        self.threads = 1
        # the randomisation's arguments (and their defaults) are the fields of ``Randomization``
        self.randomization = Randomization(**randomization)
        self.reward = Reward(reward, reward_weights, reward_widths)
        self.actions_map = ActionMap(
            action_mode, action_scale=action_scale, target_range=target_range, smoothing=action_smoothing,
            smoothing_hz=smoothing_hz, rate_limit=rate_limit, dt=CONTROL_PERIOD,
        )  # fmt: skip
        self.policy_period = validation.integer("policy_period (control steps per action)", policy_period, 1, 1000)
        duration = validation.real("episode_duration", episode_duration, "[s]", CONTROL_PERIOD, 3600.0)
        self.episode_steps = int(round(duration / CONTROL_PERIOD))
        self.control_period = CONTROL_PERIOD
        self.fall = FallCriteria()
        self.model = BipedModel()
        self.torque_limits = TORQUE_LIMITS.copy()
        cfg = np.zeros(ek.CONFIG_SIZE)
        cfg[ek.C_PERIOD] = self.policy_period
        cfg[ek.C_EPISODE_STEPS] = self.episode_steps
        cfg[ek.C_MAX_TILT] = self.fall.max_base_tilt
        cfg[ek.C_MIN_COM_Z] = self.fall.min_com_height
        cfg[ek.C_REWARD : ek.C_REWARD + self.reward.packed.size] = self.reward.packed
        cfg[ek.C_ACTION : ek.C_ACTION + self.actions_map.packed.size] = self.actions_map.packed
        self.cfg = cfg
        self.sp = np.zeros((n, k.SIM_PARAMS_SIZE))
        self.x = np.zeros((n, k.STATE_SIZE))
        self.terms = np.zeros((n, k.TERMS_SIZE))
        self.actions = np.zeros((n, 4))  # the next step's actions (float64)
        self.work = np.zeros((n, ek.ROBOT_WORK_SIZE))
        self.obs = np.zeros((n, OBS_SIZE))  # float64: the exact, or the measured, observation
        self.out = np.zeros((n, ek.ROBOT_OUT_SIZE))
        self.obs32 = np.zeros((n, OBS_SIZE), dtype=np.float32)  # the observation returned
        self.all_robots = np.ones(n, dtype=np.bool_)  # masks for run/info_arrays: pass these very objects
        self.no_robots = np.zeros(n, dtype=np.bool_)  # (not copies) for the fast path of the common case
        self.factors: list[EpisodeFactors | None] = [None] * n
        self.rngs: list[np.random.Generator | None] = [None] * n
        self._sims: list[tuple | None] = [None] * n  # (key, simulator, q0)
        # The study's start velocity and its lateral CoM speed [m/s]: the same on every ground
        # (``study_initial_velocity``), so computed once here rather than at each reset.
        q_ref = study_initial_configuration(self.model, SimConfig())
        self._study_v0 = study_initial_velocity(self.model, q_ref)
        self._study_speed = float(self.model.terms(q_ref, self._study_v0).com_vel[0])
        self._noisy_rows: list[int] = []

    # ---- episodes -------------------------------------------------------------------------------
    def _simulator(self, i: int, f: EpisodeFactors) -> tuple:
        key = (f.stiffness, f.damping_ratio, f.friction, f.torque_filter, f.coulomb)
        cached = self._sims[i]
        if cached is None or cached[0] != key:
            config = SimConfig(
                stiffness_multiplier=f.stiffness,
                damping_ratio=f.damping_ratio,
                friction_coefficient=f.friction,
                torque_filter_cutoff_hz=NOISY_TORQUE_FILTER_HZ if f.torque_filter else None,
                joint_coulomb=f.coulomb,
            )
            if cached is None:
                sim = Simulator(config, self.model)
            else:  # the robot's simulator on its new ground
                sim = cached[1]
                sim.configure(config)
            cached = (key, sim, study_initial_configuration(self.model, config))
            self._sims[i] = cached
        return cached

    def simulator(self, i: int) -> Simulator | None:
        """Robot i's reset helper: a ``Simulator`` of its episode's physics (its state is the reset's)."""
        cached = self._sims[i]
        return None if cached is None else cached[1]

    def reset_robot(self, i: int, rng: np.random.Generator, options: dict[str, Any] | None) -> None:
        """Start robot i's episode: draw its factors with ``rng`` (``options`` from ``check_options``).

        Resets the simulator of those factors, copies it into row i, sets the workspace (CoM
        reference, push window, noise, running costs, action map) and writes the first
        observation (drawing its noise from ``rng``) and the reset terms into ``out[i]``.
        """
        self.rngs[i] = rng
        f = self.randomization.draw(rng, options)
        _, sim, q0 = self._simulator(i, f)
        sim.reset(q0, self._study_v0 * (f.init_com_speed / self._study_speed) * f.init_direction)
        x, w, obs, out = self.x[i], self.work[i], self.obs[i], self.out[i]
        sim.copy_state(self.sp[i], x, self.terms[i])
        config = sim.config
        w[:] = 0.0
        com_ref = sim.terms.com
        w[ek.W_COM_REF : ek.W_COM_REF + 2] = com_ref
        w[ek.W_JERK : ek.W_JERK + 2] = sim.report[k.R_JCOM : k.R_JCOM + 2]  # updated by each step
        w[ek.W_LOG10_ALPHA] = math.log10(config.stiffness_multiplier)
        w[ek.W_MU] = config.friction_coefficient
        w[ek.W_DT] = self.control_period
        w[ek.W_TIME] = sim.time
        if f.push is not None:
            w[ek.W_PUSH_ON] = 1.0
            w[ek.W_PUSH_T0] = f.push["time"]
            w[ek.W_PUSH_T1] = f.push["time"] + f.push["duration"]
            w[ek.W_PUSH_FORCE] = f.push["force"]
        if f.noise:
            w[ek.W_NOISY] = 1.0
            w[ek.W_NOISE : ek.W_NOISE + ek.NOISE_PARAMS_SIZE] = noise_parameters(f.noise_scale, config.stiffness)
        inertia = np.diag(sim.terms.M)[3:]  # M depends on q only: the reset's terms at (q, v) hold it
        reset_action_state(w[ek.W_ACTION : ek.W_ACTION + ACTION_STATE_SIZE], sim.static_torques(), sim.q[4:], inertia)
        self.factors[i] = f
        if f.noise:
            rng.standard_normal(out=w[ek.W_NORMALS : ek.W_NORMALS + ek.NORMALS_SIZE])
            ek.env_noisy_observation(
                self.model.packed, x, w[ek.W_NOISE : ek.W_NOISE + ek.NOISE_PARAMS_SIZE],
                w[ek.W_NORMALS : ek.W_NORMALS + ek.NORMALS_SIZE], w[ek.W_LOG10_ALPHA], obs,
            )  # fmt: skip
        else:
            ek.env_observation(x, w[ek.W_LOG10_ALPHA], obs)
        self.obs32[i] = obs
        out[:] = 0.0
        ek.env_step_terms(
            x, sim.report[k.R_COM : k.R_COM + 2].copy(), com_ref.copy(), w[ek.W_JERK : ek.W_JERK + 2].copy(),
            w[ek.W_MU], w[ek.W_DT], obs, OBS_LOW64, OBS_HIGH64, out,
        )  # fmt: skip
        out[ek.E_SNAP_Y : ek.E_SNAP_SQ + 1] = 0.0  # no step yet
        noisy = [j for j in self._noisy_rows if j != i]
        self._noisy_rows = sorted([*noisy, i]) if f.noise else noisy

    def load_actions(self, actions, name: str, shape: tuple[int, ...], pending: np.ndarray) -> int:
        """Copy the next ``actions`` into ``self.actions``, checked; returns ``env_kernels.load_actions``' flags.

        ``actions`` must have ``shape``: that of ``self.actions``, (N, 4), or (4,) for the single
        env's one robot; ``name`` names it in errors. A float32/float64 C array is copied and
        checked in one compiled call; anything else is validated (``validation.real_array``: any
        real dtype, converted exactly) and checked with NumPy. The flags say whether some entry
        is not finite and whether some ``pending[i]`` is set (a robot without an episode).

        Raises:
            TypeError, ValueError: non-real entries, or not ``shape``.
        """
        buf = self.actions
        if (
            type(actions) is np.ndarray and actions.dtype in ek.ACTION_DTYPES and actions.shape == shape
            and actions.flags.c_contiguous
        ):  # fmt: skip
            return ek.load_actions(actions.reshape(buf.shape), buf, pending)
        buf[:] = validation.real_array(name, actions, shape, "joint torques in [-1, 1]").reshape(buf.shape)
        finite = bool(np.isfinite(buf).all())
        return (0 if finite else ek.ACTIONS_NONFINITE) | (ek.ACTIONS_PENDING if pending.any() else 0)

    def run(self, mask: np.ndarray) -> None:
        """Step every robot of the bool ``mask`` with its (finite) ``actions[i]``: one compiled call.

        With ``threads`` > 1 the call spreads the robots over that many threads
        (``env_kernels.env_batch_step_threaded``), unless this process cannot use numba's pool
        (``thread_pool.pool_usable``: forked from the process that uses it).
        """
        work = self.work
        for i in self._noisy_rows:
            if mask[i]:
                self.rngs[i].standard_normal(out=work[i, ek.W_NORMALS : ek.W_NORMALS + ek.NORMALS_SIZE])
        args = (
            self.model.packed, self.sp, self.x, self.terms, self.actions, mask, work, self.obs, self.out,
            self.obs32, self.torque_limits, OBS_BOUNDS64, OBS_BOX32, self.cfg,
        )  # fmt: skip
        if self.threads > 1 and thread_pool.pool_usable():
            ek.env_batch_step_threaded(self.threads, *args)
        else:
            ek.env_batch_step(*args)

    def draw_noise_ahead(self, i: int, steps: int) -> tuple[np.ndarray, dict | None]:
        """The noise draws ``run`` would make for robot i's next ``steps`` steps, made now.

        For a caller that runs those steps on the core's arrays itself (``agents.residual``).
        Returns (normals, token): ``normals`` (steps, ``NORMALS_SIZE``), row k the draws of step
        k (NumPy fills an array from the stream in order, so they are the numbers ``run`` would
        draw one step at a time), and the generator's state before them; for a noiseless
        episode, no rows and None (nothing drawn). The caller writes row k into the robot's
        workspace before its step k and must then hand the token back with ``keep_noise``.
        """
        if i not in self._noisy_rows:
            return _NO_NORMALS, None
        rng = self.rngs[i]
        state = rng.bit_generator.state
        return rng.standard_normal((steps, ek.NORMALS_SIZE)), state

    def keep_noise(self, i: int, token: dict | None, steps_run: int, steps_drawn: int) -> None:
        """After ``draw_noise_ahead(i, steps_drawn)``: leave robot i's generator as ``run`` would after ``steps_run``.

        If fewer steps ran than were drawn for (an episode end, a failure), the generator is set
        back to ``token`` and advanced by the draws of the steps that ran only.
        """
        if token is not None and steps_run < steps_drawn:
            rng = self.rngs[i]
            rng.bit_generator.state = token
            rng.standard_normal((steps_run, ek.NORMALS_SIZE))

    # ---- results ----------------------------------------------------------------------------------
    def reason(self, i: int) -> str:
        """Why robot i's last step ended its episode ("" if it did not)."""
        out = self.out[i]
        why = out[ek.E_WHY]
        if why == ek.WHY_NONE:
            return ""
        if why == ek.WHY_DIVERGED:
            steps = int(self.work[i, ek.W_STEPS])
            done = int(self.x[i, k.X_REPORT + k.R_SUBSTEPS])
            return divergence_text(int(out[ek.E_STATUS]), float(self.work[i, ek.W_TIME]), steps, done)
        if why == ek.WHY_FELL:
            q = self.x[i, k.X_Q : k.X_Q + 8]
            return self.fall.why_fallen(q, out[ek.E_COM_Z]) or (
                f"base tilt {out[ek.E_TILT]:.3f} rad or CoM height {out[ek.E_COM_Z]:.3f} m past the fall criteria"
            )
        return ENVELOPE_REASON if why == ek.WHY_ENVELOPE else NOISY_ENVELOPE_REASON

    def costs(self, i: int) -> tuple[float, float]:
        """Robot i's episode costs so far, (state [m], snap [m/s^4]) (``costs.RunningCosts``)."""
        w = self.work[i]
        n = w[ek.W_STEPS]
        if not n:
            return 0.0, 0.0
        return math.sqrt(w[ek.W_STATE_SUM] / n), math.sqrt(w[ek.W_SNAP_SUM] / n)

    def state_info(self, i: int) -> dict[str, Any]:
        """The true state of robot i for ``info`` (fresh copies), from its last ``E_*`` block.

        ``episode_state_cost`` and ``episode_snap_cost`` (added by a step) are the costs of the
        episode so far: with n steps taken the samples are 0 .. n-1 (the start of each step),
        state cost sqrt(sum |c_i - c*|^2 / n), snap cost sqrt(sum_{i < n-1} |s_i|^2 / n).
        """
        block = self.out[i, : ek.ENV_OUT_SIZE].copy()
        flags = block[ek.E_SAT : ek.E_CONTACT + 2] > 0.0
        w = self.work[i]
        return {
            "com": block[ek.E_COM : ek.E_COM + 2],
            "com_vel": block[ek.E_VCOM : ek.E_VCOM + 2],
            "com_acc": block[ek.E_ACOM : ek.E_ACOM + 2],
            "com_jerk": block[ek.E_JCOM : ek.E_JCOM + 2],
            "com_snap": block[ek.E_SNAP_Y : ek.E_SNAP_Z + 1],
            "com_ref": w[ek.W_COM_REF : ek.W_COM_REF + 2].copy(),
            "contact_forces": block[ek.E_FORCES : ek.E_FORCES + 4],
            "in_contact": flags[2:4],
            "friction_cone_saturated": flags[0:2],
            "time": float(w[ek.W_TIME]),
        }

    def reset_info(self, i: int) -> dict[str, Any]:
        """The info of robot i's reset: its factors and its state."""
        return {"factors": self.factors[i].as_dict(), **self.state_info(i)}

    def step_result(self, i: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """(obs, reward, terminated, truncated, info) of robot i's last ``run``, as the single env returns them."""
        r = self.out[i].tolist()
        return (*self._outcome(i, r), self._info(i, r))

    def step_outcome(self, i: int) -> tuple[np.ndarray, float, bool, bool]:
        """(obs, reward, terminated, truncated) of robot i's last ``run``: ``step_result`` without the info."""
        return self._outcome(i, self.out[i].tolist())

    def step_info(self, i: int) -> dict[str, Any]:
        """The info of robot i's last ``run``, ``step_result``'s."""
        return self._info(i, self.out[i].tolist())

    def reward_terms(self, i: int) -> list[float]:
        """Robot i's reward terms of its last ``run``, in the order of ``rewards.INFO_KEYS``."""
        return self.out[i, ek.E_R_ALIVE : ek.E_R_FALL + 1].tolist()

    def _outcome(self, i: int, r: list[float]) -> tuple[np.ndarray, float, bool, bool]:
        """(obs, reward, terminated, truncated) from ``r`` = ``out[i].tolist()``."""
        return self.obs32[i].copy(), r[ek.E_REWARD], r[ek.E_TERMINATED] == 1.0, r[ek.E_TRUNCATED] == 1.0

    def _info(self, i: int, r: list[float]) -> dict[str, Any]:
        """The step info of robot i from ``r`` = ``out[i].tolist()`` and ``work[i]``."""
        terminated = r[ek.E_TERMINATED] == 1.0
        ok = r[ek.E_STATUS] == k.STATUS_OK
        state_cost, snap_cost = self.costs(i)
        info = self.state_info(i)
        info.update(
            reward_alive=r[ek.E_R_ALIVE],
            reward_state=r[ek.E_R_STATE],
            reward_snap=r[ek.E_R_SNAP],
            reward_fall=r[ek.E_R_FALL],
            action_clipped=r[ek.E_ANY_CLIPPED] == 1.0,
            diverged=not ok,
            fell=ok and terminated,
            termination_reason=self.reason(i) if terminated else "",
            episode_state_cost=state_cost,
            episode_snap_cost=snap_cost,
            episode_steps=int(self.work[i, ek.W_STEPS]),
        )
        return info

    def give_up(self, i: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """End robot i's episode on the policy's give-up signal (an all-NaN action).

        The state does not advance: the observation is the last one, the reward minus the fall
        penalty (no alive bonus) and ``info["termination_reason"]`` is ``GIVE_UP_REASON``.
        """
        state_cost, snap_cost = self.costs(i)
        info = self.state_info(i)
        penalty = -self.reward.fall_penalty
        info.update(
            reward_alive=0.0,
            reward_state=0.0,
            reward_snap=0.0,
            reward_fall=penalty,
            action_clipped=False,
            diverged=False,
            fell=False,
            termination_reason=GIVE_UP_REASON,
            episode_state_cost=state_cost,
            episode_snap_cost=snap_cost,
            episode_steps=int(self.work[i, ek.W_STEPS]),
        )
        return self.obs32[i].copy(), penalty, True, False, info

    def info_arrays(self, stepped: np.ndarray, gave_up: np.ndarray, was_reset: np.ndarray) -> dict[str, Any]:
        """The info of a vector step in Gymnasium's convention: arrays over robots, ``_key`` masks.

        ``stepped`` robots report their step (``run``), ``gave_up`` ones their give-up, and
        ``was_reset`` ones their reset (``factors``); each key holds the same values as the
        single env's info of that robot, zero (None for objects) where its mask is False. The
        keys of the state part share one mask array, those of the step part another.
        """
        n = self.num_robots
        everyone_stepped = stepped is self.all_robots and gave_up is self.no_robots and was_reset is self.no_robots
        if everyone_stepped:
            acted = reported = stepped
        else:
            acted = stepped | gave_up
            reported = acted | was_reset
            if not reported.any():
                return {}
        block = self.out[:, : ek.ENV_OUT_SIZE].copy()
        side = self.work[:, _SIDE_COLUMNS]  # a copy: CoM reference (2), time, steps, cost sums (2)
        if not everyone_stepped and not reported.all():
            hidden = ~reported
            block[hidden] = 0.0
            side[hidden] = 0.0
        flags = block[:, ek.E_SAT : ek.E_CONTACT + 2] > 0.0
        infos: dict[str, Any] = {name: block[:, offset : offset + width] for name, offset, width in _BLOCK_ENTRIES}
        infos["com_ref"] = side[:, 0:2]
        infos["in_contact"] = flags[:, 2:4]
        infos["friction_cone_saturated"] = flags[:, 0:2]
        infos["time"] = side[:, 2]
        state_mask = reported.copy()
        for key in STATE_INFO_KEYS:
            infos[f"_{key}"] = state_mask
        if everyone_stepped or acted.any():
            # rows: reward terms (alive, state, snap, fall), reward, clipped, status, why, terminated, truncated
            res = self.out[:, ek.E_R_ALIVE : ek.E_TRUNCATED + 1].T.copy()
            some_gave_up = not everyone_stepped and gave_up.any()
            if not everyone_stepped:
                res[:, ~stepped] = 0.0
            if some_gave_up:
                res[3, gave_up] = -self.reward.fall_penalty
            ok = res[6] == k.STATUS_OK
            terminated = res[8] == 1.0
            why = np.full(n, None, dtype=object)
            why[acted] = ""
            if terminated.any():
                for i in np.flatnonzero(terminated):
                    why[i] = self.reason(int(i))
            if some_gave_up:
                why[gave_up] = GIVE_UP_REASON
            steps = side[:, 3]
            costs = np.zeros((2, n))
            np.divide(side[:, 4:6].T, steps, out=costs, where=steps > 0.0)
            np.sqrt(costs, out=costs)
            infos.update(
                reward_alive=res[0], reward_state=res[1], reward_snap=res[2], reward_fall=res[3],
                action_clipped=res[5] == 1.0, diverged=stepped & ~ok, fell=ok & terminated, termination_reason=why,
                episode_state_cost=costs[0], episode_snap_cost=costs[1], episode_steps=steps.astype(np.int64),
            )  # fmt: skip
            step_mask = acted.copy()
            for key in STEP_INFO_KEYS:
                infos[f"_{key}"] = step_mask
        if not everyone_stepped and was_reset.any():
            infos["factors"] = self.factor_arrays(was_reset)
            infos["_factors"] = was_reset.copy()
        return infos

    def factor_arrays(self, rows: np.ndarray) -> dict[str, Any]:
        """The ``factors`` of the robots of the bool mask ``rows``, one array (and ``_name`` mask) per factor."""
        n = self.num_robots
        dicts = {int(i): self.factors[i].as_dict() for i in np.flatnonzero(rows)}
        out: dict[str, Any] = {}
        for name, dtype in _FACTOR_DTYPES.items():
            if dtype is object:
                arr = np.full(n, None, dtype=object)
            else:
                arr = np.zeros(n, dtype=dtype)
            for i, d in dicts.items():
                arr[i] = d[name]
            out[name] = arr
            out[f"_{name}"] = rows.copy()
        return out

    # ---- views for rendering and termination texts -------------------------------------------
    def body_points(self, i: int) -> np.ndarray:
        """World (y, z) of robot i's base origin, right hip/knee/ankle, left hip/knee/ankle [m]."""
        q = self.x[i, k.X_Q : k.X_Q + 8]
        p = self.model.params
        c, s = q[2], q[3]
        pts = [(q[0], q[1])]
        for sigma, qi in ((-1.0, 4), (1.0, 6)):
            hy, hz = sigma * p.hip_half_width, p.hip_z
            hip = np.array([q[0] + c * hy - s * hz, q[1] + s * hy + c * hz])
            ang = math.atan2(s, c) + q[qi]
            ct, st = math.cos(ang), math.sin(ang)
            ky, kz = sigma * p.knee_y, p.knee_z + q[qi + 1]
            knee = hip + np.array([ct * ky - st * kz, st * ky + ct * kz])
            ankle = knee + np.array([-st * p.ankle_z, ct * p.ankle_z])
            pts += [tuple(hip), tuple(knee), tuple(ankle)]
        return np.array(pts)

    def frame_state(self, i: int):
        """Robot i's ``render.FrameState`` (robot, springs, forces, CoM, time, ground label)."""
        from viscobal_env.render import FrameState

        x = self.x[i]
        f = self.factors[i]
        return FrameState(
            body_points=self.body_points(i),
            rest_positions=x[k.X_REST : k.X_REST + 4].copy(),
            forces=x[k.X_F : k.X_F + 4].copy(),
            in_contact=x[k.X_CONTACT : k.X_CONTACT + 2].astype(bool),
            com=self.terms[i, k.OFF_COM : k.OFF_COM + 2].copy(),
            time=float(self.work[i, ek.W_TIME]),
            label=f"alpha = {f.stiffness:.3g}" + (", noisy" if f.noise else ""),
        )


#: The work columns ``info_arrays`` reads: CoM reference (2), time, steps, the two cost sums.
_SIDE_COLUMNS = np.array([ek.W_COM_REF, ek.W_COM_REF + 1, ek.W_TIME, ek.W_STEPS, ek.W_STATE_SUM, ek.W_SNAP_SUM])

#: dtype of each factor's array in ``info["factors"]`` (Gymnasium's choice for that Python type).
_FACTOR_DTYPES = {
    "stiffness": np.float64, "damping_ratio": np.float64, "friction": np.float64, "noise": np.bool_,
    "noise_scale": np.float64, "torque_filter": np.bool_, "coulomb": object, "init_com_speed": np.float64,
    "init_direction": np.int64, "push": object, "scenario": object,
}  # fmt: skip
