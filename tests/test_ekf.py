"""Momentum EKF (controllers.ekf): Kalman core vs python-control, prediction map, Jacobian,
noisy-simulator accuracy, determinism, timing rules and input checks."""

import dataclasses

import control
import numpy as np
import pytest
from numpy.polynomial import Polynomial

from controllers.ekf import IC, IDC, IDF, IF, IL, NX, EkfParams, LinearKalmanFilter, MomentumEKF
from controllers.estimation import Estimate
from viscobal_env.config import SimConfig
from viscobal_env.errors import DimensionError
from viscobal_env.model import BipedModel
from viscobal_env.robot import reference_configuration
from viscobal_env.sensors import NoiseParams, SensorModel, exact_measurement
from viscobal_env.sim import Simulator, study_initial_state

DT = 1e-3


@pytest.fixture(scope="module")
def model() -> BipedModel:
    return BipedModel()


def standing_measurement(model, t=0.0):
    """Reference posture at rest with forces balancing gravity and the CoM moment exactly."""
    q = reference_configuration()
    v = np.zeros(7)
    terms = model.terms(q, v)
    p, c = terms.foot_pos, terms.com
    weight = model.mass * model.gravity
    f_left = weight * (c[0] - p[2]) / (p[0] - p[2])
    f = np.array([0.0, f_left, 0.0, weight - f_left])
    return exact_measurement(t, q, v, f, np.zeros(4)), p.copy()


def sample_state(rng):
    """A plausible state (c, c', l, f, f') and contact points."""
    x = np.zeros(NX)
    x[IC : IC + 2] = [0.01, 0.53] + 0.01 * rng.standard_normal(2)
    x[IDC : IDC + 2] = 0.1 * rng.standard_normal(2)
    x[IL] = 0.5 * rng.standard_normal()
    x[IF : IF + 4] = [20.0, 230.0, -15.0, 240.0] + 5.0 * rng.standard_normal(4)
    x[IDF : IDF + 4] = 1000.0 * rng.standard_normal(4)
    p = np.array([0.095, 0.0, -0.095, 0.0]) + 1e-3 * rng.standard_normal(4)
    return x, p


# ---- Kalman core vs python-control --------------------------------------------------------------
def test_linear_core_gain_converges_to_dlqe():
    # Damped oscillator with a constant bias, position and bias-corrupted position measured.
    dt = 0.01
    A = np.array([[1.0, dt, 0.0], [-0.5 * dt, 1.0 - 0.1 * dt, 0.0], [0.0, 0.0, 1.0]])
    G = np.array([[0.0, 0.0], [dt, 0.0], [0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 1.0]])
    QN = np.diag([0.3, 1e-4])
    RN = np.array([[0.02, 0.005], [0.005, 0.05]])
    kf = LinearKalmanFilter(A, G @ QN @ G.T, C, RN, np.zeros(3), np.eye(3))
    for _ in range(3000):
        kf.predict()
        kf.update(np.zeros(2))
    # dlqe returns the predictor gain L = A P C^T (C P C^T + R)^-1 with P the a-priori
    # covariance; the filter (update) gain is K = P C^T (C P C^T + R)^-1 = A^-1 L.
    L, P_prior, _ = control.dlqe(A, G, C, QN, RN)
    K_filter = np.linalg.solve(A, L)
    np.testing.assert_allclose(kf.K, K_filter, rtol=1e-8, atol=1e-12)
    kf.predict()
    np.testing.assert_allclose(kf.P, P_prior, rtol=1e-8, atol=1e-14)
    np.testing.assert_array_equal(kf.P, kf.P.T)


def test_momentum_ekf_gain_at_equilibrium_matches_dlqe(model):
    # At a static equilibrium fed with its own exact measurement the estimate never moves,
    # so F is constant and the EKF is the time-invariant Kalman filter of (F, Q, H, R).
    meas, p = standing_measurement(model)
    ekf = MomentumEKF(model)
    ekf.reset(meas)
    x_star = ekf.state
    for k in range(3000):
        ekf.update(dataclasses.replace(meas, t=k * DT))
    np.testing.assert_allclose(ekf.state, x_star, rtol=0, atol=1e-12)
    F = ekf.jacobian(x_star, p)
    L, _, _ = control.dlqe(F, np.eye(NX), ekf.measurement_matrix, ekf.process_noise, ekf.measurement_noise)
    K_ss = np.linalg.solve(F, L)
    np.testing.assert_allclose(ekf.last_gain, K_ss, rtol=1e-6, atol=1e-9 * np.abs(K_ss).max())


