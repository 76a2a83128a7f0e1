"""``VisoElasticBalance-v0`` as a batched Gymnasium ``VectorEnv``: N robots, one compiled call per step.

``VisoElasticBalanceVectorEnv(num_envs, **env_kwargs)`` runs N robots of the single env
(``biped_env.VisoElasticBalanceEnv``, same keyword arguments) in the rows of (N, ...) arrays of
the shared core ``env_core.RobotBatch``: a vector step is one compiled call
(``env_kernels.env_batch_step``) that runs every robot's whole policy period (the 1 kHz inner
loop, physics, costs, checks, reward, observation), whatever N. Robot i is exactly the single
env reset with robot i's seed and fed robot i's actions: same randomisation (its own
``Randomization.draw`` with its own generator), noise, action map, policy period, rewards,
costs, termination, truncation and info -- the same bits (``tests/test_vector_env.py``).

Registered as the vector entry point of ``VisoElasticBalance-v0`` (and its alias), so
``gym.make_vec("VisoElasticBalance-v0", num_envs=N, vectorization_mode="vector_entry_point")``
(the default mode of ``make_vec`` for this id) returns it, with ``max_episode_steps`` = 6000 as
``gym.make``'s ``TimeLimit`` (constructed directly the default is None: no limit besides
``episode_duration``, as the unwrapped single env).

Seeding: ``reset(seed=s)`` seeds robot i with s + i, ``reset(seed=[s0, s1, ...])`` each with
its own (None: keep the robot's generator), as Gymnasium's ``SyncVectorEnv`` does. The robots
share one ``randomization``; ``set_randomization`` changes it for all of them from their next
reset on, and robot i then draws as the single env with the same change.

Autoreset (``metadata["autoreset_mode"]``, the ``autoreset_mode`` argument):

- ``NEXT_STEP`` (default, Gymnasium's default): the step after a robot's episode ended resets
  it (with its generator, no options) and returns its first observation, reward 0, not
  terminated, not truncated and its reset info (``factors``); its action is ignored.
- ``SAME_STEP``: the ending step resets the robot at once; ``info["final_obs"]`` and
  ``info["final_info"]`` (with ``_final_obs``/``_final_info`` masks) hold the last observation
  and info of the episode, the top-level info its reset info (SB3's convention, used by
  ``agents.sb3_vec_env.SB3VecEnv``).
- ``DISABLED``: ended robots stay ended; reset them with ``reset(options={"reset_mask": mask})``
  (stepping one before raises ``RuntimeError``).

Info: Gymnasium's vector convention, a dict of arrays over robots with a boolean ``_key`` mask
per key: the single env's keys (``com`` ... ``time`` for every robot that stepped or was reset,
the reward terms, ``action_clipped``, ``diverged``, ``fell``, ``termination_reason`` (object
array), ``episode_state_cost``, ``episode_snap_cost``, ``episode_steps`` for the robots that
stepped) and, for the robots reset, ``factors``: a dict of arrays per factor (``push`` and the
strings as object arrays) with its own masks. ``step_info="ends"`` leaves out the info of the
robots whose episode goes on (a step's info then holds only the resets and, in SAME_STEP mode,
``final_obs``/``final_info`` of the episodes that ended: all an RL training loop reads; building
the per-robot info costs about as much as the physics of a 1 ms step). ``step_info="none"``
returns an empty info at every step; in SAME_STEP mode the episodes that ended in the last step
are then in ``episode_ends``, one ``EpisodeEnd(robot, final_obs, final_info, reset_info)`` each,
with the single env's own dicts (what an adapter to per-robot infos, such as
``agents.sb3_vec_env.SB3VecEnv``, needs: no round trip through arrays over robots).

Threads: with ``threads=k`` (k > 1) the compiled step spreads the robots over k threads of
numba's pool (``env_kernels.env_batch_step_threaded``): the same bits as on one thread, the
physics at best k times faster, less the pool's hand-off (on the project's 2-vCPU machines two
threads step 32 robots 1.05-1.47x faster: ``vector_env_step_n32_threaded``'s ``x_one_thread``
in ``viscobal bench env``). The threads work only inside
``step``; between steps they spin a while, then sleep, and waking them costs: threads pay when
a step holds enough physics (inside SB3's PPO on 2 vCPUs, not for 8 robots of 1 ms; measured in
docs/performance.md). Give one thread per CPU the process may use, fewer when several training
processes share the machine (``viscobal train`` decides by both: ``--env-threads``). A process
forked from one that used the pool steps on one thread (``thread_pool``). The pool must run on
TBB or OpenMP (numba's choice when either is installed): on numba's fallback "workqueue" layer
threads cost more than they save (``thread_pool.fast_layer_available``).

Actions: an (N, 4) array of real numbers (any real dtype), each row as the single env's action;
an all-NaN row is that robot's give-up signal (its episode terminates without stepping), a row
with some non-finite entries raises ``ValueError`` before any robot steps.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
from gymnasium import spaces
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from viscobal_env import env_kernels as ek
from viscobal_env import thread_pool, validation
from viscobal_env.env_core import RobotBatch, TaskAttributes
from viscobal_env.errors import ConfigError
from viscobal_env.layout import OBS_HIGH, OBS_LOW
from viscobal_env.randomization import check_options


class EpisodeEnd(NamedTuple):
    """An episode that ended in the last step (``step_info="none"``, SAME_STEP mode): the single env's results."""

    robot: int
    final_obs: np.ndarray  # the episode's last observation, float32 (23,)
    final_info: dict[str, Any]  # the info of its last step
    reset_info: dict[str, Any]  # the info of the robot's reset into its next episode


