"""The ``viscobal`` command line and the compiled-kernel cache."""

import json
import subprocess
import sys

import numpy as np

from viscobal.bench import run_suite
from viscobal.bench_stats import paired_ratio
from viscobal.cli import main


def test_simulate_writes_trajectory_and_plot(tmp_path, capsys):
    assert main(["simulate", "--stiffness", "stiff", "--duration", "0.5", "--out", str(tmp_path)]) == 0
    data = np.load(tmp_path / "trajectory.npz")
    assert data["t"].shape == (501,) and data["tau"].shape == (500, 4)
    assert data["com"].shape == (501, 2) and np.all(np.isfinite(data["f"]))
    meta = json.loads(str(data["metadata"]))
    assert meta["outcome"] == "completed" and meta["sim_config"]["stiffness_multiplier"] == 1.0
    assert (tmp_path / "trajectory.png").stat().st_size > 10_000
    assert "completed after 0.500 s" in capsys.readouterr().out


def test_simulate_soft_ground_reports_the_fall_as_csv(tmp_path, capsys):
    assert (
        main(["simulate", "--stiffness", "0.01", "--format", "csv", "--noise", "published", "--out", str(tmp_path)])
        == 0
    )
    out = capsys.readouterr().out
    assert "fell after" in out and "base tilt" in out
    lines = (tmp_path / "trajectory.csv").read_text().splitlines()
    assert lines[0].startswith("# {") and lines[2].startswith("t[s],q.base_y[m, rad]")
    rows = np.loadtxt(tmp_path / "trajectory.csv", delimiter=",", skiprows=3)
    assert rows.shape[1] == 1 + 8 + 7 + 4 + 4 + 2 * 5 + 1 + 2 + 4


def test_simulate_rejects_bad_stiffness(capsys):
    assert main(["simulate", "--stiffness", "-2", "--duration", "0.01"]) == 2
    assert "stiffness multiplier alpha must be a finite number > 0" in capsys.readouterr().err


def test_bench_prints_json_lines():
    import io

    stream = io.StringIO()
    rows = run_suite("sim", runs=2, as_json=True, stream=stream)
    names = [json.loads(line)["name"] for line in stream.getvalue().splitlines()]
    assert names == ["sim_control_step", "model_terms", "sim_episode_6s", "sim_startup_cached"]
    for row in rows:
        assert set(row) == {"name", "median_us", "p90_us", "runs"} and row["median_us"] > 0


def test_the_vector_lines_are_timed_in_turns_and_carry_their_ratios(monkeypatch):
    from viscobal import bench_vector
    from viscobal_env import thread_pool

    order = []
    timed = bench_vector._per_robot_step_time
    monkeypatch.setattr(bench_vector, "_per_robot_step_time", lambda envs, a: order.append(envs) or timed(envs, a))
    lines = bench_vector.bench_vector_envs(runs=3)
    assert list(lines) == ["vector_env_step_n32", "vector_env_step_n32_threaded", "sync_vector_env_step_n32"]
    assert order[:3] * 6 == order and len(set(map(id, order[:3]))) == 3  # 3 warm-up rounds, then 3 timed, in turns
    one, (threaded, fields), (sync, sync_fields) = lines.values()
    assert fields == {
        "threads": min(32, thread_pool.pool_size()),
        "x_one_thread": round(float(np.median(one)) / float(np.median(threaded)), 3),
        "x_one_thread_paired": paired_ratio(one, threaded),
    }
    assert sync_fields == {
        "x_batched": round(float(np.median(sync)) / float(np.median(one)), 3),
        "x_batched_paired": paired_ratio(sync, one),
    }
    assert len(one) == len(threaded) == len(sync) == 3 and min(one + threaded + sync) > 0


def test_the_train_suite_times_its_lines_in_turns_and_reports_the_hopper_ratio(monkeypatch):
    """The compared lines share each slow spell of the machine: one rollout each per round."""
    import io

    from viscobal import bench, bench_train

    order, closed = [], []

    class FakeModel:
        def __init__(self, name):
            self.name = name
            self.env = self

        def close(self):
            closed.append(self.name)

    per_step = {"floor": 1e-5, "ours": 2e-5, "hopper": 6.2e-5}
    monkeypatch.setattr(bench_train, "_ppo", lambda make: FakeModel(make()))
    monkeypatch.setattr(bench_train, "_null_vec_env", lambda: "floor")
    monkeypatch.setattr(bench_train, "_viscobal_vec_env", lambda: "ours")
    monkeypatch.setattr(bench_train, "_hopper_vec_env", lambda: "hopper")
    monkeypatch.setattr(bench_train, "_rollout_time", lambda m: order.append(m.name) or per_step[m.name])
    monkeypatch.setitem(bench.SUITES, "train", {"ppo_rollouts": bench_train.bench_ppo_rollouts})
    stream = io.StringIO()
    rows = run_suite("train", runs=18, as_json=True, stream=stream)
    assert order == ["floor", "ours", "hopper"] * 3
    assert [row["name"] for row in rows] == [
        "ppo_policy_overhead_step_n8", "ppo_rollout_step_n8", "hopper_ppo_rollout_step_n8",
    ]  # fmt: skip
    assert [json.loads(line) for line in stream.getvalue().splitlines()] == rows
    assert rows[1]["median_us"] == 20.0 and rows[1]["runs"] == 3
    assert rows[2]["x_ours"] == 3.1 and rows[2]["x_free_env"] == 6.2 and "x_ours" not in rows[1]
    # three rounds are too few for a 95 % interval of the median: the whole range, with its coverage
    assert rows[2]["x_ours_paired"] == {"median": 3.1, "low": 3.1, "high": 3.1, "coverage": 0.75}
    assert rows[2]["x_free_env_paired"] == {"median": 6.2, "low": 6.2, "high": 6.2, "coverage": 0.75}
    from train.run import auto_env_threads

    assert rows[1]["env_threads"] == auto_env_threads(bench_train.N_ENVS) and "env_threads" not in rows[2]
    assert sorted(closed) == ["floor", "hopper", "ours"]


