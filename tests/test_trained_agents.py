"""The agents shipped in agents/trained load on a fresh clone and act like their cards say."""

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import viscobal_env  # noqa: F401  (registers the ids)
from agents.loader import load_agent
from eval.agent_episode import evaluation_env_kwargs

TRAINED = Path(__file__).parents[1] / "agents" / "trained"
RUNS = sorted(p.parent for p in TRAINED.glob("*/seed-*/model.zip"))
PPO_RUNS = [run for run in RUNS if run.parent.name == "ppo"]
#: Algorithms whose shipped agents hold the CoM within 1 cm on medium ground; SAC's stand but
#: drift 0.1-0.8 m (README, "Learned agents"), beyond the paper's 7 cm stability bound.
PRECISE = ("ppo", "residual-ppo", "residual-ppo-gated")


def test_every_shipped_agent_has_a_card_and_its_curve():
    assert len(RUNS) >= 3
    for run in RUNS:
        agent = load_agent(run)
        assert agent.card["status"] == "complete" and agent.card["command"].startswith("viscobal train ")
        assert (run / "eval.jsonl").read_text().count("\n") >= 2


@pytest.mark.parametrize("run", RUNS, ids=lambda p: f"{p.parent.name}-{p.name}")
def test_a_shipped_agent_stands_a_short_episode_on_medium_ground(run):
    agent = load_agent(run)
    # the agent's action settings without its training distribution, which the scenario replaces
    env = gym.make(agent.env_id, scenario="medium", episode_duration=1.0, **evaluation_env_kwargs(agent.env_kwargs))
    obs, _ = env.reset(seed=0)
    while True:
        action, _ = agent.predict(obs, deterministic=True)
        assert action.shape == (4,) and np.all(np.isfinite(action))
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    assert truncated and not terminated, info["termination_reason"]
    if run.parent.name in PRECISE:
        assert info["episode_state_cost"] < 0.01


@pytest.mark.parametrize("run", PPO_RUNS, ids=lambda p: f"{p.parent.name}-{p.name}")
def test_a_shipped_ppo_agent_stands_six_seconds_on_medium_ground_in_most_episodes(run):
    """Issue 12's bar for PPO from scratch: >= 80 % of evaluation episodes stand the full 6 s."""
    agent = load_agent(run)
    env = gym.make(agent.env_id, scenario="medium", **evaluation_env_kwargs(agent.env_kwargs))
    standing = 0
    for episode in range(20):
        obs, _ = env.reset(seed=1000 + episode)
        while True:
            obs, _, terminated, truncated, _ = env.step(agent.predict(obs, deterministic=True)[0])
            if terminated or truncated:
                break
        standing += truncated and not terminated
    assert standing >= 16, f"{standing}/20 episodes stood 6 s"


RESIDUAL_RUNS = [run for run in RUNS if run.parent.name == "residual-ppo"]


@pytest.mark.parametrize("run", RESIDUAL_RUNS, ids=lambda p: p.name)
def test_the_shipped_residual_breaks_its_base_on_stiff_ground(run):
    """README's negative result: TSID-Adm (#5 on stiff ground) stands; with the residual it falls."""
    from eval.agent_episode import run_agent_episode
    from train.residual_vs_base import ZeroResidual
    from viscobal_env.scenarios import SCENARIOS

    agent = load_agent(run)
    base = ZeroResidual()
    base.env_id, base.env_kwargs = agent.env_id, agent.env_kwargs
    assert run_agent_episode(base, SCENARIOS["stiff"], seed=0, duration=1.0).outcome == "completed"
    episode = run_agent_episode(agent, SCENARIOS["stiff"], seed=0, duration=1.0)
    assert episode.outcome == "fell" and episode.duration < 0.7  # 0.38-0.58 s


