"""``train.validated_deployment``: the rule on made-up evaluations, and a tiny residual run through it."""

import json
import shutil

import gymnasium as gym
import numpy as np
import pytest
import torch

import viscobal_env
from viscobal.cli import main

torch.set_num_threads(1)

from agents.loader import load_agent  # noqa: E402  (after the thread setting)
from train import validated_deployment as vd  # noqa: E402


def _episode(seed, ret, fell=False, state=0.002, snap=50.0):
    return {"seed": seed, "return": ret, "length": 600, "terminated": fell, "state_cost_m": state,
            "snap_cost_m_s4": snap, "residual_gate_max": 0.0, "gate_decision": None}  # fmt: skip


def _base(n=8):
    # episodes 0, 1 stand, the rest fall
    return [_episode(k, 1000.0 + k, fell=k >= 2) for k in range(n)]


def _shifted(base, deltas, **changes):
    out = [dict(e, **{"return": e["return"] + d}) for e, d in zip(base, deltas, strict=True)]
    for k, change in changes.items():
        out[int(k[1:])].update(change)
    return out


def test_judge_accepts_only_a_sure_improvement_that_adds_no_fall_and_raises_no_cost():
    base = _base()
    better = _shifted(base, [5.0] * 8)
    assert vd.judge(base, better)["accepted"]
    assert vd.judge(base, better)["return_difference"]["low"] > 0
    assert not vd.judge(base, base)["accepted"]  # the base itself: no improvement to be sure of
    mixed = _shifted(base, [5.0, -4.0, 6.0, -5.0, 4.0, -6.0, 5.0, -5.0])
    assert not vd.judge(base, mixed)["accepted"]  # interval straddles 0
    fell = _shifted(base, [50.0] * 8, e1={"terminated": True})
    assert vd.judge(base, fell)["falls_where_base_stood"] == 1 and not vd.judge(base, fell)["accepted"]
    snap = _shifted(base, [50.0] * 8, e0={"snap_cost_m_s4": 50.5})
    assert vd.judge(base, snap)["higher_cost_where_both_stood"] == 1 and not vd.judge(base, snap)["accepted"]


def test_too_few_episodes_that_differ_from_the_base_leave_no_evidence():
    """A gated residual differs from its base in few episodes; below ~4 of them the lower end is exactly 0."""
    base = [_episode(k, 1000.0, fell=True) for k in range(50)]
    three = _shifted(base, [100.0] * 3 + [0.0] * 47)
    assert vd.judge(base, three)["return_difference"]["low"] == 0.0 and not vd.judge(base, three)["accepted"]
    eight = _shifted(base, [100.0] * 8 + [0.0] * 42)
    assert vd.judge(base, eight)["return_difference"]["low"] > 0.0 and vd.judge(base, eight)["accepted"]


def test_a_stricter_alpha_asks_for_more_evidence():
    base = _base()
    marginal = _shifted(base, [3.0, 3.0, 3.0, 3.0, -1.0, 0.0, 0.0, 0.0])
    assert vd.judge(base, marginal)["accepted"]
    assert not vd.judge(base, marginal, alpha=0.05 / 20)["accepted"]  # Bonferroni over 20 evaluations
    low_95 = vd.judge(base, marginal)["return_difference"]["low"]
    assert vd.judge(base, marginal, alpha=0.05 / 20)["return_difference"]["low"] < low_95


def test_the_deployed_policy_is_the_last_accepted_checkpoint_and_the_base_until_one_is():
    base = _base(8)  # validation: episodes 0-3, test: 4-7
    rows = [
        {"timesteps": 0, "episodes": base},  # the untrained residual: the base exactly, refused
        {"timesteps": 10, "episodes": _shifted(base, [-3.0, 2.0, 1.0, 0.0, 9.0, 9.0, 9.0, 9.0])},  # refused
        {"timesteps": 20, "episodes": _shifted(base, [4.0, 5.0, 6.0, 5.0, -1.0, 2.0, 2.0, 2.0])},  # accepted
        {"timesteps": 30, "episodes": _shifted(base, [-9.0, 1.0, 1.0, 1.0, -50.0, -50.0, 1.0, 1.0])},  # refused
    ]
    out = vd.deployment(rows, base, validation_episodes=4)
    assert [e["validation"]["accepted"] for e in out["evaluations"]] == [False, False, True, False]
    assert [e["deployed_timesteps"] for e in out["evaluations"]] == [None, None, 20, 20]
    assert out["finally_deployed_timesteps"] == 20 and out["base_test"]["mean_reward"] == pytest.approx(1005.5)
    deployed = [e["deployed_test"] for e in out["evaluations"]]
    assert [d["mean_reward"] - 1005.5 for d in deployed] == pytest.approx([0.0, 0.0, 1.25, 1.25])
    assert deployed[3]["episodes_with_lower_return"] == 1  # the accepted checkpoint's one worse test episode
    assert out["deployed_never_below_base"] and not out["deployed_never_below_base_episode_by_episode"]
    assert not out["candidate_never_below_base"]  # the latest checkpoint at 30 is below on the test episodes
    with pytest.raises(ValueError, match=r"validation_episodes must be in \[1, 7\] .*got 8"):
        vd.deployment(rows, base, validation_episodes=8)
    with pytest.raises(ValueError, match="other episodes than the base's"):
        vd.deployment([{"timesteps": 0, "episodes": base[::-1]}], base, validation_episodes=4)


