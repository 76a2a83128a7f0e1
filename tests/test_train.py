"""``viscobal train``, the run directory, ``agents.loader`` and rl-zoo3 compatibility (tiny budgets)."""

import copy
import csv
import importlib
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from stable_baselines3.common.logger import configure as configure_logger

import viscobal_env
from viscobal.cli import build_parser, main
from viscobal_env import thread_pool
from viscobal_env.errors import ConfigError

torch.set_num_threads(1)

from agents.loader import LearnedPolicy, load_agent  # noqa: E402  (after the thread setting)
from train.callbacks import EVAL_SEED_BASE, ResidualWarmStart, run_episodes, summarize  # noqa: E402
from train.hyperparameters import ALGORITHMS, load_hyperparams, read_entry, sha256_of, shipped_file  # noqa: E402
from train.residual_vs_base import ZeroResidual  # noqa: E402

ROOT = Path(__file__).parents[1]
EPISODE_STEPS = 200
#: Small PPO: 2 envs x 512 steps per rollout, 2 epochs; short episodes.
TINY_PPO = [
    "--n-envs", "2", "--params", "n_steps=512", "batch_size=256", "n_epochs=2",
    "--env-kwargs", f"max_episode_steps={EPISODE_STEPS}", "--no-progress-bar",
]  # fmt: skip


def _train(out: Path, *extra: str, algo: str = "ppo", timesteps: int = 2048) -> int:
    return main(["train", algo, "--timesteps", str(timesteps), "--out", str(out), *extra])


def _eval_rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "eval.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("train")
    assert _train(out, *TINY_PPO, "--eval-freq", "1024", "--eval-episodes", "2") == 0
    return out / "ppo" / "seed-0"


def test_run_dir_holds_model_statistics_card_and_eval_log(ppo_run):
    for name in ("model.zip", "vecnormalize.pkl", "checkpoints/model_2048_steps.zip",
                 "checkpoints/model_vecnormalize_2048_steps.pkl", "logs/from-0/progress.csv"):  # fmt: skip
        assert (ppo_run / name).is_file(), name
    card = json.loads((ppo_run / "card.json").read_text())
    assert card["algorithm"] == "ppo" and card["sb3_class"] == "PPO" and card["env_id"] == "VisoElasticBalance-v0"
    assert card["env_kwargs"] == {"max_episode_steps": EPISODE_STEPS} and card["seed"] == 0
    assert card["status"] == "complete" and card["total_timesteps"] == 2048 and card["wall_time_s"] > 0
    hp = card["hyperparams"]
    assert hp["shipped"] and hp["sha256"] == sha256_of(shipped_file(ALGORITHMS["ppo"]))
    assert hp["entry"]["n_steps"] == 512 and hp["resolved"]["policy_kwargs"]["log_std_init"] == -1.0
    assert set(card["versions"]) >= {"torch", "stable_baselines3", "gymnasium", "numpy"}
    assert card["command"].startswith("viscobal train ppo --seeds 0 --timesteps 2048 --n-envs 2 ")
    args = build_parser().parse_args(card["argv"][1:])  # the command is one the CLI accepts
    assert args.algo == "ppo" and args.seeds == [0] and args.timesteps == 2048

    rows = _eval_rows(ppo_run)
    assert [r["timesteps"] for r in rows] == [0, 1024, 2048]
    assert all(a["wall_time_s"] <= b["wall_time_s"] for a, b in zip(rows, rows[1:], strict=False))
    for row in rows:
        assert row["mean_state_cost_m"] > 0 and row["mean_snap_cost_m_s4"] > 0
        assert 0.0 <= row["fall_rate"] <= 1.0 and 0 < row["mean_episode_length"] <= EPISODE_STEPS
        assert [e["seed"] for e in row["episodes"]] == [EVAL_SEED_BASE, EVAL_SEED_BASE + 1]  # fixed episodes
        assert row["fall_rate"] == np.mean([e["terminated"] for e in row["episodes"]])
    with (ppo_run / "logs/from-0/monitor.csv").open() as f:  # the batched env's VecMonitor: one file
        header = next(csv.reader([line for line in f if not line.startswith("#")]))
    assert header[-2:] == ["episode_state_cost", "episode_snap_cost"]


