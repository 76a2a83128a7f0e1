"""The Gymnasium env VisoElasticBalance-v0, its residual variant and the controller policies."""

import pickle
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gym_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import SubprocVecEnv

import viscobal_env
from agents.controller_policy import ControllerPolicy
from controllers.errors import SolverError
from eval.grid import RunSpec, execute
from viscobal_env.biped_env import GIVE_UP_REASON, OBSERVATION_STRUCTURE, VisoElasticBalanceEnv

IDS = ["VisoElasticBalance-v0", "VisoElasticBalanceResidual-v0"]
RANDOMISED = dict(
    stiffness_range=(0.01, 1.0), damping_ratio_range=(0.2, 0.4), friction_range=(0.25, 0.35), noise_probability=1.0,
    noise_scale_range=(0.5, 1.5), torque_filter=True, coulomb="published", random_direction=True, push_probability=1.0,
    push_time_range=(0.1, 0.5), push_force_range=(20.0, 60.0),
)  # fmt: skip


def test_registered_ids_and_alias():
    for env_id in (*IDS, "ViscoElasticBalance-v0", "viscobal_env:VisoElasticBalance-v0"):
        env = gym.make(env_id)
        assert env.spec.max_episode_steps == 6000
        env.close()


@pytest.mark.parametrize("env_id", IDS)
def test_gymnasium_and_sb3_checkers_pass_without_warnings(env_id):
    env = gym.make(env_id, render_mode="rgb_array")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        gym_check_env(env.unwrapped)
        sb3_check_env(gym.make(env_id), warn=True)


def rollout(env, steps, seed, options=None):
    """``steps`` steps under Adm-Ctrl (with its EKF) plus small seeded action noise, resetting
    after an episode ends; returns observations, rewards and infos."""
    policy = ControllerPolicy("adm-ctrl", 0, estimator="ekf")
    obs, info = env.reset(seed=seed, options=options)
    rng = np.random.default_rng(seed)
    out, rewards, infos, start = [obs], [], [info], True
    for _ in range(steps):
        action, _ = policy.predict(obs, episode_start=np.array([start]))
        action = np.clip(action + rng.uniform(-0.002, 0.002, 4), -1, 1).astype(np.float32)
        obs, reward, terminated, truncated, info = env.step(action)
        start = terminated or truncated
        if start:
            obs, reset_info = env.reset()
            infos.append(reset_info)
        out.append(obs)
        rewards.append(reward)
        infos.append(info)
    return np.array(out), np.array(rewards), infos


def same_infos(a, b):
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.keys() == y.keys()
        for key in x:
            if isinstance(x[key], dict):
                assert x[key] == y[key]
            else:
                np.testing.assert_array_equal(np.asarray(x[key]), np.asarray(y[key]))


def test_same_seed_same_rollout_with_noise_and_randomisation():
    a = rollout(VisoElasticBalanceEnv(**RANDOMISED), 1000, seed=3)
    b = rollout(VisoElasticBalanceEnv(**RANDOMISED), 1000, seed=3)
    c = rollout(VisoElasticBalanceEnv(**RANDOMISED), 1000, seed=4)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    same_infos(a[2], b[2])
    assert len(a[0]) == 1001
    assert a[2][0]["factors"] != c[2][0]["factors"]


def test_pickle_round_trip_continues_identically():
    env = VisoElasticBalanceEnv(**RANDOMISED)
    env.reset(seed=1)
    for _ in range(10):
        env.step(np.zeros(4, dtype=np.float32))
    clone = pickle.loads(pickle.dumps(env))
    for _ in range(20):
        a = env.step(np.full(4, 0.01, dtype=np.float32))
        b = clone.step(np.full(4, 0.01, dtype=np.float32))
        np.testing.assert_array_equal(a[0], b[0])
        assert a[1] == b[1]


def test_reward_is_the_sum_of_its_terms_and_info_is_complete():
    env = gym.make("VisoElasticBalance-v0")
    env.reset(seed=0)
    _, reward, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    terms = {k: v for k, v in info.items() if k.startswith("reward_")}
    assert set(terms) == {"reward_alive", "reward_state", "reward_snap", "reward_fall"}
    assert reward == pytest.approx(sum(terms.values()), abs=1e-12)
    for key in (
        "com",
        "com_vel",
        "com_acc",
        "com_jerk",
        "com_snap",
        "contact_forces",
        "friction_cone_saturated",
        "diverged",
    ):
        assert key in info


def test_truncation_reports_the_papers_costs():
    env = gym.make("VisoElasticBalance-v0", max_episode_steps=50)
    env.reset(seed=0, options={"scenario": "stiff"})
    for _ in range(50):
        _, _, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
        assert not terminated
    assert truncated and info["episode_steps"] == 50
    assert info["episode_state_cost"] > 0 and np.isfinite(info["episode_snap_cost"])


def test_a_fall_terminates_cleanly_without_nan():
    env = VisoElasticBalanceEnv()
    obs, _ = env.reset(seed=0, options={"scenario": "soft"})
    for _ in range(6000):
        obs, _, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))  # no torque: it collapses
        assert np.all(np.isfinite(obs))
        if terminated:
            break
    assert terminated and not truncated and info["termination_reason"]
    assert np.isfinite(info["episode_state_cost"]) and info["episode_steps"] < 6000


