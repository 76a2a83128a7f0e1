"""The stiffness generalisation sweep (eval/generalisation.py) and ``viscobal generalise``."""

import inspect
import math

import numpy as np
import pytest

from controllers.registry import CONTROLLERS, gain_sets
from eval import generalisation as gen
from viscobal.cli import main

AGENTS = [("ppo", 0, "/nowhere/ppo/seed-0"), ("sac", 3, "/nowhere/sac/seed-3")]


def test_specs_cover_every_alpha_condition_and_policy_with_the_mismatch():
    seeds = (0, 1, 2)
    specs = gen.build_specs(seeds, agents=AGENTS)
    assert len(set(specs)) == len(specs)
    got = {(s.policy_kind, s.policy, s.index, s.alpha, s.alpha_nominal, s.noisy, s.seed) for s in specs}
    expected = set()
    for alpha in gen.ALPHAS:
        for noisy, seed in [(False, 0)] + [(True, s) for s in seeds]:
            for name in CONTROLLERS:
                index = gen.BEST_GAIN_INDEX[name]
                expected.add(("controller", name, index, alpha, alpha, noisy, seed))
                if name in gen.MISMATCH_CONTROLLERS:
                    for factor in gen.MISMATCH_FACTORS:
                        expected.add(("controller", name, index, alpha, alpha * factor, noisy, seed))
            for algorithm, training_seed, _ in AGENTS:
                expected.add(("agent", algorithm, training_seed, alpha, alpha, noisy, seed))
    assert got == expected
    assert gen.ALPHAS == (0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0)
    assert min(gen.ALPHAS) < gen.TRAINING_RANGE[0] and max(gen.ALPHAS) > gen.TRAINING_RANGE[1]
    assert {s.run_dir for s in specs if s.policy_kind == "agent"} == {a[2] for a in AGENTS}
    assert all(s.duration == 6.0 for s in specs)


def test_specs_reject_bad_seeds_alphas_and_durations():
    for kwargs in ({"seeds": ()}, {"seeds": (0, 0)}, {"seeds": (-1,)}, {"alphas": (0.1, -1.0)}, {"duration": 7.0}):
        with pytest.raises(ValueError):
            gen.build_specs(**{"agents": [], **kwargs})


def test_only_the_contact_model_controllers_depend_on_the_nominal_stiffness():
    for name, (cls, _) in CONTROLLERS.items():
        aware = "contact_stiffness" in inspect.signature(cls).parameters
        assert aware == (name in gen.MISMATCH_CONTROLLERS), name
        if not aware:  # the same gains at every alpha, to the Riccati solve's rounding
            ref = [s.gains.to_array() for s in gain_sets(name, 0.1)]
            for alpha in (0.0015, 0.003, 6.0):
                for a, b in zip((s.gains.to_array() for s in gain_sets(name, alpha)), ref, strict=True):
                    np.testing.assert_allclose(a, b, rtol=1e-12)


def test_a_controller_run_gives_a_row_and_is_deterministic():
    spec = gen.GenSpec(
        "controller", "tsid-flex-k", 4, alpha=0.03, alpha_nominal=0.015, noisy=True, seed=1, duration=0.3
    )
    row = gen.execute(spec)
    assert tuple(row) == gen.COLUMNS
    assert row["outcome"] == "completed" and row["stable"] and row["reason"] == ""
    assert row["gain_index"] == 4 and row["training_seed"] is None
    assert (row["alpha"], row["alpha_nominal"], row["noisy"], row["seed"]) == (0.03, 0.015, True, 1)
    assert 0 < row["state_cost"] < 0.07 and math.isfinite(row["snap_cost"]) and row["duration"] == 0.3
    assert 0.25 < row["com_z0"] < 0.53
    assert gen.execute(spec) == row


def test_a_controller_run_is_the_grids_run_of_the_same_condition():
    from eval.grid import RunSpec
    from eval.grid import execute as grid_execute

    for cell, alpha, noisy, seed in (("soft-noisy", 0.01, True, 2), ("medium", 0.1, False, 0)):
        grid = grid_execute(RunSpec(cell, "tsid-adm", 6, seed, duration=0.3))["row"]
        ours = gen.execute(gen.GenSpec("controller", "tsid-adm", 6, alpha, alpha, noisy, seed, 0.3))
        for key in ("outcome", "stable", "state_cost", "snap_cost"):
            assert ours[key] == grid[key], (cell, key)