# ---- prediction map and its Jacobian -----------------------------------------------------------
def taylor_reference(x, u, p, dt, mass, gravity):
    """s+ from polynomial trajectories: f'' = u constant, c'' = g + f_net/m, l' = sum (p - c) x f."""
    t = Polynomial([0.0, 1.0])
    f = [x[IF + j] + x[IDF + j] * t + 0.5 * u[j] * t**2 for j in range(4)]
    acc = [(f[0] + f[2]) / mass, (f[1] + f[3]) / mass - gravity]
    c = [x[IC + a] + x[IDC + a] * t + acc[a].integ(2) for a in range(2)]
    dl = sum(((p[2 * i] - c[0]) * f[2 * i + 1] - (p[2 * i + 1] - c[1]) * f[2 * i]) for i in range(2))
    l_cubic = Polynomial(dl.integ(1, k=x[IL]).coef[:4])  # third-order Taylor polynomial of l
    out = np.zeros(NX)
    out[IC : IC + 2] = [c[a](dt) for a in range(2)]
    out[IDC : IDC + 2] = [c[a].deriv()(dt) for a in range(2)]
    out[IL] = l_cubic(dt)
    out[IF : IF + 4] = [f[j](dt) for j in range(4)]
    out[IDF : IDF + 4] = [f[j].deriv()(dt) for j in range(4)]
    return out


@pytest.mark.parametrize("dt", [1e-3, 0.05])
def test_prediction_is_the_taylor_expansion(model, rng, dt):
    ekf = MomentumEKF(model, EkfParams(dt=dt))
    for _ in range(5):
        x, p = sample_state(rng)
        u = 1e4 * rng.standard_normal(4)
        expected = taylor_reference(x, u, p, dt, model.mass, model.gravity)
        np.testing.assert_allclose(ekf.predict_map(x, p, u), expected, rtol=1e-12, atol=1e-12)


def test_zero_noise_filter_follows_a_constant_snap_trajectory(model):
    # P0 = 0 and Q = 0 make the gain zero, so the estimate is the repeated prediction. With
    # f'' = u constant and fixed feet, c, c', f, f' are polynomials the map reproduces exactly.
    params = EkfParams(sigma_u=0.0, sigma_d=0.0, sigma_p0=0.0)
    ekf = MomentumEKF(model, params)
    q = reference_configuration()
    v = np.array([0.05, -0.02, 0.1, 0.0, 0.0, 0.0, 0.0])
    f0 = np.array([5.0, 230.0, -3.0, 240.0])
    u = np.array([2e3, -1e3, 500.0, 4e3])
    meas = exact_measurement(0.0, q, v, f0, np.zeros(4))
    ekf.reset(meas)
    x0 = ekf.state
    est = ekf.update(meas)  # same instant: update only, and K = 0
    np.testing.assert_array_equal(ekf.state, x0)
    np.testing.assert_array_equal(ekf.last_gain, 0.0)
    n = 200
    for k in range(1, n + 1):
        est = ekf.update(dataclasses.replace(meas, t=k * DT), u=u)
    T = n * DT
    m = model.mass
    f_net0 = f0[0::2].sum(), f0[1::2].sum()
    com = x0[IC : IC + 2] + x0[IDC : IDC + 2] * T
    com += 0.5 * np.array([f_net0[0] / m, f_net0[1] / m - model.gravity]) * T**2
    com += np.array([u[0::2].sum(), u[1::2].sum()]) / (24 * m) * T**4
    com_vel = x0[IDC : IDC + 2] + np.array([f_net0[0] / m, f_net0[1] / m - model.gravity]) * T
    com_vel += np.array([u[0::2].sum(), u[1::2].sum()]) / (6 * m) * T**3
    np.testing.assert_allclose(est.com, com, rtol=1e-12)
    np.testing.assert_allclose(est.com_vel, com_vel, rtol=1e-10)
    np.testing.assert_allclose(est.f, f0 + 0.5 * u * T**2, rtol=1e-12)
    np.testing.assert_allclose(est.df, u * T, rtol=1e-12)
    # l: the exact integral of sum (p - c) x f, up to the map's O(dt^4) error per step.
    t = Polynomial([0.0, 1.0])
    p = model.terms(q, v).foot_pos
    f = [f0[j] + 0.5 * u[j] * t**2 for j in range(4)]
    acc = [(f[0] + f[2]) / m, (f[1] + f[3]) / m - model.gravity]
    c = [x0[IC + a] + x0[IDC + a] * t + acc[a].integ(2) for a in range(2)]
    dl = sum(((p[2 * i] - c[0]) * f[2 * i + 1] - (p[2 * i + 1] - c[1]) * f[2 * i]) for i in range(2))
    np.testing.assert_allclose(est.ang_mom, dl.integ()(T), rtol=1e-6)  # observed 5e-8


