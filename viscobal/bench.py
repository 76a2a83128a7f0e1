"""Benchmarks behind ``viscobal bench``: medians over repeated runs, never timed in unit tests.

Each benchmark returns per-run wall times (seconds per unit of work). A "run" of a per-call
benchmark times a batch of calls and divides, so the timer's own cost is negligible.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

from viscobal.bench_train import TRAIN_SUITE
from viscobal.bench_vector import bench_vector_envs
from viscobal_env.config import SimConfig
from viscobal_env.errors import ConfigError
from viscobal_env.model import BipedModel, ModelTerms
from viscobal_env.sensors import exact_measurement
from viscobal_env.sim import Simulator, study_initial_state

_STARTUP_SCRIPT = """
import time
t0 = time.perf_counter()
from viscobal_env.sim import Simulator
sim = Simulator()
sim.reset()
sim.step(sim.static_torques())
print(time.perf_counter() - t0)
"""


def _per_call(fn: Callable[[], object], batch: int, runs: int) -> list[float]:
    fn()
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        for _ in range(batch):
            fn()
        out.append((time.perf_counter() - t0) / batch)
    return out


def bench_sim_control_step(runs: int) -> list[float]:
    """One Simulator.step (10 sub-steps, contacts, integrator) at the study's stiff start."""
    sim = Simulator(SimConfig(stiffness_multiplier=1.0))
    sim.reset()
    tau = sim.static_torques()
    batch = 200

    def one_batch_step():
        if sim.steps >= 5000:
            sim.reset()
        sim.step(tau)

    return _per_call(one_batch_step, batch, runs)


def bench_model_terms(runs: int) -> list[float]:
    """Everything a controller needs at one state: M, h, Jc, drifts, CoM, momentum (one call)."""
    model = BipedModel()
    q, v = study_initial_state(model, SimConfig())
    out = ModelTerms()
    return _per_call(lambda: model.compute(q, v, out, full=True), 1000, runs)


