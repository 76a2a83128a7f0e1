"""The batched vector env and its SB3 adapter: the same bits as N single envs, one compiled call per step."""

import gymnasium as gym
import numpy as np
import pytest
from bit_identity import assert_identical
from gymnasium.vector import AutoresetMode

import viscobal_env  # noqa: F401  (registers the ids)
from viscobal_env import env_kernels as ek
from viscobal_env.biped_env import GIVE_UP_REASON
from viscobal_env.env_core import RobotBatch
from viscobal_env.sensors import NoiseParams, SensorModel
from viscobal_env.vector_env import VisoElasticBalanceVectorEnv

ENV_ID = "VisoElasticBalance-v0"
#: Noise, pushes (early and hard: robots fall within ~0.3 s), a random push direction, a
#: stiffness range; episodes of 0.3 s, so that robots fall, time out and autoreset in 700 steps.
RANDOMISED = dict(
    noise_probability=0.5, push_probability=0.5, random_direction=True, stiffness_range=(0.02, 1.0),
    push_time_range=(0.005, 0.05), push_force_range=(2000.0, 8000.0), episode_duration=0.3,
)  # fmt: skip


def _actions(steps, n, seed, give_up=()):
    """Random actions, about the static knee torque for the odd robots (the even ones' knees give way
    within ~0.25 s); all-NaN rows at the (step, robot) of ``give_up``."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-0.3, 0.3, (steps, n, 4)).astype(np.float32)
    actions[:, 1::2, 1::2] -= np.float32(0.14)
    for t, i in give_up:
        actions[t, i] = np.nan
    return actions


def _singles_next_step(kwargs, seeds, actions):
    """N single envs (``gym.make``) driven as a NEXT_STEP vector env: the reference trajectories."""
    envs = [gym.make(ENV_ID, **kwargs) for _ in seeds]
    first = [env.reset(seed=s) for env, s in zip(envs, seeds, strict=True)]
    records, ended = [], [False] * len(envs)
    for acts in actions:
        row = []
        for i, env in enumerate(envs):
            if ended[i]:
                obs, info = env.reset()
                row.append(("reset", obs, 0.0, False, False, info))
                ended[i] = False
            else:
                obs, reward, terminated, truncated, info = env.step(acts[i])
                row.append(("step", obs, reward, terminated, truncated, info))
                ended[i] = terminated or truncated
        records.append(row)
    return first, records


def _assert_same(value, batched, where):
    """A single env's info value equals the vector info's entry, with the same type and bits."""
    if isinstance(value, np.ndarray):
        assert batched.dtype == value.dtype and np.array_equal(batched, value), (where, value, batched)
    elif value is None or isinstance(value, (str, dict)):
        assert batched == value, (where, value, batched)
    else:
        assert type(batched.item()) is type(value) and batched.item() == value, (where, value, batched)


_FINAL = ("final_obs", "final_info")  # the SAME_STEP extras, checked on their own


def _assert_info_row(single: dict, infos: dict, i: int, where) -> None:
    """The single env's info equals robot i's entries of the vector info (and its keys are exactly those masked)."""
    masked = {key for key in infos if not key.startswith("_") and key not in _FINAL and infos[f"_{key}"][i]}
    assert masked == set(single), (where, masked ^ set(single))
    for key, value in single.items():
        if isinstance(value, dict):  # factors: one array per factor
            for name, v in value.items():
                assert infos[key][f"_{name}"][i], (where, name)
                _assert_same(v, infos[key][name][i], (*where, name))
        else:
            _assert_same(value, infos[key][i], (*where, key))


@pytest.mark.parametrize("policy_period", [1, 3])
def test_the_batch_is_bit_identical_to_single_envs_across_autoresets(policy_period):
    kwargs = {**RANDOMISED, "policy_period": policy_period}
    seeds = [11, 12, 13, 14]
    steps = 700 if policy_period == 1 else 240
    actions = _actions(steps, len(seeds), seed=policy_period, give_up=[(7, 1), (40, 3)])
    first, records = _singles_next_step(kwargs, seeds, actions)

    venv = gym.make_vec(ENV_ID, num_envs=4, vectorization_mode="vector_entry_point", **kwargs)
    assert isinstance(venv, VisoElasticBalanceVectorEnv)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP and venv.max_episode_steps == 6000
    obs, infos = venv.reset(seed=seeds)
    for i, (o, info) in enumerate(first):
        assert np.array_equal(obs[i], o)
        _assert_info_row(info, infos, i, ("reset", i))
    counts = {"step": 0, "reset": 0, "terminated": 0, "truncated": 0, "noisy": 0, "pushed": 0, "gave_up": 0}
    for t, acts in enumerate(actions):
        obs, rewards, terminated, truncated, infos = venv.step(acts)
        assert obs.dtype == np.float32 and rewards.dtype == np.float64 and terminated.dtype == np.bool_
        for i, (kind, o, r, te, tr, info) in enumerate(records[t]):
            assert np.array_equal(obs[i], o), (t, i)
            assert rewards[i] == r and terminated[i] == te and truncated[i] == tr, (t, i, rewards[i], r)
            _assert_info_row(info, infos, i, (t, i))
            counts[kind] += 1
            counts["terminated"] += te
            counts["truncated"] += tr
            counts["gave_up"] += info.get("termination_reason") == GIVE_UP_REASON
            if kind == "reset":
                counts["noisy"] += info["factors"]["noise"]
                counts["pushed"] += info["factors"]["push"] is not None
    # the window covers what it must: falls, time-outs, give-ups, resets, noisy and pushed episodes
    assert counts["gave_up"] == 2 and counts["terminated"] >= 4 and counts["truncated"] >= 2, counts
    assert counts["reset"] >= 6 and counts["noisy"] >= 2 and counts["pushed"] >= 2, counts


def test_same_step_autoreset_reports_the_final_observation_and_info():
    seeds = [3, 4, 5]
    actions = _actions(400, 3, seed=9)
    envs = [gym.make(ENV_ID, **RANDOMISED) for _ in seeds]
    for env, s in zip(envs, seeds, strict=True):
        env.reset(seed=s)
    venv = VisoElasticBalanceVectorEnv(3, autoreset_mode="SameStep", max_episode_steps=6000, **RANDOMISED)
    assert venv.metadata["autoreset_mode"] == AutoresetMode.SAME_STEP
    venv.reset(seed=seeds)
    ends = 0
    for t, acts in enumerate(actions):
        obs, rewards, terminated, truncated, infos = venv.step(acts)
        for i, env in enumerate(envs):
            o, r, te, tr, info = env.step(acts[i])
            assert rewards[i] == r and terminated[i] == te and truncated[i] == tr, (t, i)
            if te or tr:  # reset in the same step: the final observation and info are kept aside
                ends += 1
                assert infos["_final_obs"][i] and np.array_equal(infos["final_obs"][i], o)
                _assert_info_row(info, infos["final_info"], i, ("final", t, i))
                o, info = env.reset()
            else:
                assert not infos.get("_final_obs", np.zeros(3, bool))[i]
            assert np.array_equal(obs[i], o), (t, i)
            _assert_info_row(info, infos, i, (t, i))
    assert ends >= 3


@pytest.mark.parametrize("mode", ["SameStep", "NextStep"])
def test_step_info_ends_drops_only_the_infos_of_episodes_that_go_on(mode):
    actions = _actions(400, 3, seed=9)
    full = VisoElasticBalanceVectorEnv(3, autoreset_mode=mode, **RANDOMISED)
    lean = VisoElasticBalanceVectorEnv(3, autoreset_mode=mode, step_info="ends", **RANDOMISED)
    full.reset(seed=3)
    lean.reset(seed=3)
    ends = 0
    for t, acts in enumerate(actions):
        a, b = full.step(acts), lean.step(acts)
        for x, y in zip(a[:4], b[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        infos, lean_infos = a[4], b[4]
        ended = a[2] | a[3]
        reported = ended if mode == "NextStep" else np.zeros(3, bool)  # the ending step's own info
        reported |= infos.get("_factors", np.zeros(3, bool))  # and the resets
        for i in range(3):
            if reported[i]:
                assert lean_infos["_time"][i] and lean_infos["time"][i] == infos["time"][i], (t, i)
            else:
                assert not lean_infos.get("_time", np.zeros(3, bool))[i], (t, i)
        if mode == "SameStep" and ended.any():
            ends += 1
            for i in np.flatnonzero(ended):
                np.testing.assert_array_equal(lean_infos["final_obs"][i], infos["final_obs"][i])
                for key in ("episode_state_cost", "episode_snap_cost", "termination_reason"):
                    assert lean_infos["final_info"][key][i] == infos["final_info"][key][i]
        ends += int(mode == "NextStep" and ended.any())
    assert ends >= 3
    with pytest.raises(ValueError, match="step_info must be one of"):
        VisoElasticBalanceVectorEnv(2, step_info="some")


@pytest.mark.parametrize("mode", ["SameStep", "NextStep"])
def test_step_info_none_returns_empty_infos_and_in_same_step_mode_the_single_envs_ends(mode):
    actions = _actions(400, 3, seed=4, give_up=[(30, 1)])
    full = VisoElasticBalanceVectorEnv(3, autoreset_mode=mode, **RANDOMISED)
    bare = VisoElasticBalanceVectorEnv(3, autoreset_mode=mode, step_info="none", **RANDOMISED)
    full.reset(seed=8)
    bare.reset(seed=8)
    ends = 0
    for acts in actions:
        a, b = full.step(acts), bare.step(acts)
        for x, y in zip(a[:4], b[:4], strict=True):
            np.testing.assert_array_equal(x, y)
        assert b[4] == {}
        ended = np.flatnonzero(a[2] | a[3])
        if mode == "NextStep":
            assert bare.episode_ends == []
            continue
        assert [end.robot for end in bare.episode_ends] == ended.tolist()
        infos = a[4]
        for end in bare.episode_ends:
            ends += 1
            i = end.robot
            assert end.final_obs.dtype == np.float32 and np.array_equal(end.final_obs, infos["final_obs"][i])
            _assert_info_row(end.final_info, infos["final_info"], i, ("final", i))
            _assert_info_row(end.reset_info, infos, i, ("reset", i))
    assert ends >= 3 or mode == "NextStep"


def test_seeding_an_int_seeds_robot_i_with_seed_plus_i_and_is_deterministic():
    a = VisoElasticBalanceVectorEnv(3, **RANDOMISED)
    b = gym.make_vec(ENV_ID, num_envs=3, vectorization_mode="vector_entry_point", **RANDOMISED)
    obs_a, info_a = a.reset(seed=20)
    obs_b, _ = b.reset(seed=[20, 21, 22])
    single = gym.make(ENV_ID, **RANDOMISED)
    np.testing.assert_array_equal(obs_a, obs_b)
    np.testing.assert_array_equal(obs_a[2], single.reset(seed=22)[0])
    assert a.np_random_seed == (20, 21, 22)
    actions = _actions(80, 3, seed=1)
    for acts in actions:
        ra, rb = a.step(acts), b.step(acts)
        for x, y in zip(ra[:4], rb[:4], strict=True):
            np.testing.assert_array_equal(x, y)
    c = VisoElasticBalanceVectorEnv(3, **RANDOMISED)
    assert not np.array_equal(c.reset(seed=21)[0], obs_a)
    stiffness = info_a["factors"]["stiffness"]
    assert len(set(stiffness.tolist())) == 3  # each robot draws its own factors


def test_reset_mask_disabled_autoreset_and_bad_actions():
    venv = VisoElasticBalanceVectorEnv(
        2, autoreset_mode=AutoresetMode.DISABLED, scenario="soft", episode_duration=0.005
    )
    with pytest.raises(RuntimeError, match="call reset"):
        venv.step(np.zeros((2, 4)))
    venv.reset(seed=0)
    with pytest.raises(ValueError, match=r"actions\[1\] must be finite"):
        venv.step(np.array([[0, 0, 0, 0], [np.nan, 0, 0, 0]]))
    with pytest.raises(ValueError, match=r"shape \(2, 4\)"):
        venv.step(np.zeros((3, 4)))
    with pytest.raises(TypeError, match="real numbers"):
        venv.step(np.zeros((2, 4), dtype=complex))
    for _ in range(4):
        _, _, terminated, truncated, _ = venv.step(np.zeros((2, 4), dtype=np.int64))
        assert not (terminated.any() or truncated.any())
    _, _, _, truncated, infos = venv.step(np.zeros((2, 4)))
    assert truncated.all() and infos["episode_steps"].tolist() == [5, 5]
    with pytest.raises(RuntimeError, match=r"robots \[0, 1\] have no episode"):
        venv.step(np.zeros((2, 4)))
    obs, infos = venv.reset(options={"reset_mask": np.array([False, True])})
    assert infos["_factors"].tolist() == [False, True] and infos["factors"]["_stiffness"].tolist() == [False, True]
    with pytest.raises(RuntimeError, match=r"robots \[0\] have no episode"):
        venv.step(np.zeros((2, 4)))
    with pytest.raises(ValueError, match="option stiffness"):
        venv.reset(options={"stiffness": -1.0})


@pytest.mark.parametrize(
    "as_given",
    [
        lambda a: a.astype(np.float32),  # the compiled copy and check
        lambda a: np.asfortranarray(a.astype(np.float32)),  # not C-contiguous: NumPy's copy
        lambda a: a.astype(np.float16),  # a dtype the compiled copy does not take
        lambda a: a.tolist(),  # not an array: validated, then copied
    ],
    ids=["float32", "fortran-order", "float16", "list"],
)
def test_every_way_of_passing_actions_steps_and_checks_alike(as_given):
    """The compiled action copy (float32/64 C arrays) and NumPy's (the rest) give the same steps and errors."""
    actions = _actions(40, 3, seed=4, give_up=[(7, 1)]).astype(np.float16).astype(np.float64)  # float16-exact
    actions[20:, 2, 3] = np.nan  # robot 1 gives up (an all-NaN row) at step 7; a partial NaN row for robot 2 at 20
    reference = VisoElasticBalanceVectorEnv(3, **RANDOMISED)
    given = VisoElasticBalanceVectorEnv(3, **RANDOMISED)
    ref_obs, _ = reference.reset(seed=2)
    obs, _ = given.reset(seed=2)
    assert np.array_equal(obs, ref_obs)
    for t in range(20):
        ref = reference.step(actions[t])
        mine = given.step(as_given(actions[t]))
        for a, b in zip(ref[:4], mine[:4], strict=True):
            assert np.array_equal(a, b), t
        assert mine[2].tolist() == [False, t == 7, False]
        if t == 8:  # robot 1 was reset into a new episode (its action ignored)
            assert mine[4]["_termination_reason"].tolist() == [True, False, True]
    assert np.array_equal(reference.core.x, given.core.x)
    with pytest.raises(ValueError, match=r"actions\[2\] must be finite .* got \[.*nan\]"):
        given.step(as_given(actions[20]))
    inf = actions[21].copy()
    inf[0, 0] = np.inf
    with pytest.raises(ValueError, match=r"actions\[0\] must be finite .* got \[inf, "):
        given.step(as_given(inf))


