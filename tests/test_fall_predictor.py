"""The residual gate's fall predictor: its fit (against a Newton solve), its file, and the gate it drives."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agents.fall_predictor import FRAME_SIZE, PREDICTOR_DIR, FallPredictor, stacked
from viscobal_env.errors import ConfigError

ZERO = np.zeros(4, dtype=np.float32)


def _constant_predictor(tmp_path, fall: bool, e_on: float = 0.0, policy_period: int = 10) -> str:
    """A predictor file whose decision is always ``fall`` (zero weights, bias +-1, threshold 0)."""
    size = 10 * FRAME_SIZE
    predictor = FallPredictor(10, 3, policy_period, e_on, np.zeros(size), np.ones(size), np.zeros(size),
                              1.0 if fall else -1.0, 0.0)  # fmt: skip
    path = tmp_path / f"always-{'fall' if fall else 'recover'}.json"
    path.write_text(json.dumps(predictor.to_dict()))
    return str(path)


def test_stacked_frames_are_newest_first_and_start_at_the_first_frame():
    frames = [np.full(FRAME_SIZE, float(k)) for k in range(5)]
    features = stacked(frames, 3, 2).reshape(3, FRAME_SIZE)
    assert features[:, 0].tolist() == [4.0, 2.0, 0.0]
    features = stacked(frames[:2], 3, 2).reshape(3, FRAME_SIZE)
    assert features[:, 0].tolist() == [1.0, 0.0, 0.0]  # before the first frame: the first frame


def test_logistic_fit_matches_a_newton_solve():
    """train.fall_predictor.fit_logistic (L-BFGS) against Newton's method on the same objective."""
    from train.fall_predictor import fit_logistic

    rng = np.random.default_rng(3)
    x = rng.standard_normal((400, 6))
    y = (x @ np.array([1.0, -2.0, 0.5, 0.0, 0.0, 0.3]) + 0.4 + rng.standard_normal(400) > 1.0).astype(float)
    l2 = 1e-2
    w, b = fit_logistic(x, y, l2)
    s = np.where(y > 0, 0.5 / y.mean(), 0.5 / (1 - y.mean()))
    a = np.hstack([x, np.ones((400, 1))])
    theta = np.zeros(7)
    penalty = np.diag([2 * l2] * 6 + [0.0])
    for _ in range(30):  # Newton on mean s (log(1 + e^z) - y z) + l2 |w|^2
        p = 1 / (1 + np.exp(-a @ theta))
        grad = a.T @ (s * (p - y)) / 400 + penalty @ theta
        hess = (a * (s * p * (1 - p))[:, None]).T @ a / 400 + penalty
        theta -= np.linalg.solve(hess, grad)
    # both minimise a strictly convex objective; L-BFGS stops at a gradient of ~1e-5
    np.testing.assert_allclose(np.append(w, b), theta, atol=1e-4)
    with pytest.raises(ValueError, match="both outcomes"):
        fit_logistic(x, np.ones(400), l2)


def test_fit_keeps_every_recovery_below_the_threshold():
    from train.fall_predictor import FRAMES, fit

    rng = np.random.default_rng(0)
    rows = [{"seed": k, "fell": bool(k % 3), "coulomb": "off", "features": rng.standard_normal(FRAMES * FRAME_SIZE)
             + (0.3 if k % 3 else 0.0)} for k in range(150)]  # fmt: skip
    predictor = fit(rows, 0.035, 10, {"note": "synthetic"})
    x = np.array([r["features"] for r in rows])
    stood = np.array([not r["fell"] for r in rows])
    logits = predictor.logit(x)
    assert logits[stood].max() <= predictor.threshold
    training = predictor.training
    assert training["recoveries"] == 50 and training["falls"] == 100 and training["note"] == "synthetic"
    assert training["falls_flagged"] == int(np.sum(logits[~stood] > predictor.threshold))
    assert 0.5 < training["cross_validation"]["auc"] <= 1.0
    assert training["recovery_seeds"] == [k for k in range(150) if k % 3 == 0]


