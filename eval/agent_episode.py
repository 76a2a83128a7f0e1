"""One episode of a learned agent under one of the study's conditions, scored as the controllers' runs.

The controllers' runs (``eval.grid.execute``) drive the simulator directly; an agent acts in the
env it was trained in (``VisoElasticBalance-v0`` with its action mode and policy period, or the
residual env around its base controller), so its episode runs there: the env is built from the
agent's card with the training distribution removed (``evaluation_env_kwargs``), and reset with
the condition fixed by options -- ground stiffness, sensor noise (with the 30 Hz torque filter,
as in the study's noisy conditions) and joint Coulomb friction -- from the study's initial
state, with no push. The noise seed is the reset seed.

Scores are those of ``eval.metrics`` over the same 1 kHz samples: the env accumulates the state
and snap costs at every control step (``viscobal_env.costs``, tested equal to the whole-log
form), and a run is stable when it completes its 6 s with a state cost <= 0.07 m. Two
differences from a controller's run, both documented in REPORT.md: the noise realisation of a
seed differs (the env draws its noise from its own generator), and the CoM reference c* is the
true CoM at the start, where a controller takes its first (noisy) measurement.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from eval.metrics import UNSTABLE_STATE_COST
from viscobal_env.randomization import Randomization
from viscobal_env.scenarios import Scenario

#: The env arguments that describe the training distribution: dropped for evaluation.
DISTRIBUTION_ARGUMENTS = frozenset(f.name for f in dataclasses.fields(Randomization))


def evaluation_env_kwargs(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """The agent's env arguments without those of its training distribution (action, reward, period stay)."""
    return {key: value for key, value in env_kwargs.items() if key not in DISTRIBUTION_ARGUMENTS}


def condition_options(condition: Scenario) -> dict[str, Any]:
    """``reset`` options that put the env in ``condition`` (stiffness, noise + filter, Coulomb; no push)."""
    return {
        "stiffness": condition.alpha,
        "noise": condition.noisy,
        "torque_filter": condition.noisy,
        "coulomb": "published" if condition.coulomb else "off",
        "push": None,
    }


@dataclass(frozen=True)
class AgentEpisode:
    """The outcome and the paper's scores of one agent episode."""

    outcome: str  # "completed", "fell", "diverged", "policy-failed" or "controller-failed" (residual base)
    reason: str  # why it is unstable: the env's termination reason, or the state cost over the bound ("" if stable)
    stable: bool  # completed with a state cost <= UNSTABLE_STATE_COST
    state_cost: float  # [m] RMS |c - c*| over the episode's 1 kHz samples (NaN when not completed)
    snap_cost: float  # [m/s^4] RMS CoM snap (NaN when not completed)
    duration: float  # [s] simulated time reached
    t: np.ndarray  # [s] time at each policy step
    com: np.ndarray  # [m] true CoM (y, z) at each policy step


def make_agent_env(policy):
    """A single env for ``policy`` (``agents.loader.LearnedPolicy``) with evaluation settings."""
    import gymnasium as gym

    import viscobal_env  # noqa: F401  (registers the ids)

    return gym.make(policy.env_id, **evaluation_env_kwargs(policy.env_kwargs))


def run_agent_episode(policy, condition: Scenario, seed: int, duration: float = 6.0, *, env=None) -> AgentEpisode:
    """Run ``policy`` for ``duration`` seconds under ``condition`` with noise seed ``seed``.

    Args:
        policy: a ``LearnedPolicy`` (or anything with its ``predict``, ``env_id`` and ``env_kwargs``).
        condition: the ground and sensing (any alpha, not only the paper's three grounds).
        seed: the reset seed (the noise realisation).
        duration: episode length [s]: whole policy periods, at most the env's 6 s episode.
        env: an env from ``make_agent_env(policy)`` to reuse (reset here), or None for a new one.
    """
    own_env = env is None
    env = make_agent_env(policy) if own_env else env
    try:
        obs, _ = env.reset(seed=seed, options=condition_options(condition))
        period_s = policy_period_s(env)
        n_steps = int(round(duration / period_s))
        t, com = [0.0], [base_com(env)]
        info: dict[str, Any] = {}
        terminated = truncated = False
        for _ in range(n_steps):
            action, _ = policy.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            t.append(t[-1] + period_s)
            com.append(np.asarray(info["com"], dtype=np.float64))
            if terminated or truncated:
                break
    finally:
        if own_env:
            env.close()
    reached = float(info.get("time", t[-1]))
    completed = not terminated and reached >= duration - 1e-9
    state_cost = float(info.get("episode_state_cost", math.nan))
    snap_cost = float(info.get("episode_snap_cost", math.nan))
    if not completed:
        reason = str(info.get("termination_reason") or f"stopped at t = {reached:.3f} s")
        outcome = _outcome(info, reason)
        return AgentEpisode(outcome, reason, False, math.nan, math.nan, reached, np.array(t), np.array(com))
    stable = math.isfinite(state_cost) and math.isfinite(snap_cost) and state_cost <= UNSTABLE_STATE_COST
    reason = "" if stable else f"state cost {state_cost:.3g} m > {UNSTABLE_STATE_COST} m"
    return AgentEpisode("completed", reason, stable, state_cost, snap_cost, reached, np.array(t), np.array(com))


def _robot_env(env):
    """The ``VisoElasticBalanceEnv`` that steps the robot: the env itself, or the residual env's base env."""
    outer = env.unwrapped
    return outer.inner.env if hasattr(outer, "inner") else outer


def policy_period_s(env) -> float:
    """Simulated time of one env step [s] (the control period x the agent's policy period)."""
    outer = env.unwrapped  # the env, or the residual env (its own policy period)
    return outer.control_period * outer.policy_period


def base_com(env) -> np.ndarray:
    """The true CoM of the env's robot after its reset [m]."""
    return np.asarray(_robot_env(env).core.simulator(0).terms.com, dtype=np.float64).copy()


def _outcome(info: dict[str, Any], reason: str) -> str:
    """The controllers' outcome names for an env episode that ended early."""
    if info.get("diverged"):
        return "diverged"
    for prefix in ("policy-failed", "controller-failed"):
        if reason.startswith(prefix):
            return prefix
    return "fell"  # a fall, or a state outside the observation envelope