def test_loaded_agent_normalises_like_vecnormalize_and_reproduces_the_last_evaluation(ppo_run):
    from stable_baselines3.common.evaluation import evaluate_policy
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    policy = load_agent(ppo_run)
    assert isinstance(policy, LearnedPolicy) and policy.env_id == "VisoElasticBalance-v0"
    assert policy.env_kwargs == {"max_episode_steps": EPISODE_STEPS} and policy.card["seed"] == 0
    env = gym.make(policy.env_id, **policy.env_kwargs)
    obs, _ = env.reset(seed=3)
    reference = VecNormalize.load(str(ppo_run / "vecnormalize.pkl"), DummyVecEnv([lambda: gym.make(policy.env_id)]))
    reference.training, reference.norm_reward = False, False
    np.testing.assert_array_equal(policy.normalizer(obs), reference.normalize_obs(obs))
    assert policy.predict(obs)[0].shape == (4,) and policy.predict(np.stack([obs] * 3))[0].shape == (3, 4)
    with pytest.raises(ValueError, match="shape"):
        policy.predict(obs[:5])

    rewards, lengths = evaluate_policy(policy, env, n_eval_episodes=1, return_episode_rewards=True, warn=False)
    assert len(rewards) == 1 and 0 < lengths[0] <= EPISODE_STEPS
    last = _eval_rows(ppo_run)[-1]  # the learning curve's last point is what load_agent gives
    again = summarize(run_episodes(policy, env, [e["seed"] for e in last["episodes"]]))
    assert again["mean_reward"] == last["mean_reward"] and again["mean_snap_cost_m_s4"] == last["mean_snap_cost_m_s4"]
    checkpoint = load_agent(ppo_run / "checkpoints" / "model_2048_steps.zip")
    np.testing.assert_array_equal(checkpoint.predict(obs)[0], policy.predict(obs)[0])


def test_resume_continues_the_timestep_count(ppo_run, tmp_path, capsys):
    out = tmp_path / "copy"
    shutil.copytree(ppo_run.parents[1], out)
    run_dir = out / "ppo" / "seed-0"
    assert _train(out, "--resume", "--n-envs", "4", "--no-progress-bar", timesteps=3072) == 2
    assert "n_envs = 4 differs from the run's card (2)" in capsys.readouterr().err
    assert _train(out, *TINY_PPO, timesteps=3072) == 2
    assert "already holds a run: pass --resume" in capsys.readouterr().err
    assert _train(out, "--resume", "--eval-episodes", "3", "--no-progress-bar", timesteps=3072) == 2
    assert "eval_episodes = 3 differs from the run's card (2)" in capsys.readouterr().err

    assert _train(out, "--resume", "--no-progress-bar", timesteps=3072) == 0  # the card's settings
    card = json.loads((run_dir / "card.json").read_text())
    assert card["settings"]["eval_freq"] == card["eval"]["freq"] == 1024 and card["eval"]["episodes"] == 2
    assert all(len(row["episodes"]) == 2 for row in _eval_rows(run_dir))
    assert (card["settings"]["checkpoint_freq"], card["vec_env"], card["torch_threads"]) == (500_000, "batched", 1)
    from train.run import RunConfig, auto_env_threads, plan

    threads = auto_env_threads(2)  # 2 robot-ms of physics a step: below MIN_THREADED_ROBOT_MS, one thread
    assert card["env_threads"] == threads == 1
    assert f"--checkpoint-freq 500000 --vec-env batched --torch-threads 1 --env-threads {threads}" in card["command"]
    changed = plan(RunConfig("ppo", 0, out, timesteps=4096, checkpoint_freq=1024, vec_env="dummy", torch_threads=2,
                             resume=True))  # fmt: skip
    assert (changed.checkpoint_freq, changed.vec_env, changed.torch_threads) == (1024, "dummy", 2)  # how, not what
    assert changed.env_threads == 1  # the card's threads are the batched env's
    assert card["total_timesteps"] == 3072 and card["env_kwargs"] == {"max_episode_steps": EPISODE_STEPS}
    assert [(s["start_timesteps"], s["end_timesteps"]) for s in card["segments"]] == [(0, 2048), (2048, 3072)]
    assert card["segments"][1]["from_checkpoint"] == "model_2048_steps.zip"
    assert [r["timesteps"] for r in _eval_rows(run_dir)] == [0, 1024, 2048, 3072]
    assert (run_dir / "checkpoints" / "model_3072_steps.zip").is_file() and (run_dir / "logs" / "from-2048").is_dir()
    assert load_agent(run_dir).model.num_timesteps == 3072
    assert main(["train", "ppo", "--out", str(out), "--resume", "--no-progress-bar"]) == 0  # up to the card's target
    assert "already at 3072 >= 3072 timesteps; nothing to do" in capsys.readouterr().out