def test_a_tiny_residual_run_through_the_rule_and_an_exported_checkpoint_that_loads(tmp_path, capsys):
    warm_start = 'callback=[{"train.callbacks.ResidualWarmStart": {"critic_only_steps": 1024}}]'
    assert main([
        "train", "residual-ppo", "--timesteps", "1024", "--out", str(tmp_path), "--n-envs", "2",
        "--params", "n_steps=512", "batch_size=256", "n_epochs=1", warm_start,
        "--env-kwargs", "max_episode_steps=30", "--eval-env-kwargs", "max_episode_steps=40",
        "--eval-freq", "1024", "--checkpoint-freq", "1024",
        "--eval-episodes", "4", "--no-progress-bar",
    ]) == 0  # fmt: skip
    run_dir = tmp_path / "residual-ppo" / "seed-0"
    out = vd.analyse([run_dir], validation_episodes=2)[str(run_dir)]
    # actor frozen throughout: every evaluation is the base's, no candidate can be sure to improve on it
    assert [e["validation"]["accepted"] for e in out["evaluations"]] == [False, False]
    assert out["finally_deployed_timesteps"] is None and out["deployed_never_below_base_episode_by_episode"]
    assert vd.export({str(run_dir): out}, tmp_path / "deployed") == []
    assert "no checkpoint was accepted" in capsys.readouterr().out

    as_if = {str(run_dir): {**out, "finally_deployed_timesteps": 1024}}
    (target,) = vd.export(as_if, tmp_path / "deployed")
    card = json.loads((target / "card.json").read_text())
    assert card["validated_deployment"]["checkpoint_timesteps"] == 1024
    # deployed where it was validated: the evaluation env's settings, the training env's kept in the record
    assert card["env_kwargs"] == {"max_episode_steps": 40} == load_agent(target).env_kwargs
    assert card["validated_deployment"]["training_env_kwargs"] == {"max_episode_steps": 30}
    assert card["env_id"] == viscobal_env.RESIDUAL_ENV_ID
    obs, _ = gym.make(viscobal_env.RESIDUAL_ENV_ID, max_episode_steps=40).reset(seed=3)
    checkpoint = load_agent(run_dir / "checkpoints" / "model_1024_steps.zip")
    np.testing.assert_array_equal(load_agent(target).predict(obs)[0], checkpoint.predict(obs)[0])
    shutil.rmtree(target)
    shutil.rmtree(run_dir / "checkpoints")  # the last evaluation's policy is the final model too
    (target,) = vd.export(as_if, tmp_path / "deployed")
    np.testing.assert_array_equal(load_agent(target).predict(obs)[0], checkpoint.predict(obs)[0])
    with pytest.raises(FileNotFoundError, match="--checkpoint-freq equal to --eval-freq"):
        vd.export({str(run_dir): {**out, "finally_deployed_timesteps": 512}}, tmp_path / "none")

    groups = vd.write_curves({str(run_dir): out}, tmp_path / "curves")
    rows = [json.loads(line) for line in (groups["deployed"][0] / "eval.jsonl").read_text().splitlines()]
    assert [r["timesteps"] for r in rows] == [0, 1024] and rows[0]["mean_reward"] == out["base_test"]["mean_reward"]


def _deployment_log(run_dir):
    return [json.loads(line) for line in (run_dir / vd.DEPLOYMENT_LOG).read_text().splitlines()]