@pytest.mark.parametrize("controller", ["tsid-rigid", "adm-ctrl", "tsid-adm", "tsid-flex-k"])
def test_evaluate_policy_gives_the_costs_of_a_direct_run(controller):
    scenario_name, gain = ("stiff", 3) if controller == "tsid-rigid" else ("soft", 0 if controller == "adm-ctrl" else 2)
    env = gym.make("VisoElasticBalance-v0")
    env.reset(seed=0, options={"scenario": scenario_name})
    final = {}

    def grab(locals_, globals_):
        if locals_["done"]:
            final.update(locals_["info"])

    class FixedScenario(gym.Wrapper):
        def reset(self, **kwargs):
            return self.env.reset(seed=0, options={"scenario": scenario_name})

    evaluate_policy(ControllerPolicy(controller, gain), Monitor(FixedScenario(env)), n_eval_episodes=1, callback=grab)
    direct = execute(RunSpec(scenario_name, controller, gain, 0))["row"]
    assert final["episode_steps"] == 6000
    assert final["episode_state_cost"] == pytest.approx(direct["state_cost"], rel=1e-4)
    assert final["episode_snap_cost"] == pytest.approx(direct["snap_cost"], rel=1e-3)


def test_policy_is_batched_and_resets_on_episode_start():
    envs = gym.make_vec("VisoElasticBalance-v0", num_envs=2, vectorization_mode="sync")
    obs, _ = envs.reset(seed=[0, 1], options={"scenario": "medium"})
    policy = ControllerPolicy("tsid-adm", 2)
    actions, state = policy.predict(obs, episode_start=np.array([True, True]))
    assert actions.shape == (2, 4) and state is None and actions.dtype == np.float32
    first = policy._controllers[0]
    policy.predict(obs, episode_start=np.array([True, False]))
    assert policy._controllers[0] is not first and policy._steps[1] == 2
    with pytest.raises(ValueError, match="observation, info"):
        policy.predict(envs.reset(seed=0))
    envs.close()


def test_subproc_vec_env_runs():
    venv = SubprocVecEnv([lambda: gym.make("VisoElasticBalance-v0") for _ in range(2)], start_method="fork")
    obs = venv.reset()
    for _ in range(5):
        obs, rewards, dones, infos = venv.step(np.zeros((2, 4), dtype=np.float32))
    assert obs.shape == (2, 23) and np.all(np.isfinite(rewards))
    venv.close()


def test_residual_env_adds_the_scaled_residual_and_records_its_base():
    env = gym.make("VisoElasticBalanceResidual-v0", residual_scale=0.1)
    obs, info = env.reset(seed=0, options={"scenario": "soft"})
    assert info["base_controller"] == {
        "controller": "tsid-adm",
        "gain_index": [[0.03, 2], [0.3, 4], [100.0, 5]],
        "estimator": "by-noise",
        "alpha": None,
        "episode_estimator": "kinematic",  # soft ground is noiseless: the exact state
    }
    _, _, _, _, step_info = env.step(np.ones(4, dtype=np.float32))
    base = step_info["base_action"]
    assert np.all(np.abs(base) <= 1.0)
    with pytest.raises(ValueError, match=r"residual_scale must be a finite number in \(0, 1\]"):
        gym.make("VisoElasticBalanceResidual-v0", residual_scale=2.0)
    with pytest.raises(ValueError, match=r"base_controller keys must be among .*, got unknown key\(s\) \[.gains.\]"):
        gym.make("VisoElasticBalanceResidual-v0", base_controller={"gains": 1})


def test_a_closed_residual_gate_leaves_the_base_torques_bit_for_bit():
    """gate_com_error: while the base's estimated CoM error is below e_on, any residual is ignored."""
    from agents.residual import VisoElasticBalanceResidualEnv

    rng = np.random.default_rng(0)
    base = VisoElasticBalanceResidualEnv(residual_scale=0.05)
    gated = VisoElasticBalanceResidualEnv(residual_scale=0.05, gate_com_error=(0.035, 0.07))
    obs_b, _ = base.reset(seed=3, options={"scenario": "medium"})
    obs_g, info = gated.reset(seed=3, options={"scenario": "medium"})
    assert info["gate_com_error"] == [0.035, 0.07]
    for _ in range(100):  # 1 s
        obs_b, reward_b, *_ = base.step(np.zeros(4, dtype=np.float32))
        obs_g, reward_g, _, _, info = gated.step(rng.uniform(-1.0, 1.0, 4).astype(np.float32))
        assert np.array_equal(obs_b, obs_g) and reward_b == reward_g
    assert info["residual_gate"] == 0.0 and info["residual_gate_max"] == 0.0