def test_env_threads_by_default_share_the_cpus_when_a_step_holds_enough_physics(tmp_path):
    from train.run import MIN_THREADED_ROBOT_MS, RunConfig, auto_env_threads, plan, usable_cpus

    cpus = min(usable_cpus(), thread_pool.pool_size())
    assert auto_env_threads(8) == 1 and auto_env_threads(MIN_THREADED_ROBOT_MS - 1) == 1  # too little to share
    assert auto_env_threads(8, 10) == min(8, cpus) and auto_env_threads(64) == min(64, cpus)
    assert auto_env_threads(8, 10, concurrent_runs=usable_cpus()) == 1  # --jobs as many as CPUs: one each
    shipped = plan(RunConfig("ppo", 0, tmp_path))  # the shipped entry: 8 envs, 10 ms a step
    assert (shipped.n_envs, shipped.env_kwargs["policy_period"]) == (8, 10)
    assert shipped.env_threads == min(8, cpus)
    assert plan(RunConfig("residual-ppo", 0, tmp_path)).env_threads == 1  # a DummyVecEnv


def test_env_threads_by_default_stay_one_on_numbas_slow_workqueue_layer(monkeypatch):
    from numba.core import config as numba_config

    from train.run import auto_env_threads

    def layer(name):
        monkeypatch.setattr(numba_config, "THREADING_LAYER", name)
        thread_pool.fast_layer_available.cache_clear()
        return thread_pool.fast_layer_available()

    def loads(module):
        try:
            importlib.import_module(module)
        except ImportError:
            return False
        return True

    omp, tbb = loads("numba.np.ufunc.omppool"), loads("numba.np.ufunc.tbbpool")
    try:
        assert layer("workqueue") is False and auto_env_threads(8, 10) == 1
        assert layer("omp") is omp and layer("tbb") is tbb and layer("forksafe") is tbb
        assert layer("threadsafe") is layer("default") is (omp or tbb)
    finally:
        monkeypatch.undo()
        thread_pool.fast_layer_available.cache_clear()


def test_resume_of_a_card_without_recorded_evaluation_settings_takes_those_in_effect(ppo_run, tmp_path):
    from train.run import RunConfig, plan

    out = tmp_path / "copy"
    shutil.copytree(ppo_run.parents[1], out)
    card_path = out / "ppo" / "seed-0" / "card.json"
    card = json.loads(card_path.read_text())  # as written before eval_* and deploy_* were settings
    card["settings"] = {k: v for k, v in card["settings"].items() if not k.startswith(("eval_", "deploy_"))}
    card_path.write_text(json.dumps(card))
    resumed = plan(RunConfig("ppo", 0, out, timesteps=4096, resume=True))
    assert (resumed.eval_freq, resumed.eval_episodes, resumed.deployment) == (1024, 2, None)
    assert resumed.eval_overrides == {}
    with pytest.raises(ConfigError, match=r"eval_freq = 512 differs from the run's card \(1024\)"):
        plan(RunConfig("ppo", 0, out, timesteps=4096, eval_freq=512, resume=True))


@pytest.mark.parametrize(
    ("algo", "args", "message"),
    [
        ("ppo", ["--deploy-alpha", "0.01"], "deploy_alpha must be left out: the validated deployment applies to"),
        ("residual-ppo", ["--eval-episodes", "1", "--deploy-validation-episodes", "1"], "with eval_episodes 1"),
        ("residual-ppo", ["--deploy-alpha", "1.5"], "deploy_alpha must be in (0, 1) (the return interval's"),
        ("residual-ppo", ["--eval-episodes", "10", "--deploy-validation-episodes", "10"],
         "deploy_validation_episodes must be in [1, 9] (of the 10 evaluation episodes"),
    ],
)  # fmt: skip
def test_the_deployment_settings_are_checked_before_training(tmp_path, capsys, algo, args, message):
    assert _train(tmp_path, *args, algo=algo) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / algo).exists()


def test_same_seed_same_run_other_seed_other_run(ppo_run, tmp_path):
    args = [*TINY_PPO, "--eval-freq", "1024", "--eval-episodes", "2"]
    assert _train(tmp_path, *args) == 0 and _train(tmp_path, *args, "--seeds", "1") == 0
    same, other = tmp_path / "ppo" / "seed-0", tmp_path / "ppo" / "seed-1"

    def monitor(run_dir):  # episode return and length of every training episode (not its wall time)
        lines = (run_dir / "logs/from-0/monitor.csv").read_text().splitlines()[2:]
        return [line.split(",")[:2] for line in lines]

    assert monitor(same) == monitor(ppo_run) != monitor(other)
    strip = [{k: v for k, v in row.items() if k != "wall_time_s"} for row in _eval_rows(ppo_run)]
    assert [{k: v for k, v in row.items() if k != "wall_time_s"} for row in _eval_rows(same)] == strip
    obs, _ = gym.make("VisoElasticBalance-v0").reset(seed=0)
    first = load_agent(ppo_run).predict(obs)[0]
    np.testing.assert_array_equal(load_agent(same).predict(obs)[0], first)
    assert not np.array_equal(load_agent(other).predict(obs)[0], first)