def test_predictor_files_round_trip_and_are_checked(tmp_path):
    path = _constant_predictor(tmp_path, fall=True)
    predictor = FallPredictor.load(path)
    assert predictor.predicts_fall([np.zeros(FRAME_SIZE)]) == (True, 1.0)
    assert FallPredictor(**{k: v for k, v in predictor.to_dict().items()}).to_dict() == predictor.to_dict()
    with pytest.raises(ConfigError, match=r"must name a shipped predictor \[.*'tsid-adm-hard'.*got 'no-such'"):
        FallPredictor.load("no-such")
    data = predictor.to_dict()
    with pytest.raises(ConfigError, match=r"fall predictor scale must be 270 positive finite numbers"):
        FallPredictor(**{**data, "scale": [0.0] * 270})
    with pytest.raises(ConfigError, match=r"fall predictor weights must be 270 finite numbers, got shape \(3,\)"):
        FallPredictor(**{**data, "weights": [1.0, 2.0, 3.0]})
    with pytest.raises(ConfigError, match=r"fall predictor frames must be an integer >= 1, got 0"):
        FallPredictor(**{**data, "frames": 0})
    del data["threshold"]
    (tmp_path / "broken.json").write_text(json.dumps(data))
    with pytest.raises(ConfigError, match=r"lacks \['threshold'\]"):
        FallPredictor.load(str(tmp_path / "broken.json"))


def test_the_residual_env_checks_its_predictor_against_its_gate(tmp_path):
    from agents.residual import VisoElasticBalanceResidualEnv

    path = _constant_predictor(tmp_path, fall=True, e_on=0.035)
    with pytest.raises(ConfigError, match=r"gate_predictor must come with gate_com_error .*got gate_predictor"):
        VisoElasticBalanceResidualEnv(gate_predictor=path)
    with pytest.raises(ConfigError, match=r"e_on must be the CoM error gate_predictor .* \(0.035 m\), got 0.02 m"):
        VisoElasticBalanceResidualEnv(gate_com_error=(0.02, 0.07), gate_predictor=path)
    with pytest.raises(ConfigError, match=r"policy_period must be the one .* \(10 control steps\), got 5"):
        VisoElasticBalanceResidualEnv(gate_com_error=(0.035, 0.07), gate_predictor=path, policy_period=5)


def _base_and_gated(tmp_path, fall: bool):
    """The base alone and the gate of test_env's open-gate test (0 to 1 mm) with a constant predictor, reset alike."""
    from agents.residual import VisoElasticBalanceResidualEnv

    base = VisoElasticBalanceResidualEnv(residual_scale=0.05)
    gated = VisoElasticBalanceResidualEnv(residual_scale=0.05, gate_com_error=(0.0, 0.001),
                                          gate_predictor=_constant_predictor(tmp_path, fall=fall))  # fmt: skip
    base.reset(seed=3, options={"scenario": "soft"})
    _, info = gated.reset(seed=3, options={"scenario": "soft"})
    return base, gated, info


def test_a_predicted_recovery_keeps_the_gate_shut_for_the_whole_episode(tmp_path):
    """A predictor that always foresees a recovery: the gate never opens."""
    base, gated, info = _base_and_gated(tmp_path, fall=False)
    assert info["gate_predictor"].endswith("always-recover.json")
    for _ in range(50):
        obs_b, reward_b, *_ = base.step(ZERO)
        obs_g, reward_g, _, _, info = gated.step(np.full(4, 0.1, dtype=np.float32))
        assert np.array_equal(obs_b, obs_g) and reward_b == reward_g
    assert info["gate_decision"] == {"time": pytest.approx(0.01), "logit": -1.0, "fall_predicted": False}
    assert info["residual_gate_max"] == 0.0