def test_an_open_residual_gate_passes_the_residual():
    """A gate open from 0 to 1 mm of CoM error: the residual acts once the base's error passes 1 mm."""
    from agents.residual import VisoElasticBalanceResidualEnv

    envs = [VisoElasticBalanceResidualEnv(residual_scale=0.05, gate_com_error=(0.0, 0.001)) for _ in range(2)]
    for env in envs:
        env.reset(seed=3, options={"scenario": "soft"})
    gates = []
    for _ in range(20):  # 0.2 s
        obs_0, _, _, _, info_0 = envs[0].step(np.zeros(4, dtype=np.float32))
        obs_1, _, ended, _, info_1 = envs[1].step(np.full(4, 0.1, dtype=np.float32))
        assert not ended
        gates.append(info_1["residual_gate"])
    assert gates[0] < 1.0 and max(gates) == 1.0  # opens as the CoM error grows past 1 mm
    assert info_1["residual_gate_max"] == 1.0
    assert not np.array_equal(obs_0, obs_1)


@pytest.mark.parametrize(
    "gate", [(0.05, 0.01), (0.05, 0.05), (-0.01, 0.02), (0.0, 2.0), "0.1", (0.1,), (0.0, float("nan"))]
)
def test_bad_residual_gates_are_rejected_with_their_name(gate):
    from agents.residual import VisoElasticBalanceResidualEnv

    with pytest.raises(ValueError, match=r"gate_com_error must .*\[m\].*got"):
        VisoElasticBalanceResidualEnv(gate_com_error=gate)


def test_tsid_adm_on_stiff_ground_tolerates_almost_no_persistent_residual():
    """docs/residual.md, table 1: a held 0.05 % hip torque (0.15 N m) topples TSID-Adm on alpha = 1 within 0.5 s."""
    from agents.residual import VisoElasticBalanceResidualEnv

    env = VisoElasticBalanceResidualEnv(residual_scale=1.0)
    ground = {"stiffness": 1.0, "noise": False, "torque_filter": False, "push": None}

    def fell_within(action, steps):
        env.reset(seed=1, options=ground)
        for _ in range(steps):
            _, _, terminated, _, _ = env.step(np.asarray(action, dtype=np.float32))
            if terminated:
                return True
        return False

    assert not fell_within([0.0, 0.0, 0.0, 0.0], 100)  # the base alone stands 1 s
    hip_offsets = [[s * 0.0005, 0, 0, 0] for s in (1, -1)] + [[0, 0, s * 0.0005, 0] for s in (1, -1)]
    assert any(fell_within(a, 50) for a in hip_offsets)


def test_rendered_frame_is_a_real_image(tmp_path):
    env = gym.make("VisoElasticBalance-v0", render_mode="rgb_array")
    env.reset(seed=0, options={"scenario": "soft"})
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 10
    assert env.metadata["render_fps"] == 50
    env.close()


def test_bad_arguments_raise_clear_errors():
    with pytest.raises(
        ValueError, match=r"stiffness_range must be a \(min, max\) pair with 0.0001 <= min <= max <= 100"
    ):
        VisoElasticBalanceEnv(stiffness_range=(0.0, 1.0))
    with pytest.raises(
        ValueError, match=r"noise_probability must be a finite number in \[0, 1\] \(a probability\), got 2"
    ):
        VisoElasticBalanceEnv(noise_probability=2)
    with pytest.raises(ValueError, match="coulomb must be one of"):
        VisoElasticBalanceEnv(coulomb="swapped")
    env = VisoElasticBalanceEnv()
    with pytest.raises(ValueError, match=r"reset options keys must be among .*, got unknown key\(s\) \[.stifness.\]"):
        env.reset(seed=0, options={"stifness": 0.1})
    with pytest.raises(ValueError, match="option scenario must be one of"):
        env.reset(seed=0, options={"scenario": "squishy"})
    with pytest.raises(ValueError, match=r"option stiffness must be a finite number in \[0.0001, 100\]"):
        env.reset(seed=0, options={"stiffness": -1.0})
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(4,\)"):
        env.step(np.zeros(3))
    with pytest.raises(ValueError, match="action must be finite"):
        env.step(np.array([np.nan, 0, 0, 0]))
    _, _, _, _, info = env.step(np.array([2.0, 0, 0, 0]))
    assert info["action_clipped"]


def test_observation_structure_names_every_slice():
    covered = sorted(i for s in OBSERVATION_STRUCTURE.values() for i in range(s.start, s.stop))
    assert covered == list(range(23))
    assert viscobal_env.ENV_ID == "VisoElasticBalance-v0"