def test_batched_env_trains_as_a_dummy_vec_env_of_single_envs(ppo_run, tmp_path):
    """The default vectorisation (the batched env) is a speed-up, not another experiment."""
    assert json.loads((ppo_run / "card.json").read_text())["vec_env"] == "batched"
    args = [*TINY_PPO, "--eval-freq", "1024", "--eval-episodes", "2", "--vec-env", "dummy"]
    assert _train(tmp_path, *args) == 0
    dummy = tmp_path / "ppo" / "seed-0"
    assert json.loads((dummy / "card.json").read_text())["vec_env"] == "dummy"
    strip = [{k: v for k, v in row.items() if k != "wall_time_s"} for row in _eval_rows(ppo_run)]
    assert [{k: v for k, v in row.items() if k != "wall_time_s"} for row in _eval_rows(dummy)] == strip
    batched_params = load_agent(ppo_run).model.policy.state_dict()
    for name, value in load_agent(dummy).model.policy.state_dict().items():
        torch.testing.assert_close(value, batched_params[name], rtol=0, atol=0)  # same process, same ops
    if thread_pool.pool_size() >= 2:  # and on threads: the same again
        threaded = tmp_path / "threaded"
        assert _train(threaded, *args[:-2], "--env-threads", "2") == 0
        run_dir = threaded / "ppo" / "seed-0"
        assert json.loads((run_dir / "card.json").read_text())["env_threads"] == 2
        assert [{k: v for k, v in row.items() if k != "wall_time_s"} for row in _eval_rows(run_dir)] == strip
        for name, value in load_agent(run_dir).model.policy.state_dict().items():
            torch.testing.assert_close(value, batched_params[name], rtol=0, atol=0)


def test_residual_ppo_smoke(tmp_path):
    warm_start = 'callback=[{"train.callbacks.ResidualWarmStart": {"critic_only_steps": 1024}}]'
    args = [*TINY_PPO, "--params", "n_epochs=1", warm_start, "--eval-freq", "0", "--eval-episodes", "1"]
    assert _train(tmp_path, *args, algo="residual-ppo", timesteps=1024) == 0
    run_dir = tmp_path / "residual-ppo" / "seed-0"
    policy = load_agent(run_dir)
    assert policy.env_id == viscobal_env.RESIDUAL_ENV_ID and policy.card["total_timesteps"] == 1024
    assert policy.card["hyperparams"]["entry"]["callback"] == json.loads(warm_start.partition("=")[2])
    rows = _eval_rows(run_dir)
    assert [r["timesteps"] for r in rows] == [0, 1024] and rows[0]["mean_snap_cost_m_s4"] > 0
    # zeroed head, actor frozen throughout: both evaluations are the base controller's, bit for bit
    assert rows[1]["episodes"] == rows[0]["episodes"]
    base = run_episodes(ZeroResidual(), gym.make(viscobal_env.RESIDUAL_ENV_ID, **policy.env_kwargs), [EVAL_SEED_BASE])
    assert rows[0]["episodes"][0]["return"] == base[0]["return"]


def test_eval_env_kwargs_evaluate_in_another_setting_and_stay_with_the_run(ppo_run, tmp_path, capsys):
    """``--eval-env-kwargs`` replaces keys of the training env in the evaluation env only, and is recorded."""
    short = 50  # evaluation episodes of 50 steps, training ones of EPISODE_STEPS
    args = [*TINY_PPO, "--eval-env-kwargs", f"max_episode_steps={short}", "--eval-freq", "1024", "--eval-episodes", "2"]
    assert _train(tmp_path, *args) == 0
    run_dir = tmp_path / "ppo" / "seed-0"
    card = json.loads((run_dir / "card.json").read_text())
    assert card["env_kwargs"] == {"max_episode_steps": EPISODE_STEPS}
    assert card["eval"]["env_kwargs"] == {"max_episode_steps": short}
    assert card["settings"]["eval_env_kwargs"] == {"max_episode_steps": short}
    assert "--eval-env-kwargs" in card["argv"]
    rows = _eval_rows(run_dir)
    assert all(e["length"] == short and not e["terminated"] for row in rows for e in row["episodes"])

    # the training itself is the run without the option: same training episodes, same policy
    def episodes(run):  # return and length of every training episode
        return [line.split(",")[:2] for line in (run / "logs/from-0/monitor.csv").read_text().splitlines()[2:]]

    assert episodes(run_dir) == episodes(ppo_run) != []
    obs, _ = gym.make("VisoElasticBalance-v0").reset(seed=0)
    np.testing.assert_array_equal(load_agent(run_dir).predict(obs)[0], load_agent(ppo_run).predict(obs)[0])
    assert _train(tmp_path, "--resume", "--eval-env-kwargs", "max_episode_steps=60", "--no-progress-bar") == 2
    assert "eval_env_kwargs = {'max_episode_steps': 60} differs from the run's card" in capsys.readouterr().err
    assert _train(tmp_path / "bad", *TINY_PPO, "--eval-env-kwargs", "stiffness_range=[2,1]") == 2
    assert "--eval-env-kwargs: " in capsys.readouterr().err and not (tmp_path / "bad" / "ppo").exists()