class RobotView:
    """Robot i of a vector env seen as a sub-env: its own attributes, the shared ones by delegation.

    ``factors``, ``np_random`` (settable) and ``np_random_seed`` are the robot's;
    ``observation_space`` and ``action_space`` the single spaces; ``render()`` its frame;
    anything else is the vector env's (shared configuration), unless set on this view with
    ``set_attr`` (then it is this robot's).
    """

    def __init__(self, venv: VisoElasticBalanceVectorEnv, index: int) -> None:
        self.__dict__["_venv"] = venv
        self.__dict__["index"] = index

    @property
    def factors(self):
        """This robot's episode factors (``EpisodeFactors``)."""
        return self._venv.core.factors[self.index]

    @property
    def np_random(self) -> np.random.Generator:
        """This robot's generator (created from a random seed if it has none yet)."""
        return self._venv._robot_rng(self.index)

    @np_random.setter
    def np_random(self, value: np.random.Generator) -> None:
        self._venv._rngs[self.index] = value
        self._venv._rng_seeds[self.index] = -1

    @property
    def np_random_seed(self) -> int | None:
        """The seed of this robot's generator (-1 if the generator was set directly)."""
        self._venv._robot_rng(self.index)
        return self._venv._rng_seeds[self.index]

    @property
    def observation_space(self) -> spaces.Box:
        """The single robot's observation space."""
        return self._venv.single_observation_space

    @property
    def action_space(self) -> spaces.Box:
        """The single robot's action space."""
        return self._venv.single_action_space

    def render(self):
        """This robot's rgb_array frame (None, with a warning, without a render mode)."""
        return self._venv._render_robot(self.index)

    def get_wrapper_attr(self, name: str) -> Any:
        """``getattr`` (a robot has no wrappers)."""
        return getattr(self, name)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):  # private names (and those looked up while unpickling) are not shared
            raise AttributeError(name)
        return getattr(self._venv, name)

    def __setattr__(self, name: str, value: Any) -> None:
        if isinstance(getattr(type(self), name, None), property):
            object.__setattr__(self, name, value)
        else:
            self.__dict__[name] = value