def test_residual_vs_base_compares_on_the_same_episodes(tmp_path):
    from train.residual_vs_base import compare, plot_curves

    out = compare(RESIDUAL_RUNS[:1], 2)
    assert out["episodes"] == 2 and set(out["base"]) == {"falls", "mean_return", "mean_state_cost_m",
                                                         "median_snap_cost_m_s4"}  # fmt: skip
    mine = out[str(RESIDUAL_RUNS[0])]
    assert 0 <= mine["falls_where_base_stood"] <= 2 and 0 <= mine["episodes_with_lower_return"] <= 2
    counts = ("falls_where_base_stood", "episodes_with_lower_return", "higher_state_cost_where_both_stood",
              "higher_snap_cost_where_both_stood")  # fmt: skip
    assert mine["never_worse"] is (sum(mine[key] for key in counts) == 0) is (mine["worse_episodes"] == [])
    worse_returns = [e for e in mine["worse_episodes"] if "lower return" in e["why"]]
    assert len(worse_returns) == mine["episodes_with_lower_return"]
    assert all(e["agent"]["return"] < e["base"]["return"] for e in worse_returns)
    assert mine["paired"]["return_difference"]["n"] == 2
    curve = mine["learning_curve"]
    rows = (RESIDUAL_RUNS[0] / "eval.jsonl").read_text().splitlines()
    assert [c["timesteps"] for c in curve["evaluations"]] == [json.loads(r)["timesteps"] for r in rows]
    assert curve["base_evaluation"]["fall_rate"] == curve["base_fall_rate"]
    assert curve["base_evaluation"]["mean_reward"] == curve["base_mean_return"]
    assert plot_curves(RESIDUAL_RUNS[:1], out, tmp_path / "curves.png").stat().st_size > 10_000
    assert curve["curve_never_below_base"] is all(
        c["fall_rate"] <= curve["base_fall_rate"] and c["mean_return"] >= curve["base_mean_return"]
        for c in curve["evaluations"]
    )
    low, high = curve["base_rounding_range"]["mean_return"]
    assert low <= curve["base_mean_return"] <= high
    assert curve["curve_never_below_base_beyond_rounding"] >= curve["curve_never_below_base"]
    assert all(
        c["episodes_with_lower_return_beyond_rounding"] <= c["episodes_with_lower_return"] for c in curve["evaluations"]
    )
    spread = out["base_rounding_spread"]
    assert spread["twin_residuals"] == [1e-9, -1e-9] and 0 <= spread["outcome_differs"] <= 2
    # the rounding envelope only widens the base: every episode worse beyond it is worse than the base alone
    strict = {e["seed"]: set(e["why"]) for e in mine["worse_episodes"]}
    beyond = mine["beyond_rounding"]
    assert all(set(e["why"]) <= strict.get(e["seed"], set()) for e in beyond["worse_episodes"])
    assert beyond["never_worse"] is (beyond["worse_episodes"] == [])
    assert all(beyond[key] <= mine[key] for key in counts)