@pytest.mark.parametrize("value", ["inf", "nan", "1e400", "2.5", "0", "ten"])
def test_train_rejects_a_timestep_count_that_is_not_a_whole_number_before_running(tmp_path, capsys, value):
    with pytest.raises(SystemExit) as exc:
        main(["train", "ppo", "--timesteps", value, "--out", str(tmp_path)])
    assert exc.value.code == 2
    assert f"argument --timesteps: must be an integer >= 1, got '{value}'" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def _pendulum_ppo(seed: int = 0):
    from stable_baselines3 import PPO

    return PPO("MlpPolicy", gym.make("Pendulum-v1"), n_steps=64, batch_size=32, n_epochs=2, seed=seed,
               device="cpu", policy_kwargs={"net_arch": {"pi": [16], "vf": [16]}})  # fmt: skip


def _actor_and_critic(model) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    policy = model.policy
    actor = [*policy.mlp_extractor.policy_net.parameters(), *policy.action_net.parameters(), policy.log_std]
    critic = [*policy.mlp_extractor.value_net.parameters(), *policy.value_net.parameters()]
    return [p.detach().clone() for p in actor], [p.detach().clone() for p in critic]


def test_residual_warm_start_zeroes_the_mean_action_and_trains_the_critic_alone_first():
    model = _pendulum_ppo()
    actor_before, critic_before = _actor_and_critic(model)
    model.learn(128, callback=ResidualWarmStart(critic_only_steps=128))  # two updates, both critic-only
    actor, critic = _actor_and_critic(model)
    assert all(torch.equal(p, torch.zeros_like(p)) for p in actor[2:4])  # the action head
    assert all(
        torch.equal(a, b) for a, b in zip(actor_before[:2] + actor_before[4:], actor[:2] + actor[4:], strict=True)
    )
    assert not all(torch.equal(a, b) for a, b in zip(critic_before, critic, strict=True))
    observation, _ = gym.make("Pendulum-v1").reset(seed=1)
    assert model.predict(observation, deterministic=True)[0].tolist() == [0.0]
    # a continued run is not zeroed again, and past the critic-only steps the actor learns
    model.learn(64, callback=ResidualWarmStart(critic_only_steps=128), reset_num_timesteps=False)
    assert not all(torch.equal(a, b) for a, b in zip(actor, _actor_and_critic(model)[0], strict=True))
    assert all(p.requires_grad for p in model.policy.parameters())


def test_residual_warm_start_actor_warmup_is_the_actor_learning_rate_times_the_ramp():
    """One optimizer step at ramp s = 1/4 equals torch's Adam with the actor's lr times 1/4."""
    model = _pendulum_ppo()
    warm_start = ResidualWarmStart(critic_only_steps=1000, actor_warmup_steps=4000, zero_action_head=False)
    model.set_logger(configure_logger(None, []))
    warm_start.init_callback(model)
    warm_start.on_training_start(locals(), globals())
    # as after a learn() that raised; two ramps would move the actor by s^2 = 1/16 of Adam's step
    warm_start.on_training_start(locals(), globals())
    model.num_timesteps = 2000  # s = (2000 - 1000) / 4000
    warm_start.on_rollout_end()
    assert warm_start.actor_step_scale() == 0.25
    policy = model.policy
    twin = copy.deepcopy(policy)
    actor_ids = {id(p) for p in warm_start._actor}
    pairs = list(zip(policy.parameters(), twin.parameters(), strict=True))
    lr = policy.optimizer.param_groups[0]["lr"]
    reference = torch.optim.Adam(
        [{"params": [t for p, t in pairs if id(p) in actor_ids], "lr": lr / 4},
         {"params": [t for p, t in pairs if id(p) not in actor_ids], "lr": lr}],
        eps=policy.optimizer.defaults["eps"],
    )  # fmt: skip
    observations = torch.as_tensor(np.random.default_rng(0).normal(size=(32, 3)), dtype=torch.float32)
    actions = torch.as_tensor(np.random.default_rng(1).normal(size=(32, 1)), dtype=torch.float32)
    before = [p.detach().clone() for p, _ in pairs]
    for net, optimizer in ((policy, policy.optimizer), (twin, reference)):
        optimizer.zero_grad()
        values, log_prob, _ = net.evaluate_actions(observations, actions)
        (values.square().mean() - log_prob.mean()).backward()
        optimizer.step()
    for (p, t), b in zip(pairs, before, strict=True):
        assert not torch.equal(p, b)  # every tensor moved (actor by a quarter of Adam's step)
        # the two paths round differently by ~1 ulp; a missing ramp would be off by 3/4 of Adam's step (~2e-4)
        _assert_within_ulps(p, t, 4)
    # after training the hooks are gone: the next step is plain Adam's (a left-over ramp would make the actor's 1/4)
    warm_start.on_training_end()
    twin.load_state_dict(policy.state_dict())
    plain = torch.optim.Adam(twin.parameters(), lr=lr, eps=policy.optimizer.defaults["eps"])
    plain.load_state_dict(copy.deepcopy(policy.optimizer.state_dict()))  # its moments, not shared
    for net, optimizer in ((policy, policy.optimizer), (twin, plain)):
        optimizer.zero_grad()
        values, log_prob, _ = net.evaluate_actions(observations, actions)
        (values.square().mean() - log_prob.mean()).backward()
        optimizer.step()
    for p, t in zip(policy.parameters(), twin.parameters(), strict=True):
        _assert_within_ulps(p, t, 4)