def test_the_rule_applied_during_training_gives_the_analysis_made_afterwards(tmp_path):
    assert main([
        "train", "residual-ppo", "--timesteps", "2048", "--out", str(tmp_path), "--n-envs", "2",
        "--params", "n_steps=512", "batch_size=256", "n_epochs=1", "--env-kwargs", "max_episode_steps=30",
        "--eval-freq", "1024", "--checkpoint-freq", "0", "--eval-episodes", "6", "--no-progress-bar",
        "--deploy-validation-episodes", "3", "--deploy-alpha", "0.2",
    ]) == 0  # fmt: skip
    run_dir = tmp_path / "residual-ppo" / "seed-0"
    card = json.loads((run_dir / "card.json").read_text())
    assert card["deployment"]["validation_episodes"] == 3 and card["deployment"]["test_episodes"] == 3
    assert card["deployment"]["alpha"] == card["settings"]["deploy_alpha"] == 0.2
    assert "--deploy-alpha 0.2 --deploy-validation-episodes 3" in card["command"]
    lines = _deployment_log(run_dir)
    out = vd.analyse([run_dir])[str(run_dir)]  # the rule as the run applied it, from its card
    assert (out["alpha"], out["validation_episodes"]) == (0.2, 3)
    assert [line["timesteps"] for line in lines] == [e["timesteps"] for e in out["evaluations"]] == [0, 1024, 2048]
    for line, e in zip(lines, out["evaluations"], strict=True):
        assert line["validation"] == e["validation"] and e["validation"]["return_difference"]["n"] == 3
        assert line["deployed_timesteps"] == e["deployed_timesteps"] and line["deployed_test"] == e["deployed_test"]


def test_an_accepted_evaluation_is_checkpointed_deployed_and_kept_across_resume(tmp_path, monkeypatch, capsys):
    real_judge, calls = vd.judge, []

    def second_call_accepted(base, candidate, alpha=0.05):  # the actor is frozen: force one acceptance
        calls.append(1)
        return {**real_judge(base, candidate, alpha), "accepted": len(calls) == 2}

    monkeypatch.setattr(vd, "judge", second_call_accepted)
    warm_start = 'callback=[{"train.callbacks.ResidualWarmStart": {"critic_only_steps": 100000}}]'
    train = [
        "train", "residual-ppo", "--out", str(tmp_path), "--n-envs", "2",
        "--params", "n_steps=512", "batch_size=256", "n_epochs=1", warm_start,
        "--env-kwargs", "max_episode_steps=30", "--eval-env-kwargs", "max_episode_steps=40",
        "--eval-freq", "1024", "--checkpoint-freq", "0", "--eval-episodes", "4", "--no-progress-bar",
    ]  # fmt: skip
    assert main([*train, "--timesteps", "2048"]) == 0
    run_dir = tmp_path / "residual-ppo" / "seed-0"
    lines = _deployment_log(run_dir)
    assert [line["validation"]["accepted"] for line in lines] == [False, True, False]
    assert [line["deployed_timesteps"] for line in lines] == [None, 1024, 1024]
    assert "deployed: the policy of 1024 steps" in capsys.readouterr().out
    checkpoint = run_dir / "checkpoints" / "model_1024_steps.zip"  # written for the acceptance (no frequency)
    deployed = run_dir / vd.DEPLOYED
    card = json.loads((deployed / "card.json").read_text())
    assert card["validated_deployment"]["checkpoint_timesteps"] == 1024
    assert card["env_kwargs"] == {"max_episode_steps": 40}  # validated in the evaluation env
    obs, _ = gym.make(viscobal_env.RESIDUAL_ENV_ID, max_episode_steps=40).reset(seed=3)
    np.testing.assert_array_equal(load_agent(deployed).predict(obs)[0], load_agent(checkpoint).predict(obs)[0])

    assert main([*train, "--timesteps", "3072", "--resume"]) == 0  # from the 2048 checkpoint: one more evaluation
    assert [line["deployed_timesteps"] for line in _deployment_log(run_dir)] == [None, 1024, 1024, 1024]
    assert json.loads((deployed / "card.json").read_text())["validated_deployment"]["checkpoint_timesteps"] == 1024

    rows = [json.loads(line) for line in (run_dir / "eval.jsonl").read_text().splitlines()]
    tracker = vd.DeploymentTracker(run_dir, make_env=None, n_episodes=4, save_checkpoint=None)
    shutil.rmtree(deployed)
    tracker.start(rows)  # a deployed/ out of step with the log is brought back from the checkpoint
    assert json.loads((deployed / "card.json").read_text())["validated_deployment"]["checkpoint_timesteps"] == 1024
    tracker.start(rows[:1])  # a run restarted before the acceptance: its line and the policy go
    assert len(_deployment_log(run_dir)) == 1 and not deployed.exists()
    with pytest.raises(ValueError, match="n_episodes must be >= 2"):
        vd.DeploymentTracker(run_dir, make_env=None, n_episodes=1, save_checkpoint=None)