def test_the_time_limit_and_robot_attributes():
    venv = gym.make_vec(
        ENV_ID, num_envs=2, vectorization_mode="vector_entry_point", max_episode_steps=3, scenario="stiff"
    )
    venv.reset(seed=0)
    for _ in range(3):
        _, _, terminated, truncated, _ = venv.step(np.zeros((2, 4)))
    assert truncated.all() and not terminated.any()  # TimeLimit's truncation, as gym.make(..., max_episode_steps=3)
    assert [f.scenario for f in venv.get_attr("factors")] == ["stiff", "stiff"]
    assert venv.get_attr("observation_space")[0] == venv.single_observation_space
    venv.set_attr("tag", ["a", "b"])
    assert venv.get_attr("tag") == ("a", "b") and not hasattr(venv, "tag")
    assert venv.call("policy_period") == (1, 1)


def test_rgb_array_frames_per_robot():
    venv = VisoElasticBalanceVectorEnv(2, render_mode="rgb_array", scenario="soft")
    venv.reset(seed=0)
    frames = venv.render()
    single = gym.make(ENV_ID, render_mode="rgb_array", scenario="soft")
    single.reset(seed=1)
    assert len(frames) == 2 and frames[0].shape == (480, 480, 3)
    np.testing.assert_array_equal(frames[1], single.render())
    venv.close()