def test_an_agent_run_gives_a_row():
    pytest.importorskip("stable_baselines3")
    from agents.loader import shipped_agents

    agents = shipped_agents()
    if not agents:
        pytest.skip("no shipped agent")
    algorithm, training_seed, run_dir = agents[0]
    spec = gen.GenSpec("agent", algorithm, training_seed, 0.1, 0.1, False, 0, 0.3, str(run_dir))
    row = gen.execute(spec)
    assert tuple(row) == gen.COLUMNS
    assert row["policy_kind"] == "agent" and row["policy"] == algorithm
    assert row["training_seed"] == training_seed and row["gain_index"] is None
    assert row["outcome"] == "completed" and row["stable"] and math.isfinite(row["state_cost"])


def _row(kind, policy, index, alpha, noisy, seed, stable, state=2e-3, snap=100.0, factor=1.0, com_z0=0.5):
    return {
        "policy_kind": kind, "policy": policy, "gain_index": index if kind == "controller" else None,
        "training_seed": index if kind == "agent" else None, "alpha_nominal": alpha * factor, "alpha": alpha,
        "noisy": noisy, "seed": seed, "outcome": "completed" if stable else "fell", "stable": stable,
        "state_cost": state if stable else math.nan, "snap_cost": snap if stable else math.nan,
        "reason": "" if stable else "base tilt", "duration": 6.0, "com_z0": com_z0,
    }  # fmt: skip


def _synthetic_rows():
    rows = []
    for alpha in (0.003, 0.1, 3.0):
        for noisy, seeds in ((False, (0,)), (True, (0, 1, 2, 3))):
            for seed in seeds:
                rows.append(_row("controller", "tsid-adm", 6, alpha, noisy, seed, not (noisy and alpha == 3.0)))
                rows.append(_row("controller", "tsid-adm", 6, alpha, noisy, seed, alpha < 3.0, factor=2.0))
                rows.append(_row("controller", "tsid-rigid", 1, alpha, noisy, seed, alpha > 0.003 or seed < 2))
                for training_seed in (0, 1):
                    z0 = 0.14 if alpha == 0.003 else 0.5
                    rows.append(_row("agent", "ppo", training_seed, alpha, noisy, seed, alpha == 0.1, com_z0=z0))
    return rows


def test_report_lines_render_the_tables_from_rows():
    lines = gen.report_lines(_synthetic_rows())
    text = "\n".join(lines)
    assert lines[0] == "## Stiffness generalisation and mismatch"
    assert "![stiffness generalisation](figures/generalisation.png)" in text
    assert "| policy | α = 0.003 | α = 0.1 | α = 3 |" in text
    assert "- **TSID-Adm #6**: noiseless all (0.003–3); noisy 0.003–0.1" in text
    assert "- **TSID-Rigid #1**: noiseless all (0.003–3); noisy 0.1–3" in text  # 2/4 stable at 0.003 do not count
    assert "- **PPO (2 training seeds)**: noiseless 0.1; noisy 0.1 († at α = 0.003)" in text
    assert "| PPO seed 1 | 0/1 † | 1/1 · 2 mm · 1.0e+02 | 0/1 |" in text
    assert "| TSID-Adm #6 | 4/4 · 2 mm · 1.0e+02 | 4/4 · 2 mm · 1.0e+02 | 0/4 |" in text
    assert "### Mismatched nominal stiffness" in text
    assert "- **TSID-Adm #6, nominal 2 α**: noiseless 0.003–0.1; noisy 0.003–0.1" in text
    assert "TSID-Rigid #1, nominal" not in text


def test_rows_round_trip_through_the_csv_and_the_figures_draw(tmp_path):
    rows = _synthetic_rows()
    back = gen.read_rows(gen.write_rows(tmp_path / "generalisation.csv", rows))
    assert len(back) == len(rows)
    for a, b in zip(rows, back, strict=True):
        for key in gen.COLUMNS:
            assert a[key] == b[key] or (math.isnan(a[key]) and math.isnan(b[key])), key
    assert gen.plot_generalisation(rows, tmp_path / "g.png").stat().st_size > 10_000
    assert gen.plot_mismatch(rows, tmp_path / "m.png").stat().st_size > 10_000