def bench_sim_episode_6s(runs: int) -> list[float]:
    """A whole 6 s episode (6000 steps) with the standing joint PD and logging."""
    from controllers.joint_pd import StandingJointPD
    from eval.episode import run_episode

    sim = Simulator(SimConfig(stiffness_multiplier=1.0))
    ctrl = StandingJointPD(sim.model)
    out = []
    run_episode(sim, ctrl, 0.01)
    for _ in range(max(1, runs // 10)):
        t0 = time.perf_counter()
        run_episode(sim, ctrl, 6.0)
        out.append(time.perf_counter() - t0)
    return out


def bench_sim_startup_cached(runs: int) -> list[float]:
    """A fresh process: import, build, reset and step once, reusing numba's on-disk cache."""
    cmd = [sys.executable, "-c", _STARTUP_SCRIPT]
    subprocess.run(cmd, check=True, capture_output=True)  # make sure the cache is warm
    out = []
    for _ in range(max(1, runs // 20)):
        res = subprocess.run(cmd, check=True, capture_output=True, text=True)
        out.append(float(res.stdout.strip().splitlines()[-1]))
    return out


GROUNDS = ("soft", "medium", "stiff")


def bench_controller_step(name: str, runs: int, noisy: bool = True) -> tuple[list[float], dict]:
    """Each ``compute`` of controller ``name`` (gain set 3) over whole 6 s episodes on the 3 grounds.

    ``noisy``: the paper's noisy configuration (sensor noise, the momentum EKF inside the
    controller, 30 Hz torque filter, Coulomb friction), the real-time-relevant case; otherwise
    the noiseless one (estimates = measurements). Only ``compute`` is timed, EKF update
    included; an episode that falls or ends on a controller failure is timed up to there.
    ``max(1, runs // 60)`` passes over the three grounds.

    Returns:
        (seconds per call, extra fields): ``p99_us``, ``max_us``, ``max_iterations`` (the
        largest active-set iteration count of any of the controller's QPs in any solve),
        ``over_1ms`` (calls above 1 ms of wall time), ``over_1ms_cpu`` (of those, the calls that
        also took more than 1 ms of the thread's CPU time: the controller's own work; the rest
        are the OS descheduling the process) and ``over_1ms_max_iterations`` (the largest QP
        iteration count at a call above 1 ms of wall time).
    """
    from controllers.errors import ControllerFailure
    from controllers.registry import make_controller
    from eval.grid import estimator_for
    from viscobal_env.falls import FallCriteria
    from viscobal_env.scenarios import scenario

    wall, slow_cpu, slow_iterations, iterations = [], 0, 0, 0
    fall = FallCriteria()
    clock, thread = time.perf_counter_ns, time.thread_time_ns
    for _ in range(max(1, runs // 60)):
        for ground in GROUNDS:
            sc = scenario(f"{ground}-noisy" if noisy else ground)
            sim = Simulator(sc.sim_config())
            sensors = sc.sensors(sim.model)
            rng = np.random.default_rng(0)
            gain_index = min(3, _n_gain_sets(name, sc.alpha) - 1)
            ctrl = make_controller(
                name, gain_index=gain_index, alpha=sc.alpha, model=sim.model, estimator=estimator_for(sc)
            )
            sim.reset()
            meas = _measure(sim, sensors, rng)
            warm = make_controller(
                name, gain_index=gain_index, alpha=sc.alpha, model=sim.model, estimator=estimator_for(sc)
            )
            warm.reset(meas)
            for _ in range(20):  # a throw-away copy loads the compiled kernels before the timed run
                warm.compute(meas)
            ctrl.reset(meas)
            for _ in range(6000):
                meas = _measure(sim, sensors, rng)
                c0, t0 = thread(), clock()
                try:
                    tau = ctrl.compute(meas)
                except ControllerFailure:
                    break
                t1, c1 = clock(), thread()
                wall.append((t1 - t0) * 1e-9)
                if t1 - t0 > 1_000_000:
                    slow_cpu += c1 - c0 > 1_000_000
                    slow_iterations = max(slow_iterations, max(qp.iterations for qp in ctrl.qps.values()))
                if not sim.step(tau) or fall.why_fallen(sim.q, sim.terms.com[1]):
                    break
            iterations = max(iterations, max(qp.iterations_max for qp in ctrl.qps.values()))
    times = np.asarray(wall) * 1e6
    return wall, {
        "p99_us": round(float(np.percentile(times, 99)), 3),
        "max_us": round(float(times.max()), 3),
        "max_iterations": int(iterations),
        "over_1ms": int(np.sum(times > 1000.0)),
        "over_1ms_cpu": int(slow_cpu),
        "over_1ms_max_iterations": int(slow_iterations),
    }


def _measure(sim, sensors, rng):
    """What the controller sees: the exact state, or the sensor model's noisy reading."""
    if sensors is None:
        return exact_measurement(sim.time, sim.q, sim.v, sim.f, sim.df)
    return sensors.measure(sim.time, sim.q, sim.v, sim.f, sim.df, rng)


def _n_gain_sets(name: str, alpha: float) -> int:
    from controllers.registry import gain_sets

    return len(gain_sets(name, alpha))


def _controller_suite() -> dict[str, Callable[[int], list[float]]]:
    from controllers.registry import CONTROLLERS

    suite = {"sim_control_step": bench_sim_control_step}  # the reference, in the same process
    for name in CONTROLLERS:
        suite[f"controller_{name}_step"] = lambda runs, name=name: bench_controller_step(name, runs, noisy=True)
        suite[f"controller_{name}_step_noiseless"] = lambda runs, name=name: bench_controller_step(
            name, runs, noisy=False
        )
    return suite


def bench_grid_single_seed(runs: int) -> list[float]:
    """Wall time of the whole single-seed Figure-6 grid (132 runs), local backend, all CPUs."""
    import os
    import tempfile

    from eval.grid import build_grid
    from eval.runner import run_grid

    specs = build_grid((0,), include_figure8=False)
    out = []
    for _ in range(max(1, runs // 60)):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            run_grid(specs, tmp, jobs=os.cpu_count() or 1, progress=False)
            out.append(time.perf_counter() - t0)
    return out


def _env_step_times(env, action_fn, calls: int) -> list[float]:
    out = []
    obs, _ = env.reset(seed=0)
    start = True
    while len(out) < calls:
        t0 = time.perf_counter()
        action = action_fn(obs, start)
        obs, _, terminated, truncated, _ = env.step(action)
        out.append(time.perf_counter() - t0)
        start = terminated or truncated
        if start:
            obs, _ = env.reset()
    return out


def bench_env_step(runs: int) -> list[float]:
    """One ``VisoElasticBalance-v0`` step with a constant action (no controller), stiff ground."""
    import gymnasium as gym
    import numpy as np

    import viscobal_env  # noqa: F401  (registers the ids)

    env = gym.make("VisoElasticBalance-v0", stiffness_range=(1.0, 1.0))
    action = np.zeros(4, dtype=np.float32)
    action[[1, 3]] = -214.5 / 1500.0  # about the static knee torque
    return _env_step_times(env, lambda obs, start: action, 50 * runs)


def bench_env_step_quiet(runs: int) -> list[float]:
    """``env_step``'s step through ``step_quiet`` (no info) on the bare ``VisoElasticBalanceEnv``.

    Against ``env_step_bare`` (the same env's ``step``) it gives what building the info costs,
    which the residual env saves in all but the last millisecond of its period.
    """
    return _bare_env_step_times("step_quiet", 50 * runs)


def bench_env_step_bare(runs: int) -> list[float]:
    """``env_step``'s step on the bare ``VisoElasticBalanceEnv`` (no Gymnasium wrappers), info included."""
    return _bare_env_step_times("step", 50 * runs)


def _bare_env_step_times(method: str, calls: int) -> list[float]:
    import numpy as np

    from viscobal_env.biped_env import VisoElasticBalanceEnv

    env = VisoElasticBalanceEnv(stiffness_range=(1.0, 1.0))
    step = getattr(env, method)
    action = np.zeros(4, dtype=np.float32)
    action[[1, 3]] = -214.5 / 1500.0  # about the static knee torque, as env_step
    out = []
    env.reset(seed=0)
    while len(out) < calls:
        t0 = time.perf_counter()
        result = step(action)
        out.append(time.perf_counter() - t0)
        if result[2] or result[3]:
            env.reset()
    return out


def bench_env_reset(runs: int) -> list[float]:
    """One ``VisoElasticBalance-v0`` reset with the default randomisation: a new ground (and simulator) each time."""
    import gymnasium as gym

    import viscobal_env  # noqa: F401

    env = gym.make("VisoElasticBalance-v0")
    env.reset(seed=0)
    return _per_call(env.reset, 10, runs)


def bench_env_step_tsid_adm(runs: int) -> list[float]:
    """One env step plus the TSID-Adm policy's ``predict`` (gain set 2), medium ground."""
    import gymnasium as gym
    import numpy as np

    import viscobal_env  # noqa: F401
    from agents.controller_policy import ControllerPolicy

    env = gym.make("VisoElasticBalance-v0", stiffness_range=(0.1, 0.1))
    policy = ControllerPolicy("tsid-adm", 2)
    return _env_step_times(env, lambda obs, start: policy.predict(obs, episode_start=np.array([start]))[0], 50 * runs)


def bench_residual_env_step(runs: int) -> list[float]:
    """One ``VisoElasticBalanceResidual-v0`` step with a zero residual, default settings.

    A step is the residual's policy period: ten 1 kHz steps of TSID-Adm (gain set by ground, EKF in
    noisy episodes) and the robot. Episodes start on a newly drawn ground each time.
    """
    import gymnasium as gym
    import numpy as np

    import viscobal_env  # noqa: F401

    env = gym.make("VisoElasticBalanceResidual-v0")
    action = np.zeros(4, dtype=np.float32)
    return _env_step_times(env, lambda obs, start: action, 5 * runs)


def bench_residual_env_step_noisy(runs: int) -> list[float]:
    """``residual_env_step`` with the published sensor noise in every episode: the base estimates with the EKF."""
    import gymnasium as gym
    import numpy as np

    import viscobal_env  # noqa: F401

    env = gym.make("VisoElasticBalanceResidual-v0", noise_probability=1.0)
    action = np.zeros(4, dtype=np.float32)
    return _env_step_times(env, lambda obs, start: action, 5 * runs)


def bench_residual_env_reset(runs: int) -> list[float]:
    """A ``VisoElasticBalanceResidual-v0`` episode start on a newly drawn ground: reset and first step.

    The first step builds the TSID-Adm base for the episode's nominal stiffness (its gain set,
    designed for a stiffness the gain file lacks), so the two are timed together.
    """
    import gymnasium as gym
    import numpy as np

    import viscobal_env  # noqa: F401

    env = gym.make("VisoElasticBalanceResidual-v0")
    env.reset(seed=0)
    action = np.zeros(4, dtype=np.float32)

    def start() -> None:
        env.reset()
        env.step(action)

    return _per_call(start, 1, max(3, runs // 3))


def bench_env_render_rgb_array(runs: int) -> list[float]:
    """One ``render()`` of a 480 x 480 rgb_array frame while the robot moves (soft ground)."""
    import gymnasium as gym
    import numpy as np

    import viscobal_env  # noqa: F401

    env = gym.make("VisoElasticBalance-v0", render_mode="rgb_array", stiffness_range=(0.01, 0.01))
    env.reset(seed=0)
    action = np.zeros(4, dtype=np.float32)
    action[[1, 3]] = -214.5 / 1500.0
    out = []
    for _ in range(runs):
        for _ in range(5):
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        t0 = time.perf_counter()
        env.render()
        out.append(time.perf_counter() - t0)
    env.close()
    return out


def bench_hopper_v5_step(runs: int) -> list[float]:
    """Gymnasium's MuJoCo Hopper-v5 step with a zero action, for comparison.

    Needs ``pip install -e ".[bench]"`` (mujoco, imageio); raises ConfigError saying so otherwise.
    """
    import gymnasium as gym
    import numpy as np

    try:
        env = gym.make("Hopper-v5")
    except (ImportError, gym.error.DependencyNotInstalled) as exc:
        raise ConfigError(f'hopper_v5_step needs MuJoCo: pip install -e ".[bench]" ({exc})') from exc
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    return _env_step_times(env, lambda obs, start: action, 50 * runs)


#: suite -> benchmark -> function of the run count returning per-run seconds, (seconds, extra
#: fields), or a dict of such results by line name for lines measured together (the train suite)
SUITES: dict[str, dict[str, Callable[[int], list[float] | tuple | dict]]] = {
    "sim": {
        "sim_control_step": bench_sim_control_step,
        "model_terms": bench_model_terms,
        "sim_episode_6s": bench_sim_episode_6s,
        "sim_startup_cached": bench_sim_startup_cached,
    },
    "grid": {"grid_single_seed_132": bench_grid_single_seed},
    "train": TRAIN_SUITE,
    "env": {
        "env_step": bench_env_step,
        "env_step_bare": bench_env_step_bare,
        "env_step_quiet": bench_env_step_quiet,
        "env_reset": bench_env_reset,
        "env_step_tsid-adm": bench_env_step_tsid_adm,
        "residual_env_step": bench_residual_env_step,
        "residual_env_step_noisy": bench_residual_env_step_noisy,
        "residual_env_reset": bench_residual_env_reset,
        "env_render_rgb_array": bench_env_render_rgb_array,
        "vector_envs": bench_vector_envs,  # vector_env_step_n32, its threaded variant, sync_vector_env_step_n32
        "hopper_v5_step": bench_hopper_v5_step,
    },
}


def run_suite(suite: str, runs: int = 60, as_json: bool = False, stream=None) -> list[dict]:
    """Run every benchmark of ``suite`` and print one line each (JSON objects with ``as_json``)."""
    suites = {**SUITES, "controllers": _controller_suite()}
    if suite not in suites:
        raise ValueError(f"unknown benchmark suite {suite!r}; valid suites are {sorted(suites)}")
    stream = stream if stream is not None else sys.stdout
    results = []
    for name, fn in suites[suite].items():
        result = fn(runs)
        lines = result if isinstance(result, dict) else {name: result}  # a dict: several lines measured together
        for line, times in lines.items():
            results.append(_report(line, times, as_json, stream))
    return results


def _report(name: str, result, as_json: bool, stream) -> dict:
    """One benchmark's row from its per-run seconds (or ``(seconds, extra fields)``), printed to ``stream``."""
    extra = {}
    if isinstance(result, tuple):  # (times, extra fields of this benchmark)
        result, extra = result
    times = np.asarray(result) * 1e6
    row = {
        "name": name,
        "median_us": round(float(np.median(times)), 3),
        "p90_us": round(float(np.percentile(times, 90)), 3),
        "runs": int(times.size),
        **extra,
    }
    if as_json:
        print(json.dumps(row), file=stream, flush=True)
    else:
        print(
            f"{name:<24} median {row['median_us']:>14.3f} us   p90 {row['p90_us']:>14.3f} us   runs {row['runs']}"
            + "".join(f"   {key} {value}" for key, value in extra.items()),
            file=stream,
            flush=True,
        )
    return row