def _assert_within_ulps(p: torch.Tensor, t: torch.Tensor, ulps: int) -> None:
    ulp = torch.finfo(torch.float32).eps * max(1.0, t.abs().max().item())
    torch.testing.assert_close(p.detach(), t.detach(), rtol=0, atol=ulps * ulp)


def test_callback_key_builds_fresh_callbacks_and_names_bad_ones():
    given = {"callback": [{"train.callbacks.ResidualWarmStart": {"critic_only_steps": 1e5}}]}
    hp = load_hyperparams(ALGORITHMS["residual-ppo"], overrides=given)
    first, second = hp.make_callbacks()[0], hp.make_callbacks()[0]
    assert isinstance(first, ResidualWarmStart) and first is not second and first.critic_only_steps == 100_000
    assert "callback" not in hp.model_kwargs and hp.entry["callback"] == given["callback"]
    for callback, message in (
        ("train.callbacks.EVAL_SEED_BASE", "is not a stable_baselines3 BaseCallback class"),
        ({"train.callbacks.ResidualWarmStart": {"steps": 1}}, "callback ResidualWarmStart does not take {'steps': 1}"),
        ({"train.callbacks.ResidualWarmStart": {"critic_only_steps": -1}}, "critic_only_steps must be an integer >= 0"),
        (
            {"train.callbacks.ResidualWarmStart": {"actor_warmup_steps": 0.5}},
            "actor_warmup_steps must be an integer >= 0",
        ),
        ({"train.callbacks.ResidualWarmStart": {"actor_warmup_steps": float("inf")}}, "got inf"),
        ("train.callbacks.NoSuchCallback", "callback 'train.callbacks.NoSuchCallback' cannot be imported"),
        (
            {"train.callbacks.RandomizationSchedule": {"schedule": [[0, {}], [0, {}]]}},
            "with increasing timesteps, got 0 after 0",
        ),
    ):
        with pytest.raises(ConfigError, match=re.escape(message)):
            load_hyperparams(ALGORITHMS["residual-ppo"], overrides={"callback": callback})