def test_record_video_writes_a_file(tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    base = gym.make("VisoElasticBalance-v0", render_mode="rgb_array", max_episode_steps=40)
    env = RecordVideo(base, str(tmp_path / "videos"), episode_trigger=lambda episode: True, disable_logger=True)
    env.reset(seed=0, options={"scenario": "stiff"})
    for _ in range(40):
        *_, terminated, truncated, _ = env.step(np.zeros(4, dtype=np.float32))
        if terminated or truncated:
            break
    env.close()
    assert list((tmp_path / "videos").glob("*.mp4"))


# The reproducer of a QP failure of TSID-Flex-K (gain set 2) under a hard push on stiff ground: it
# escaped env.step as SolverError at step 62. Whatever the QP layer does with it, the episode must
# end cleanly, with a reason if it terminates.
_FAILING_RESET = {"stiffness": 1.0, "push": {"time": 0.05, "duration": 0.2, "force": -1000.0}}
_FAILING_BASE = {"controller": "tsid-flex-k", "gain_index": 2}


def _run_to_end(env, act):
    obs, _ = env.reset(seed=0, options=_FAILING_RESET)
    for _ in range(6000):
        obs, reward, terminated, truncated, info = env.step(act(obs))
        assert np.all(np.isfinite(obs)) and np.isfinite(reward)
        if terminated or truncated:
            return terminated, reward, info
    raise AssertionError("the episode did not end")


def test_the_residual_reproducer_ends_cleanly():
    env = gym.make("VisoElasticBalanceResidual-v0", base_controller=_FAILING_BASE)
    terminated, _, info = _run_to_end(env, lambda obs: np.zeros(4))
    assert not terminated or info["termination_reason"]


def _fail_after(policy: ControllerPolicy, steps: int, monkeypatch) -> None:
    """Make every controller the policy builds raise SolverError from its ``steps``-th compute."""
    start = policy._start

    def patched_start(i, obs):
        start(i, obs)
        ctrl, calls = policy._controllers[i], [0]
        compute = ctrl.compute

        def failing_compute(meas):
            calls[0] += 1
            if calls[0] >= steps:
                raise SolverError("primal infeasible", 12, "injected")
            return compute(meas)

        monkeypatch.setattr(ctrl, "compute", failing_compute)

    monkeypatch.setattr(policy, "_start", patched_start)


def test_base_controller_failure_ends_the_residual_episode_with_a_reason(monkeypatch):
    env = gym.make("VisoElasticBalanceResidual-v0", base_controller=_FAILING_BASE)
    _fail_after(env.unwrapped.inner.base, 30, monkeypatch)
    terminated, reward, info = _run_to_end(env, lambda obs: np.zeros(4))
    # 9 alive steps of this 10 ms period, then the fall penalty of the give-up step
    assert terminated and -100.0 < reward < -90.0 and info["reward_fall"] == -100.0 and info["episode_steps"] == 29
    assert info["termination_reason"] == (
        "controller-failed: base controller tsid-flex-k failed at t = 0.029 s: "
        "QP solve failed with status 'primal infeasible' after 12 iterations: injected"
    )
    with pytest.raises(RuntimeError, match="call reset"):
        env.step(np.zeros(4))


def test_controller_policy_failure_ends_the_episode_through_evaluate_policy(monkeypatch):
    policy = ControllerPolicy("tsid-flex-k", gain_index=2)
    _fail_after(policy, 30, monkeypatch)
    reasons = []

    def record(local_vars, _globals):
        if local_vars["dones"][0]:
            reasons.append(local_vars["infos"][0]["termination_reason"])

    env = Monitor(gym.make("VisoElasticBalance-v0", scenario="stiff"))
    rewards, lengths = evaluate_policy(policy, env, n_eval_episodes=2, return_episode_rewards=True, callback=record)
    assert lengths == [30, 30] and all(np.isfinite(rewards))  # 29 steps, then the give-up step
    assert reasons == [GIVE_UP_REASON, GIVE_UP_REASON]
    assert policy.failures[0].startswith("tsid-flex-k failed at t = 0.029 s: QP solve failed")
    assert np.isnan(policy.predict(np.zeros(23, np.float32))[0]).all()  # stays failed until the next start


def test_the_readme_env_snippet_runs_what_it_shows():
    import re
    from pathlib import Path

    readme = (Path(__file__).parents[1] / "README.md").read_text()
    code = re.search(r"```python\n(.*?)```", readme, re.S).group(1)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - the README's own example
    assert scope["env"].unwrapped.factors.scenario == "soft-noisy"
    assert scope["env"].get_episode_lengths() == [6000, 6000]  # both evaluated episodes stood 6 s
    assert scope["train_env"].unwrapped.factors.stiffness == 0.05


def test_the_running_costs_equal_the_costs_of_the_whole_log():
    from viscobal_env.costs import snap_cost, state_cost

    env = gym.make("VisoElasticBalance-v0", scenario="soft")
    policy = ControllerPolicy("tsid-adm", 2)
    obs, info = env.reset(seed=0)
    com, jerk = [info["com"]], [info["com_jerk"]]
    for i in range(400):
        obs, _, terminated, truncated, info = env.step(policy.predict(obs, episode_start=np.array([i == 0]))[0])
        com.append(info["com"])
        jerk.append(info["com_jerk"])
    samples = np.array(com[:-1]), np.array(jerk[:-1])  # the starts of the 400 steps
    # the same sums, accumulated step by step vs pairwise in numpy: a few ulps per term
    assert info["episode_state_cost"] == pytest.approx(state_cost(samples[0], info["com_ref"], 1e-3), rel=1e-12)
    assert info["episode_snap_cost"] == pytest.approx(snap_cost(samples[1], 1e-3), rel=1e-12)


def _run_zero_action(**kwargs):
    env = gym.make("VisoElasticBalance-v0", **kwargs)
    env.reset(seed=0)
    rewards = []
    while True:
        _, reward, terminated, truncated, info = env.step(np.zeros(4))
        rewards.append(reward)
        if terminated or truncated:
            return rewards, info, terminated


def test_the_bounded_reward_pays_alive_steps_and_penalises_the_fall():
    rewards, info, terminated = _run_zero_action(scenario="soft")  # raw torques: the knees collapse
    assert terminated and info["reward_fall"] == -100.0 and rewards[-1] < -99.0
    assert all(0.5 <= r <= 1.0 for r in rewards[:-1])
    quadratic, _, _ = _run_zero_action(scenario="soft", reward="quadratic")
    assert len(quadratic) == len(rewards)  # same dynamics, same fall
    assert min(quadratic) < -1e4 and quadratic[-1] > -1e3  # snap-dominated, unbounded below; no fall term


def test_offset_and_target_actions_stand_where_raw_torques_collapse():
    raw, _, _ = _run_zero_action(scenario="stiff")
    offset, _, _ = _run_zero_action(scenario="stiff", action_mode="torque_offset")
    targets, info, terminated = _run_zero_action(scenario="stiff", action_mode="joint_targets")
    assert len(raw) < 300 and len(offset) > 3 * len(raw)  # gravity support at a = 0
    assert not terminated and info["episode_steps"] == 6000  # the joint PD stands on stiff ground


def test_a_policy_period_repeats_the_action_bit_for_bit():
    fine = gym.make("VisoElasticBalance-v0", scenario="medium", action_mode="torque_offset")
    coarse = gym.make("VisoElasticBalance-v0", scenario="medium", action_mode="torque_offset", policy_period=20)
    fine.reset(seed=0)
    coarse.reset(seed=0)
    rng = np.random.default_rng(1)
    for decision in range(10):
        action = rng.uniform(-0.3, 0.3, 4)
        total = 0.0
        for _ in range(20):
            obs_fine, reward, *_ = fine.step(action)
            total += reward
        obs_coarse, reward_coarse, _, _, info = coarse.step(action)
        np.testing.assert_array_equal(obs_fine, obs_coarse)
        assert reward_coarse == pytest.approx(total, rel=1e-12)
        assert info["episode_steps"] == 20 * (decision + 1)


def test_a_policy_period_truncates_after_six_simulated_seconds():
    env = gym.make("VisoElasticBalance-v0", scenario="stiff", action_mode="joint_targets", policy_period=25)
    env.reset(seed=0)
    decisions = 0
    while True:
        *_, terminated, truncated, info = env.step(np.zeros(4))
        decisions += 1
        if terminated or truncated:
            break
    assert truncated and not terminated and decisions == 240 and info["episode_steps"] == 6000


def test_smoothing_lowers_the_snap_of_random_actions():
    snaps = {}
    for smoothing in ("none", "lowpass", "rate"):
        env = gym.make(
            "VisoElasticBalance-v0", scenario="stiff", action_mode="joint_targets", action_smoothing=smoothing
        )
        env.reset(seed=0)
        rng = np.random.default_rng(0)
        for _ in range(300):
            *_, info = env.step(rng.uniform(-1.0, 1.0, 4))
        snaps[smoothing] = info["episode_snap_cost"]
    assert snaps["lowpass"] < 0.5 * snaps["none"] and snaps["rate"] < 0.5 * snaps["none"], snaps


@pytest.mark.parametrize("ground", ["soft", "medium"])
def test_random_residual_exploration_does_not_topple_the_base(ground):
    env = gym.make("VisoElasticBalanceResidual-v0", scenario=ground, episode_duration=2.0)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    while True:
        *_, terminated, truncated, info = env.step(rng.uniform(-1.0, 1.0, 4))
        if terminated or truncated:
            break
    assert truncated and not terminated, info["termination_reason"]
    assert info["episode_state_cost"] < 0.02  # TSID-Adm alone: 3 mm (soft), 1 mm (medium)


def test_the_residual_base_gain_set_follows_the_ground_and_is_designed_once(monkeypatch):
    import controllers.registry as registry

    calls = []
    design = registry.tune_all
    monkeypatch.setattr(registry, "tune_all", lambda alphas: calls.append(alphas) or design(alphas))
    env = gym.make("VisoElasticBalanceResidual-v0", stiffness_range=(0.02, 0.5))
    base = env.unwrapped.inner.base
    assert [base.gain_for(a) for a in (0.01, 0.1, 1.0)] == [2, 4, 5]
    for _ in range(3):
        env.reset(seed=3, options={"stiffness": 0.0421})  # an alpha the gain file lacks
        env.step(np.zeros(4))  # the base controller is built at the first step of an episode
    # designed at the first episode only (it took 0.35 s at every reset)
    assert len(calls) == 1 and calls[0] == [pytest.approx(0.0421, rel=1e-6)]


def test_the_residual_base_solves_no_lqr_at_the_reset_of_a_new_ground(monkeypatch):
    """Training draws a new stiffness every episode: the LQR gains, which do not depend on it,
    are solved once per process (they were solved again at every reset, 0.3 s each)."""
    import control

    from controllers import lqr_tuning, registry

    solves = []
    solve = control.lqr
    monkeypatch.setattr(control, "lqr", lambda *args: solves.append(args) or solve(*args))
    lqr_tuning._solved_lqr.cache_clear()
    registry._designed.cache_clear()  # as in a fresh process
    env = gym.make("VisoElasticBalanceResidual-v0", stiffness_range=(0.02, 0.5))
    env.reset(seed=3, options={"stiffness": 0.0421})
    env.step(np.zeros(4))  # the base controller is built at the first step of an episode
    first = len(solves)
    assert first == len(lqr_tuning.TSID_RIGID_WU) + len(lqr_tuning.FLEX_K_WU)  # TSID-Adm reuses Flex-K's
    for alpha in (0.0517, 0.233, 0.0291):
        env.reset(seed=4, options={"stiffness": alpha})
        env.step(np.zeros(4))
    assert len(solves) == first
    gains = env.unwrapped.inner.base._controllers[0].gains  # soft ground (alpha < 0.03): set 2
    stiffness = gains.design["stiffness"]  # the nominal stiffness the observation gave
    assert stiffness == pytest.approx(0.0291 * lqr_tuning.NOMINAL_STIFFNESS, rel=1e-6)
    solves.clear()
    lqr_tuning._solved_lqr.cache_clear()
    fresh = lqr_tuning.design_tsid_adm(lqr_tuning.FLEX_K_WU[2], stiffness=stiffness)
    assert len(solves) == 1 and np.array_equal(gains.to_array(), fresh.to_array())  # a solve of its own: same bits


def test_cached_lqr_gains_are_the_solvers_own_bits_and_cannot_be_corrupted():
    import control

    from controllers import lqr_tuning

    a, b = lqr_tuning.integrator_chain(4)
    k, _, _ = control.lqr(a, b, np.diag([1.0, 0.0, 0.0, 0.0]), np.array([[1e-9]]))
    first = lqr_tuning.lqr_gains(4, w_u=1e-9)
    assert np.array_equal(first, np.asarray(k).ravel())  # the same call, so the same bits
    first[:] = 0.0  # a caller's copy: the cached solution is untouched
    assert np.array_equal(lqr_tuning.lqr_gains(4, w_u=1e-9), np.asarray(k).ravel())


def test_paper_noisy_conditions_and_coulomb_are_drawn_per_episode():
    env = VisoElasticBalanceEnv(noise_probability=0.5, filter_with_noise=True, coulomb_probability=0.5)
    drawn = set()
    for seed in range(64):
        env.reset(seed=seed)
        f = env.factors
        assert f.torque_filter == f.noise  # every noisy episode has the paper's 30 Hz torque filter
        drawn.add((f.noise, f.coulomb))
    assert drawn == {(n, c) for n in (False, True) for c in ("off", "published")}
    # the new draws come last and only when asked for: the other factors' draws are unchanged
    plain = VisoElasticBalanceEnv(noise_probability=0.5)
    for seed in range(8):
        plain.reset(seed=seed)
        env.reset(seed=seed)
        assert (plain.factors.noise, plain.factors.stiffness) == (env.factors.noise, env.factors.stiffness)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(coulomb_probability=1.5), "coulomb_probability must be"),
        (dict(coulomb_probability=0.5, coulomb="published"), "coulomb must then be 'off'"),
        (dict(filter_with_noise=1), "filter_with_noise must be True or False"),
        (dict(scenario="soft", coulomb_probability=0.2), "do not also pass ['coulomb_probability']"),
    ],
)
def test_noisy_condition_arguments_are_checked(kwargs, message):
    with pytest.raises(ValueError) as err:
        VisoElasticBalanceEnv(**kwargs)
    assert message in str(err.value)


