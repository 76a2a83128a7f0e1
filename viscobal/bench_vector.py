"""Benchmarks of the batched vector env against Gymnasium's ``SyncVectorEnv`` of single envs.

Both run N = 32 robots of ``VisoElasticBalance-v0`` with the kwargs of ``bench.bench_env_step``
(stiff ground, a constant action about the static knee torque, NEXT_STEP autoreset) in the same
process; each returns per-run times in seconds per *robot* step (a run times ``BATCH`` vector
steps and divides by ``BATCH`` x 32), so the two medians compare directly with each other and
with ``env_step`` (one single-env step). ``vector_env_step_n32_threaded`` is the batched env
with ``threads`` = numba's pool size (one per CPU by default; its ``threads`` field).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

NUM_ROBOTS = 32
BATCH = 10  # vector steps per timed run
ENV_KWARGS = {"stiffness_range": (1.0, 1.0)}


def _static_actions(n: int) -> np.ndarray:
    actions = np.zeros((n, 4), dtype=np.float32)
    actions[:, [1, 3]] = -214.5 / 1500.0  # about the static knee torque
    return actions


def _per_robot_step(step: Callable[[], object], n: int, runs: int) -> list[float]:
    for _ in range(3):  # warm up (compiled kernels, first allocations)
        step()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for _ in range(BATCH):
            step()
        out.append((time.perf_counter() - t0) / (BATCH * n))
    return out


def _timed(vectorization_mode: str, runs: int, **vector_kwargs) -> list[float]:
    import gymnasium as gym

    import viscobal_env  # noqa: F401  (registers the ids)

    envs = gym.make_vec(
        "VisoElasticBalance-v0", num_envs=NUM_ROBOTS, vectorization_mode=vectorization_mode,
        **ENV_KWARGS, **vector_kwargs,
    )  # fmt: skip
    envs.reset(seed=0)
    actions = _static_actions(NUM_ROBOTS)
    try:
        return _per_robot_step(lambda: envs.step(actions), NUM_ROBOTS, runs)
    finally:
        envs.close()


def bench_vector_env_step_n32(runs: int) -> list[float]:
    """One robot's share of a step of the batched ``VisoElasticBalanceVectorEnv`` of 32 robots."""
    return _timed("vector_entry_point", runs)


def bench_vector_env_step_n32_threaded(runs: int) -> tuple[list[float], dict]:
    """``vector_env_step_n32`` with the robots stepped on every thread of numba's pool."""
    from viscobal_env import thread_pool

    threads = min(NUM_ROBOTS, thread_pool.pool_size())
    return _timed("vector_entry_point", runs, threads=threads), {"threads": threads}


def bench_sync_vector_env_step_n32(runs: int) -> list[float]:
    """One robot's share of a step of Gymnasium's ``SyncVectorEnv`` of 32 single envs (``gym.make``)."""
    return _timed("sync", runs)