def test_randomization_schedule_changes_the_training_envs_at_its_step_counts():
    """A curriculum: each entry applies to the episodes drawn once its step count is reached."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback

    from agents.sb3_vec_env import SB3VecEnv
    from train.callbacks import RandomizationSchedule

    venv = SB3VecEnv(2, step_info="ends", monitor=True, episode_duration=0.02)  # 20-step episodes
    venv.seed(0)
    schedule = RandomizationSchedule(
        [[0, {"stiffness_range": [0.5, 0.5]}], [256, {"stiffness_range": [0.2, 0.2], "noise_probability": 1.0}]]
    )
    started = []  # (total steps after the env step that reset the robot, its new episode's factors)

    class Starts(BaseCallback):
        def _on_step(self) -> bool:
            for i in np.flatnonzero(self.locals["dones"]):
                started.append((self.num_timesteps, venv.reset_infos[i]["factors"]))
            return True

    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(512, callback=[schedule, Starts()])
    assert schedule.stage == 2 and venv.venv.randomization.stiffness_range == (0.2, 0.2)
    assert len(started) >= 20 and {steps - venv.num_envs >= 256 for steps, _ in started} == {False, True}
    for steps, factors in started:  # an entry applies after the step that reached its count
        late = steps - venv.num_envs >= 256
        assert factors["stiffness"] == pytest.approx(0.2 if late else 0.5, rel=1e-15) and factors["noise"] is late
    # every entry is checked before the first step, against the training env's randomisation
    bad = RandomizationSchedule([[0, {"noise_probability": 0.5}], [64, {"stiffness_range": [0.5, 500]}]])
    fresh = PPO("MlpPolicy", SB3VecEnv(2, episode_duration=0.02), n_steps=64, batch_size=64, device="cpu")
    with pytest.raises(ConfigError, match=r"schedule\[1\] \(at 64 steps\): stiffness_range must be"):
        fresh.learn(128, callback=bad)
    assert fresh.num_timesteps == 0 and fresh.env.get_attr("randomization")[0].noise_probability == 0.0
    for given, message in [
        ([], "schedule must be a list of [timesteps, {set_randomization arguments}] pairs"),
        ([[0, {}], [0, {}]], "with increasing timesteps, got 0 after 0"),
        ([[-5, {}]], "schedule[0] timesteps must be an integer >= 0 (environment steps), got -5"),
        ([[10, "stiff"]], "schedule[0] must be [timesteps, {...}], got [10, 'stiff']"),
    ]:
        with pytest.raises(ConfigError, match=re.escape(message)):
            RandomizationSchedule(given)


def test_sac_checkpoints_keep_the_newest_replay_buffer_and_resume(tmp_path):
    args = ["--params", "learning_starts=100", "buffer_size=2000", "train_freq=64", "gradient_steps=2",
            "--env-kwargs", f"max_episode_steps={EPISODE_STEPS}", "--checkpoint-freq", "128",
            "--eval-freq", "0", "--eval-episodes", "1", "--no-progress-bar"]  # fmt: skip
    seed = ["--seeds", "3"]  # env seeds 3 * 2**32 + ..., beyond 32 bits
    assert _train(tmp_path, *args, *seed, algo="sac", timesteps=256) == 0
    assert _train(tmp_path, "--resume", "--no-progress-bar", *seed, algo="sac", timesteps=384) == 0
    checkpoints = tmp_path / "sac" / "seed-3" / "checkpoints"
    assert [p.name for p in checkpoints.glob("model_replay_buffer_*")] == ["model_replay_buffer_384_steps.pkl"]
    policy = load_agent(checkpoints.parent)
    assert policy.card["sb3_class"] == "SAC" and policy.model.num_timesteps == 384
    assert policy.model.replay_buffer.size() == 0  # inference only: no 2000-transition buffer


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--env-kwargs", "stiffness_range=[0.1,"], "--env-kwargs stiffness_range: '[0.1,' is not a JSON value"),
        (["--env-kwargs", "coulomb=published"], "write strings in JSON quotes"),
        (["--env-kwargs", "{bad json"], "--env-kwargs: '{bad json' is not a JSON object"),
        (["--env-kwargs", "no_such_option=1"], "does not take these arguments"),
        (["--env-kwargs", "stiffness_range=[2,1]"], "stiffness_range"),
        (["--params", "no_such_param=1"], "is not an argument of PPO"),
        (["--params", 'learning_rate="fast"'], "learning_rate must be a number or 'lin_<number>'"),
        (["--seeds", "1", "1"], "--seeds lists a seed twice"),
        (["--env-threads", "3"], "env_threads must be in [1, "),  # at most --n-envs 2
        (["--vec-env", "dummy", "--env-threads", "2"], "env_threads must be 1 with vec_env 'dummy'"),
        (
            ["--params", 'callback=[{"train.callbacks.RandomizationSchedule": {"schedule": [[0, {"coulomb": 1}]]}}]'],
            "RandomizationSchedule schedule[0] (at 0 steps): coulomb must be one of",
        ),
    ],
)
def test_bad_options_fail_before_training(tmp_path, capsys, argv, message):
    assert _train(tmp_path, *argv, "--no-progress-bar") == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "ppo").exists()


def test_unwritable_out_and_syntax_errors_fail_at_parse_time(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    assert _train(blocker / "sub") == 2
    assert "--out must be a directory viscobal can write" in capsys.readouterr().err
    for argv, message in (
        (["train", "dqn"], "invalid choice: 'dqn'"),
        (["train", "ppo", "--timesteps", "0"], "argument --timesteps: must be an integer >= 1, got '0'"),
        (["train", "ppo", "--hyperparams", str(tmp_path / "none.yml")], "no such file"),
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2 and message in capsys.readouterr().err


def test_hyperparameter_files_key_both_spellings_and_resolve_like_the_zoo():
    ppo, sac = shipped_file(ALGORITHMS["ppo"]), shipped_file(ALGORITHMS["sac"])
    assert ppo.is_file() and sac.is_file() and ppo.parent == ROOT / "train" / "hyperparams"
    for path, ids in (
        (ppo, ("VisoElasticBalance-v0", "VisoElasticBalanceResidual-v0")),
        (sac, ("VisoElasticBalance-v0",)),
    ):
        for env_id in ids:
            assert read_entry(path, env_id) == read_entry(path, env_id.replace("Viso", "Visco"))
    residual = load_hyperparams(ALGORITHMS["residual-ppo"])
    assert residual.model_kwargs["policy_kwargs"] == {
        "log_std_init": -2,
        "net_arch": {"pi": [256, 256], "vf": [256, 256]},
    }
    assert residual.model_kwargs["learning_rate"](0.5) == pytest.approx(1.5e-5)  # lin_3e-5 at half-way
    assert residual.env_kwargs["residual_scale"] == 0.05
    assert "gate_com_error" not in residual.env_kwargs  # tried, not shipped (the file's comments)
    assert residual.model_kwargs["gamma"] == 0.99 and "use_sde" not in residual.model_kwargs
    soft = load_hyperparams(ALGORITHMS["sac"])
    assert soft.normalize == {"norm_obs": True, "norm_reward": False, "gamma": 0.99} and soft.n_envs == 1
    assert soft.env_kwargs["action_mode"] == "joint_targets" and soft.env_kwargs["policy_period"] == 10
    assert soft.monitor_kwargs == {"info_keywords": ("episode_state_cost", "episode_snap_cost")}


def test_rl_zoo3_trains_and_enjoys_with_the_shipped_file(tmp_path):
    pytest.importorskip(
        "rl_zoo3", reason='rl_zoo3 is not installed (it is part of the test extra: pip install -e ".[test]")'
    )
    common = ["--algo", "ppo", "--env", "VisoElasticBalance-v0", "--gym-packages", "viscobal_env", "--num-threads", "1"]
    conf = str(shipped_file(ALGORITHMS["ppo"]))
    train = [sys.executable, "-m", "rl_zoo3.train", *common, "--conf-file", conf, "-n", "2048", "--eval-freq", "-1"]
    done = subprocess.run([*train, "-f", "logs"], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert (tmp_path / "logs/ppo/VisoElasticBalance-v0_1/VisoElasticBalance-v0/vecnormalize.pkl").is_file()
    enjoy = [sys.executable, "-m", "rl_zoo3.enjoy", *common, "-f", "logs/", "--no-render", "-n", "200"]
    done = subprocess.run(enjoy, cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "Loading running average" in done.stdout


def test_kwargs_option_merges_json_objects_and_key_value_tokens():
    import argparse

    from train.arguments import KwargsAction

    parser = argparse.ArgumentParser()
    parser.add_argument("--env-kwargs", nargs="+", action=KwargsAction, default=None)
    args = parser.parse_args(["--env-kwargs", '{"residual_scale": 0.2, "policy_period": 5}', "policy_period=10"])
    assert args.env_kwargs == {"residual_scale": 0.2, "policy_period": 10}  # later keys win
    assert parser.parse_args([]).env_kwargs is None


def test_sigterm_of_a_parallel_run_stops_its_children_with_a_checkpoint(tmp_path):
    """``kill`` of ``viscobal train --jobs 2`` reaches its children as Ctrl-C would: no run is left training.

    Started with SIGINT ignored, as a shell's background job is (and as CI ran it): the children
    must stop on what the parent passes on, not on an inherited SIGINT handler.
    """
    import signal
    import time

    import psutil

    err = tmp_path / "stderr"
    argv = ["train", "ppo", "--seeds", "0", "1", "--jobs", "2", "--timesteps", "1000000", *TINY_PPO]
    argv += ["--eval-freq", "0", "--eval-episodes", "1", "--out", str(tmp_path)]
    with err.open("w") as stderr:
        proc = subprocess.Popen(
            [sys.executable, "-m", "viscobal.cli", *argv],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=stderr,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
        )  # fmt: skip
    parent, deadline = psutil.Process(proc.pid), time.monotonic() + 180
    runs = [tmp_path / "ppo" / f"seed-{seed}" for seed in (0, 1)]

    def training(run):  # a first rollout logged: learn() has started its callbacks
        progress = run / "logs/from-0/progress.csv"
        return progress.is_file() and len(progress.read_text().splitlines()) >= 2

    while len(parent.children()) < 2 or not all(training(run) for run in runs):
        assert proc.poll() is None and time.monotonic() < deadline, err.read_text()
        time.sleep(0.1)
    children = parent.children()
    proc.terminate()
    assert proc.wait(timeout=120) == 128 + signal.SIGTERM
    _, alive = psutil.wait_procs(children, timeout=10)
    for process in alive:
        process.kill()
    assert not alive, f"runs {[p.pid for p in alive]} outlived their parent"
    assert "viscobal train: stopped by SIGTERM" in err.read_text()
    for run in runs:
        card = json.loads((run / "card.json").read_text())
        assert card["status"] == "interrupted" and card["total_timesteps"] < 1000000
        assert list((run / "checkpoints").glob("model_*_steps.zip"))