def test_transition_matrix_matches_finite_differences(model, rng):
    ekf = MomentumEKF(model)
    g = np.array([0.0, -model.gravity])
    for _ in range(5):
        x, p = sample_state(rng)
        F = ekf.jacobian(x, p)
        # The map is at most quadratic in s, so central differences are exact for any step.
        J = np.zeros((NX, NX))
        for j in range(NX):
            h = max(1.0, abs(x[j]))
            e = np.zeros(NX)
            e[j] = h
            J[:, j] = (ekf.predict_map(x + e, p) - ekf.predict_map(x - e, p)) / (2 * h)
        linear = np.arange(NX) != IL
        np.testing.assert_allclose(F[linear], J[linear], rtol=1e-6, atol=1e-18)
        # The l-row is the published approximation: it drops the documented dt^3 terms.
        # Restored, it is the exact derivative; as published it is off by ~1e-8 of the row's
        # norm (~1e-4 relative in its smallest entries). All its off-diagonal entries are nonzero.
        off = np.arange(NX) != IL
        exact = F[IL].copy()
        exact[IF : IF + 4 : 2] += -(DT**3) / 6 * -g[1]  # -dt^3/6 [g]_x, [a]_x = (-a_z, a_y)
        exact[IF + 1 : IF + 4 : 2] += -(DT**3) / 6 * g[0]
        dc = x[IDC : IDC + 2]
        exact[IDF : IDF + 4 : 2] += -(DT**3) / 3 * -dc[1]  # -dt^3/3 [c']_x
        exact[IDF + 1 : IDF + 4 : 2] += -(DT**3) / 3 * dc[0]
        np.testing.assert_allclose(exact[off], J[IL, off], rtol=1e-8, atol=0)
        assert np.linalg.norm(F[IL, off] - J[IL, off]) <= 1e-6 * np.linalg.norm(J[IL, off])
        assert not np.allclose(F[IL, off], J[IL, off], rtol=1e-6, atol=0)


# ---- with the simulator -------------------------------------------------------------------------
def run_noisy(seed, steps=500, hold=True):
    """Simulate, feed the EKF the noisy measurements; return estimates, truth and raw errors.

    hold=True: start at rest, joints held by a high-gain PD around the start posture on the
    true state, a 2 Hz 20 N lateral push on the base. hold=False: the study's initial push
    with the static torques (the robot slips and falls).
    """
    sim = Simulator(SimConfig(stiffness_multiplier=1.0))
    if hold:
        q0, _ = study_initial_state(sim.model, sim.config)
        sim.reset(q0, np.zeros(7))
    else:
        sim.reset()
    tau0 = sim.static_torques()
    diag = np.diag(sim.terms.M)[3:].copy()
    q_hold = sim.q[4:].copy()
    sensors = SensorModel(NoiseParams(), sim.model, sim.config.stiffness)
    rng = np.random.default_rng(seed)
    ekf = MomentumEKF(sim.model)
    meas = sensors.measure(sim.time, sim.q, sim.v, sim.f, sim.df, rng)
    ekf.reset(meas)
    ekf.update(meas)
    est_log, true_log, raw_log = [], [], []
    for _ in range(steps):
        if hold:
            tau = tau0 + 1e4 * diag * (q_hold - sim.q[4:]) - 200.0 * diag * sim.v[3:]
            push = np.array([20.0 * np.sin(2 * np.pi * 2.0 * sim.time), 0.0, 0.0])
        else:
            tau, push = sim.static_torques(), None
        assert sim.step(tau, push)
        meas = sensors.measure(sim.time, sim.q, sim.v, sim.f, sim.df, rng)
        est = ekf.update(meas)
        est_log.append(np.concatenate([est.com, est.com_vel, [est.ang_mom], est.f, est.df]))
        true_log.append(np.concatenate([sim.f, sim.df]))
        raw_log.append(np.concatenate([meas.f - sim.f, meas.df - sim.df]))
    return np.array(est_log), np.array(true_log), np.array(raw_log), ekf


