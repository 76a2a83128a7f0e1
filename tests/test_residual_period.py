"""The residual env's compiled period (``agents.residual.residual_period``) against its Python loop.

Both run the same episodes (same seeds, same random residuals) and must give the same
observations, rewards, flags and infos, bit for bit: falls, time-outs, pushes, joint friction,
an unfiltered residual, noisy episodes (the EKF base, the env's noise draws), gates (on
Pythons whose ``math.hypot`` ``python_hypot`` reproduces; the loop elsewhere), a base QP that
fails and an EKF step that fails (both end the episode).
"""

import sys

import gymnasium as gym
import numpy as np
import pytest
from bit_identity import assert_identical

import viscobal_env
from agents import residual as residual_module
from agents.python_math import REPRODUCES_MATH_HYPOT, python_hypot
from controllers import kernels as ck

#: The gated residual's training conditions (agents/trained/residual-ppo-gated): TSID-Adm falls in most.
HARD = dict(residual_scale=0.2, stiffness_range=[0.1, 1.0], noise_probability=1.0, coulomb_probability=0.5,
            push_probability=0.3, push_force_range=[20.0, 80.0], episode_duration=2.0)  # fmt: skip


def _episodes(kwargs, seed, steps, *, python_loop, corrupt_at=None, corrupt=(slice(0, 15), -1e3)) -> list:
    """Every reset and step record of ``steps`` random residual steps (resetting after each end).

    With ``corrupt_at``, TSID-Adm's whole-body QP regularisation entries ``corrupt[0]`` are set
    to ``corrupt[1]`` before that step, and the run stops at its episode's end.
    """
    env = gym.make(viscobal_env.RESIDUAL_ENV_ID, **kwargs)
    wrapper = env.unwrapped.inner
    if python_loop:
        wrapper._compiled_period = lambda action, sums: None
    rng = np.random.default_rng(seed)
    records = [env.reset(seed=seed)]
    for t in range(steps):
        if t == corrupt_at:  # a Hessian that is, or may become, indefinite: TSID-Adm's QP fails
            entries, value = corrupt
            wrapper.base._controllers[0]._params[ck.TA_H_REG :][entries] = value
        result = env.step(rng.uniform(-1, 1, 4).astype(np.float32))
        records.append(result)
        if result[2] or result[3]:
            if corrupt_at is not None:
                break
            records.append(env.reset())
    return records


@pytest.fixture
def compiled_calls(monkeypatch):
    """How many times the compiled period ran (it must, where it applies: not a vacuous comparison)."""
    calls = [0]
    kernel = residual_module.residual_period

    def counting(*args):
        calls[0] += 1
        return kernel(*args)

    monkeypatch.setattr(residual_module, "residual_period", counting)
    return calls


@pytest.mark.parametrize(
    "kwargs, compiled, seed",
    [
        # falls (a 20 % residual), pushes, joint friction, episodes on a new ground each time
        (dict(noise_probability=0.0, coulomb_probability=0.5, push_probability=0.5, residual_scale=0.2), True, 3),
        # stiff ground, the full residual, no filter, 1 s episodes: falls, envelope exits and time-outs
        (dict(stiffness_range=[1.0, 1.0], residual_scale=1.0, smoothing_hz=None, episode_duration=1.0), True, 3),
        # noisy episodes: the EKF base, the env's noise draws (falls in mid-period: the generator set back)
        (dict(noise_probability=1.0, residual_scale=0.3, push_probability=0.5), True, 3),
        # noisy and noiseless episodes mixed, with joint friction (the study's distribution's kind)
        (dict(noise_probability=0.5, coulomb_probability=0.5, residual_scale=0.2), True, 3),
        # the EKF on noiseless episodes, and the exact state on noisy ones
        (dict(noise_probability=0.0, residual_scale=0.2, base_controller={"estimator": "ekf"}), True, 3),
        (dict(noise_probability=1.0, residual_scale=0.2, base_controller={"estimator": "kinematic"}), True, 3),
        # gates (compiled where python_hypot is this Python's math.hypot): opening on 1-2 mm; on
        # TSID-Adm's hard conditions at 35-70 mm; and that gate behind the shipped fall predictor
        # (2 s episodes; seeds whose window holds falls, the gate shut, on its ramp and open)
        (dict(gate_com_error=(0.001, 0.002), residual_scale=0.2), REPRODUCES_MATH_HYPOT, 3),
        (dict(HARD, gate_com_error=(0.035, 0.07)), REPRODUCES_MATH_HYPOT, 5),
        (dict(HARD, gate_com_error=(0.035, 0.07), gate_predictor="tsid-adm-hard"), REPRODUCES_MATH_HYPOT, 10),
    ],
)
def test_the_compiled_period_is_the_python_loop_bit_for_bit(kwargs, compiled, seed, compiled_calls):
    fast = _episodes(kwargs, seed, 600, python_loop=False)
    assert (compiled_calls[0] > 100) is compiled and (compiled_calls[0] == 0) is not compiled, compiled_calls
    slow = _episodes(kwargs, seed, 600, python_loop=True)
    assert len(fast) == len(slow)
    for k, (a, b) in enumerate(zip(fast, slow, strict=True)):
        assert_identical(a, b, (k,))
    ends = [r for r in fast if len(r) == 5 and (r[2] or r[3])]
    assert len(ends) >= 3  # the window covers episode ends and the resets after them
    if compiled:  # and an episode that ended inside a period, not at its last millisecond
        assert any(r[4]["episode_steps"] % 10 for r in ends), [r[4]["episode_steps"] for r in ends]
    gates = [r[4]["residual_gate"] for r in fast if len(r) == 5]
    if "gate_com_error" in kwargs:  # the gate shut, on its ramp and open in the window
        assert min(gates) == 0.0 and max(gates) == 1.0 and any(0.0 < g < 1.0 for g in gates), gates