def test_set_randomization_is_a_curriculum_that_draws_as_the_constructor_would():
    """From the next reset on, the env draws as one built with the new settings (same seed, same bits)."""
    env = VisoElasticBalanceEnv(noise_probability=0.5, push_probability=0.3)
    obs, _ = env.reset(seed=4)
    before = env.factors
    new = env.set_randomization(stiffness_range=(0.2, 0.4), noise_probability=1.0)
    assert env.randomization is new and new.stiffness_range == (0.2, 0.4) and new.push_probability == 0.3
    env.step(np.zeros(4))
    assert env.factors == before  # the episode under way keeps its factors
    built = VisoElasticBalanceEnv(stiffness_range=(0.2, 0.4), noise_probability=1.0, push_probability=0.3)
    for seed in (7, 8):
        obs, info = env.reset(seed=seed)
        ref_obs, ref_info = built.reset(seed=seed)
        assert np.array_equal(obs, ref_obs) and info["factors"] == ref_info["factors"]
        assert 0.2 <= env.factors.stiffness <= 0.4 and env.factors.noise
    for changes, message in [
        (dict(stiffness_range=(0.2, 400.0)), "stiffness_range must be a (min, max) pair with 0.0001 <= min"),
        (dict(noise_probability=2), "noise_probability must be"),
        (dict(stiffnes_range=(0.2, 0.4)), "randomisation changes must be fields of Randomization"),
    ]:
        with pytest.raises(ValueError) as err:
            env.set_randomization(**changes)
        assert message in str(err.value) and env.randomization is new  # a refused change changes nothing
    paper = VisoElasticBalanceEnv(scenario="soft")
    with pytest.raises(ValueError, match=r"scenario='soft' fixes .* do not also pass \['stiffness_range'\]"):
        paper.set_randomization(stiffness_range=(0.1, 1.0))
    paper.set_randomization(scenario=None, stiffness_range=(0.1, 0.1))
    paper.reset(seed=0)
    # a degenerate log-uniform range draws exp(log(0.1)): 0.1 to the last bit or two
    assert paper.factors.stiffness == pytest.approx(0.1, rel=1e-15) and paper.factors.scenario is None