def test_a_predicted_fall_opens_the_gate_from_the_next_policy_step(tmp_path):
    base, gated, _ = _base_and_gated(tmp_path, fall=True)
    obs_b, *_ = base.step(ZERO)
    obs_g, _, _, _, info = gated.step(np.full(4, 0.1, dtype=np.float32))
    assert np.array_equal(obs_b, obs_g) and info["residual_gate"] == 0.0  # shut until the decision
    assert info["gate_decision"]["fall_predicted"] and info["gate_decision"]["time"] == pytest.approx(0.01)
    for _ in range(20):
        obs_b, *_ = base.step(ZERO)
        obs_g, _, _, _, info = gated.step(np.full(4, 0.1, dtype=np.float32))
    assert info["residual_gate_max"] == 1.0 and not np.array_equal(obs_b, obs_g)


def test_an_open_gate_with_a_zero_residual_is_the_base_bit_for_bit(tmp_path):
    """What docs/residual.md section 5 relies on: the gated env stepped with zero is the base alone."""
    base, gated, _ = _base_and_gated(tmp_path, fall=True)
    for _ in range(100):
        obs_b, reward_b, *_ = base.step(ZERO)
        obs_g, reward_g, _, _, info = gated.step(ZERO)
        assert np.array_equal(obs_b, obs_g) and reward_b == reward_g
    assert info["residual_gate_max"] == 1.0  # the gate did open


def test_the_wrapper_decides_on_the_features_the_predictor_was_fitted_on():
    """train.fall_predictor.decisions and the gated env compute the same logit at the same moment."""
    from agents.residual import VisoElasticBalanceResidualEnv
    from train.fall_predictor import decisions

    predictor = FallPredictor.load("tsid-adm-hard")
    kwargs = predictor.training["env_kwargs"]
    seed = predictor.training["flagged_fall_seeds"][0]
    (row,) = decisions(kwargs, [seed], predictor.e_on)
    env = VisoElasticBalanceResidualEnv(**{**kwargs, "gate_predictor": "tsid-adm-hard"})
    env.reset(seed=seed)
    info = {"gate_decision": None}
    while info["gate_decision"] is None:
        _, _, ended, _, info = env.step(ZERO)
        assert not ended
    assert info["gate_decision"]["time"] == pytest.approx(row["decision_s"])
    assert info["gate_decision"]["logit"] == pytest.approx(float(predictor.logit(row["features"])), rel=1e-12)
    assert row["fell"] and info["gate_decision"]["fall_predicted"]


def test_the_shipped_predictor_leaves_a_recovery_of_its_data_to_the_base():
    """A recovery seed of the predictor's data: with a large constant residual the episode is still the base's."""
    from agents.residual import VisoElasticBalanceResidualEnv

    predictor = FallPredictor.load("tsid-adm-hard")
    training = predictor.training
    assert training["recoveries"] == len(training["recovery_seeds"]) > 100
    assert training["falls_flagged"] == len(training["flagged_fall_seeds"]) > 0
    kwargs = training["env_kwargs"]
    seed = training["recovery_seeds"][0]
    runs = []
    for gate_predictor, residual in ((None, ZERO), ("tsid-adm-hard", np.full(4, 0.5, dtype=np.float32))):
        env = VisoElasticBalanceResidualEnv(**{**kwargs, "gate_predictor": gate_predictor})
        obs, _ = env.reset(seed=seed)
        trajectory, ended = [obs], False
        while not ended:
            obs, reward, terminated, truncated, info = env.step(residual)
            trajectory.append(np.append(obs, reward))
            ended = terminated or truncated
        runs.append((np.array(trajectory[1:]), terminated, info))
    (base, base_fell, _), (gated, gated_fell, info) = runs
    assert not base_fell and not gated_fell
    assert np.array_equal(base, gated)
    assert info["gate_decision"]["fall_predicted"] is False and info["residual_gate_max"] == 0.0


