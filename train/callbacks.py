"""The callbacks of ``viscobal train``: evaluation on a fixed episode set, and checkpoints.

``CostEvalCallback`` evaluates the policy every ``eval_freq`` environment steps (total over the
vectorised envs) on the same ``n_episodes`` episodes each time: episode j resets a fresh
``gym.make(env_id, **env_kwargs)`` with seed ``EVAL_SEED_BASE + j``, whatever the run, its seed
or its algorithm (common random numbers: every curve point of every run sees the same grounds,
pushes and noise). Actions are deterministic; observations are normalised with a frozen snapshot
of the training ``VecNormalize`` statistics (the ``training=False`` behaviour, through
``agents.loader.LearnedPolicy``, the object ``load_agent`` returns later), and rewards are the
env's raw rewards (``norm_reward=False``). Each evaluation appends one JSON line to
``eval.jsonl`` and logs the same means to the SB3 logger (TensorBoard when installed):

    timesteps, wall_time_s, mean_reward, std_reward, mean_state_cost_m, mean_snap_cost_m_s4,
    fall_rate, mean_episode_length, and per-episode lists under "episodes"

where ``wall_time_s`` is the training time [s] when the evaluation started (earlier
evaluations and earlier ``--resume`` segments included), the costs are the env's
``episode_state_cost`` [m] and ``episode_snap_cost`` [m/s^4] of each episode's last step (over
the steps it lasted, falls included) and ``fall_rate`` the share of episodes terminated before
the time limit (a fall, a divergence, or a failed base controller). An evaluation also runs
at step 0 of a fresh run and at the end of training.

Evaluations and checkpoints fall due when the step count passes a multiple of their frequency
and run at the start of the next rollout, after the update that used those steps (or at the end
of training): an evaluation row, a checkpoint and a saved model of the same step count are
therefore the same policy, and ``timesteps`` is the exact count (a rollout boundary at or just
past the multiple: PPO collects n_steps x n_envs per rollout, SAC train_freq x n_envs).

``ResidualWarmStart`` is the residual-RL start of Silver et al. (2018, "Residual Policy
Learning") for SB3's PPO: the action head zeroed, so that the first policy is the base controller
exactly, and a critic-only phase in which the updates fit the value function while the actor
stays frozen. A hyperparameter file names it under the zoo's ``callback`` key, so rl_zoo3 runs
it too.

``RandomizationSchedule`` is a curriculum over the training envs' domain randomisation
(``set_randomization`` at given step counts), named under ``callback`` in the same way.

``RunCheckpointCallback`` is SB3's ``CheckpointCallback`` (model, ``VecNormalize`` statistics,
replay buffer) due every ``save_freq`` total timesteps, so checkpoint names
(``model_<N>_steps.zip``) continue across ``--resume``; only the newest replay buffer is kept.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from stable_baselines3.common.callbacks import BaseCallback, CheckpointCallback

from agents.loader import LearnedPolicy, ObservationNormalizer
from agents.run_files import CHECKPOINT_PREFIX, checkpoint_steps
from viscobal_env.errors import ConfigError

#: Reset seed of evaluation episode j: EVAL_SEED_BASE + j (disjoint from the training envs' seeds).
EVAL_SEED_BASE = 2**62


def _finite_or_none(value: float) -> float | None:
    return float(value) if math.isfinite(value) else None


def run_episodes(policy, env, seeds) -> list[dict[str, Any]]:
    """One deterministic episode of ``policy`` in ``env`` per reset seed; each episode's outcome.

    Returns:
        one dict per episode: seed, return (sum of raw rewards), length [steps], terminated
        (ended before the time limit), reason (the env's ``termination_reason``), state_cost_m,
        snap_cost_m_s4 (from the last step's info; None if the env does not report them),
        residual_gate_max (the residual env's largest gate opening of the episode, else None),
        gate_decision (a predicted-fall gate's decision, ``agents.residual``; None without one or
        if it never decided).
    """
    out = []
    for seed in seeds:
        obs, _ = env.reset(seed=int(seed))
        start, total, steps = True, 0.0, 0
        while True:
            action, _ = policy.predict(obs, episode_start=np.array([start]), deterministic=True)
            obs, reward, terminated, truncated, info = env.step(action)
            start, total, steps = False, total + float(reward), steps + 1
            if terminated or truncated:
                break
        out.append(
            {
                "seed": int(seed),
                "return": total,
                "length": steps,
                "terminated": bool(terminated),
                "reason": str(info.get("termination_reason", "")),
                "state_cost_m": _finite_or_none(info.get("episode_state_cost", math.nan)),
                "snap_cost_m_s4": _finite_or_none(info.get("episode_snap_cost", math.nan)),
                "residual_gate_max": info.get("residual_gate_max"),  # the residual env's gate, else None
                "gate_decision": info.get("gate_decision"),
            }
        )
    return out


def summarize(episodes: list[dict[str, Any]]) -> dict[str, Any]:
    """Means over the episodes (costs over the episodes that report them; None if none do)."""

    def mean(key: str) -> float | None:
        values = [e[key] for e in episodes if e[key] is not None]
        return float(np.mean(values)) if values else None

    returns = np.array([e["return"] for e in episodes])
    return {
        "mean_reward": float(returns.mean()),
        "std_reward": float(returns.std()),
        "mean_state_cost_m": mean("state_cost_m"),
        "mean_snap_cost_m_s4": mean("snap_cost_m_s4"),
        "fall_rate": float(np.mean([e["terminated"] for e in episodes])),
        "mean_episode_length": float(np.mean([e["length"] for e in episodes])),
    }


class CostEvalCallback(BaseCallback):
    """Evaluate on fixed seeds every ``eval_freq`` total timesteps; log to ``log_path`` and SB3's logger.

    Args:
        make_env: builds the evaluation env (``gym.make(env_id, **env_kwargs)``).
        env_id, env_kwargs: recorded on the evaluated ``LearnedPolicy``.
        eval_freq: total environment steps between evaluations (0: only at the start and end).
        n_episodes: episodes per evaluation.
        log_path: the JSON-lines file, appended to.
        wall_offset: seconds of training in earlier segments of the run (``--resume``).
        on_evaluation: called with each evaluation's row after it is logged; the dict of scalars
            it returns is recorded to SB3's logger with the evaluation (``viscobal train`` passes
            ``train.validated_deployment.DeploymentTracker.update`` for a residual run).
        verbose: 1 prints one line per evaluation.
    """

    def __init__(
        self,
        make_env,
        env_id: str,
        env_kwargs: dict[str, Any],
        eval_freq: int,
        n_episodes: int,
        log_path: Path,
        wall_offset: float = 0.0,
        on_evaluation=None,
        verbose: int = 1,
    ) -> None:
        super().__init__(verbose)
        self.on_evaluation = on_evaluation
        self.make_env = make_env
        self.env_id = env_id
        self.env_kwargs = dict(env_kwargs)
        self.eval_freq = eval_freq
        self.seeds = [EVAL_SEED_BASE + j for j in range(n_episodes)]
        self.log_path = Path(log_path)
        self.wall_offset = wall_offset
        self.env = None
        self.last_eval_timesteps: int | None = None

    def _on_training_start(self) -> None:
        self._t0 = time.perf_counter()
        self.env = self.make_env()
        self._schedule = DueEvery(self.eval_freq, self.model.num_timesteps)
        if self.model.num_timesteps == 0:
            self.evaluate()

    def _on_step(self) -> bool:
        self._schedule.count(self.num_timesteps)
        return True

    def _on_rollout_start(self) -> None:
        if self._schedule.due:
            self.evaluate()

    def _on_training_end(self) -> None:
        if self.last_eval_timesteps != self.model.num_timesteps:
            self.evaluate()
        self.env.close()

    def evaluate(self) -> dict[str, Any]:
        """Run the evaluation episodes now, append the row to the log and record it; returns the row."""
        wall_time = self.wall_offset + time.perf_counter() - self._t0
        normalizer = ObservationNormalizer.from_vecnormalize(self.model.get_vec_normalize_env())
        policy = LearnedPolicy(self.model, normalizer, env_id=self.env_id, env_kwargs=self.env_kwargs)
        episodes = run_episodes(policy, self.env, self.seeds)
        timesteps = int(self.model.num_timesteps)
        row = {
            "timesteps": timesteps,
            "wall_time_s": round(wall_time, 3),
            **summarize(episodes),
            "episodes": episodes,
        }
        with self.log_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        if self.verbose:
            state, snap = row["mean_state_cost_m"], row["mean_snap_cost_m_s4"]
            print(
                f"eval at {row['timesteps']} steps ({row['wall_time_s']:.0f} s): reward {row['mean_reward']:.1f}, "
                f"state cost {state if state is None else f'{state:.4g}'} m, "
                f"snap cost {snap if snap is None else f'{snap:.4g}'} m/s^4, "
                f"falls {row['fall_rate']:.0%}, length {row['mean_episode_length']:.0f} steps",
                flush=True,
            )
        for key in ("mean_reward", "mean_state_cost_m", "mean_snap_cost_m_s4", "fall_rate", "mean_episode_length"):
            if row[key] is not None:
                self.logger.record(f"eval/{key}", row[key])
        if self.on_evaluation is not None:
            for key, value in self.on_evaluation(row).items():
                self.logger.record(key, value)
        self.logger.record("time/wall_time_s", row["wall_time_s"])
        self.logger.dump(timesteps)
        self.last_eval_timesteps = timesteps
        self._schedule.due = False
        return row


class ResidualWarmStart(BaseCallback):
    """Start a residual policy at exactly zero and train its critic alone for a while.

    Without it, the first PPO updates use the advantages of a critic that knows nothing yet and
    move the mean residual away from zero: after 100k steps the shipped gated residual's
    evaluation return was below its base's in 6 of the 10 fixed episodes, in every seed
    (``python -m train.residual_vs_base``'s learning curve). With it (100k critic-only steps) no
    evaluation fell below the base beyond noise, but the mean return still dipped after the
    first actor update (``agents/trials/README.md``, gated-residual-warm-start). That update is
    small: in a one-off probe (ppo.yml's residual settings on gated-residual-snap-weighted's env,
    from a zeroed head without the critic-only phase) one PPO update moved the mean residual by
    8e-4 of its range on average (approximate KL 0.007, so a ``target_kl`` of 0.01 does not stop
    it; in that trial it never bound), but these episodes are chaotic enough that it shows in their returns
    (``train.residual_vs_base``: the base's rounding twins).

    Optionally, the actor's steps then ramp up: with ``actor_warmup_steps`` W > 0, each optimizer
    step of an update whose rollout ends at total step count t moves the actor's parameters by
    s(t) = clip((t - critic_only_steps) / W, 0, 1) times the step the optimizer computed,

        theta <- theta_before + s(t) (theta_optimizer - theta_before),

    while the critic takes its full step. Adam's moment estimates do not depend on the learning
    rate, so for Adam (PPO's optimizer) this is exactly the actor's learning rate times s(t).
    The point is the actor's first updates after the critic-only phase: Adam starts their
    moments from zero, and its first steps have the full learning rate's size in every
    coordinate whatever the gradient's. Measured on the gated residual
    (``agents/trials/README.md``, gated-residual-actor-warmup; W = 100k, 3 seeds x 400k against
    a control without it), the ramp removes the dip of the first actor update. At 100k every
    seed is within the base's rounding, where the control's seeds 1 and 2 dip by 1.7 and 2.4 (of 1780). The later
    dips are not removed: 3 evaluations below the base at 150-250k, against the control's 4. At
    the full 1M steps (gated-residual-actor-warmup-1m) it does worse than its control on every
    per-episode count against the base, so it is off by default.

    Args:
        critic_only_steps: total environment steps from the start of training during which the
            actor (``mlp_extractor.policy_net``, ``action_net``, ``log_std``) gets no gradient:
            every update whose rollout ends at or before this step count fits the value function
            alone; >= 0 (0: none).
        zero_action_head: set the action head's weights and bias to 0 when a run starts from
            step 0 (a resumed run keeps its weights), so that the mean action is exactly 0: a
            residual env then runs its base controller bit for bit under deterministic actions.
        actor_warmup_steps: W above, environment steps after the critic-only phase over which
            the actor's step scale rises linearly from 0 to 1; >= 0 (0: no ramp, the default).

    Logs ``train/actor_frozen`` (1 during the critic-only phase, else 0) and
    ``train/actor_step_scale`` (s above; 0 while frozen) at each update.
    Requires an actor-critic policy whose actor and critic share no trainable parameter (SB3's
    ``MlpPolicy``: ``net_arch`` with separate ``pi`` and ``vf``, a parameter-free features
    extractor); anything else raises ``ConfigError`` when training starts.
    """

    def __init__(
        self,
        critic_only_steps: int = 100_000,
        zero_action_head: bool = True,
        actor_warmup_steps: int = 0,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if not isinstance(zero_action_head, bool):
            raise ConfigError(f"ResidualWarmStart zero_action_head must be true or false, got {zero_action_head!r}")
        self.critic_only_steps = _step_count("ResidualWarmStart critic_only_steps", critic_only_steps)
        self.actor_warmup_steps = _step_count("ResidualWarmStart actor_warmup_steps", actor_warmup_steps)
        self.zero_action_head = zero_action_head
        self._hooks: list = []
        self._before: list[torch.Tensor] = []

    def _actor_parameters(self) -> list:
        policy = self.model.policy
        needed = ("mlp_extractor", "action_net", "value_net", "features_extractor")
        if not all(hasattr(policy, name) for name in needed):
            raise ConfigError(f"ResidualWarmStart needs an actor-critic policy ({needed}), got {type(policy).__name__}")
        shared = [p for p in policy.features_extractor.parameters() if p.requires_grad]
        if shared and getattr(policy, "share_features_extractor", True):
            raise ConfigError(
                "ResidualWarmStart needs an actor and a critic that share no trainable parameter; "
                f"{type(policy.features_extractor).__name__} has {len(shared)} shared tensors"
            )
        actor = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters()]
        if isinstance(getattr(policy, "log_std", None), torch.nn.Parameter):
            actor.append(policy.log_std)
        if not getattr(policy, "share_features_extractor", True):
            actor.extend(policy.pi_features_extractor.parameters())
        return actor

    def _on_training_start(self) -> None:
        self._actor = self._actor_parameters()
        if self.zero_action_head and self.model.num_timesteps == 0:
            with torch.no_grad():
                for tensor in self.model.policy.action_net.parameters():
                    tensor.zero_()
        self._remove_hooks()  # a learn() that raised never reached _on_training_end
        if self.actor_warmup_steps > 0:
            optimizer = self.model.policy.optimizer
            self._hooks = [
                optimizer.register_step_pre_hook(self._remember_actor),
                optimizer.register_step_post_hook(self._scale_actor_step),
            ]
        self._set_frozen()

    def actor_step_scale(self) -> float:
        """s(t) of the class docstring at the model's current step count (0 while the actor is frozen)."""
        past = self.model.num_timesteps - self.critic_only_steps
        if past <= 0:
            return 0.0
        return 1.0 if self.actor_warmup_steps == 0 else min(1.0, past / self.actor_warmup_steps)

    def _remember_actor(self, optimizer, args, kwargs) -> None:
        scale = self.actor_step_scale()
        self._before = [p.detach().clone() for p in self._actor] if 0.0 < scale < 1.0 else []

    def _scale_actor_step(self, optimizer, args, kwargs) -> None:
        if self._before:
            weight_of_before = 1.0 - self.actor_step_scale()  # theta + (1 - s)(theta_before - theta)
            with torch.no_grad():
                for tensor, before in zip(self._actor, self._before, strict=True):
                    tensor.lerp_(before, weight_of_before)
            self._before = []

    def _set_frozen(self) -> None:
        frozen = self.model.num_timesteps <= self.critic_only_steps  # the rollout just collected lies within
        for tensor in self._actor:
            tensor.requires_grad_(not frozen)
        self.logger.record("train/actor_frozen", int(frozen))
        self.logger.record("train/actor_step_scale", self.actor_step_scale())

    def _on_step(self) -> bool:
        return True

    def _on_rollout_end(self) -> None:
        self._set_frozen()  # the update that follows uses the rollout just collected

    def _on_training_end(self) -> None:
        for tensor in self._actor:
            tensor.requires_grad_(True)
        self._remove_hooks()

    def _remove_hooks(self) -> None:
        for hook in self._hooks:
            hook.remove()
        self._hooks = []


def _step_count(name: str, value: Any) -> int:
    """``value`` as an integer >= 0 of environment steps (YAML's 1e5 is a float: whole numbers pass)."""
    whole = isinstance(value, (int, float)) and not isinstance(value, bool) and 0 <= value < math.inf
    if not whole or value != int(value):
        raise ConfigError(f"{name} must be an integer >= 0 (environment steps), got {value!r}")
    return int(value)


class RandomizationSchedule(BaseCallback):
    """A curriculum: change the training envs' domain randomisation at given total step counts.

    ``schedule`` is a list of ``[timesteps, changes]`` pairs, timesteps strictly increasing and
    >= 0, ``changes`` a dict of the env's ``set_randomization`` arguments (fields of
    ``viscobal_env.randomization.Randomization``, e.g. ``{"stiffness_range": [0.1, 1.0]}``). Once
    the total step count reaches an entry's timesteps, the training envs draw their next
    episodes with its changes, on top of the earlier entries' (episodes under way keep their
    factors; the first episodes of a run are drawn by SB3's reset before callbacks start, so
    an entry at 0 applies from the next ones). Every entry is checked against the training env's
    randomisation when training starts, before the first step (``ConfigError`` naming the
    entry). A resumed run applies at its start every entry its step count has reached. The
    evaluations (``CostEvalCallback``) keep the run's env kwargs: the learning curve is on the
    distribution the run targets.

    A hyperparameter file or ``--params`` names it under the zoo's ``callback`` key, e.g.
    ``callback: [{train.callbacks.RandomizationSchedule: {schedule: [[0, {stiffness_range:
    [0.3, 1.0]}], [200000, {stiffness_range: [0.01, 1.0]}]]}}]``. Logs ``train/curriculum_stage``
    (the number of entries applied) at each rollout's end.
    """

    def __init__(self, schedule: list, verbose: int = 0) -> None:
        super().__init__(verbose)
        expected = "a list of [timesteps, {set_randomization arguments}] pairs with increasing timesteps"
        if not isinstance(schedule, (list, tuple)) or not schedule:
            raise ConfigError(f"RandomizationSchedule schedule must be {expected}, got {schedule!r}")
        entries = []
        for k, entry in enumerate(schedule):
            if not (isinstance(entry, (list, tuple)) and len(entry) == 2 and isinstance(entry[1], dict)):
                raise ConfigError(f"RandomizationSchedule schedule[{k}] must be [timesteps, {{...}}], got {entry!r}")
            steps = _step_count(f"RandomizationSchedule schedule[{k}] timesteps", entry[0])
            if entries and steps <= entries[-1][0]:
                raise ConfigError(
                    f"RandomizationSchedule schedule must be {expected}, got {steps} after {entries[-1][0]}"
                )
            entries.append((steps, dict(entry[1])))
        self.schedule = tuple(entries)
        self.stage = 0  # entries applied

    def check_env(self, env) -> None:
        """Check every entry against ``env``'s randomisation (``viscobal train`` calls it before any run)."""
        self._check(env.get_wrapper_attr("randomization"))

    def _check(self, randomization) -> None:
        for k, (steps, changes) in enumerate(self.schedule):
            try:
                randomization = randomization.with_changes(**changes)
            except ConfigError as exc:
                raise ConfigError(f"RandomizationSchedule schedule[{k}] (at {steps} steps): {exc}") from None

    def _on_training_start(self) -> None:
        self._check(self.training_env.get_attr("randomization", indices=[0])[0])
        self._apply_due()

    def _apply_due(self) -> None:
        while self.stage < len(self.schedule) and self.schedule[self.stage][0] <= self.num_timesteps:
            self.training_env.env_method("set_randomization", **self.schedule[self.stage][1])
            self.stage += 1

    def _on_step(self) -> bool:
        self._apply_due()
        return True

    def _on_rollout_end(self) -> None:
        self.logger.record("train/curriculum_stage", self.stage)


class RunCheckpointCallback(CheckpointCallback):
    """SB3's ``CheckpointCallback`` every ``save_freq`` total timesteps, keeping the newest replay buffer only.

    Args:
        save_freq: total environment steps between checkpoints (0: only when ``save`` is called).
        save_path: the checkpoint directory; the files of ``agents.run_files.checkpoint_files``
            (the replay buffer for off-policy algorithms only).
        on_save: called after each checkpoint (``viscobal train`` rewrites the card there).
    """

    def __init__(self, save_freq: int, save_path: Path, on_save=None) -> None:
        super().__init__(
            save_freq=1,
            save_path=str(save_path),
            name_prefix=CHECKPOINT_PREFIX,
            save_replay_buffer=True,
            save_vecnormalize=True,
        )
        self.every = save_freq
        self.on_save = on_save

    def _init_callback(self) -> None:
        super()._init_callback()
        self._schedule = DueEvery(self.every, self.model.num_timesteps)

    def _on_step(self) -> bool:
        self._schedule.count(self.num_timesteps)
        return True

    def _on_rollout_start(self) -> None:
        if self._schedule.due:
            self.save()

    def save(self) -> None:
        """Write a checkpoint at the model's current timestep count."""
        self.num_timesteps = self.model.num_timesteps
        super()._on_step()  # save_freq = 1: always saves
        self._schedule.due = False
        pattern = f"{CHECKPOINT_PREFIX}_replay_buffer_*_steps.pkl"
        buffers = sorted(Path(self.save_path).glob(pattern), key=checkpoint_steps)
        for old in buffers[:-1]:
            old.unlink()
        if self.on_save is not None:
            self.on_save()


class DueEvery:
    """The schedule of evaluations and checkpoints (module docstring): due once the step count passes a multiple.

    ``due`` becomes True when ``count`` sees a step count at or past the next multiple of
    ``every`` above ``timesteps`` (the count a run starts from), and stays True until the owner
    acts and sets it back to False; ``every`` = 0 is never due.
    """

    def __init__(self, every: int, timesteps: int) -> None:
        self.every = every
        self.due = False
        self._next = self._next_multiple(timesteps)

    def _next_multiple(self, timesteps: int) -> int | None:
        return (timesteps // self.every + 1) * self.every if self.every > 0 else None

    def count(self, timesteps: int) -> None:
        """Note the step count after an env step (total over the vectorised envs)."""
        if self._next is not None and timesteps >= self._next:
            self._next = self._next_multiple(timesteps)
            self.due = True