def rms(a):
    return np.sqrt(np.mean(a**2, axis=0))


def test_filter_beats_the_raw_force_noise_on_the_simulator():
    est, true, raw, ekf = run_noisy(seed=7)
    assert np.all(np.isfinite(est)) and not ekf.nonfinite
    f_err = rms(est[:, IF : IF + 4] - true[:, :4])
    df_err = rms(est[:, IDF : IDF + 4] - true[:, 4:])
    np.testing.assert_allclose(rms(raw[:, :4]), 1.0, rtol=0.15)  # sigma_f = 1 N
    np.testing.assert_allclose(rms(raw[:, 4:]), 1000.0, rtol=0.15)  # sigma_f / 1e-3 s
    assert np.all(f_err < 0.6), f_err
    assert np.all(df_err < 50.0), df_err


def test_estimates_stay_finite_through_slip_and_lift_off():
    est, true, _, ekf = run_noisy(seed=7, hold=False)
    assert np.all(np.isfinite(est)) and not ekf.nonfinite
    assert np.any(true[:, 3] == 0.0)  # the right foot lifted off


def test_same_seed_gives_bit_identical_estimates():
    a = run_noisy(seed=3, steps=200)[0]
    b = run_noisy(seed=3, steps=200)[0]
    c = run_noisy(seed=4, steps=200)[0]
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)


# ---- interface, timing rules and input checks ---------------------------------------------------
def test_estimate_fields(model):
    meas, _ = standing_measurement(model)
    q = meas.q.copy()
    q[2:4] = [np.cos(0.1), np.sin(0.1)]
    v = np.linspace(-0.2, 0.3, 7)
    meas = dataclasses.replace(meas, q=q, v=v)
    ekf = MomentumEKF(model)
    ekf.reset(meas)
    est = ekf.update(dataclasses.replace(meas, t=DT))
    assert isinstance(est, Estimate)
    x = ekf.state
    np.testing.assert_array_equal(est.com, x[IC : IC + 2])
    np.testing.assert_array_equal(est.com_vel, x[IDC : IDC + 2])
    assert est.ang_mom == x[IL]
    np.testing.assert_array_equal(est.f, x[IF : IF + 4])
    np.testing.assert_array_equal(est.df, x[IDF : IDF + 4])
    assert est.theta == pytest.approx(0.1, abs=1e-15)
    reference = model.terms(q, v)
    np.testing.assert_array_equal(est.terms.M, reference.M)
    np.testing.assert_array_equal(est.terms.com, reference.com)
    np.testing.assert_array_equal(ekf.measurement[:4], np.r_[reference.com, reference.com_vel])
    est.f[:] = 0.0  # the Estimate's arrays are copies: writing them leaves the filter intact
    np.testing.assert_array_equal(ekf.state, x)
    assert ekf.last_gain.shape == (13, 9) and ekf.covariance.shape == (13, 13)


def test_reset_state_and_first_update_only_fuses(model):
    meas, _ = standing_measurement(model)
    meas = dataclasses.replace(meas, v=np.linspace(-0.2, 0.3, 7))
    ekf = MomentumEKF(model)
    ekf.reset(meas)
    terms = model.terms(meas.q, meas.v)
    np.testing.assert_array_equal(ekf.state, np.r_[terms.com, terms.com_vel, 0.0, meas.f, np.zeros(4)])
    np.testing.assert_array_equal(ekf.covariance, 1e-4 * np.eye(NX))
    ekf.update(meas)
    # No prediction: the covariance is the Joseph update of P0 alone, K = P0 H^T (H P0 H^T + R)^-1.
    H, R = ekf.measurement_matrix, ekf.measurement_noise
    P0 = 1e-4 * np.eye(NX)
    K = P0 @ H.T @ np.linalg.inv(H @ P0 @ H.T + R)
    np.testing.assert_allclose(ekf.last_gain, K, rtol=1e-12)
    np.testing.assert_allclose(ekf.state[IL], K[IL, IL] * terms.ang_mom, rtol=1e-12)


