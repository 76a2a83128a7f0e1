"""Sensor noise model and end-to-end determinism."""

import numpy as np
import pytest

from controllers.joint_pd import StandingJointPD
from eval.episode import run_episode
from viscobal_env.config import SimConfig
from viscobal_env.errors import ConfigError
from viscobal_env.sensors import NoiseParams, SensorModel
from viscobal_env.sim import Simulator


def sensor_and_state(params=None):
    sim = Simulator(SimConfig(stiffness_multiplier=0.1))
    sim.reset()
    sensors = SensorModel(params or NoiseParams(), sim.model, sim.config.stiffness)
    return sim, sensors


def test_quantisation_is_a_floor():
    sim, sensors = sensor_and_state()
    meas = sensors.measure(0.0, sim.q, sim.v, sim.f, sim.df, np.random.default_rng(1))
    dq = NoiseParams().encoder_quantum
    assert np.all(meas.q[4:] <= sim.q[4:]) and np.all(sim.q[4:] - meas.q[4:] < dq)
    np.testing.assert_allclose(np.mod(meas.q[4:], dq), 0.0, atol=1e-12 * dq)
    np.testing.assert_array_equal(meas.v[1:], sim.v[1:])  # joint and other velocities noise-free
    quanta = np.array([0.0183, 0.073, 0.0183, 0.073])
    ratio = meas.f / quanta
    np.testing.assert_allclose(ratio, np.round(ratio), atol=1e-6)
    np.testing.assert_array_equal(meas.q[2:4], sim.q[2:4])  # base orientation untouched


def test_noise_magnitudes_match_the_published_values():
    sim, sensors = sensor_and_state()
    rng = np.random.default_rng(7)
    samples = [sensors.measure(0.0, sim.q, sim.v, sim.f, sim.df, rng) for _ in range(4000)]
    f_err = np.array([m.f - sim.f for m in samples])
    v_err = np.array([m.v[0] - sim.v[0] for m in samples])
    z_err = np.array([m.q[1] - sim.q[1] for m in samples])
    assert f_err.std(axis=0) == pytest.approx([1.0] * 4, rel=0.05)
    assert v_err.std() == pytest.approx(6.37104149715e-3, rel=0.05)
    # deflection error sigma_fz / K (2e-4 m at alpha = 0.1) plus the tiny quantisation offset
    assert z_err.std() == pytest.approx(1.0 / sim.config.stiffness, rel=0.05)
    df_err = np.array([m.df - sim.df for m in samples])
    assert df_err.std(axis=0) == pytest.approx([1000.0] * 4, rel=0.05)


def test_zero_scale_leaves_only_quantisation():
    sim, sensors = sensor_and_state(NoiseParams(scale=0.0))
    meas = sensors.measure(0.0, sim.q, sim.v, sim.f, sim.df, np.random.default_rng(0))
    np.testing.assert_array_equal(meas.v, sim.v)
    assert np.all(np.abs(meas.f - sim.f) < 0.074)
    assert np.abs(meas.q[:2] - sim.q[:2]).max() < 1e-4  # base error from encoder quantisation only


def test_paper_table3_differs_where_the_paper_does():
    paper = NoiseParams.paper_table3()
    assert paper.force_sigma_y == 1.3e-2 and NoiseParams().force_sigma_y == 1.0
    with pytest.raises(ConfigError, match="encoder_quantum must be a finite number > 0"):
        NoiseParams(encoder_quantum=0.0)
    with pytest.raises(ConfigError, match="scale must be a finite number >= 0"):
        NoiseParams(scale=-1.0)


def noisy_episode(seed):
    cfg = SimConfig(stiffness_multiplier=1.0, torque_filter_cutoff_hz=30.0, joint_coulomb="published")
    sim = Simulator(cfg)
    sensors = SensorModel(NoiseParams(), sim.model, cfg.stiffness)
    return run_episode(sim, StandingJointPD(sim.model), 0.5, sensors=sensors, rng=np.random.default_rng(seed))


def test_same_seed_same_trajectory_bit_for_bit():
    a, b, c = noisy_episode(3), noisy_episode(3), noisy_episode(4)
    assert a.outcome == b.outcome == "completed"
    np.testing.assert_array_equal(a.tau, b.tau)
    for name in a.signals:
        np.testing.assert_array_equal(a.signals[name], b.signals[name])
    assert not np.array_equal(a.tau, c.tau)


def test_sensor_streams_are_reproducible():
    sim, sensors = sensor_and_state()
    streams = []
    for _ in range(2):
        rng = np.random.default_rng(11)
        streams.append(
            np.array(
                [
                    np.concatenate([m.q, m.v, m.f, m.df])
                    for m in (sensors.measure(0.0, sim.q, sim.v, sim.f, sim.df, rng) for _ in range(50))
                ]
            )
        )
    np.testing.assert_array_equal(streams[0], streams[1])