def test_residual_vs_base_extends_a_comparison_from_a_first_episode(capsys):
    from train.residual_vs_base import episode_seeds, main

    assert episode_seeds(3)[1:] == episode_seeds(2, first_episode=1)  # 100 then 200 more = the first 300
    run = str(RESIDUAL_RUNS[0])
    for argv, message in [
        (["2", run, "--first-episode", "-1"], "argument --first-episode: must be an integer >= 0, got '-1'"),
        (["2", run, "--first-episode", "1.5"], "argument --first-episode: must be an integer >= 0, got '1.5'"),
        (["2", run, "--first-episode"], "argument --first-episode: expected one argument"),
        (["inf", run], "argument episodes: must be an integer >= 1, got 'inf'"),
        (["2", run, "--env-kwargs", "gate_predictor=tsid-adm-hard"], "is not a JSON value"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            main(argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


TRIALS = Path(__file__).parents[1] / "agents" / "trials"
#: The gated residuals: the shipped ones (agents/trained/README.md) and the trial before them.
GATED_RUNS = sorted(p.parent for p in TRAINED.glob("residual-ppo-gated/seed-*/model.zip")) + sorted(
    p.parent for p in TRIALS.glob("gated-residual-hard/seed-*/model.zip")
)


def test_the_gated_residual_agents_are_shipped():
    assert len([run for run in GATED_RUNS if run.parent.name == "residual-ppo-gated"]) == 3


@pytest.mark.parametrize("run", GATED_RUNS, ids=lambda p: f"{p.parent.name}-{p.name}")
def test_the_gated_residual_is_its_base_bit_for_bit_where_the_base_is_comfortable(run):
    """agents/trained/README.md: on the paper's stiff ground (where the ungated residual topples
    TSID-Adm) the base's CoM error stays below the gate's 35 mm, so the agent's episode is the
    base's exactly."""
    from eval.agent_episode import run_agent_episode
    from train.residual_vs_base import ZeroResidual
    from viscobal_env.scenarios import SCENARIOS

    agent = load_agent(run)
    assert agent.env_kwargs["gate_com_error"] == [0.035, 0.07]
    base = ZeroResidual()
    base.env_id, base.env_kwargs = agent.env_id, agent.env_kwargs
    for scenario in ("stiff", "medium"):
        alone = run_agent_episode(base, SCENARIOS[scenario], seed=0, duration=1.0)
        gated = run_agent_episode(agent, SCENARIOS[scenario], seed=0, duration=1.0)
        assert alone.outcome == gated.outcome == "completed"
        assert (gated.state_cost, gated.snap_cost) == (alone.state_cost, alone.snap_cost)


def test_every_shipped_agent_file_is_package_data():
    """A non-editable install carries the agents that ``viscobal reproduce --agents`` scores, and the predictors."""
    import tomllib

    from agents.fall_predictor import PREDICTOR_DIR

    root = Path(__file__).parents[1]
    globs = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["agents"]
    packaged = {path for pattern in globs for path in (root / "agents").glob(pattern)}
    predictors = set(PREDICTOR_DIR.glob("*.json"))
    shipped = {path for path in TRAINED.rglob("*") if path.is_file()} | predictors
    assert predictors and shipped and shipped == packaged


def test_the_rounding_envelope_forgives_what_a_twin_of_the_base_also_does():
    from train.residual_vs_base import FELL, HIGHER_SNAP, HIGHER_STATE, LOWER_RETURN, _worse, envelope

    def episode(ret, fell=False, state=0.010, snap=100.0):
        return {"return": ret, "terminated": fell, "state_cost_m": state, "snap_cost_m_s4": snap}

    base, twin_up, twin_down = episode(500.0), episode(500.4, snap=102.0), episode(499.5, state=0.011)
    alone, envelope_ = envelope([base]), envelope([base, twin_up, twin_down])
    assert envelope_ == {"return_low": 499.5, "all_stood": True, "state_cost_high": 0.011, "snap_cost_high": 102.0}
    agent = episode(499.8, state=0.0105, snap=101.0)  # below the base, within what its twins do
    assert _worse(alone, agent) == [LOWER_RETURN, HIGHER_STATE, HIGHER_SNAP] and _worse(envelope_, agent) == []
    assert _worse(envelope_, episode(499.0, snap=103.0)) == [LOWER_RETURN, HIGHER_SNAP]
    assert _worse(envelope_, episode(200.0, fell=True)) == [FELL, LOWER_RETURN]
    twin_falls = envelope([base, episode(300.0, fell=True)])  # a fall a rounding twin also has is not counted
    assert twin_falls["all_stood"] is False and _worse(twin_falls, episode(400.0, fell=True)) == []


def test_paired_interval_brackets_the_mean_and_flags_only_a_consistent_difference():
    from train.residual_vs_base import paired, paired_interval

    rng = np.random.default_rng(5)
    noise = rng.normal(0.0, 1.0, 200)
    centred, shifted = paired_interval(noise - noise.mean()), paired_interval(noise - noise.mean() - 1.0)
    assert centred["low"] < 0.0 < centred["high"] and shifted["high"] < 0.0
    assert centred["high"] - centred["low"] == pytest.approx(2 * 1.96 / np.sqrt(200), rel=0.15)  # ~ 2 z sigma/sqrt(n)
    assert paired_interval([]) == {"n": 0, "mean": None, "low": None, "high": None}

    def episode(ret, fell, state=0.01, snap=100.0):
        return {"return": ret, "terminated": fell, "state_cost_m": state, "snap_cost_m_s4": snap}

    base = [episode(100.0 + k, False) for k in range(20)]
    smoother = [episode(100.0 + k, False, snap=90.0 + (k % 3)) for k in range(20)]  # same return, less snap
    verdict = paired(list(zip(base, smoother, strict=True)))
    assert verdict["worse_beyond_noise"] == [] and verdict["snap_cost_ratio_where_both_stood"]["high"] < 1.0
    rougher = [episode(99.0 + k, False, snap=110.0 + (k % 3)) for k in range(20)]
    assert paired(list(zip(base, rougher, strict=True)))["worse_beyond_noise"] == ["return", "snap_cost"]