def test_the_compiled_noisy_observation_is_the_sensor_model():
    rng = np.random.default_rng(0)
    core = RobotBatch(1, noise_probability=1.0, noise_scale_range=(0.5, 2.0))
    for seed in range(5):
        core.reset_robot(0, np.random.default_rng(seed), {})
        for _ in range(rng.integers(1, 30)):
            core.actions[0] = rng.uniform(-0.2, 0.2, 4) - np.array([0, 0.14, 0, 0.14])
            core.run(core.all_robots)
        sensor = SensorModel(
            NoiseParams(scale=core.factors[0].noise_scale), core.model, core.simulator(0).config.stiffness
        )
        x = core.x[0]
        q, v, f, df = x[0:8], x[8:15], x[15:19], x[19:23]
        normals = rng.standard_normal(11)
        obs = np.zeros(23)
        w = core.work[0]
        ek.env_noisy_observation(
            core.model.packed, x, w[ek.W_NOISE : ek.W_NOISE + ek.NOISE_PARAMS_SIZE], normals, w[ek.W_LOG10_ALPHA], obs
        )
        meas = sensor.measure(0.0, q, v, f, df, _Replay(normals))
        expected = np.concatenate(
            [meas.q[4:], meas.q[0:2], [np.arctan2(meas.q[3], meas.q[2])], meas.v, meas.f, meas.df]
        )
        np.testing.assert_array_equal(obs[:22], expected)