@pytest.mark.parametrize("env_id", IDS)
def test_set_randomization_reaches_every_env_of_an_sb3_vec_env(env_id):
    from stable_baselines3.common.env_util import make_vec_env

    venv = make_vec_env(env_id, n_envs=2, seed=0, env_kwargs=dict(episode_duration=0.02))
    assert venv.env_method("set_randomization", stiffness_range=(0.3, 0.3))[0].stiffness_range == (0.3, 0.3)
    venv.reset()
    assert [infos["factors"]["stiffness"] for infos in venv.reset_infos] == [0.3, 0.3]
    assert venv.env_method("get_wrapper_attr", "randomization")[1].stiffness_range == (0.3, 0.3)
    venv.close()


def test_the_residual_base_estimates_through_the_ekf_in_noisy_episodes_only():
    env = gym.make("VisoElasticBalanceResidual-v0", noise_probability=0.5, episode_duration=0.05)
    seen = {}
    for seed in range(8):
        _, info = env.reset(seed=seed)
        seen[env.unwrapped.inner.env.factors.noise] = info["base_controller"]["episode_estimator"]
        env.step(np.zeros(4))
    assert seen == {False: "kinematic", True: "ekf"}
    assert info["base_controller"]["estimator"] == "by-noise"
    with pytest.raises(ValueError, match="estimator must be one of"):
        gym.make("VisoElasticBalanceResidual-v0", base_controller={"estimator": "oracle"})