def test_time_steps_other_than_zero_or_dt_are_rejected(model):
    meas, _ = standing_measurement(model)
    ekf = MomentumEKF(model)
    ekf.reset(meas)
    ekf.update(dataclasses.replace(meas, t=DT))
    with pytest.raises(ValueError, match=r"step 2.*expected 0 or dt"):
        ekf.update(dataclasses.replace(meas, t=3 * DT))
    with pytest.raises(RuntimeError, match="before reset"):
        MomentumEKF(model).update(meas)
    with pytest.raises(DimensionError, match="u must have shape"):
        ekf.update(dataclasses.replace(meas, t=2 * DT), u=np.zeros(3))


def test_nonfinite_measurement_raises_and_leaves_the_filter_intact(model):
    meas, _ = standing_measurement(model)
    ekf = MomentumEKF(model)
    ekf.reset(meas)
    ekf.update(dataclasses.replace(meas, t=DT))
    x, P = ekf.state, ekf.covariance
    bad = dataclasses.replace(meas, t=2 * DT, f=np.array([0.0, np.nan, 0.0, 230.0]))
    with pytest.raises(ValueError, match=r"step 2 \(t = 0.002 s\).*not finite"):
        ekf.update(bad)
    np.testing.assert_array_equal(ekf.state, x)
    np.testing.assert_array_equal(ekf.covariance, P)
    assert not ekf.nonfinite
    ekf.update(dataclasses.replace(meas, t=2 * DT))  # the filter still works


def test_overflowing_state_raises_floating_point_error(model):
    meas, _ = standing_measurement(model)
    ekf = MomentumEKF(model)
    ekf.reset(meas)
    ekf.update(meas)
    x = ekf.state
    with pytest.raises(FloatingPointError, match=r"step 2 .*not finite"):
        ekf.update(dataclasses.replace(meas, t=DT), u=np.full(4, 1e308))
    assert ekf.nonfinite
    np.testing.assert_array_equal(ekf.state, x)  # the last finite state is kept
    with pytest.raises(FloatingPointError, match="call reset"):
        ekf.update(dataclasses.replace(meas, t=DT))
    ekf.reset(meas)
    assert not ekf.nonfinite
    assert np.all(np.isfinite(ekf.update(meas).f))


# ---- parameters -----------------------------------------------------------------------------------
def test_default_and_paper_parameters(model):
    p = EkfParams()
    assert (p.sigma_c, p.sigma_dc, p.sigma_l, p.sigma_f) == (1e-3, 6.371e-3, 0.1, 1.0)
    assert (p.sigma_u, p.sigma_d, p.sigma_p0, p.dt) == (1e4, 10.0, 1e-2, 1e-3)
    paper = EkfParams.paper_table4()
    assert paper.sigma_dc == 1e-2
    assert paper.sigma_d == pytest.approx(10.0 * model.mass)
    assert EkfParams.paper_table4(mass=2.0).sigma_d == 20.0
    # Q's disturbance part: a CoM acceleration of sigma_d / m.
    ekf = MomentumEKF(model, EkfParams(sigma_u=0.0))
    assert ekf.process_noise[IDC, IDC] == pytest.approx((DT * 10.0 / model.mass) ** 2, rel=1e-12)
    np.testing.assert_allclose(np.diag(ekf.measurement_noise), [1e-6] * 2 + [6.371e-3**2] * 2 + [0.01] + [1.0] * 4)


@pytest.mark.parametrize("field", [f.name for f in dataclasses.fields(EkfParams)])
@pytest.mark.parametrize("value", [-1.0, float("nan"), float("inf"), "1"])
def test_bad_parameters_name_the_field(field, value):
    with pytest.raises(ValueError, match=rf"{field} must be a finite number"):
        EkfParams(**{field: value})


@pytest.mark.parametrize("field", ["sigma_c", "sigma_dc", "sigma_l", "sigma_f", "dt"])
def test_zero_measurement_noise_or_period_is_rejected(field):
    with pytest.raises(ValueError, match=rf"{field} must be a finite number > 0 \["):
        EkfParams(**{field: 0.0})


def test_bad_mass_is_rejected(model):
    with pytest.raises(ValueError, match=r"mass must be a finite number > 0 \[kg\], got -3"):
        MomentumEKF(model, mass=-3.0)
    with pytest.raises(ValueError, match="mass"):
        EkfParams.paper_table4(mass=0.0)