class _Replay:
    """A generator stand-in returning given standard normals."""

    def __init__(self, normals):
        self.normals = normals

    def standard_normal(self, n):
        assert n == 11
        return self.normals.copy()


def _assert_same_dict(single: dict, mine: dict, where) -> None:
    """Two per-robot info dicts hold the same keys, types and bits (nested dicts alike)."""
    assert set(mine) == set(single), (where, set(mine) ^ set(single))
    for key, value in single.items():
        if isinstance(value, np.ndarray):
            assert mine[key].dtype == value.dtype and np.array_equal(mine[key], value), (where, key)
        elif isinstance(value, dict):
            _assert_same_dict(value, mine[key], (*where, key))
        else:
            assert type(mine[key]) is type(value) and mine[key] == value, (where, key, value, mine[key])


@pytest.mark.parametrize("step_info", ["ends", "all"])
def test_sb3_adapter_is_n_single_envs_with_same_step_autoreset(step_info):
    """SB3's semantics on the batch: robot i is the single env seeded s + i, reset in its ending step."""
    from agents.sb3_vec_env import SB3VecEnv

    seeds = [11, 12, 13, 14]
    actions = _actions(700, 4, seed=5, give_up=[(9, 2), (61, 0)])
    venv = SB3VecEnv(4, step_info=step_info, **RANDOMISED)
    venv.seed(seeds[0])
    obs = venv.reset()
    singles = [gym.make(ENV_ID, **RANDOMISED) for _ in seeds]
    for i, (env, seed) in enumerate(zip(singles, seeds, strict=True)):
        o, info = env.reset(seed=seed)
        assert np.array_equal(obs[i], o)
        _assert_same_dict(info, venv.reset_infos[i], ("reset", i))
    ends = 0
    for t, acts in enumerate(actions):
        obs, rewards, dones, infos = venv.step(acts)
        assert rewards.dtype == np.float32 and dones.dtype == np.bool_
        for i, env in enumerate(singles):
            o, r, te, tr, info = env.step(acts[i])
            assert rewards[i] == np.float32(r) and dones[i] == (te or tr), (t, i)
            mine = dict(infos[i])
            assert mine.pop("TimeLimit.truncated") == (tr and not te), (t, i)
            if te or tr:
                ends += 1
                assert np.array_equal(mine.pop("terminal_observation"), o), (t, i)
                _assert_same_dict(info, mine, ("final", t, i))
                o, info = env.reset()
                _assert_same_dict(info, venv.reset_infos[i], ("reset", t, i))
            elif step_info == "all":
                _assert_same_dict(info, mine, (t, i))
            else:
                assert mine == {}, (t, i)
            assert np.array_equal(obs[i], o), (t, i)
    assert ends >= 8


