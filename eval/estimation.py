"""How well the momentum EKF tracks the true contact forces in noisy closed-loop runs."""

from __future__ import annotations

import numpy as np

from controllers.errors import ControllerFailure
from controllers.registry import make_controller
from viscobal_env.scenarios import scenario
from viscobal_env.sim import Simulator


def ekf_tracking_errors(controller: str, scenario_name: str, gain_index: int = 0, seed: int = 0, duration: float = 2.0):
    """RMS errors of the EKF's f and f' against the simulator's true f and f' = -K p'.

    The controller runs with the EKF on the noisy scenario ``scenario_name``; after each
    control step's estimate the filtered (f, f') is compared with the true values at the
    same instant, together with the raw measured f.

    Returns:
        dict with steps (completed control steps), ended ("" or why the run stopped early),
        all_finite (no estimate was ever non-finite), rms_f, rms_df, rms_f_raw (N, N/s, N).
    """
    sc = scenario(scenario_name)
    if not sc.noisy:
        raise ValueError(f"scenario {scenario_name!r} is noiseless: the EKF is bypassed there")
    sim = Simulator(sc.sim_config())
    sensors = sc.sensors(sim.model)
    rng = np.random.default_rng(seed)
    ctrl = make_controller(controller, gain_index=gain_index, alpha=sc.alpha, model=sim.model, estimator="ekf")
    sim.reset()
    ctrl.reset(sensors.measure(sim.time, sim.q, sim.v, sim.f, sim.df, rng))
    n = int(round(duration / sim.config.control_period))
    err_f, err_df, err_raw = np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 4))
    finite, ended, steps = True, "", 0
    for i in range(n):
        meas = sensors.measure(sim.time, sim.q, sim.v, sim.f, sim.df, rng)
        try:
            tau = ctrl.compute(meas)
        except (ControllerFailure, FloatingPointError) as exc:
            ended = f"{type(exc).__name__} at t = {sim.time:.3f} s"
            break
        est = ctrl.estimator.latest
        finite = finite and bool(np.all(np.isfinite(est.f)) and np.all(np.isfinite(est.df)))
        err_f[i], err_df[i], err_raw[i] = est.f - sim.f, est.df - sim.df, meas.f - sim.f
        steps = i + 1
        if not sim.step(tau):
            ended = sim.divergence_reason
            break

    def rms(a):
        return float(np.sqrt(np.mean(np.square(a[:steps])))) if steps else float("nan")

    return {
        "steps": steps,
        "ended": ended,
        "all_finite": finite,
        "rms_f": rms(err_f),
        "rms_df": rms(err_df),
        "rms_f_raw": rms(err_raw),
    }
