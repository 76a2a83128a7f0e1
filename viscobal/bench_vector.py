"""Benchmarks of the batched vector env against Gymnasium's ``SyncVectorEnv`` of single envs.

All three lines run N = 32 robots of ``VisoElasticBalance-v0`` with the kwargs of
``bench.bench_env_step`` (stiff ground, a constant action about the static knee torque,
NEXT_STEP autoreset) in the same process, in per-run times in seconds per *robot* step (a run
times ``BATCH`` vector steps and divides by ``BATCH`` x 32), so that their medians compare
directly with each other and with ``env_step`` (one single-env step):

- ``vector_env_step_n32``: the batched ``VisoElasticBalanceVectorEnv``, one thread;
- ``vector_env_step_n32_threaded``: the same with ``threads`` = numba's pool size (one per CPU
  by default; its ``threads`` field), and ``x_one_thread``, the first line's median over its own;
- ``sync_vector_env_step_n32``: Gymnasium's ``SyncVectorEnv`` of 32 single envs (``gym.make``),
  and ``x_batched``, its median over the first line's.

The three envs take turns, one run each per round, so that a slow spell of the machine falls on
all of them alike and the ratios compare the envs, not the moments they ran at. Each ratio also
comes round by round (``x_one_thread_paired``, ``x_batched_paired``: the median of the rounds'
ratios and its distribution-free confidence interval, ``viscobal.bench_stats``).
"""

from __future__ import annotations

import statistics
import time

import numpy as np

from viscobal.bench_stats import paired_ratio

NUM_ROBOTS = 32
BATCH = 10  # vector steps per timed run
ENV_KWARGS = {"stiffness_range": (1.0, 1.0)}


def _static_actions(n: int) -> np.ndarray:
    actions = np.zeros((n, 4), dtype=np.float32)
    actions[:, [1, 3]] = -214.5 / 1500.0  # about the static knee torque
    return actions


def _make(vectorization_mode: str, **vector_kwargs):
    import gymnasium as gym

    import viscobal_env  # noqa: F401  (registers the ids)

    envs = gym.make_vec(
        "VisoElasticBalance-v0", num_envs=NUM_ROBOTS, vectorization_mode=vectorization_mode,
        **ENV_KWARGS, **vector_kwargs,
    )  # fmt: skip
    envs.reset(seed=0)
    return envs


def _per_robot_step_time(envs, actions: np.ndarray) -> float:
    """Seconds per robot step of ``BATCH`` vector steps of ``envs``."""
    t0 = time.perf_counter()
    for _ in range(BATCH):
        envs.step(actions)
    return (time.perf_counter() - t0) / (BATCH * NUM_ROBOTS)


def bench_vector_envs(runs: int) -> dict:
    """The three lines of the module docstring, measured in turns."""
    from viscobal_env import thread_pool

    threads = min(NUM_ROBOTS, thread_pool.pool_size())
    envs = {
        "vector_env_step_n32": _make("vector_entry_point"),
        "vector_env_step_n32_threaded": _make("vector_entry_point", threads=threads),
        "sync_vector_env_step_n32": _make("sync"),
    }
    actions = _static_actions(NUM_ROBOTS)
    times: dict[str, list[float]] = {name: [] for name in envs}
    try:
        for _ in range(3):  # warm up (compiled kernels, first allocations)
            for env in envs.values():
                _per_robot_step_time(env, actions)
        for _ in range(runs):
            for name, env in envs.items():
                times[name].append(_per_robot_step_time(env, actions))
    finally:
        for env in envs.values():
            env.close()
    medians = {name: statistics.median(t) for name, t in times.items()}
    one = times["vector_env_step_n32"]
    threaded = times["vector_env_step_n32_threaded"]
    sync = times["sync_vector_env_step_n32"]
    return {
        "vector_env_step_n32": one,
        "vector_env_step_n32_threaded": (
            threaded,
            {
                "threads": threads,
                "x_one_thread": round(medians["vector_env_step_n32"] / medians["vector_env_step_n32_threaded"], 3),
                "x_one_thread_paired": paired_ratio(one, threaded),
            },
        ),
        "sync_vector_env_step_n32": (
            sync,
            {
                "x_batched": round(medians["sync_vector_env_step_n32"] / medians["vector_env_step_n32"], 3),
                "x_batched_paired": paired_ratio(sync, one),
            },
        ),
    }