@pytest.mark.parametrize("step_info", ["ends", "all"])
def test_sb3_adapter_monitor_is_sb3_vec_monitor_without_the_layer(step_info, tmp_path):
    """monitor=True gives VecMonitor's episode records and monitor.csv rows (all but the clock), and says so."""
    import warnings

    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import VecMonitor

    from agents.sb3_vec_env import SB3VecEnv

    keywords = ("episode_state_cost", "termination_reason")
    mine = SB3VecEnv(
        4, step_info=step_info, monitor=True, monitor_filename=str(tmp_path / "mine"), monitor_info_keywords=keywords,
        **RANDOMISED,
    )  # fmt: skip
    theirs = VecMonitor(SB3VecEnv(4, step_info=step_info, **RANDOMISED), str(tmp_path / "theirs"), keywords)
    assert mine.env_is_wrapped(Monitor) == [True] * 4 and mine.env_is_wrapped(gym.Wrapper) == [True] * 4
    assert theirs.venv.env_is_wrapped(Monitor) == [False] * 4
    for venv in (mine, theirs):
        venv.seed(3)
        venv.reset()
    records = 0
    for t, acts in enumerate(_actions(700, 4, seed=8, give_up=[(30, 1)])):
        _, _, dones, infos = mine.step(acts)
        _, _, their_dones, their_infos = theirs.step(acts)
        assert np.array_equal(dones, their_dones), t
        for i in range(4):
            assert ("episode" in infos[i]) is bool(dones[i]) is ("episode" in their_infos[i]), (t, i)
            if dones[i]:
                records += 1
                ours, ref = dict(infos[i]["episode"]), dict(their_infos[i]["episode"])
                assert 0 <= ours.pop("t") < 60 and ref.pop("t") >= 0
                assert ours == ref and type(ours["r"]) is type(ref["r"]) is np.float32, (t, i)
                assert type(ours["l"]) is type(ref["l"]) is np.int32
    assert records >= 8
    mine.close()
    theirs.close()
    rows = [(tmp_path / f"{name}.monitor.csv").read_text().splitlines() for name in ("mine", "theirs")]
    assert rows[0][1] == rows[1][1] == "r,l,t,episode_state_cost,termination_reason"
    assert len(rows[0]) == len(rows[1]) == records + 2
    without_clock = [[line.split(",")[:2] + line.split(",")[3:] for line in r[2:]] for r in rows]
    assert without_clock[0] == without_clock[1]
    with warnings.catch_warnings(record=True) as caught:  # VecMonitor around it knows it would overwrite the records
        warnings.simplefilter("always")
        VecMonitor(SB3VecEnv(1, monitor=True))
    assert any("already wrapped with a `Monitor`" in str(w.message) for w in caught)