def test_best_gain_index_applies_the_documented_rule():
    rows = []
    for cell in ("soft", "medium", "stiff", "soft-noisy", "medium-noisy", "stiff-noisy"):
        seeds = range(4) if "noisy" in cell else (0,)
        for gain, (n_stable, cost) in {0: (6, 5e-3), 1: (6, 4e-3), 2: (5, 1e-3)}.items():
            ok = "stiff" not in cell or n_stable == 6
            for seed in seeds:
                rows.append({"scenario": cell, "controller": "tsid-rigid", "gain_index": gain, "seed": seed,
                             "stable": ok, "state_cost": cost if ok else math.nan})  # fmt: skip
        rows.append({"scenario": cell, "controller": "adm-ctrl", "gain_index": 0, "seed": 0, "stable": False,
                     "state_cost": math.nan})  # fmt: skip
    rows.append(
        {
            "scenario": "soft-noisy-no-coulomb",
            "controller": "tsid-rigid",
            "gain_index": 2,
            "seed": 0,
            "stable": True,
            "state_cost": 1e-6,
        }
    )  # fmt: skip; Figure 8 does not count
    assert gen.best_gain_index(rows) == {"tsid-rigid": 1, "adm-ctrl": 0}


def test_generalise_writes_the_csv_figures_and_markdown(tmp_path, capsys):
    out = tmp_path / "gen"
    assert (
        main(
            [
                "generalise",
                "--out",
                str(out),
                "--seeds",
                "1",
                "--alphas",
                "0.1",
                "--duration",
                "0.05",
                "--agents",
                str(tmp_path),
            ]
        )
        == 0
    )  # fmt: skip; an empty agents dir: controllers only
    rows = gen.read_rows(out / "generalisation.csv")
    assert len(rows) == 4 * 2 + 2 * 2 * 2 and {r["policy_kind"] for r in rows} == {"controller"}
    assert (out / "figures" / "generalisation.png").is_file() and (
        out / "figures" / "generalisation_mismatch.png"
    ).is_file()
    assert "## Stiffness generalisation and mismatch" in (out / "GENERALISATION.md").read_text()
    assert "16 runs (0 agents)" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--seeds", "0"], "--seeds must be an integer >= 1"),
        (["--jobs", "0"], "--jobs must be an integer >= 1"),
        (["--alphas", "0.1", "-1"], "--alphas must be distinct finite numbers > 0"),
        (["--duration", "7"], "--duration must be in (0, 6] s"),
    ],
)
def test_generalise_rejects_bad_options(tmp_path, capsys, argv, message):
    assert main(["generalise", "--out", str(tmp_path / "o"), *argv]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_generalise_rejects_an_out_that_is_a_file(tmp_path, capsys):
    target = tmp_path / "file"
    target.write_text("")
    assert main(["generalise", "--out", str(target)]) == 2
    assert "--out must be a directory viscobal can write" in capsys.readouterr().err


def test_generalise_rejects_a_seed_count_that_is_not_a_number(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["generalise", "--seeds", "many"])
    assert exc.value.code == 2 and "--seeds: invalid int value" in capsys.readouterr().err


def test_rows_come_in_spec_order_whatever_the_process_count():
    specs = gen.build_specs((0,), alphas=(0.1,), agents=[], duration=0.05, controllers=("adm-ctrl", "tsid-rigid"))
    assert gen.run_specs(specs, jobs=2, progress=False) == gen.run_specs(specs, jobs=1, progress=False)


def test_reproduce_with_generalisation_adds_the_sweep_section(tmp_path, monkeypatch):
    import eval.reproduce as reproduce_module
    from eval.runner import Sweep

    calls = []

    def fake_generalise(out, **kwargs):
        calls.append(kwargs)
        return {"rows": _synthetic_rows(), "figures": []}

    monkeypatch.setattr(reproduce_module, "run_grid", lambda specs, out, **kw: Sweep([], 0, 0, {}))
    monkeypatch.setattr(gen, "generalise", fake_generalise)
    result = reproduce_module.reproduce(tmp_path, quick=True, progress=False, seeds=20, generalisation=True)
    report = result["report"].read_text()
    assert "## Stiffness generalisation and mismatch" in report
    assert calls[0]["seeds"] == gen.DEFAULT_SEEDS and calls[0]["agents"] == []  # 20 seeds capped at 10
    plain = reproduce_module.reproduce(tmp_path, quick=True, progress=False)["report"].read_text()
    assert "Stiffness generalisation" not in plain and len(calls) == 1


def test_cli_reproduce_passes_generalisation(tmp_path, monkeypatch):
    import eval.reproduce as reproduce_module

    calls = []

    def fake(out, **kwargs):
        calls.append(kwargs)
        return {"runs": 0, "new_runs": 0, "wall_s": 0.0, "report": "r", "missing": []}

    monkeypatch.setattr(reproduce_module, "reproduce", fake)
    assert main(["reproduce", "--out", str(tmp_path), "--generalisation"]) == 0
    assert calls[0]["generalisation"] is True
