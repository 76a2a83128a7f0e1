"""Hostile inputs to the env: every rejection is a clear ValueError/TypeError, every acceptance is safe.

A seeded generator draws constructor arguments, reset options and actions from pools of
hostile values (wrong types, non-finite and extreme numbers, containers, NumPy scalars and
arrays of every dtype). For each input the test asserts one of two outcomes:

- rejected: the exception is a ``ValueError`` or ``TypeError`` (never a compiled-code error,
  never anything else), and its message names the argument, says what is expected ("must")
  and what was given ("got");
- accepted: an episode runs (up to ``STEPS`` steps of random actions) and every observation
  lies in ``observation_space`` and every reward is finite, to the episode's clean end if the
  input makes the robot fall or the simulation diverge.

Finally no input may have compiled a new signature of the env's step kernel.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from agents.residual import VisoElasticBalanceResidualEnv
from viscobal_env import env_kernels as ek
from viscobal_env.biped_env import VisoElasticBalanceEnv
from viscobal_env.randomization import OPTION_KEYS

STEPS = 25  # control steps run after each accepted input
# alpha = 100 is accepted with SimConfig's warning that 10 sub-steps are coarse for it
pytestmark = pytest.mark.filterwarnings("ignore:sub-step .* is coarse:UserWarning")
NAN, INF = math.nan, math.inf

#: Values that are wrong for most arguments, or right only at the edge of a range.
HOSTILE = [
    None, True, False, 0, -1, 1, 2, 0.5, -0.5, 1e-300, 1e300, -1e300, 1e40, NAN, INF, -INF, 100.0, 1e4, 2.0,
    "no", "", "0.1", "soft", b"1", 1j, [], ["off"], ["soft"], {}, {"a": 1}, {"state": INF}, {"alive": "a"},
    (1,), (0.1, 0.2), (0.2, 0.1), (NAN, 1.0), (0.0, INF), (1, 2, 3), ("a", "b"), (None, 1), "12",
    (np.float32(0.02), np.float32(0.5)), np.float32(0.1), np.float64(0.3), np.int64(1), np.bool_(True),
    np.array([0.1, 0.3]), np.array([[0.1, 0.3]]), object(), (0.0, 1e300), (-1e4, 1e4), (1e-5, 1e-4),
]  # fmt: skip
CONSTRUCTOR_ARGS = [
    "stiffness_range", "damping_ratio_range", "friction_range", "noise_probability", "noise_scale_range",
    "torque_filter", "coulomb", "init_com_speed_range", "random_direction", "push_probability", "push_time_range",
    "push_duration_range", "push_force_range", "reward_weights", "render_mode", "frame_skip", "scenario",
    "reward", "reward_widths", "action_mode", "action_scale", "target_range", "action_smoothing", "smoothing_hz",
    "rate_limit", "policy_period", "episode_duration",
]  # fmt: skip
#: Constructor values worth trying beyond HOSTILE: the bounds of each range.
CONSTRUCTOR_EXTRAS = {
    "stiffness_range": [(1e-4, 100.0), (100.0, 100.0), (1e-4, 1e-4), (9e-5, 1.0)],
    "damping_ratio_range": [(0.0, 10.0), (10.0, 10.0)],
    "friction_range": [(0.0, 0.0), (10.0, 10.0)],
    "noise_scale_range": [(100.0, 100.0), (0.0, 0.0)],
    "noise_probability": [1.0, np.float32(0.5)],
    "init_com_speed_range": [(2.0, 2.0), (0.0, 0.0)],
    "push_probability": [1.0],
    "push_time_range": [(0.0, 0.0), (0.0, 0.01)],
    "push_duration_range": [(10.0, 10.0), (0.0, 0.0)],
    "push_force_range": [(1e4, 1e4), (0.0, 1e4)],
    "scenario": ["stiff-noisy", "soft", "medium-noisy-no-coulomb"],
    "reward_weights": [{"alive": 1e12, "state": 1e12, "snap": 1e12}, {"snap": 0.0}],
    "coulomb": ["published", "intended"],
    "reward": ["quadratic", "bounded"],
    "reward_widths": [{"state": 1e-9, "snap": 1e12}],
    "action_mode": ["torque_offset", "joint_targets"],
    "action_scale": [1.0, 1e-6],
    "target_range": [(1.0, 1.0, 1.0, 1.0)],
    "action_smoothing": ["lowpass", "rate"],
    "smoothing_hz": [1e3, 1e-3],
    "rate_limit": [1e6],
    "policy_period": [1000, 7],
    "episode_duration": [1e-3, 0.01],
}
#: Option values worth trying beyond HOSTILE: the bounds and just past them.
OPTION_EXTRAS = {
    "stiffness": [1e-4, 100.0, 1e6, 9.9e-5, 0.0],
    "damping_ratio": [0.0, 10.0, 10.1],
    "friction": [0.0, 10.0, 11.0],
    "noise_scale": [0.0, 100.0, 1e300],
    "init_com_speed": [0.0, 2.0, 2.5, 1e40],
    "init_direction": [1, -1, 1.0, 0, np.int64(-1)],
    "scenario": ["stiff-noisy", "soft-noisy-no-coulomb", "squishy"],
    "coulomb": ["published", "intended", "swapped"],
    "push": [
        {"time": 0.0, "duration": 10.0, "force": 1e4},
        {"time": 0.0, "duration": 0.02, "force": -1e4},
        {"time": 0.0, "duration": 1.0, "force": 1e300},
        {"time": -1.0, "duration": 1.0, "force": 10.0},
        {"time": 0.0, "duration": 1.0},
        {"time": "0", "duration": 1.0, "force": 1.0},
    ],
}
ACTIONS = [
    np.zeros(4), np.zeros(4, np.float32), np.zeros(4, np.float16), np.ones(4, bool), np.zeros(4, complex),
    np.zeros(4, object), np.array(["a"] * 4), np.zeros(4, ">f8"), np.zeros(4, np.int8), np.zeros(4, np.uint64),
    np.zeros(8)[::2], [None] * 4, [0, 0, 0, None], [0.0] * 3, [0.0] * 5, np.zeros((1, 4)), np.zeros((2, 2)),
    0.0, None, "0000", [[0.0], [0.0], [0.0], [0.0]], [0, [0], 0, 0], np.full(4, 1e300), np.full(4, -1e300),
    np.array([NAN, 0, 0, 0]), np.array([INF, 0, 0, 0]), np.full(4, -INF), np.array([1, 2, 3, 4], np.int64),
    (0.1, -0.1, 0.1, -0.1), np.full(4, 0.5, np.float32), object(), {"a": 1}, np.zeros(4, "datetime64[s]"),
]  # fmt: skip


def _check_rejection(exc: BaseException, names: list[str]) -> None:
    assert type(exc).__module__.split(".")[0] != "numba", f"compiled-code error reached the user: {exc!r}"
    assert isinstance(exc, (ValueError, TypeError)), f"{type(exc).__name__}: {exc}"
    message = str(exc)
    assert any(name in message for name in names), f"message does not name {names}: {message}"
    assert "must" in message and "got" in message, f"message lacks the expected and given values: {message}"


def _run_accepted(env, rng: np.random.Generator, options=None) -> None:
    obs, _ = env.reset(seed=int(rng.integers(2**31)), options=options)
    assert env.observation_space.contains(obs), obs
    for _ in range(STEPS):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1.0, 1.0, 4))
        assert env.observation_space.contains(obs), (obs, info["termination_reason"])
        assert math.isfinite(reward), info
        if terminated or truncated:
            assert bool(info["termination_reason"]) == terminated, info
            with pytest.raises(RuntimeError, match="call reset"):
                env.step(np.zeros(4))
            return


def _draw(rng: np.random.Generator, pool: list):
    return pool[int(rng.integers(len(pool)))]


def test_hostile_constructor_arguments():
    rng = np.random.default_rng(20261215)
    outcomes = {"accepted": 0, "rejected": 0}
    for _ in range(400):
        names = [_draw(rng, CONSTRUCTOR_ARGS) for _ in range(int(rng.integers(1, 3)))]
        kwargs = {name: _draw(rng, HOSTILE + CONSTRUCTOR_EXTRAS.get(name, []) * 8) for name in names}
        try:
            env = VisoElasticBalanceEnv(**kwargs)
        except Exception as exc:  # noqa: BLE001 - the type is what is checked
            _check_rejection(exc, [*kwargs, "scenario"])
            outcomes["rejected"] += 1
            continue
        outcomes["accepted"] += 1
        _run_accepted(env, rng)
        env.close()
    assert min(outcomes.values()) >= 20, outcomes


def test_hostile_reset_options():
    rng = np.random.default_rng(7)
    env = VisoElasticBalanceEnv(random_direction=True, push_probability=0.5, noise_probability=0.5)
    outcomes = {"accepted": 0, "rejected": 0}
    keys = [*OPTION_KEYS, "stifness", 5, None]
    for _ in range(400):
        if rng.uniform() < 0.05:
            options = _draw(rng, [5, "soft", ["scenario"], ("stiffness", 1.0), 1.5])
            names = ["reset options"]
        else:
            options = {}
            for key in [_draw(rng, keys) for _ in range(int(rng.integers(1, 3)))]:
                pool = HOSTILE + OPTION_EXTRAS.get(key, []) * 10
                options[key] = _draw(rng, pool)
            names = [f"option {key}" for key in options] + ["reset options", "option push"]
        try:
            _run_accepted(env, rng, options)
        except (RuntimeError, AssertionError):
            raise
        except Exception as exc:  # noqa: BLE001 - the type is what is checked
            _check_rejection(exc, names)
            outcomes["rejected"] += 1
            with pytest.raises(RuntimeError, match="call reset"):  # a rejected reset leaves no episode
                env.step(np.zeros(4))
            continue
        outcomes["accepted"] += 1
    assert min(outcomes.values()) >= 20, outcomes


def test_hostile_actions_and_one_compiled_signature():
    rng = np.random.default_rng(3)
    env = VisoElasticBalanceEnv(noise_probability=0.5)
    env.reset(seed=0)
    outcomes = {"accepted": 0, "rejected": 0, "episodes": 0}
    for _ in range(400):
        action = _draw(rng, ACTIONS)
        try:
            obs, reward, terminated, truncated, info = env.step(action)
        except Exception as exc:  # noqa: BLE001 - the type is what is checked
            _check_rejection(exc, ["action"])
            outcomes["rejected"] += 1
            continue
        outcomes["accepted"] += 1
        assert env.observation_space.contains(obs) and math.isfinite(reward), info
        if terminated or truncated:
            outcomes["episodes"] += 1
            env.reset(seed=int(rng.integers(2**31)))
    assert min(outcomes["accepted"], outcomes["rejected"]) >= 50, outcomes
    assert len(ek.env_batch_step.signatures) == 1, ek.env_batch_step.signatures


RESIDUAL_ARGS = ["base_controller", "residual_scale", "gate_com_error", "gate_predictor"]


def test_hostile_residual_arguments():
    rng = np.random.default_rng(11)
    pool = [*HOSTILE, {"controller": "tsid-rigid"}, {"gain_index": 9}, {"controller": "pd"}, {"estimator": "x"}]
    outcomes = {"accepted": 0, "rejected": 0}
    for _ in range(60):
        kwargs = {_draw(rng, RESIDUAL_ARGS): _draw(rng, pool)}
        try:
            env = VisoElasticBalanceResidualEnv(**kwargs)
        except Exception as exc:  # noqa: BLE001 - the type is what is checked
            _check_rejection(exc, [*kwargs, "controller", "gain_index", "estimator"])
            outcomes["rejected"] += 1
            continue
        outcomes["accepted"] += 1
        _run_accepted(env, rng)
    assert outcomes["rejected"] >= 20 and outcomes["accepted"] >= 3, outcomes