def test_sb3_adapter_refuses_monitor_settings_it_cannot_honour():
    from agents.sb3_vec_env import SB3VecEnv
    from viscobal_env.errors import ConfigError

    with pytest.raises(ConfigError, match="must come with monitor=True, got monitor=False"):
        SB3VecEnv(1, monitor_filename="monitor.csv")
    with pytest.raises(ConfigError, match=r"must be keys of an episode's final info .* \['cost'\]"):
        SB3VecEnv(1, monitor=True, monitor_info_keywords=("episode_state_cost", "cost"))
    with pytest.raises(ConfigError, match=r"final info \['fell'\], got \['episode_steps'\]"):
        SB3VecEnv(1, monitor=True, info_keys=("fell",), monitor_info_keywords=("episode_steps",))
    with pytest.raises(ConfigError, match="monitor must be"):
        SB3VecEnv(1, monitor="yes")


def test_set_randomization_changes_every_robot_of_the_batch_from_its_next_reset():
    """The batch's robots share one randomisation; robot i then draws as the single env with the same change."""
    from agents.sb3_vec_env import SB3VecEnv
    from viscobal_env.errors import ConfigError

    venv = SB3VecEnv(3, step_info="ends", monitor=True, episode_duration=0.003)
    venv.seed(20)
    venv.reset()
    with pytest.raises(ConfigError, match=r"indices must be None or all 3 robots, got \[0, 2\]"):
        venv.env_method("set_randomization", stiffness_range=(0.5, 0.5), indices=[0, 2])
    assert venv.venv.randomization.stiffness_range == (0.01, 1.0)  # refused: nothing changed
    result = venv.env_method("set_randomization", stiffness_range=(0.2, 0.4), noise_probability=1.0)
    assert len(result) == 3 and all(r is venv.venv.randomization for r in result)
    singles = [gym.make(ENV_ID, episode_duration=0.003) for _ in range(3)]
    for i, env in enumerate(singles):
        env.reset(seed=20 + i)
        env.unwrapped.set_randomization(stiffness_range=(0.2, 0.4), noise_probability=1.0)
    for _ in range(3):  # the episodes under way end; every robot starts its next under the new settings
        obs, _, dones, infos = venv.step(np.zeros((3, 4), dtype=np.float32))
    assert dones.all()
    for i, env in enumerate(singles):
        for _ in range(3):
            env.step(np.zeros(4, dtype=np.float32))
        o, info = env.reset()
        assert np.array_equal(obs[i], o)
        assert venv.reset_infos[i]["factors"] == info["factors"] and info["factors"]["noise"]
        assert 0.2 <= info["factors"]["stiffness"] <= 0.4