def test_a_failing_base_qp_in_a_compiled_period_ends_the_episode_as_the_python_loop_does(compiled_calls):
    kwargs = dict(stiffness_range=[0.1, 0.1], noise_probability=0.0)
    fast = _episodes(kwargs, 5, 20, python_loop=False, corrupt_at=7)
    slow = _episodes(kwargs, 5, 20, python_loop=True, corrupt_at=7)
    for k, (a, b) in enumerate(zip(fast, slow, strict=True)):
        assert_identical(a, b, (k,))
    obs, reward, terminated, truncated, info = fast[-1]
    assert len(fast) == 9 and terminated and reward == -100.0 and info["episode_steps"] == 70
    assert info["termination_reason"].startswith(
        "controller-failed: base controller tsid-adm failed at t = 0.070 s: QP solve failed with status "
        "'not positive definite'"
    )
    assert compiled_calls[0] == 7  # periods 0-6 compiled (after the first millisecond), the 8th failed in it


def test_a_base_qp_failing_in_the_middle_of_a_compiled_period_ends_it_as_the_python_loop_does(compiled_calls):
    """A slightly negative regularisation of one joint acceleration: the QP fails once the state makes H indefinite."""
    kwargs = dict(stiffness_range=[0.1, 0.1], noise_probability=0.0, residual_scale=0.3)
    corrupt = (slice(3, 4), -1e-4)
    fast = _episodes(kwargs, 0, 200, python_loop=False, corrupt_at=3, corrupt=corrupt)
    slow = _episodes(kwargs, 0, 200, python_loop=True, corrupt_at=3, corrupt=corrupt)
    for k, (a, b) in enumerate(zip(fast, slow, strict=True)):
        assert_identical(a, b, (k,))
    info = fast[-1][4]
    assert info["termination_reason"].startswith("controller-failed: base controller tsid-adm failed at t = ")
    assert info["episode_steps"] % 10 == 4 and compiled_calls[0] >= 20  # failed at the 5th millisecond of a period


def _until_the_ekf_fails(python_loop: bool) -> tuple:
    """Noisy residual steps until the EKF base fails (a negative process noise from the 4th step on).

    Returns (the step records, the env generator's state after them).
    """
    from controllers import ekf

    env = gym.make(viscobal_env.RESIDUAL_ENV_ID, noise_probability=1.0, residual_scale=0.2, stiffness_range=[0.1, 0.1])
    wrapper = env.unwrapped.inner
    if python_loop:
        wrapper._compiled_period = lambda action, sums: None
    rng = np.random.default_rng(9)
    records = [env.reset(seed=9)]
    for t in range(10):
        if t == 3:  # Q = -1e3 I: the predicted covariance, and S, are no longer positive definite
            Q = wrapper.base._controllers[0].estimator._ws[ekf._Q : ekf._Q + ekf.NX * ekf.NX].reshape(ekf.NX, ekf.NX)
            Q[:] = -1e3 * np.eye(ekf.NX)
        records.append(env.step(rng.uniform(-1, 1, 4).astype(np.float32)))
        if records[-1][2]:
            return records, wrapper.env.core.rngs[0].bit_generator.state
    raise AssertionError("the EKF did not fail")