def test_the_compiled_unit_action_is_numpys_to_the_bit():
    """The policies' 1 kHz torques-to-action: np.clip(tau / limits, -1, 1) as float32 (NaN stays NaN)."""
    from agents.controller_policy import INV_LIMITS, unit_action

    rng = np.random.default_rng(0)
    edges = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, 300.0, -1500.0, np.nextafter(300.0, 1e3), -1e300, 5e-324])
    for tau in [*rng.normal(scale=600.0, size=(500, 4)), *(edges[i : i + 4] for i in range(7))]:
        expected = np.clip(tau * INV_LIMITS, -1.0, 1.0).astype(np.float32)
        got = unit_action(tau, INV_LIMITS)
        assert got.dtype == np.float32 and got.tobytes() == expected.tobytes(), tau


def test_the_compiled_residual_torques_are_numpys_to_the_bit():
    """The residual env's 1 kHz combination: clip(base + authority clip(residual)) as NumPy computes it."""
    from agents.residual import residual_torques

    rng = np.random.default_rng(1)
    edges = [np.nan, np.inf, -np.inf, -0.0, 0.0, 1.0, -1.0, np.nextafter(1.0, 2.0), -1e300, 5e-324]
    cases = [(rng.normal(size=4).astype(np.float32), float(a), rng.normal(scale=3.0, size=4))
             for a in rng.uniform(0.0, 0.05, 300)]  # fmt: skip
    base_edges = np.array([e if abs(e) < 1e38 or np.isinf(e) else -3e38 for e in edges], dtype=np.float32)
    cases += [(base_edges[i : i + 4], a, np.array(edges[j : j + 4]))
              for i in range(7) for j in range(7) for a in (0.0, 0.01, 1.0, 1e300)]  # fmt: skip
    for base, authority, residual in cases:
        expected = np.clip(base + authority * np.clip(residual, -1.0, 1.0), -1.0, 1.0)
        got = residual_torques(base, authority, residual)
        assert got.dtype == expected.dtype == np.float64 and got.tobytes() == expected.tobytes(), (base, residual)


def _assert_same_info(expected: dict, got: dict) -> None:
    """Two infos hold the same keys, types and bits (nested dicts alike)."""
    assert set(got) == set(expected), set(got) ^ set(expected)
    for key, value in expected.items():
        if isinstance(value, np.ndarray):
            assert got[key].dtype == value.dtype and got[key].tobytes() == value.tobytes(), key
        elif isinstance(value, dict):
            _assert_same_info(value, got[key])
        else:
            assert type(got[key]) is type(value) and got[key] == value, (key, value, got[key])


@pytest.mark.parametrize(
    "as_given",
    [
        lambda a: a.astype(np.float32),  # the compiled copy and check
        lambda a: a,  # float64: the same
        lambda a: np.stack([a, a], axis=1)[:, 0],  # not C-contiguous: validated, then copied
        lambda a: a.astype(np.float16),  # a dtype the compiled copy does not take
        lambda a: a.tolist(),  # not an array
    ],
    ids=["float32", "float64", "strided", "float16", "list"],
)
def test_every_way_of_passing_an_action_steps_and_checks_alike(as_given):
    """The compiled action copy (float32/64 C vectors) and the validated one (the rest) give the same steps."""
    rng = np.random.default_rng(3)
    actions = rng.uniform(-0.3, 0.3, (30, 4)).astype(np.float16).astype(np.float64)  # exact in every dtype
    reference, env = VisoElasticBalanceEnv(**RANDOMISED), VisoElasticBalanceEnv(**RANDOMISED)
    assert np.array_equal(reference.reset(seed=5)[0], env.reset(seed=5)[0])
    for a in actions[:20]:
        ref, mine = reference.step(a), env.step(as_given(a))
        assert np.array_equal(ref[0], mine[0]) and ref[1:4] == mine[1:4]
    partial = actions[20].copy()
    partial[2] = np.inf
    with pytest.raises(ValueError, match=r"action must be finite .* got \[.*, inf, "):
        env.step(as_given(partial))
    ref, mine = reference.step(actions[21]), env.step(as_given(actions[21]))  # the refused action left no trace
    assert np.array_equal(ref[0], mine[0]) and ref[1:4] == mine[1:4]
    _, reward, terminated, truncated, info = env.step(as_given(np.full(4, np.nan)))
    assert terminated and not truncated and info["termination_reason"] == GIVE_UP_REASON