@pytest.mark.parametrize("name", sorted(p.stem for p in PREDICTOR_DIR.glob("*.json")))
def test_the_sensitivity_document_counts_the_predictor_decisions_of_its_episodes(name):
    """docs/residual.md section 5: a flagged fall and a recovery of a shipped predictor's data, counted as such.

    Each shipped file's recorded decisions reproduce (every file of ``PREDICTOR_DIR``): its first
    flagged fall is flagged again and its first recovery (its data's) is left to the base.
    """
    from train.residual_sensitivity import _predictor_lines, gate_signals

    training = FallPredictor.load(name).training
    seeds = [training["flagged_fall_seeds"][0], training["recovery_seeds"][0]]
    gates = gate_signals(training["env_kwargs"], name, seeds)
    fall, recovery = gates["episodes"]
    assert fall["fell"] and fall["decision"]["fall_predicted"]
    assert not recovery["fell"] and not recovery["decision"]["fall_predicted"]
    assert 0.0 < fall["decision"]["time"] < fall["duration_s"]
    lines = _predictor_lines(gates)
    assert "| base fell | 1 | 1 | 0 |" in lines and "| base recovered | 1 | 0 | 1 |" in lines


def test_episode_records_carry_the_decision_and_the_comparison_counts_it(tmp_path):
    from agents.residual import VisoElasticBalanceResidualEnv
    from train.callbacks import run_episodes
    from train.residual_vs_base import ZeroResidual, _decisions

    env = VisoElasticBalanceResidualEnv(residual_scale=0.05, gate_com_error=(0.0, 0.001), episode_duration=0.2,
                                        gate_predictor=_constant_predictor(tmp_path, fall=False))  # fmt: skip
    (episode,) = run_episodes(ZeroResidual(), env, [3])
    assert episode["gate_decision"] == {"time": pytest.approx(0.01), "logit": -1.0, "fall_predicted": False}
    assert run_episodes(ZeroResidual(), VisoElasticBalanceResidualEnv(episode_duration=0.05), [3])[0][
        "gate_decision"
    ] is None  # fmt: skip
    base = [{"terminated": t} for t in (True, False, True, False, True)]
    decisions = [None, {"fall_predicted": True}, {"fall_predicted": True}, {"fall_predicted": False},
                 {"fall_predicted": False}]  # fmt: skip
    mine = [{"gate_decision": d} for d in decisions]
    assert _decisions(base, mine) == {
        "gate_decisions": 4, "predicted_falls": 2, "predicted_falls_where_base_stood": 1,
        "predicted_recoveries_where_base_fell": 1,
    }  # fmt: skip
    assert _decisions(base, [{"gate_decision": None}] * 5) == {}


def test_check_counts_what_a_predictor_flags_on_fresh_decisions(tmp_path):
    from train.fall_predictor import check

    predictor = FallPredictor.load(_constant_predictor(tmp_path, fall=True))
    rows = [{"seed": k, "fell": k != 2, "features": np.zeros(10 * FRAME_SIZE)} for k in range(4)]
    assert check(predictor, rows) == {"decisions": 4, "falls": 3, "recoveries": 1, "falls_flagged": 3,
                                      "recoveries_flagged": 1, "recovery_seeds_flagged": [2]}  # fmt: skip


@pytest.mark.parametrize(
    ("flag", "value"), [("--jobs", "0"), ("--episodes", "-5"), ("--episodes", "two"), ("--jobs", "inf")]
)
def test_the_fit_command_rejects_bad_counts_before_running(tmp_path, capsys, flag, value):
    from train.fall_predictor import main

    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "p.json"), flag, value])
    assert exc.value.code == 2
    assert f"argument {flag}: must be an integer >= 1, got '{value}'" in capsys.readouterr().err
    assert not (tmp_path / "p.json").exists()


def test_the_fit_command_rejects_bad_env_kwargs_before_running(tmp_path, capsys):
    from train.fall_predictor import main

    with pytest.raises(SystemExit) as exc:
        main([str(tmp_path / "p.json"), "--env-kwargs", "residual_scale=0.2", "gate_com_error=[0.035,"])
    assert exc.value.code == 2
    assert "--env-kwargs gate_com_error: '[0.035,' is not a JSON value" in capsys.readouterr().err
    assert not (tmp_path / "p.json").exists()
