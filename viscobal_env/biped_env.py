"""The Gymnasium environment ``VisoElasticBalance-v0``: keep the biped's CoM still on soft ground."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from viscobal_env import env_kernels as ek
from viscobal_env import kernels as k
from viscobal_env import validation
from viscobal_env.actions import DEFAULT_TARGET_RANGE, ActionMap
from viscobal_env.config import CONTROL_PERIOD, SimConfig
from viscobal_env.costs import RunningCosts
from viscobal_env.falls import FallCriteria
from viscobal_env.layout import (
    OBS_BASE_POSE,
    OBS_BASE_VEL,
    OBS_FORCE_RATES,
    OBS_FORCES,
    OBS_HIGH,
    OBS_JOINT_POS,
    OBS_JOINT_VEL,
    OBS_LOG10_ALPHA,
    OBS_LOW,
    OBS_SIZE,
    OBSERVATION_STRUCTURE,
    TORQUE_LIMITS,
)
from viscobal_env.model import BipedModel
from viscobal_env.randomization import STUDY_COM_SPEED, EpisodeFactors, Randomization, check_options
from viscobal_env.rewards import Reward
from viscobal_env.scenarios import NOISY_TORQUE_FILTER_HZ
from viscobal_env.sensors import NoiseParams, SensorModel
from viscobal_env.sim import Simulator, study_initial_state

OBS_HIGH64 = OBS_HIGH.astype(np.float64)
OBS_LOW64 = OBS_LOW.astype(np.float64)
OBS_BOUNDS64 = np.stack([OBS_LOW64, OBS_HIGH64])
GIVE_UP_REASON = "policy-failed: the policy returned an all-NaN action (its signal that it cannot act)"


def as_action(action, size: int = 4) -> np.ndarray:
    """``action`` as a C-contiguous float64 vector of ``size`` real numbers (NaN/inf are checked later).

    Raises:
        TypeError: the entries are not real numbers (bool, complex, strings, objects, None).
        ValueError: the shape is not ``(size,)``.
    """
    if type(action) is np.ndarray and action.dtype == np.float64 and action.flags.c_contiguous:
        arr = action
    else:
        try:
            arr = np.asarray(action)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"action must be {size} joint torques in [-1, 1], got {action!r} ({exc})") from None
        if arr.dtype.kind not in "fiu":
            raise TypeError(
                f"action must hold real numbers (a float array of {size} joint torques in [-1, 1]), "
                f"got dtype {arr.dtype} ({action!r})"
            )
        arr = np.ascontiguousarray(arr, dtype=np.float64)
    if arr.shape != (size,):
        raise ValueError(f"action must have shape ({size},) (joint torques in [-1, 1]), got shape {arr.shape}")
    return arr


class VisoElasticBalanceEnv(gym.Env):
    """Balance the reduced planar biped standing on visco-elastic (spring-damper) ground.

    ## Description
    The robot of Flayols et al. (2021) -- planar base, two hip roll joints, two prismatic knees,
    point feet on linear springs with damping B = 2 zeta sqrt(K) -- starts on pre-loaded
    springs with the study's lateral CoM push (about 0.11 m/s). The agent acts every
    ``policy_period`` control steps of 1 ms (each 10 simulator sub-steps; default 1, the
    paper's controllers' rate) and is rewarded for keeping the CoM at its initial position with a
    smooth (low-snap) motion, the paper's two objectives.

    ## Action Space
    ``Box(-1, 1, (4,), float32)``, held for the policy period while a 1 kHz inner loop turns it
    into joint torques (``viscobal_env.actions``): ``action_mode="torque"`` (default) gives
    torque = action * limit; ``"torque_offset"`` adds ``action_scale`` (0.1) * action * limit to
    the static gravity-compensating torques, so a zero action stands; ``"joint_targets"``
    tracks joint targets (reset posture + action * ``target_range``) with a stiff joint PD.
    ``action_smoothing`` ("none", "lowpass" at ``smoothing_hz``, "rate" at ``rate_limit``)
    filters the action at 1 kHz. Any real dtype is accepted (converted to float64); torque
    commands past the limits are clipped and flagged (``info["action_clipped"]``). A wrongly
    shaped action or one of non-real entries (bool, complex, strings, None) raises
    ``ValueError``/``TypeError``, as does an action with some NaN or infinite entries. An
    all-NaN action is the policy's give-up signal: the episode terminates there without
    stepping (reward: minus the fall penalty, ``info["termination_reason"]`` starts with
    "policy-failed"); the controller policies send it when their QP fails.

    | index | joint | torque at +-1 |
    |---|---|---|
    | 0 | right hip | 300 N m |
    | 1 | right knee (prismatic) | 1500 N |
    | 2 | left hip | 300 N m |
    | 3 | left knee (prismatic) | 1500 N |

    ## Observation Space
    ``Box(low, high, (23,), float32)`` with a generous physical envelope (``OBS_HIGH``; a state
    leaving it ends the episode), what the robot senses (noisy when noise is on), sliced by
    ``observation_structure``:

    | slice | name | quantity | unit |
    |---|---|---|---|
    | 0:4 | joint_pos | encoders (rhip, rknee, lhip, lknee) | rad, m |
    | 4:7 | base_pose | base y, z (world) and angle theta | m, m, rad |
    | 7:10 | base_vel | base linear velocity (base frame) and angular rate | m/s, rad/s |
    | 10:14 | joint_vel | joint velocities | rad/s, m/s |
    | 14:18 | contact_forces | foot forces (L y, L z, R y, R z) | N |
    | 18:22 | contact_force_rates | their derivatives (the simulator's -K p') | N/s |
    | 22 | log10_stiffness | log10 alpha of the nominal K = alpha 2e5 N/m | - |

    ## Rewards
    Per 1 ms control step, summed over the policy period, with c* the CoM at reset and s the CoM
    snap (finite difference of the force-based CoM jerk, as the paper's snap cost); the default
    ``reward="bounded"`` (``viscobal_env.rewards``)::

        r = 0.5 + 0.3 exp(-|c - c*|^2 / (5 mm)^2) + 0.2 exp(-|s|^2 / (200 m/s^4)^2)   in [0, 1]

    minus a fall penalty of 100 on the step that ends the episode early, so staying alive
    always pays more than falling (``reward_weights`` alive/state/snap/fall, ``reward_widths``
    state/snap). ``reward="quadratic"`` is the first v0 reward, 1 - 1e4 |c - c*|^2 - 1e-6 |s|^2.
    The terms are in ``info["reward_alive" | "reward_state" | "reward_snap" | "reward_fall"]``
    and sum to the reward. Every step's ``info`` also carries
    ``episode_state_cost`` [m] and ``episode_snap_cost`` [m/s^4], the paper's RMS costs of the
    episode so far (``viscobal_env.costs``: samples at the start of each control step), so the
    info of the last step, whether terminated or truncated, holds the episode's costs.

    ## Starting State
    The study's start (docs/model.md §2.7) on ground of the drawn stiffness; the initial
    velocity is the study's, scaled to the drawn CoM speed and direction.

    ## Episode End
    Terminated on a fall (base tilt > 0.7 rad or CoM below 0.25 m), a true state outside the
    observation envelope, or a diverged simulation (``info["diverged"]``; the observation then holds the
    last finite state); ``info["termination_reason"]`` says which. Truncated after
    ``episode_duration`` (6 s = 6000 control steps; the registered limit of 6000 env steps is
    the same at ``policy_period`` 1 and never reached before it otherwise).

    ## Arguments
    ``stiffness_range`` (alpha, log-uniform, default (0.01, 1)), ``damping_ratio_range``
    (zeta, uniform, (0.3, 0.3)), ``friction_range`` (mu, uniform, (0.3, 0.3)),
    ``noise_probability`` (chance of a noisy episode, 0), ``noise_scale_range`` (multiplier of
    the published sensor noise, (1, 1)), ``torque_filter`` (30 Hz torque low-pass, False),
    ``coulomb`` ("off", "published", "intended"), ``init_com_speed_range`` (m/s, (0.109,
    0.109)), ``random_direction`` (random push sign, False), ``push_probability`` (0),
    ``push_time_range`` (s, (0.5, 3)), ``push_duration_range`` (s, (0.05, 0.2)),
    ``push_force_range`` (N, (50, 200), random sign), ``reward``, ``reward_weights`` (dict, each
    weight in [0, 1e12]), ``reward_widths``, ``action_mode``, ``action_scale``, ``target_range``,
    ``action_smoothing``, ``smoothing_hz``, ``rate_limit``, ``policy_period`` (control steps
    per action, 1), ``episode_duration`` (s, 6), ``render_mode``, ``frame_skip`` (control steps
    per rendered frame, 20), and
    ``scenario`` (a name of ``viscobal_env.scenarios.SCENARIOS``: every episode runs that
    condition of the paper -- its stiffness, noise, torque filter and Coulomb friction -- so
    that ``evaluate_policy``, vector envs and rl-zoo3, which reset without options, evaluate
    it; it cannot be combined with ``stiffness_range``, ``noise_probability``,
    ``torque_filter`` or ``coulomb``). Every range is a (min, max) pair within the bounds of
    ``viscobal_env.randomization.FACTOR_BOUNDS``, the same bounds as the ``reset`` option of
    that factor; flags must be bools and numbers real (NumPy scalars included); anything else
    raises ``ValueError`` naming the argument, its range and unit, and the value given. The
    ranges become a ``Randomization`` (``env.randomization``); each episode's draw is an
    ``EpisodeFactors`` (``env.factors``).
    ``reset(options=...)`` fixes any factor: ``scenario`` (a name of
    ``viscobal_env.scenarios.SCENARIOS``, e.g. "soft-noisy"), ``stiffness``,
    ``damping_ratio``, ``friction``, ``noise`` (bool), ``noise_scale``, ``torque_filter``
    (bool), ``coulomb``, ``init_com_speed``, ``init_direction`` (+1 or -1), ``push`` (None or
    {"time", "duration", "force"}, the force signed). A rejected ``reset`` leaves no episode:
    ``step`` then raises until a ``reset`` succeeds.

    ## Rendering
    ``rgb_array`` returns a 480 x 480 frame (robot, spring compression, contact-force arrows,
    CoM), headless (matplotlib Agg, about 14 ms); ``human`` shows the frames in a matplotlib
    window every ``frame_skip`` control steps, so ``render_fps`` = 1 / (frame_skip x 1 ms) = 50.
    Gymnasium's ``RecordVideo`` calls ``render`` after every step, i.e. one frame per 1 ms:
    pass ``fps=1000`` to it for real-time playback.

    ## Version History
    - v0: first release. Later within v0: the ``scenario`` argument; reset options bounded like
      the constructor's ranges; the all-NaN give-up action; a noisy observation outside the
      envelope terminates the episode (it used to be returned). Then, for learning: the default
      reward became the bounded one with a fall penalty (the first reward, unbounded below and
      dominated by snap, is ``reward="quadratic"``); action modes, smoothing and the policy
      period were added, their defaults reproducing the first release's dynamics.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        *,
        stiffness_range=(0.01, 1.0),
        damping_ratio_range=(0.3, 0.3),
        friction_range=(0.3, 0.3),
        noise_probability: float = 0.0,
        noise_scale_range=(1.0, 1.0),
        torque_filter: bool = False,
        coulomb: str = "off",
        init_com_speed_range=(STUDY_COM_SPEED, STUDY_COM_SPEED),
        random_direction: bool = False,
        push_probability: float = 0.0,
        push_time_range=(0.5, 3.0),
        push_duration_range=(0.05, 0.2),
        push_force_range=(50.0, 200.0),
        reward_weights: Mapping[str, float] | None = None,
        render_mode: str | None = None,
        frame_skip: int = 20,
        scenario: str | None = None,
        reward: str = "bounded",
        reward_widths: Mapping[str, float] | None = None,
        action_mode: str = "torque",
        action_scale: float = 0.1,
        target_range=DEFAULT_TARGET_RANGE,
        action_smoothing: str = "none",
        smoothing_hz: float = 20.0,
        rate_limit: float = 20.0,
        policy_period: int = 1,
        episode_duration: float = 6.0,
    ) -> None:
        self.randomization = Randomization(
            stiffness_range=stiffness_range, damping_ratio_range=damping_ratio_range, friction_range=friction_range,
            noise_probability=noise_probability, noise_scale_range=noise_scale_range, torque_filter=torque_filter,
            coulomb=coulomb, init_com_speed_range=init_com_speed_range, random_direction=random_direction,
            push_probability=push_probability, push_time_range=push_time_range,
            push_duration_range=push_duration_range, push_force_range=push_force_range, scenario=scenario,
        )  # fmt: skip
        frame_skip = validation.integer("frame_skip (control steps per rendered frame)", frame_skip, 1)
        if render_mode is not None:
            validation.choice("render_mode", render_mode, self.metadata["render_modes"])
        self.reward = Reward(reward, reward_weights, reward_widths)
        self.reward_weights = self.reward.weights
        self.actions = ActionMap(
            action_mode, action_scale=action_scale, target_range=target_range, smoothing=action_smoothing,
            smoothing_hz=smoothing_hz, rate_limit=rate_limit, dt=CONTROL_PERIOD,
        )  # fmt: skip
        self.policy_period = validation.integer("policy_period (control steps per action)", policy_period, 1, 1000)
        duration = validation.real("episode_duration", episode_duration, "[s]", CONTROL_PERIOD, 3600.0)
        self.episode_steps = int(round(duration / CONTROL_PERIOD))
        self.render_mode = render_mode
        self.frame_skip = frame_skip
        self.control_period = CONTROL_PERIOD
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / (self.control_period * frame_skip)))}
        self.observation_structure = dict(OBSERVATION_STRUCTURE)
        self.torque_limits = TORQUE_LIMITS.copy()
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self.fall = FallCriteria()
        self.model = BipedModel()
        self._sim: Simulator | None = None
        self._sim_key = None
        self._sensors: SensorModel | None = None
        self._renderer = None
        self._human_fig = None
        self.factors: EpisodeFactors | None = None
        self._obs64 = np.zeros(OBS_SIZE)
        self._work = np.zeros(ek.ENV_WORK_SIZE)  # CoM reference, previous jerk, push wrench, scalars
        self._terms = np.zeros(ek.ENV_OUT_SIZE)
        self._costs = RunningCosts()
        self._joint_q = np.zeros(4)
        self._joint_v = np.zeros(4)

    # ---- episode --------------------------------------------------------------------------------
    def _simulator(self, f: EpisodeFactors) -> Simulator:
        key = (f.stiffness, f.damping_ratio, f.friction, f.torque_filter, f.coulomb)
        if key != self._sim_key:
            config = SimConfig(
                stiffness_multiplier=f.stiffness,
                damping_ratio=f.damping_ratio,
                friction_coefficient=f.friction,
                torque_filter_cutoff_hz=NOISY_TORQUE_FILTER_HZ if f.torque_filter else None,
                joint_coulomb=f.coulomb,
            )
            self._sim = Simulator(config, self.model)
            self._sim_key = key
        return self._sim

    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        """Start an episode; ``options`` may fix any randomised factor (class docstring)."""
        super().reset(seed=seed)
        self._ended = True  # until this reset succeeds: a rejected reset leaves no episode to step
        f = self.randomization.draw(self.np_random, check_options(options))
        self.factors = f
        sim = self._simulator(f)
        q0, v0 = study_initial_state(self.model, sim.config)
        study_speed = float(self.model.terms(q0, v0).com_vel[0])
        v0 = v0 * (f.init_com_speed / study_speed) * f.init_direction
        sim.reset(q0, v0)
        self._sensors = (
            SensorModel(NoiseParams(scale=f.noise_scale), self.model, sim.config.stiffness) if f.noise else None
        )
        self._steps = 0
        self._com_ref = sim.terms.com.copy()
        self._com = sim.report[k.R_COM : k.R_COM + 2].copy()
        work = self._work
        work[:] = 0.0
        work[ek.W_COM_REF : ek.W_COM_REF + 2] = self._com_ref
        work[ek.W_JERK : ek.W_JERK + 2] = sim.report[k.R_JCOM : k.R_JCOM + 2]  # updated by each step
        work[ek.W_LOG10_ALPHA] = math.log10(sim.config.stiffness_multiplier)
        work[ek.W_MU] = sim.config.friction_coefficient
        work[ek.W_DT] = self.control_period
        self._costs.reset()
        self._last_snap_sq = 0.0  # |snap|^2 of the newest sample, added with the next one
        inertia = np.diag(self.model.terms(sim.q, np.zeros(7)).M)[3:]
        self.actions.reset(sim.static_torques(), sim.q[4:], inertia)
        self._ended = False
        obs = self._get_obs()
        self._last_obs = obs
        info = self._get_reset_info()
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(self, action):
        """Hold ``action`` for ``policy_period`` control steps of 1 ms (class docstring)."""
        if self._sim is None or self._ended:
            raise RuntimeError("call reset() before step() (and after an episode ended)")
        action = as_action(action)
        if not np.all(np.isfinite(action)):
            if np.isnan(action).all():
                return self._give_up()
            raise ValueError(
                f"action must be finite (4 numbers in [-1, 1]; all-NaN is the give-up signal), got {action.tolist()}"
            )
        reward = r_alive = r_state = r_snap = r_fall = 0.0
        clipped = False
        ok, why = True, ""
        for _ in range(self.policy_period):
            ok, why = self._control_step(action)
            alive, state, snap = self.reward.terms(self._terms[ek.E_STATE_SQ], self._terms[ek.E_SNAP_SQ])
            r_alive += alive
            r_state += state
            r_snap += snap
            clipped |= self._terms[ek.E_CLIPPED] == 1.0
            if why or self._steps >= self.episode_steps:
                break
        obs = self._obs64.astype(np.float32) if self._sensors is None else self._get_obs()
        self._last_obs = obs
        if not why and self._sensors is not None and not self.observation_space.contains(obs):
            why = "the measured (noisy) observation left its envelope (observation_space bounds)"
        terminated = bool(why)
        if terminated:
            r_fall = -self.reward.fall_penalty
            self._ended = True
        truncated = not terminated and self._steps >= self.episode_steps
        reward = r_alive + r_state + r_snap + r_fall
        info = self._state_info(self._terms)
        info.update(
            reward_alive=r_alive,
            reward_state=r_state,
            reward_snap=r_snap,
            reward_fall=r_fall,
            action_clipped=clipped,
            diverged=not ok,
            fell=ok and terminated,
            termination_reason=why,
            episode_state_cost=self._costs.state_cost,
            episode_snap_cost=self._costs.snap_cost,
            episode_steps=self._steps,
        )
        if truncated:
            self._ended = True
        return obs, reward, terminated, truncated, info

    def _control_step(self, action: np.ndarray) -> tuple[bool, str]:
        """One 1 ms step of the inner loop; returns (simulation ok, termination reason or "")."""
        sim = self._sim
        push = self.factors.push
        work = self._work
        work[ek.W_WRENCH] = 0.0
        if push is not None and push["time"] <= sim.time < push["time"] + push["duration"]:
            work[ek.W_WRENCH] = push["force"]
        if self.actions.mode == "joint_targets":
            self._joint_q[:] = sim.q[4:]
            self._joint_v[:] = sim.v[3:]
        command = self.actions.command(action, self._joint_q, self._joint_v)
        terms = self._terms
        status = sim.advance(ek.env_control_step, command, self.torque_limits, work, self._obs64, OBS_BOUNDS64, terms)
        ok = status == k.STATUS_OK
        self._steps += 1
        self._costs.add(terms[ek.E_STATE_SQ], self._last_snap_sq)
        self._last_snap_sq = terms[ek.E_SNAP_SQ]
        fall = self.fall
        normal = ok and terms[ek.E_TILT] <= fall.max_base_tilt and terms[ek.E_COM_Z] >= fall.min_com_height
        why = "" if normal and terms[ek.E_IN_BOUNDS] == 1.0 else self._termination_reason(ok, terms)
        if self.render_mode == "human" and self._steps % self.frame_skip == 0:
            self.render()
        return ok, why

    def _give_up(self):
        """End the episode on the policy's give-up signal (an all-NaN action).

        The state does not advance: the observation is the last one, the reward 0 (no alive
        bonus) and ``info["termination_reason"]`` is ``GIVE_UP_REASON``. A controller policy sends
        this signal when its controller fails (``agents.controller_policy.ControllerPolicy``).
        """
        self._ended = True
        n = self._steps
        info = self._state_info(self._terms)
        info.update(
            reward_alive=0.0,
            reward_state=0.0,
            reward_snap=0.0,
            reward_fall=-self.reward.fall_penalty,
            action_clipped=False,
            diverged=False,
            fell=False,
            termination_reason=GIVE_UP_REASON,
            episode_state_cost=self._costs.state_cost,
            episode_snap_cost=self._costs.snap_cost,
            episode_steps=n,
        )
        return self._last_obs.copy(), -self.reward.fall_penalty, True, False, info

    def _termination_reason(self, ok: bool, terms: np.ndarray) -> str:
        if not ok:
            return self._sim.divergence_reason
        fell = self.fall.why_fallen(self._sim.q, terms[ek.E_COM_Z])
        if fell:
            return fell
        if terms[ek.E_IN_BOUNDS] == 0.0:
            return "the observation left its physical envelope (observation_space bounds)"
        return ""

    # ---- pieces -------------------------------------------------------------------------------------
    def _get_obs(self) -> np.ndarray:
        sim = self._sim
        obs = self._obs64
        log10_alpha = math.log10(sim.config.stiffness_multiplier)
        if self._sensors is None:
            sim.observe(ek.env_observation, log10_alpha, obs)
        else:
            meas = self._sensors.measure(sim.time, sim.q, sim.v, sim.f, sim.df, self.np_random)
            q = meas.q
            obs[OBS_JOINT_POS : OBS_JOINT_POS + 4] = q[4:]
            obs[OBS_BASE_POSE : OBS_BASE_POSE + 2] = q[0:2]
            obs[OBS_BASE_POSE + 2] = math.atan2(q[3], q[2])
            obs[OBS_BASE_VEL : OBS_BASE_VEL + 3] = meas.v[:3]
            obs[OBS_JOINT_VEL : OBS_JOINT_VEL + 4] = meas.v[3:]
            obs[OBS_FORCES : OBS_FORCES + 4] = meas.f
            obs[OBS_FORCE_RATES : OBS_FORCE_RATES + 4] = meas.df
            obs[OBS_LOG10_ALPHA] = log10_alpha
        return obs.astype(np.float32)

    def _state_info(self, terms: np.ndarray) -> dict[str, Any]:
        """The true state for ``info`` from the ``env_step_terms`` block (a fresh copy).

        ``episode_state_cost`` and ``episode_snap_cost`` (added by ``step``) are the costs of the
        episode so far: with n steps taken the samples are 0 .. n-1 (the start of each step),
        state cost sqrt(sum |c_i - c*|^2 / n), snap cost sqrt(sum_{i < n-1} |s_i|^2 / n).
        """
        block = terms.copy()
        flags = block[ek.E_SAT : ek.E_CONTACT + 2] > 0.0
        return {
            "com": block[ek.E_COM : ek.E_COM + 2],
            "com_vel": block[ek.E_VCOM : ek.E_VCOM + 2],
            "com_acc": block[ek.E_ACOM : ek.E_ACOM + 2],
            "com_jerk": block[ek.E_JCOM : ek.E_JCOM + 2],
            "com_snap": block[ek.E_SNAP_Y : ek.E_SNAP_Z + 1],
            "com_ref": self._com_ref.copy(),
            "contact_forces": block[ek.E_FORCES : ek.E_FORCES + 4],
            "in_contact": flags[2:4],
            "friction_cone_saturated": flags[0:2],
            "time": self._sim.time,
        }

    def _get_reset_info(self) -> dict[str, Any]:
        sim = self._sim
        terms = self._terms
        sim.observe(
            ek.env_step_terms, self._com, self._com_ref, self._work[ek.W_JERK : ek.W_JERK + 2].copy(),
            sim.config.friction_coefficient, self.control_period, self._obs64, OBS_LOW64, OBS_HIGH64, terms,
        )  # fmt: skip
        terms[ek.E_SNAP_Y : ek.E_SNAP_SQ + 1] = 0.0  # no step yet
        return {"factors": self.factors.as_dict(), **self._state_info(terms)}

    # ---- rendering ------------------------------------------------------------------------------
    def render(self):
        """``rgb_array``: an (H, W, 3) uint8 frame; ``human``: show it in a matplotlib window."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from viscobal_env.render import BipedRenderer, FrameState

        if self._renderer is None:
            self._renderer = BipedRenderer()
        sim = self._sim
        frame = self._renderer.frame(
            FrameState(
                body_points=self._body_points(),
                rest_positions=sim.contact_anchors,
                forces=sim.f.copy(),
                in_contact=sim.in_contact,
                com=sim.terms.com.copy(),
                time=sim.time,
                label=f"alpha = {sim.config.stiffness_multiplier:.3g}" + (", noisy" if self._sensors else ""),
            )
        )
        if self.render_mode == "rgb_array":
            return frame
        import matplotlib.pyplot as plt

        if self._human_fig is None:
            plt.ion()
            self._human_fig, ax = plt.subplots()
            self._human_image = ax.imshow(frame)
            ax.axis("off")
        else:
            self._human_image.set_data(frame)
        self._human_fig.canvas.draw_idle()
        plt.pause(1.0 / self.metadata["render_fps"])
        return None

    def _body_points(self) -> np.ndarray:
        """World (y, z) of base origin, right hip/knee/ankle, left hip/knee/ankle [m]."""
        q = self._sim.q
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

    def close(self) -> None:
        """Release the renderer and any window."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._human_fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._human_fig)
            self._human_fig = None
