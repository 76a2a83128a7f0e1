"""Stable-Baselines3 on the batched env: ``SB3VecEnv``, an SB3 ``VecEnv`` over ``VisoElasticBalanceVectorEnv``.

SB3 consumes the batched env directly, with no ``DummyVecEnv`` of N single envs: a step of all
N robots is one compiled call (``viscobal_env.vector_env``). The adapter gives SB3's semantics:

- same-step autoreset (the vector env runs in ``AutoresetMode.SAME_STEP``): a robot whose
  episode ends is reset in that step; the returned observation is its new episode's first,
  ``infos[i]["terminal_observation"]`` the last one of the ended episode,
  ``infos[i]["TimeLimit.truncated"]`` = truncated and not terminated, ``dones`` = terminated or
  truncated, and ``reset_infos[i]`` the new episode's reset info (as ``DummyVecEnv``);
- ``infos[i]`` is the single env's info of robot i (the keys of ``info_keys`` only, if given:
  fewer keys, less per-step work); with ``step_info="ends"`` it is empty except at an episode
  end (the final info), which is all SB3's algorithms, ``VecMonitor`` and ``VecNormalize`` read
  (``viscobal train`` uses it: 6.7 instead of 16.5 us per robot step at n = 8 on the env's
  defaults, robots falling every ~250 steps, CPU time of 4000 steps, median of 5). In that
  mode the vector env runs with its ``step_info="none"`` and hands over each ended episode's
  final and reset info as the single env's dicts (``EpisodeEnd``), with no arrays over robots
  in between;
- ``seed(s)`` / ``set_options(...)`` apply at the next ``reset`` only (SB3 2.x ``_seeds`` and
  ``_options``), robot i seeded with s + i, so that robot i is the single env reset with seed s + i;
- rewards as float32, as ``DummyVecEnv``;
- with ``monitor=True``, the episode statistics of SB3's ``Monitor``: at an episode end
  ``infos[i]["episode"] = {"r": return, "l": length, "t": seconds since construction}`` (float32
  return and int32 length, accumulated from the returned rewards, plus the
  ``monitor_info_keywords`` from the final info), one row per episode in ``monitor_filename``
  (SB3's ``monitor.csv`` format) if given; what ``VecMonitor`` around the adapter gives, without
  its extra layer per step (``viscobal train`` monitors this way). ``env_is_wrapped(Monitor)``
  is then True, so that ``evaluate_policy`` reads the returns from ``info["episode"]``.

``get_attr``, ``set_attr`` and ``env_method`` reach robot i through the vector env's
``RobotView`` (its ``factors``, ``np_random``, the shared configuration), except
``env_method("set_randomization", ...)``, which changes the randomisation all robots share (once,
for all of them: a curriculum); ``env_is_wrapped`` is
False for every other wrapper (the robots carry no Gymnasium wrappers: use SB3's
``VecNormalize`` and the like around the adapter).

Example:
    >>> from stable_baselines3 import PPO
    >>> venv = SB3VecEnv(16, action_mode="torque_offset", monitor=True)
    >>> model = PPO("MlpPolicy", venv).learn(10_000)  # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.monitor import Monitor, ResultsWriter
from stable_baselines3.common.vec_env.base_vec_env import VecEnv, VecEnvIndices, VecEnvObs, VecEnvStepReturn

from viscobal_env import ENV_ID, MAX_EPISODE_STEPS, validation
from viscobal_env.env_core import STATE_INFO_KEYS, STEP_INFO_KEYS
from viscobal_env.errors import ConfigError
from viscobal_env.vector_env import VisoElasticBalanceVectorEnv

#: Methods of the vector env's shared settings, which ``env_method`` calls once for all robots.
SHARED_METHODS = ("set_randomization",)


def unbatch_infos(infos: dict[str, Any], rows: Sequence[int], keys: Sequence[str] | None = None) -> list[dict]:
    """Per-robot info dicts from a vector info (Gymnasium's arrays and ``_key`` masks), for ``rows``.

    Robot i's dict holds the keys whose mask is set for i, with the single env's types (Python
    scalars and strings, arrays for the array-valued entries, dicts for nested infos such as
    ``factors``); ``keys`` restricts the top-level keys.
    """
    out: list[dict] = [{} for _ in rows]
    for key, value in infos.items():
        if key.startswith("_") or (keys is not None and key not in keys):
            continue
        mask = infos[f"_{key}"]
        if isinstance(value, dict):
            nested = unbatch_infos(value, rows)
            for d, i, sub in zip(out, rows, nested, strict=True):
                if mask[i]:
                    d[key] = sub
        elif value.ndim == 1:
            as_list = value.tolist()
            for d, i in zip(out, rows, strict=True):
                if mask[i]:
                    d[key] = as_list[i]
        else:
            for d, i in zip(out, rows, strict=True):
                if mask[i]:
                    d[key] = value[i]
    return out


class SB3VecEnv(VecEnv):
    """SB3 ``VecEnv`` of N robots of ``VisoElasticBalance-v0`` (module docstring).

    Args:
        num_envs: the number of robots (ignored with ``venv``).
        venv: an existing ``VisoElasticBalanceVectorEnv`` in SAME_STEP autoreset mode (its
            ``step_info`` "all" or "none" gives this adapter's "all" or "ends"); by default one is
            built from ``num_envs``, ``max_episode_steps``, ``step_info`` and ``env_kwargs``.
        max_episode_steps: the time limit in env steps, as ``gym.make``'s ``TimeLimit`` (the
            registered 6000), or None.
        info_keys: the single-env info keys to put in ``infos[i]`` (default all).
        step_info: "all" (default) or "ends" (module docstring); ignored with ``venv``.
        monitor: record SB3 ``Monitor``'s episode statistics in the infos (module docstring).
        monitor_filename: with ``monitor``, write one row per episode to this CSV file (SB3's
            ``ResultsWriter``: a ``.monitor.csv`` suffix is added unless the name ends in
            ``monitor.csv``), or None.
        monitor_info_keywords: with ``monitor``, final-info keys to copy into each episode record.
        **env_kwargs: the single env's arguments (stiffness_range, noise_probability, ...) and the vector
            env's ``threads`` (its robots stepped on that many threads, the same results).
    """

    def __init__(
        self,
        num_envs: int | None = None,
        *,
        venv: VisoElasticBalanceVectorEnv | None = None,
        max_episode_steps: int | None = MAX_EPISODE_STEPS,
        info_keys: Sequence[str] | None = None,
        step_info: str = "all",
        monitor: bool = False,
        monitor_filename: str | None = None,
        monitor_info_keywords: Sequence[str] = (),
        **env_kwargs,
    ) -> None:
        monitor = validation.flag("monitor", monitor)
        monitor_info_keywords = tuple(monitor_info_keywords)
        if not monitor and (monitor_filename is not None or monitor_info_keywords):
            raise ConfigError(
                "monitor_filename and monitor_info_keywords must come with monitor=True, got monitor=False with "
                f"monitor_filename={monitor_filename!r}, monitor_info_keywords={monitor_info_keywords!r}"
            )
        final_keys = (*STATE_INFO_KEYS, *STEP_INFO_KEYS) if info_keys is None else tuple(info_keys)
        missing = [key for key in monitor_info_keywords if key not in final_keys]
        if missing:
            raise ConfigError(
                f"monitor_info_keywords must be keys of an episode's final info {list(final_keys)}, got {missing}"
            )
        if venv is None:
            mode = validation.choice("step_info", step_info, ("all", "ends"))
            venv = VisoElasticBalanceVectorEnv(
                1 if num_envs is None else num_envs, autoreset_mode=AutoresetMode.SAME_STEP,
                max_episode_steps=max_episode_steps, step_info="all" if mode == "all" else "none", **env_kwargs,
            )  # fmt: skip
        elif env_kwargs:
            raise TypeError(f"pass either venv or env arguments, not both (got {sorted(env_kwargs)})")
        if venv.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError(
                f"SB3VecEnv needs a vector env with autoreset_mode=SAME_STEP (SB3 resets in the ending step), "
                f"got {venv.autoreset_mode}"
            )
        if venv.step_info not in ("all", "none"):
            raise ValueError(f"SB3VecEnv needs a vector env with step_info 'all' or 'none', got {venv.step_info!r}")
        self.venv = venv
        self.info_keys = None if info_keys is None else tuple(info_keys)
        self._actions: np.ndarray | None = None
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._rows = list(range(self.num_envs))
        self.monitor = monitor
        self.monitor_info_keywords = monitor_info_keywords
        self.t_start = time.time()  # the episodes' "t" counts from here [s], as Monitor's
        self.results_writer = None
        if monitor and monitor_filename is not None:
            self.results_writer = ResultsWriter(
                monitor_filename, header={"t_start": self.t_start, "env_id": ENV_ID},
                extra_keys=monitor_info_keywords,
            )  # fmt: skip
        self._episode_returns = np.zeros(self.num_envs, dtype=np.float32)  # as Monitor's, from the float32 rewards
        self._episode_lengths = np.zeros(self.num_envs, dtype=np.int32)

    # ---- VecEnv API ---------------------------------------------------------------------------
    def reset(self) -> VecEnvObs:
        """Reset every robot with the pending seeds and options (then forgotten), as SB3's VecEnvs do."""
        seeds = None if all(s is None for s in self._seeds) else list(self._seeds)
        options = self._options
        if all(o == options[0] for o in options):
            obs, infos = self.venv.reset(seed=seeds, options=options[0] or None)
            self.reset_infos = unbatch_infos(infos, self._rows)
        else:  # different options per robot: one masked reset each
            for i, opts in enumerate(options):
                mask = np.zeros(self.num_envs, dtype=np.bool_)
                mask[i] = True
                seed_i = None if seeds is None else [s if j == i else None for j, s in enumerate(seeds)]
                obs, infos = self.venv.reset(seed=seed_i, options={**opts, "reset_mask": mask})
                self.reset_infos[i] = unbatch_infos(infos, [i])[0]
        self._reset_seeds()
        self._reset_options()
        self._episode_returns[:] = 0.0
        self._episode_lengths[:] = 0
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        """Store the actions for ``step_wait``."""
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        """One step of every robot; same-step autoreset with SB3's info keys (module docstring)."""
        obs, rewards, terminated, truncated, infos = self.venv.step(self._actions)
        dones = terminated | truncated
        rewards = rewards.astype(np.float32)
        if self.venv.step_info == "none":  # "ends": only the ended episodes' final infos
            out = [{"TimeLimit.truncated": False} for _ in self._rows]
            ended = []
            for end in self.venv.episode_ends:  # the robots done, in order
                i = end.robot
                ended.append(i)
                final = end.final_info
                if self.info_keys is not None:
                    final = {key: final[key] for key in self.info_keys if key in final}
                final["terminal_observation"] = end.final_obs
                final["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                out[i] = final
                self.reset_infos[i] = end.reset_info
        else:
            ended = [int(i) for i in np.flatnonzero(dones)] if dones.any() else []
            out = self._step_infos(infos, dones, ended, terminated, truncated)
        if self.monitor:
            self._record_episodes(rewards, ended, out)
        return obs, rewards, dones, out

    def _step_infos(self, infos, dones, ended, terminated, truncated) -> list[dict]:
        """``step_info="all"``: per-robot infos from the vector info, the final infos of the robots ``ended``."""
        # the top level of a vector info: the step or reset info of each robot, and the final_* entries
        robot_keys = [key for key in infos if key not in ("final_obs", "final_info")]
        out = unbatch_infos(infos, self._rows, self.info_keys or robot_keys)
        if ended:
            finals = unbatch_infos(infos["final_info"], ended, self.info_keys)
            resets = unbatch_infos(infos, ended, robot_keys)
            for i, final, reset_info in zip(ended, finals, resets, strict=True):
                final["terminal_observation"] = infos["final_obs"][i]
                final["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
                out[i] = final
                self.reset_infos[i] = reset_info
        for i in range(self.num_envs):
            if not dones[i]:
                out[i]["TimeLimit.truncated"] = False
        return out

    def _record_episodes(self, rewards: np.ndarray, ended: list[int], infos: list[dict]) -> None:
        """``monitor``: count this step in each episode; Monitor's ``episode`` record in the infos of ``ended``."""
        self._episode_returns += rewards
        self._episode_lengths += 1
        for i in ended:
            info = infos[i]
            episode = {
                "r": self._episode_returns[i], "l": self._episode_lengths[i],
                "t": round(time.time() - self.t_start, 6),
            }  # fmt: skip
            for key in self.monitor_info_keywords:
                episode[key] = info[key]
            info["episode"] = episode
            self._episode_returns[i] = 0.0
            self._episode_lengths[i] = 0
            if self.results_writer is not None:
                self.results_writer.write_row(episode)

    def close(self) -> None:
        """Close the monitor file and the vector env."""
        if self.results_writer is not None:
            self.results_writer.close()
        self.venv.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        """One rgb_array frame per robot (None each without ``render_mode="rgb_array"``)."""
        if self.render_mode != "rgb_array":
            return [None] * self.num_envs
        return list(self.venv.render())

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        """``attr_name`` of each robot of ``indices`` (``RobotView``: its own or the shared value)."""
        return [getattr(self.venv.robots[i], attr_name) for i in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        """Set ``attr_name`` to ``value`` on each robot of ``indices``."""
        for i in self._get_indices(indices):
            setattr(self.venv.robots[i], attr_name, value)

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        """Call ``method_name`` of each robot of ``indices`` (``RobotView``).

        A method of the robots' shared settings (``SHARED_METHODS``: ``set_randomization``) is
        called once, on the vector env, and only for every robot (``indices`` None or all of them).
        """
        rows = list(self._get_indices(indices))
        if method_name in SHARED_METHODS:
            if sorted(rows) != self._rows:
                raise ConfigError(
                    f"{method_name} changes a setting the batched env's robots share: indices must be None or all "
                    f"{self.num_envs} robots, got {rows}"
                )
            result = getattr(self.venv, method_name)(*method_args, **method_kwargs)
            return [result for _ in rows]
        return [getattr(self.venv.robots[i], method_name)(*method_args, **method_kwargs) for i in rows]

    def env_is_wrapped(self, wrapper_class: type, indices: VecEnvIndices = None) -> list[bool]:
        """With ``monitor``, as for envs in SB3's ``Monitor`` (the adapter records its statistics); else False."""
        wrapped = self.monitor and issubclass(Monitor, wrapper_class)
        return [wrapped for _ in self._get_indices(indices)]