def test_a_failing_ekf_step_in_a_compiled_period_ends_the_episode_as_the_python_loop_does(compiled_calls):
    fast, fast_rng = _until_the_ekf_fails(python_loop=False)
    slow, slow_rng = _until_the_ekf_fails(python_loop=True)
    assert len(fast) == len(slow) == 5 and compiled_calls[0] == 3  # the 4th period's first millisecond failed
    for k, (a, b) in enumerate(zip(fast, slow, strict=True)):
        assert_identical(a, b, (k,))
    assert fast_rng == slow_rng  # the period's noise draws given back: none of its milliseconds was stepped
    obs, reward, terminated, truncated, info = fast[-1]
    assert terminated and reward == -100.0 and info["episode_steps"] == 30
    assert info["termination_reason"] == (
        "controller-failed: base controller tsid-adm failed at t = 0.030 s: MomentumEKF step 32 (t = 0.03 s): the "
        "innovation covariance H P H^T + R is not positive definite; the last finite state is kept"
    )


def test_the_compiled_measurement_is_numpys_indexing_and_pythons_cos_and_sin(rng):
    """``measurement_vector`` (both paths' measurement) against NumPy indexing and ``math``, bit for bit."""
    import math

    from agents.controller_policy import measurement_from_observation
    from viscobal_env.layout import OBSERVATION_STRUCTURE as S

    angles = np.concatenate([rng.normal(0.0, 10.0 ** rng.uniform(-8, 3, 20_000)), [0.0, -0.0, np.nan, 1e300, 5e-324]])
    for k, theta in enumerate(angles):
        obs = rng.normal(0.0, 10.0 ** rng.uniform(-6, 6), 23)
        obs[S["base_pose"].start + 2] = theta
        if k % 2 and abs(theta) < 1e38:  # the float32 observation the env returns (where it can hold theta)
            obs = obs.astype(np.float32)
        meas = measurement_from_observation(obs, 0.0)
        o = obs.astype(np.float64)
        th = o[S["base_pose"].start + 2]
        expected_q = np.r_[o[S["base_pose"]][:2], math.cos(th), math.sin(th), o[S["joint_pos"]]]
        expected_v = np.r_[o[S["base_vel"]], o[S["joint_vel"]]]
        expected = (expected_q, expected_v, o[S["contact_forces"]], o[S["contact_force_rates"]])
        for got, want in zip((meas.q, meas.v, meas.f, meas.df), expected, strict=True):
            assert got.dtype == np.float64 and np.array_equal(got.view(np.int64), want.view(np.int64)), (k, got, want)
    obs = np.zeros(23)
    obs[S["base_pose"].start + 2] = np.inf
    with pytest.raises(ValueError, match=r"observation\[6\] \(the base angle \[rad\]\) must not be infinite, got inf"):
        measurement_from_observation(obs, 0.0)


def test_python_hypot_is_this_pythons_math_hypot(rng):
    """Bit for bit on 2M pairs of every magnitude (CoM errors, subnormal, huge), both ways, and the special values."""
    import math

    if not REPRODUCES_MATH_HYPOT:  # the gate then runs in the Python loop (the parametrized test above checks it)
        pytest.skip(f"python_hypot reproduces CPython 3.10-3.13's math.hypot, not {sys.version.split()[0]}'s")
    n = 250_000
    magnitude = np.abs(rng.normal(0.0, 1.0, n))
    x = np.concatenate([
        rng.normal(0.0, 0.05, n),  # CoM errors [m]
        rng.normal(0.0, 1.0, n) * 10.0 ** rng.uniform(-300.0, 300.0, n),
        rng.uniform(-2.3e-308, 2.3e-308, n),  # subnormal and near-subnormal
        rng.normal(0.0, 1.0, n),
    ])  # fmt: skip
    y = np.concatenate([
        rng.normal(0.0, 0.05, n),
        x[n : 2 * n] * 10.0 ** rng.uniform(-20.0, 0.0, n),
        x[2 * n : 3 * n] * rng.uniform(-1.0, 1.0, n),
        magnitude * 10.0 ** rng.uniform(-30.0, 0.0, n),
    ])  # fmt: skip
    special = [0.0, -0.0, 5e-324, 2.2250738585072014e-308, 1.7976931348623157e308, math.inf, -math.inf, math.nan]
    x, y = (np.concatenate([x, y, np.repeat(special, len(special))]),
            np.concatenate([y, x, np.tile(special, len(special))]))  # fmt: skip
    want = np.array(list(map(math.hypot, x.tolist(), y.tolist())))
    got = np.array([python_hypot(a, b) for a, b in zip(x.tolist(), y.tolist(), strict=True)])
    differ = (got.view(np.int64) != want.view(np.int64)) & ~(np.isnan(got) & np.isnan(want))
    assert not differ.any(), [(x[i], y[i], got[i], want[i]) for i in np.flatnonzero(differ)[:5]]