def test_second_process_loads_kernels_from_the_numba_cache():
    script = (
        "from viscobal_env import kernels as k\n"
        "from viscobal_env.sim import Simulator\n"
        "s = Simulator(); s.reset(); s.step(s.static_torques())\n"
        "print(sum(k.control_step.stats.cache_hits.values()), sum(k.control_step.stats.cache_misses.values()))\n"
    )
    subprocess.run([sys.executable, "-c", script], check=True, capture_output=True)
    res = subprocess.run([sys.executable, "-c", script], check=True, capture_output=True, text=True)
    hits, misses = map(int, res.stdout.split())
    assert hits >= 1 and misses == 0


def test_tune_prints_tables_and_writes_the_gain_file(tmp_path, capsys):
    out = tmp_path / "gains.json"
    assert main(["tune", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "82.6343" in text and "295.822" in text  # K_j at w_u = 1e-12, K_p^m of TSID-Adm
    from controllers.lqr_tuning import load_gain_file
    from controllers.registry import GAIN_FILE

    fresh, packaged = load_gain_file(out), load_gain_file(GAIN_FILE)
    assert fresh.keys() == packaged.keys()
    for name in fresh:  # the packaged file is up to date, to the accuracy of the Riccati solve
        assert len(fresh[name]) == len(packaged[name])
        for new, old in zip(fresh[name], packaged[name], strict=True):
            assert new.alpha == old.alpha and new.gains.design == old.gains.design
            # LAPACK builds differ in the last digits of the Riccati solution: 2.3e-9 relative was
            # seen on another CPU at w_u = 1e-12, where the Hamiltonian's condition number is ~1e8;
            # 1e-6 leaves three orders of margin and still catches any change of the design.
            np.testing.assert_allclose(new.gains.to_array(), old.gains.to_array(), rtol=1e-6, atol=0, err_msg=name)


def test_simulate_with_a_model_based_controller(tmp_path, capsys):
    args = ["simulate", "--controller", "tsid-rigid", "--gains", "2", "--stiffness", "medium"]
    assert main([*args, "--duration", "1.0", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "tsid-rigid on alpha = 0.1" in out and "completed" in out and "state cost" in out
    assert main(["simulate", "--controller", "adm-ctrl", "--gains", "1", "--duration", "0.1"]) == 2
    assert "gain_index for 'adm-ctrl' must be an integer in [0, 0]" in capsys.readouterr().err


def test_simulate_accepts_every_registered_controller_name():
    from controllers.registry import CONTROLLERS
    from viscobal.commands.simulate import CONTROLLER_CHOICES

    assert set(CONTROLLER_CHOICES) == {"joint-pd", *CONTROLLERS}


def test_bad_command_lines_fail_before_running(tmp_path, capsys):
    cases = [
        (
            ["simulate", "--out", "/proc/forbidden"],
            "--out must be a directory viscobal can write, got '/proc/forbidden'",
        ),
        (["simulate", "--duration", "1e9"], "--duration must be in (0, 600] s, got 1e+09"),
        (["simulate", "--gains", "99"], "--gains needs a model-based controller"),
        (["simulate", "--estimator", "ekf"], "--estimator needs a model-based controller"),
        (["simulate", "--controller", "adm-ctrl", "--paper-form"], "--paper-form needs --controller in ['tsid-rigid']"),
        (["tune", "--out", "/proc/forbidden/gains.json"], "--out must be a directory viscobal can write"),
    ]
    for argv, message in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, (argv, err)


def test_tune_never_writes_the_package_by_default(tmp_path, monkeypatch):
    from controllers.registry import GAIN_FILE

    before = GAIN_FILE.stat().st_mtime_ns
    monkeypatch.chdir(tmp_path)
    assert main(["tune"]) == 0
    assert (tmp_path / "gains.json").exists() and GAIN_FILE.stat().st_mtime_ns == before


def test_output_piped_into_head_ends_quietly():
    cmd = f"{sys.executable} -m viscobal.cli bench sim --json --runs 2 | head -1"
    res = subprocess.run(["bash", "-c", cmd], capture_output=True, text=True, timeout=300)
    assert json.loads(res.stdout)["name"] == "sim_control_step"
    assert res.stderr == "", res.stderr
