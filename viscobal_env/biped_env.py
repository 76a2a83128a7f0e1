"""The Gymnasium environment ``VisoElasticBalance-v0``: keep the biped's CoM still on soft ground."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from viscobal_env import env_kernels as ek
from viscobal_env import validation
from viscobal_env.env_core import GIVE_UP_REASON, RobotBatch, TaskAttributes
from viscobal_env.layout import OBS_HIGH, OBS_LOW, OBSERVATION_STRUCTURE
from viscobal_env.randomization import check_options
from viscobal_env.rewards import INFO_KEYS as REWARD_INFO_KEYS

__all__ = ["GIVE_UP_REASON", "OBSERVATION_STRUCTURE", "VisoElasticBalanceEnv", "as_action"]


def as_action(action, size: int = 4) -> np.ndarray:
    """``action`` as a C-contiguous float64 vector of ``size`` real numbers (``validation.real_array``).

    Raises:
        TypeError: the entries are not real numbers (bool, complex, strings, objects, None).
        ValueError: the shape is not ``(size,)``.
    """
    return validation.real_array("action", action, (size,), "joint torques in [-1, 1]")


class VisoElasticBalanceEnv(TaskAttributes, gym.Env):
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
    ``filter_with_noise`` (the filter on in every noisy episode, as in the paper's noisy
    conditions, False), ``coulomb`` ("off", "published", "intended"), ``coulomb_probability``
    (chance of the published joint Coulomb friction, 0; needs ``coulomb="off"``), ``init_com_speed_range`` (m/s, (0.109,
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
    ``torque_filter``, ``filter_with_noise``, ``coulomb`` or ``coulomb_probability``). Every
    range is a (min, max) pair within the bounds of
    ``viscobal_env.randomization.FACTOR_BOUNDS``, the same bounds as the ``reset`` option of
    that factor; flags must be bools and numbers real (NumPy scalars included); anything else
    raises ``ValueError`` naming the argument, its range and unit, and the value given. The
    ranges become a ``Randomization`` (``env.randomization``); each episode's draw is an
    ``EpisodeFactors`` (``env.factors``). ``env.unwrapped.set_randomization(**changes)`` changes
    some of them from the next reset on, checked alike (a curriculum; from SB3,
    ``vec_env.env_method("set_randomization", stiffness_range=(0.1, 1.0))``): the env then draws
    as one built with the new settings.
    ``reset(options=...)`` fixes any factor: ``scenario`` (a name of
    ``viscobal_env.scenarios.SCENARIOS``, e.g. "soft-noisy"), ``stiffness``,
    ``damping_ratio``, ``friction``, ``noise`` (bool), ``noise_scale``, ``torque_filter``
    (bool), ``coulomb``, ``init_com_speed``, ``init_direction`` (+1 or -1), ``push`` (None or
    {"time", "duration", "force"}, the force signed). A rejected ``reset`` leaves no episode:
    ``step`` then raises until a ``reset`` succeeds.

    ## Rendering
    ``rgb_array`` returns a 480 x 480 frame (robot, spring compression, contact-force arrows,
    CoM), headless (matplotlib Agg, about 14 ms); ``human`` shows the frames in a matplotlib
    window every ``frame_skip`` control steps, so ``render_fps`` = 1 / (frame_skip x 1 ms) = 50
    (with a ``policy_period`` > 1: after each env step that crossed a multiple of ``frame_skip``).
    Gymnasium's ``RecordVideo`` calls ``render`` after every step, i.e. one frame per 1 ms:
    pass ``fps=1000`` to it for real-time playback.

    ## Vectorisation
    This env is the one-robot case of ``viscobal_env.env_core.RobotBatch``: an env step is one
    compiled call (``env_kernels.env_batch_step``) that runs the whole policy period. The same
    core with N robots is ``viscobal_env.vector_env.VisoElasticBalanceVectorEnv``, registered as
    this id's vector entry point: ``gym.make_vec("VisoElasticBalance-v0", num_envs=N)`` (mode
    "vector_entry_point", ``make_vec``'s default for this id; "sync" still gives
    ``SyncVectorEnv``) steps N robots in one call, robot i bit-identical to this env reset
    with seed s + i and fed robot i's actions; ``agents.sb3_vec_env.SB3VecEnv`` hands it to SB3.

    ## Version History
    - v0: first release. Later within v0: the ``scenario`` argument; reset options bounded like
      the constructor's ranges; the all-NaN give-up action; a noisy observation outside the
      envelope terminates the episode (it used to be returned). Then, for learning: the default
      reward became the bounded one with a fall penalty (the first reward, unbounded below and
      dominated by snap, is ``reward="quadratic"``); action modes, smoothing and the policy
      period were added, their defaults reproducing the first release's dynamics. Then the
      batched vector env (same trajectories, bit for bit); the env became its one-robot case,
      with the same trajectories as before, ``info["action_clipped"]`` a Python bool. Then
      ``filter_with_noise`` and ``coulomb_probability``, for a training distribution that covers
      the paper's noisy conditions (the draws of existing settings are unchanged). Then
      ``step_quiet``, ``last_step_info`` and ``last_reward_terms`` for wrappers that step the
      env every millisecond (``step`` unchanged). Then ``set_randomization`` for curricula (the
      draws of a given randomisation unchanged).
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(self, *, render_mode: str | None = None, frame_skip: int = 20, **task) -> None:
        frame_skip = validation.integer("frame_skip (control steps per rendered frame)", frame_skip, 1)
        if render_mode is not None:
            validation.choice("render_mode", render_mode, self.metadata["render_modes"])
        #: The shared core, a batch of one robot: every step is one compiled call on its rows.
        self.core = RobotBatch(1, **task)
        self.render_mode = render_mode
        self.frame_skip = frame_skip
        self.metadata = {**self.metadata, "render_fps": int(round(1.0 / (self.control_period * frame_skip)))}
        self.action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self._renderer = None
        self._human_fig = None
        self._ended = True
        self._last_step = "none"  # since the reset: "none", "step" or "give-up" (the give-up signal)

    @property
    def factors(self):
        """This episode's ``EpisodeFactors`` (None before the first reset)."""
        return self.core.factors[0]

    @property
    def _sim(self):
        """The reset helper ``Simulator`` of this episode's physics (its state is the reset's)."""
        return self.core.simulator(0)

    # ---- episode --------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: Mapping[str, Any] | None = None):
        """Start an episode; ``options`` may fix any randomised factor (class docstring)."""
        super().reset(seed=seed)
        self._ended = True  # until this reset succeeds: a rejected reset leaves no episode to step
        core = self.core
        core.reset_robot(0, self.np_random, check_options(options))
        self._ended = False
        self._last_step = "none"
        obs = core.obs32[0].copy()
        info = core.reset_info(0)
        if self.render_mode == "human":
            self.render()
        return obs, info

    def step(self, action):
        """Hold ``action`` for ``policy_period`` control steps of 1 ms (class docstring)."""
        if not self._advance(action):
            return self.core.give_up(0)
        result = self.core.step_result(0)
        self.book_core_step(result[2] or result[3])
        return result

    def step_quiet(self, action) -> tuple[np.ndarray, float, bool, bool]:
        """``step`` without its info: (obs, reward, terminated, truncated), the same values and types.

        For a wrapper that steps this env every millisecond but reports one info per period
        of its own (the residual env, ``agents.residual``): ``step``'s info, a dict of fresh
        arrays, is ~40 % of a 1 ms step (``viscobal bench env``: ``env_step_bare`` 22.4-22.9 us,
        ``env_step_quiet`` 13.4-14.1 us, idle machine).
        ``last_step_info()`` builds the info ``step`` would have returned, and
        ``last_reward_terms()`` gives its four reward terms.
        """
        if not self._advance(action):
            return self.core.give_up(0)[:4]
        outcome = self.core.step_outcome(0)
        self.book_core_step(outcome[2] or outcome[3])
        return outcome

    @property
    def episode_running(self) -> bool:
        """True between a successful reset and the step that ends the episode."""
        return not self._ended

    def book_core_step(self, ended: bool) -> None:
        """Record that the episode was stepped, and is over if ``ended`` (the last step terminated or truncated it).

        What ``step`` and ``step_quiet`` record after their step; also for a wrapper that runs
        whole periods of its inner loop on ``core`` itself in one compiled call (robot 0,
        ``env_kernels.env_robot_step``: ``agents.residual``), which must have checked
        ``episode_running`` and must not render.
        """
        self._last_step = "step"
        if ended:
            self._ended = True

    def last_step_info(self) -> dict[str, Any]:
        """The info of the last ``step_quiet`` (or ``step``) of this episode, as ``step`` returns it."""
        if self._check_stepped() == "give-up":
            return self.core.give_up(0)[4]
        return self.core.step_info(0)

    def last_reward_terms(self) -> list[float]:
        """The last step's reward terms, in the order of ``rewards.INFO_KEYS`` (alive, state, snap, fall)."""
        if self._check_stepped() == "give-up":
            info = self.core.give_up(0)[4]
            return [info[key] for key in REWARD_INFO_KEYS]
        return self.core.reward_terms(0)

    def _check_stepped(self) -> str:
        """How this episode's last step went ("step" or "give-up"); RuntimeError before its first."""
        if self._last_step == "none":
            raise RuntimeError("last_step_info/last_reward_terms need a step of this episode: call step_quiet() first")
        return self._last_step

    def _advance(self, action) -> bool:
        """Check ``action`` and run one env step; False for the give-up signal (the episode ends unstepped).

        The caller marks the episode ended if the step terminated or truncated it.
        """
        if self._ended:
            raise RuntimeError("call reset() before step() (and after an episode ended)")
        core = self.core
        if core.load_actions(action, "action", (4,), core.no_robots):  # not finite: give-up or refused
            loaded = core.actions[0]
            if np.isnan(loaded).all():
                self._ended = True
                self._last_step = "give-up"
                return False
            raise ValueError(
                f"action must be finite (4 numbers in [-1, 1]; all-NaN is the give-up signal), got {loaded.tolist()}"
            )
        core.rngs[0] = self.np_random  # the episode's noise comes from the env's generator
        human = self.render_mode == "human"
        frame = core.work[0, ek.W_STEPS] // self.frame_skip if human else 0.0
        core.run(core.all_robots)
        if human and core.work[0, ek.W_STEPS] // self.frame_skip > frame:
            self.render()  # after an env step that crossed a frame boundary (every frame_skip ms at period 1)
        return True

    # ---- rendering ------------------------------------------------------------------------------
    def render(self):
        """``rgb_array``: an (H, W, 3) uint8 frame; ``human``: show it in a matplotlib window."""
        if self.render_mode is None:
            gym.logger.warn("render() called without a render_mode; pass render_mode='rgb_array' or 'human'")
            return None
        from viscobal_env.render import BipedRenderer

        if self._renderer is None:
            self._renderer = BipedRenderer()
        frame = self._renderer.frame(self.core.frame_state(0))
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
        return self.core.body_points(0)

    def close(self) -> None:
        """Release the renderer and any window."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self._human_fig is not None:
            import matplotlib.pyplot as plt

            plt.close(self._human_fig)
            self._human_fig = None