@pytest.mark.parametrize("give_up", [False, True])
def test_step_quiet_is_step_without_building_the_info(give_up):
    """step_quiet + last_step_info + last_reward_terms return step's results, types and bits."""
    kwargs = {"noise_probability": 1.0, "push_probability": 1.0, "push_force_range": (150.0, 200.0)}
    loud, quiet = VisoElasticBalanceEnv(**kwargs), VisoElasticBalanceEnv(**kwargs)
    rng = np.random.default_rng(1)
    for episode in range(2):
        expected, _ = loud.reset(seed=episode)
        got, _ = quiet.reset(seed=episode)
        with pytest.raises(RuntimeError, match="need a step of this episode"):
            quiet.last_step_info()
        for t in range(6000):
            action = np.full(4, np.nan) if give_up and t == 40 else rng.uniform(-0.3, 0.3, 4)
            expected, reward, terminated, truncated, info = loud.step(action)
            outcome = quiet.step_quiet(action)
            assert outcome[0].dtype == expected.dtype and outcome[0].tobytes() == expected.tobytes()
            assert [type(v) for v in outcome[1:]] == [float, bool, bool]
            assert outcome[1:] == (reward, terminated, truncated)
            assert quiet.last_reward_terms() == [info[key] for key in viscobal_env.rewards.INFO_KEYS]
            if t % 50 == 0 or terminated or truncated:
                _assert_same_info(info, quiet.last_step_info())
            if terminated or truncated:
                break
        assert terminated and info["termination_reason"]  # each episode ends (a fall or the give-up)
        assert (info["termination_reason"] == GIVE_UP_REASON) == give_up
        with pytest.raises(RuntimeError, match="call reset"):
            quiet.step_quiet(np.zeros(4))


def test_controller_policy_act_is_predict_for_one_env():
    """act(obs, start): predict's float32 action for one env, bit for bit, through an episode with the EKF."""
    env = VisoElasticBalanceEnv(scenario="soft-noisy")
    by_predict = ControllerPolicy("tsid-adm", gain_index=2, estimator="ekf")
    by_act = ControllerPolicy("tsid-adm", gain_index=2, estimator="ekf")
    for episode in range(2):
        obs, _ = env.reset(seed=episode)
        for t in range(300):
            expected, _ = by_predict.predict(obs, episode_start=np.array([t == 0]))
            got = by_act.act(obs, t == 0)
            assert got.dtype == np.float32 and got.tobytes() == expected.tobytes()
            obs, *_ = env.step(got)
    by_act.predict(np.stack([obs, obs]))  # a batch of two: act then forgets them and starts afresh
    fresh = ControllerPolicy("tsid-adm", gain_index=2, estimator="ekf")
    assert by_act.act(obs).tobytes() == fresh.act(obs, True).tobytes()
    with pytest.raises(ValueError, match=r"observation must have shape \(23,\) \(one env\), got \(2, 23\)"):
        by_act.act(np.zeros((2, 23)))


def test_the_residual_wrapper_takes_only_a_bare_torque_env():
    """It steps the env through step_quiet every 1 ms: Gymnasium wrappers or other action modes are refused."""
    from agents.residual import ResidualControllerWrapper

    with pytest.raises(ValueError, match=r"env must be a bare VisoElasticBalanceEnv .*, got <TimeLimit"):
        ResidualControllerWrapper(gym.make("VisoElasticBalance-v0"))
    with pytest.raises(ValueError, match=r"env must take raw torques every 1 ms .* got action_mode 'torque_offset'"):
        ResidualControllerWrapper(VisoElasticBalanceEnv(action_mode="torque_offset"))
    with pytest.raises(ValueError, match=r"action_smoothing 'none', policy_period 2"):
        ResidualControllerWrapper(VisoElasticBalanceEnv(policy_period=2))


def test_the_residual_env_and_its_wrapper_share_their_defaults():
    """The registered env repeats the wrapper's arguments in its signature: the same names and defaults."""
    import inspect

    from agents.residual import ResidualControllerWrapper, VisoElasticBalanceResidualEnv

    wrapper = dict(inspect.signature(ResidualControllerWrapper).parameters)
    wrapper.pop("env")
    env = {
        name: p
        for name, p in inspect.signature(VisoElasticBalanceResidualEnv).parameters.items()
        if p.kind != p.VAR_KEYWORD
    }
    assert list(env) == list(wrapper)
    assert {name: p.default for name, p in env.items()} == {name: p.default for name, p in wrapper.items()}