def test_sb3_adapter_learns_and_normalises():
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

    from agents.sb3_vec_env import SB3VecEnv

    venv = SB3VecEnv(4, scenario="soft", action_mode="torque_offset", episode_duration=0.05)
    venv.seed(7)
    obs = venv.reset()
    assert obs.shape == (4, 23) and venv.reset_infos[2]["factors"]["scenario"] == "soft"
    terminal = 0
    for _ in range(60):
        obs, rewards, dones, infos = venv.step(np.zeros((4, 4), dtype=np.float32))
        assert rewards.dtype == np.float32 and dones.dtype == np.bool_ and len(infos) == 4
        for i in np.flatnonzero(dones):
            terminal += 1
            assert infos[i]["terminal_observation"].shape == (23,) and infos[i]["TimeLimit.truncated"]
            assert infos[i]["episode_steps"] == 50 and "factors" in venv.reset_infos[i]
    assert terminal == 4
    # the seeds are used once, as SB3's VecEnvs do: robot i of seed 7 is the single env of seed 7 + i
    venv.seed(7)
    first = venv.reset()
    single = gym.make(ENV_ID, scenario="soft", action_mode="torque_offset", episode_duration=0.05)
    np.testing.assert_array_equal(first[3], single.reset(seed=10)[0])
    assert venv.get_attr("policy_period") == [1] * 4 and venv.env_is_wrapped(gym.Wrapper) == [False] * 4
    assert [f.scenario for f in venv.get_attr("factors", indices=[0, 1])] == ["soft", "soft"]
    assert venv.env_method("get_wrapper_attr", "policy_period", indices=[0, 2]) == [1, 1]
    venv.set_attr("tag", 5, indices=[1])
    assert venv.get_attr("tag", indices=1) == [5]

    norm = VecNormalize(VecMonitor(venv), norm_reward=True)
    model = PPO("MlpPolicy", norm, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(256)
    assert model.num_timesteps >= 256 and norm.obs_rms.count > 256
    norm.close()


def _threaded_run(threads: int, seeds: list[int], actions: np.ndarray, set_threads: int | None = None) -> list:
    """Every (obs, rewards, terminated, truncated, infos) of a SAME_STEP batch of ``threads`` threads, reset first."""
    venv = VisoElasticBalanceVectorEnv(
        len(seeds), threads=threads, autoreset_mode=AutoresetMode.SAME_STEP, policy_period=3, **RANDOMISED
    )
    if set_threads is not None:  # more threads than numba's pool may have: the kernel's interleaving still holds
        venv.core.threads = set_threads
    records = [venv.reset(seed=seeds)]
    records += [venv.step(acts) for acts in actions]
    return records


def test_threads_step_the_robots_to_the_same_bits_as_one_thread():
    """Robots spread over threads (noise, pushes, falls, time-outs, give-ups, autoresets) match one thread exactly."""
    from viscobal_env import thread_pool

    seeds = [31, 32, 33, 34, 35]
    actions = _actions(240, len(seeds), seed=9, give_up=[(9, 2), (50, 4)])
    one = _threaded_run(1, seeds, actions)
    ended = sum(int((r[2] | r[3]).sum()) for r in one[1:])
    assert ended >= 8, ended  # the window covers episode ends and resets
    assert_identical(_threaded_run(1, seeds, actions, set_threads=3), one)  # robots {0, 3}, {1, 4}, {2}
    if thread_pool.pool_size() >= 2:
        assert_identical(_threaded_run(2, seeds, actions), one)
        assert VisoElasticBalanceVectorEnv(2, threads=2).threads == 2


def test_threads_are_checked_against_the_batch_and_numbas_pool():
    from viscobal_env import thread_pool
    from viscobal_env.errors import ConfigError

    pool = thread_pool.pool_size()
    for bad in (0, 4, True, 1.0):
        message = rf"threads .*at most num_envs = 3 and numba's pool of {pool}.* got {bad!r}"
        with pytest.raises(ConfigError, match=message):
            VisoElasticBalanceVectorEnv(3, threads=bad)
    with pytest.raises(TypeError, match="threads"):
        gym.make(ENV_ID, threads=2)  # a single env has one robot


def _child_steps_threaded(seeds, actions, queue) -> None:
    import warnings

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        records = _threaded_run(2, seeds, actions)
    queue.put((records[-1][0].tobytes(), [str(w.message) for w in caught if w.category is RuntimeWarning]))


def test_a_process_forked_after_the_pool_ran_steps_on_one_thread_instead_of_being_terminated():
    """GNU OpenMP's pool does not survive fork(): numba would terminate the child; the env falls back instead."""
    import multiprocessing

    from viscobal_env import thread_pool

    if thread_pool.pool_size() < 2:
        pytest.skip("numba's pool has one thread on this machine: no threaded step to fork from")
    seeds = [41, 42]
    actions = _actions(30, 2, seed=3)
    parent = _threaded_run(2, seeds, actions)  # this process now uses the pool
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_child_steps_threaded, args=(seeds, actions, queue))
    child.start()
    obs_bytes, warned = queue.get(timeout=120)
    child.join(timeout=60)
    assert child.exitcode == 0
    assert obs_bytes == parent[-1][0].tobytes()
    assert len(warned) == 1 and "forked from process" in warned[0] and "one thread" in warned[0]