class VisoElasticBalanceVectorEnv(TaskAttributes, VectorEnv):
    """N robots of ``VisoElasticBalance-v0`` stepped together (module docstring).

    Args:
        num_envs: the number of robots N >= 1.
        max_episode_steps: truncate an episode after this many env steps (``gym.make``'s
            ``TimeLimit``; ``make_vec`` passes the registered 6000), or None.
        autoreset_mode: ``AutoresetMode`` (or its value): NEXT_STEP (default), SAME_STEP, DISABLED.
        render_mode: None or "rgb_array" (``render`` returns one frame per robot).
        frame_skip: control steps per rendered frame, as the single env's (sets ``render_fps``).
        step_info: "all" (default: every robot's info at every step), "ends" (only the infos
            of episode ends and resets) or "none" (empty infos; the ends in ``episode_ends``),
            module docstring.
        threads: step the robots on this many threads (module docstring), at most ``num_envs``
            and numba's pool size (``NUMBA_NUM_THREADS``, by default the CPU count); 1 (default):
            on the calling thread.
        **env_kwargs: the single env's task arguments (stiffness_range, ..., episode_duration).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 50, "autoreset_mode": AutoresetMode.NEXT_STEP}

    def __init__(
        self,
        num_envs: int = 1,
        *,
        max_episode_steps: int | None = None,
        autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
        render_mode: str | None = None,
        frame_skip: int = 20,
        step_info: str = "all",
        threads: int = 1,
        **env_kwargs,
    ) -> None:
        n = validation.integer("num_envs", num_envs, 1)
        pool = thread_pool.pool_size()
        threads = validation.integer(
            f"threads (robots stepped at once; at most num_envs = {n} and numba's pool of {pool}, NUMBA_NUM_THREADS)",
            threads, 1, min(n, pool),
        )  # fmt: skip
        self.step_info = validation.choice("step_info", step_info, ("all", "ends", "none"))
        if max_episode_steps is not None:
            max_episode_steps = validation.integer("max_episode_steps", max_episode_steps, 1)
        try:
            mode = AutoresetMode(autoreset_mode)
        except ValueError:
            raise ConfigError(
                f"autoreset_mode must be one of {[m.value for m in AutoresetMode]}, got {autoreset_mode!r}"
            ) from None
        frame_skip = validation.integer("frame_skip (control steps per rendered frame)", frame_skip, 1)
        if render_mode is not None:
            validation.choice("render_mode", render_mode, self.metadata["render_modes"])
        self.core = core = RobotBatch(n, **env_kwargs)
        core.threads = threads
        self.num_envs = n
        self.max_episode_steps = max_episode_steps
        self.autoreset_mode = mode
        self.render_mode = render_mode
        self.frame_skip = frame_skip
        self.metadata = {
            **self.metadata,
            "autoreset_mode": mode,
            "render_fps": int(round(1.0 / (core.control_period * frame_skip))),
        }
        self.single_action_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.single_observation_space = spaces.Box(OBS_LOW, OBS_HIGH, dtype=np.float32)
        self.action_space = batch_space(self.single_action_space, n)
        self.observation_space = batch_space(self.single_observation_space, n)
        self.robots = [RobotView(self, i) for i in range(n)]
        self._rngs: list[np.random.Generator | None] = [None] * n
        self._rng_seeds: list[int | None] = [None] * n
        self._needs_reset = np.ones(n, dtype=np.bool_)  # no episode yet, or ended (autoreset pending)
        self._decisions = np.zeros(n, dtype=np.int64)  # env steps of each episode (the time limit)
        self._none = core.no_robots
        #: The episodes that ended in the last step, with ``step_info="none"`` in SAME_STEP mode.
        self.episode_ends: list[EpisodeEnd] = []
        self._started = False
        self._renderer = None

    # ---- seeding ----------------------------------------------------------------------------------
    def _robot_rng(self, i: int) -> np.random.Generator:
        if self._rngs[i] is None:
            self._rngs[i], self._rng_seeds[i] = seeding.np_random()
        return self._rngs[i]

    @property
    def threads(self) -> int:
        """The threads ``step`` spreads the robots over (the constructor's ``threads``)."""
        return self.core.threads

    @property
    def np_random(self) -> tuple[np.random.Generator, ...]:
        """The robots' generators (as ``SyncVectorEnv``: one per sub-env)."""
        return tuple(self._robot_rng(i) for i in range(self.num_envs))

    @property
    def np_random_seed(self) -> tuple[int | None, ...]:
        """The robots' seeds."""
        return tuple(view.np_random_seed for view in self.robots)

    def _seeds(self, seed) -> list[int | None]:
        n = self.num_envs
        if seed is None:
            return [None] * n
        if isinstance(seed, (int, np.integer)) and not isinstance(seed, (bool, np.bool_)):
            return [int(seed) + i for i in range(n)]
        if not isinstance(seed, Sequence) or isinstance(seed, (str, bytes)):
            raise ValueError(f"seed must be None, an int or a list of {n} ints/None, got {seed!r}")
        if len(seed) != n:
            raise ValueError(
                f"If seeds are passed as a list the length must match num_envs={n} but got length={len(seed)}."
            )
        return [int(s) if isinstance(s, np.integer) else s for s in seed]

    # ---- reset ------------------------------------------------------------------------------------
    def reset(self, *, seed: int | Sequence[int | None] | None = None, options: Mapping[str, Any] | None = None):
        """Reset every robot (or those of ``options["reset_mask"]``); returns (obs (N, 23), infos).

        ``options`` (besides ``reset_mask``) are the single env's reset options, the same for
        every robot reset.
        """
        seeds = self._seeds(seed)
        reset_mask = None
        if isinstance(options, Mapping) and "reset_mask" in options:
            options = dict(options)
            reset_mask = options.pop("reset_mask")
            n = self.num_envs
            if not isinstance(reset_mask, np.ndarray):
                raise TypeError(f"`options['reset_mask']` must be a numpy array, got {type(reset_mask)}")
            if reset_mask.shape != (n,):
                raise ValueError(f"`options['reset_mask']` must have shape `({n},)`, got {reset_mask.shape}")
            if reset_mask.dtype != np.bool_:
                raise TypeError(f"`options['reset_mask']` must have `dtype=np.bool_`, got {reset_mask.dtype}")
            if not np.any(reset_mask):
                raise ValueError(
                    f"`options['reset_mask']` must contain a boolean array with at least one True value, "
                    f"got reset_mask={reset_mask}"
                )
        checked = check_options(options)
        mask = self.core.all_robots.copy() if reset_mask is None else reset_mask.copy()
        for i in np.flatnonzero(mask):
            i = int(i)
            if seeds[i] is not None:
                self._rngs[i], self._rng_seeds[i] = seeding.np_random(seeds[i])
            self._reset_robot(i, checked)
        self._started = True
        self.episode_ends = []
        return self.core.obs32.copy(), self.core.info_arrays(self._none, self._none, mask)

    def _reset_robot(self, i: int, options: dict[str, Any] | None) -> None:
        self._needs_reset[i] = True  # until this reset succeeds
        self.core.reset_robot(i, self._robot_rng(i), options)
        self._needs_reset[i] = False
        self._decisions[i] = 0

    # ---- step -------------------------------------------------------------------------------------
    def step(self, actions):
        """One env step of every robot (module docstring: autoreset, give-up, info)."""
        if not self._started:
            raise RuntimeError("call reset() before step()")
        core = self.core
        flags = core.load_actions(actions, "actions", core.actions.shape, self._needs_reset)
        acts = core.actions
        resetting = self._none
        live = core.all_robots
        if flags & ek.ACTIONS_PENDING:
            pending = self._needs_reset
            if self.autoreset_mode != AutoresetMode.NEXT_STEP:
                raise RuntimeError(
                    f"robots {np.flatnonzero(pending).tolist()} have no episode (ended or never reset): reset them "
                    "first, e.g. reset(options={'reset_mask': mask})"
                )
            resetting = pending.copy()
            live = ~resetting
        stepped, gave_up = live, self._none
        if flags & ek.ACTIONS_NONFINITE:
            finite = np.isfinite(acts).all(axis=1)
            nan_rows = np.isnan(acts).all(axis=1)
            bad = live & ~finite & ~nan_rows
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"actions[{i}] must be finite (4 numbers in [-1, 1]; all-NaN is the give-up signal), "
                    f"got {acts[i].tolist()}"
                )
            gave_up = live & nan_rows
            stepped = live & ~gave_up
        if resetting is not self._none:
            for i in np.flatnonzero(resetting):  # NEXT_STEP: their actions are ignored
                self._reset_robot(int(i), None)
        if stepped is core.all_robots or stepped.any():
            core.run(stepped)
        n = self.num_envs
        rewards, terminated = np.empty(n), np.empty(n, dtype=np.bool_)
        truncated, done = np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_)
        n_done = ek.vector_step_outcomes(
            core.out, stepped, live, self._decisions, self.max_episode_steps or 0, rewards, terminated, truncated, done
        )  # the robots just reset count 0 decisions
        if gave_up is not self._none and gave_up.any():
            rewards[gave_up] = -core.reward.fall_penalty
            terminated[gave_up] = True
            done |= gave_up
            n_done = int(done.sum())
        infos = self._step_infos(done, n_done, stepped, gave_up, resetting)
        return core.obs32.copy(), rewards, terminated, truncated, infos

    def _step_infos(self, done, n_done, stepped, gave_up, resetting) -> dict[str, Any]:
        """The step's info (``step_info``); in SAME_STEP mode resets the robots that ended (``n_done`` of them)."""
        core, none = self.core, self._none
        every = self.step_info == "all"
        if self.step_info == "none":
            return self._record_episode_ends(done, n_done, gave_up)
        if self.autoreset_mode == AutoresetMode.SAME_STEP and n_done:
            final_info = core.info_arrays(stepped & done, gave_up & done, none)
            final_obs = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(done):
                final_obs[i] = core.obs32[i].copy()
            for i in np.flatnonzero(done):
                self._reset_robot(int(i), None)
            infos = (
                core.info_arrays(stepped & ~done, gave_up & ~done, done)
                if every
                else core.info_arrays(none, none, done)
            )
            infos["final_obs"], infos["_final_obs"] = final_obs, done.copy()
            infos["final_info"], infos["_final_info"] = final_info, done.copy()
            return infos
        self._needs_reset = done
        if every:
            return core.info_arrays(stepped, gave_up, resetting)
        if self.autoreset_mode == AutoresetMode.SAME_STEP:
            return {}  # nobody ended, nobody was reset
        return core.info_arrays(stepped & done, gave_up & done, resetting)  # an ending step's info, resets

    def _record_episode_ends(self, done, n_done, gave_up) -> dict[str, Any]:
        """``step_info="none"``: an empty info; in SAME_STEP mode reset the robots that ended into ``episode_ends``."""
        if self.autoreset_mode != AutoresetMode.SAME_STEP:
            self._needs_reset = done
            return {}
        ends = []
        if n_done:
            core = self.core
            for i in np.flatnonzero(done):
                i = int(i)
                obs, _, _, _, final_info = core.give_up(i) if gave_up[i] else core.step_result(i)
                self._reset_robot(i, None)
                ends.append(EpisodeEnd(i, obs, final_info, core.reset_info(i)))
        self.episode_ends = ends
        return {}

    # ---- sub-env access (Gymnasium's call/get_attr/set_attr) ---------------------------------------
    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call (or read) ``name`` on every robot (``RobotView``); a tuple over robots."""
        results = []
        for view in self.robots:
            attr = getattr(view, name)
            results.append(attr(*args, **kwargs) if callable(attr) else attr)
        return tuple(results)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """``name`` of every robot (``RobotView``)."""
        return tuple(getattr(view, name) for view in self.robots)

    def set_attr(self, name: str, values: Any) -> None:
        """Set ``name`` on every robot: one value each (list or tuple of N) or the same for all."""
        if not isinstance(values, (list, tuple)):
            values = [values] * self.num_envs
        if len(values) != self.num_envs:
            raise ValueError(
                "Values must be a list or tuple with length equal to the number of environments. "
                f"Got `{len(values)}` values for {self.num_envs} environments."
            )
        for view, value in zip(self.robots, values, strict=True):
            setattr(view, name, value)

    # ---- rendering ------------------------------------------------------------------------------
    def _render_robot(self, i: int):
        if self.render_mode is None:
            from gymnasium import logger

            logger.warn("render() called without a render_mode; pass render_mode='rgb_array'")
            return None
        from viscobal_env.render import BipedRenderer

        if self._renderer is None:
            self._renderer = BipedRenderer()
        return self._renderer.frame(self.core.frame_state(i))

    def render(self) -> tuple[np.ndarray, ...] | None:
        """One rgb_array frame per robot (None without a render mode)."""
        if self.render_mode is None:
            return self._render_robot(0)
        return tuple(self._render_robot(i) for i in range(self.num_envs))

    def close_extras(self, **kwargs: Any) -> None:
        """Release the renderer."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
