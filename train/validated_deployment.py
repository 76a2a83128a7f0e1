"""Which checkpoint of a residual run to deploy so that it does no worse than its base: a validation rule.

    python -m train.validated_deployment RUN_DIR ... [--validation-episodes V] [--curves-dir DIR]
        [--figure PNG] [--export DIR]

PPO does not promise that a policy it passes through is better than the one it started from;
along training a residual's evaluation can dip below its base controller (``agents/trials``).
This module asks the question deployment asks instead: given the run's evaluations
(``eval.jsonl``: the per-episode outcomes of each checkpoint on the run's fixed evaluation
episodes, ``train.callbacks``), which policy would a cautious user put on the robot at each
point of training, and is *that* ever worse than the base?

The evaluation episodes are split: the first V **validate**, the rest **test**. V defaults to
70 % of them (``DEFAULT_VALIDATION_SHARE``): a gated residual differs from its base only in the
episodes where its gate opens (about 1 in 10 on the hard distribution under the 9000-episode
predictor), and with k such episodes among V a bootstrap resample misses all of them with
probability (1 - k / V)^V ~ exp(-k); once that exceeds 2.5 % (k < 4) the interval's lower end
is exactly 0 and no candidate can pass condition 3 below. Half of 100 episodes (k = 3-5) was
the first default and never accepted a candidate of ``agents/trials/gated-residual-predictor-eval``'s
retraining for that reason (``agents/trials/README.md``).
At evaluation k the checkpoint of that evaluation (the candidate) is **accepted** if, on the
validation episodes, against the base alone on the same episodes (``residual_vs_base``'s
zero residual, in the run's evaluation env):

1. it falls in no episode where the base stood;
2. where both stood, neither its state nor its snap cost is higher than the base's, in any episode;
3. its return is higher on average with confidence: the lower end of the paired 95 % bootstrap
   interval of the per-episode return difference (``residual_vs_base.paired_interval``) is > 0
   (``--alpha``: another level, e.g. 0.05 divided by the number of evaluations for a Bonferroni
   bound over the whole run).

The **deployed** policy after evaluation k is the last accepted candidate up to k, and the base
controller alone (a zero residual) until one is. This is a one-sided version of
high-confidence policy improvement (Thomas et al., 2015, "High Confidence Policy Improvement"):
a policy replaces the base only on held-out evidence that it improves on it. Accepting the
*last* accepted candidate, not the best one, keeps the rule free of a search over checkpoints on
the validation episodes (each acceptance is one test of one candidate; no correction for the
repeated tests over training is made: the test episodes are there to show what that costs).

The test episodes report, per evaluation, the deployed policy and the candidate against the base
alone on them: fall rate, mean return, the episodes with a lower return or a fall where the base
stood, and the paired return interval. ``deployed_never_below_base`` holds if no evaluation of the
deployed policy has a higher fall rate or a lower mean return than the base's on the test
episodes; ``..._episode_by_episode`` if no test episode of it falls where the base stood or
returns less than the base. ``--curves-dir`` writes both curves as ``eval.jsonl`` files
(``DIR/deployed/<run>/``, ``DIR/candidate/<run>/``; test episodes only) for
``eval.learning_curves``; ``--figure`` draws them with the base on the test episodes as the
reference; ``--export`` copies each run's finally deployed checkpoint (model, VecNormalize
statistics and the run's card, with the rule's record added) into ``DIR/<run>/``, loadable by
``agents.loader.load_agent``; the exported card's ``env_kwargs`` are those of the run's evaluation
env, where the checkpoint was validated (the training env's are kept in its record). The
checkpoints of the evaluations must exist (``viscobal train --checkpoint-freq`` equal to
``--eval-freq``) for ``--export``, but for the last one, whose policy is the run's final model;
the analysis needs only ``eval.jsonl`` and ``card.json``.

**During training** (``DeploymentTracker``): ``viscobal train`` applies the same rule to a
residual run as its evaluations come (the residual env, at least 2 evaluation episodes; the
defaults above, or ``--deploy-alpha`` and ``--deploy-validation-episodes``, recorded in the
run's card), so the run directory itself holds what to deploy:

    deployment.jsonl   one line per evaluation: timesteps, the validation verdict (``judge``),
                       deployed_timesteps (None: the base alone) and the deployed policy against
                       the base on the test episodes (``against_base``)
    deployed/          the last accepted policy: model.zip, vecnormalize.pkl and card.json (the
                       run's card with the rule's record and the evaluation env's kwargs, as
                       ``--export`` writes it); absent while the base alone is deployed

An accepted evaluation also writes a checkpoint of its policy (``checkpoints/model_<N>_steps.zip``,
unless one of that step count exists), so ``--export`` and ``--resume`` find every accepted
policy. The base's episodes are run once per training segment, at its first evaluation (one
evaluation's time). The verdicts are those ``python -m train.validated_deployment RUN_DIR``
computes afterwards from the same ``eval.jsonl`` (``tests/test_validated_deployment.py``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

from agents.run_files import CARD_FILE, CHECKPOINTS_DIR, MODEL_FILE, VECNORMALIZE_FILE, checkpoint_files
from train.arguments import count
from viscobal_env.errors import ConfigError

#: The share of a run's evaluation episodes that validate by default (module docstring).
DEFAULT_VALIDATION_SHARE = 0.7
#: The default alpha: the return interval is the 95 % one.
DEFAULT_ALPHA = 0.05
#: The files of the rule applied during training, in the run directory (module docstring).
DEPLOYMENT_LOG = "deployment.jsonl"
DEPLOYED = "deployed"
#: The rule in words, recorded on an exported card (with its alpha).
RULE = (
    "accept the checkpoint of an evaluation iff on the validation episodes it falls nowhere the base stood, "
    "raises neither cost in any episode both stood, and its paired 1 - alpha bootstrap return interval lies above 0; "
    "deploy the last accepted checkpoint, the base alone until one is"
)


def _return_difference(base: list[dict], episodes: list[dict], alpha: float = DEFAULT_ALPHA) -> dict:
    """The paired bootstrap interval of the per-episode return difference (``episodes`` minus ``base``)."""
    from train.residual_vs_base import paired_interval

    return paired_interval([e["return"] - b["return"] for b, e in zip(base, episodes, strict=True)], alpha)


def _whys(base: list[dict], episodes: list[dict]) -> list[list[str]]:
    """Per episode, how ``episodes`` are worse than the base alone: ``residual_vs_base``'s one rule."""
    from train.residual_vs_base import _worse, envelope

    return [_worse(envelope([b]), e) for b, e in zip(base, episodes, strict=True)]


def judge(base: list[dict], candidate: list[dict], alpha: float = DEFAULT_ALPHA) -> dict:
    """The rule's three checks of ``candidate`` against ``base`` on the same episodes, and the verdict.

    ``alpha``: the return interval is the 1 - alpha two-sided one, so its lower end is a one-sided
    bound at confidence 1 - alpha / 2.
    """
    from train.residual_vs_base import FELL, HIGHER_SNAP, HIGHER_STATE

    whys = _whys(base, candidate)
    out = {
        "falls_where_base_stood": sum(FELL in why for why in whys),
        "higher_cost_where_both_stood": sum(HIGHER_STATE in why or HIGHER_SNAP in why for why in whys),
        "return_difference": _return_difference(base, candidate, alpha),
    }
    low = out["return_difference"]["low"]
    out["accepted"] = bool(
        out["falls_where_base_stood"] == 0 and out["higher_cost_where_both_stood"] == 0 and low is not None and low > 0
    )
    return out


def against_base(base: list[dict], episodes: list[dict]) -> dict:
    """``episodes`` against ``base`` (the same episodes): means, per-episode counts and the paired return interval."""
    from train.callbacks import summarize
    from train.residual_vs_base import FELL, LOWER_RETURN

    whys = _whys(base, episodes)
    return {
        **summarize(episodes),
        "falls_where_base_stood": sum(FELL in why for why in whys),
        "episodes_with_lower_return": sum(LOWER_RETURN in why for why in whys),
        "return_difference": _return_difference(base, episodes),
    }


def rule_step(
    base: list[dict], row: dict, deployed: dict | None, validation_episodes: int, alpha: float = DEFAULT_ALPHA
):
    """One evaluation under the rule: the candidate of ``row`` judged on the first ``validation_episodes``.

    ``deployed`` is the eval row of the policy deployed before it (None: the base alone). Returns
    (the validation verdict, the deployed row after it, the deployed policy against the base on
    the test episodes). ``deployment`` and ``DeploymentTracker`` both take this step.
    """
    val, test = slice(0, validation_episodes), slice(validation_episodes, len(base))
    verdict = judge(base[val], row["episodes"][val], alpha)
    if verdict["accepted"]:
        deployed = row
    deployed_test = against_base(base[test], base[test] if deployed is None else deployed["episodes"][test])
    return verdict, deployed, deployed_test


def deployment(rows: list[dict], base: list[dict], validation_episodes: int, alpha: float = DEFAULT_ALPHA) -> dict:
    """The rule along one run: ``rows`` its ``eval.jsonl`` rows, ``base`` the base's episodes (same seeds).

    Returns the base on the test episodes (``base_test``: an eval.jsonl-like summary) and one
    entry per evaluation: its timesteps, the candidate's validation verdict (``judge``), the
    deployed checkpoint's timesteps (None: the base alone) and both policies on the test episodes.
    """
    from train.callbacks import summarize

    n = len(base)
    check_rule(n, validation_episodes, alpha)
    seeds = [e["seed"] for e in base]
    test = slice(validation_episodes, n)
    evaluations, deployed = [], None
    for row in rows:
        episodes = row["episodes"]
        if [e["seed"] for e in episodes] != seeds:
            raise ValueError(f"the evaluation at {row['timesteps']} steps ran other episodes than the base's")
        verdict, deployed, deployed_test = rule_step(base, row, deployed, validation_episodes, alpha)
        evaluations.append(
            {
                "timesteps": row["timesteps"],
                "validation": verdict,
                "deployed_timesteps": None if deployed is None else deployed["timesteps"],
                "deployed_test": deployed_test,
                "candidate_test": against_base(base[test], episodes[test]),
            }
        )
    base_test = summarize(base[test])
    deployed_tests = [e["deployed_test"] for e in evaluations]
    return {
        "alpha": alpha,
        "validation_episodes": validation_episodes,
        "test_episodes": n - validation_episodes,
        "base_test": base_test,
        "evaluations": evaluations,
        "deployed_never_below_base": all(
            d["fall_rate"] <= base_test["fall_rate"] and d["mean_reward"] >= base_test["mean_reward"]
            for d in deployed_tests
        ),
        "deployed_never_below_base_episode_by_episode": all(
            d["falls_where_base_stood"] == 0 and d["episodes_with_lower_return"] == 0 for d in deployed_tests
        ),
        "candidate_never_below_base": all(
            e["candidate_test"]["fall_rate"] <= base_test["fall_rate"]
            and e["candidate_test"]["mean_reward"] >= base_test["mean_reward"]
            for e in evaluations
        ),
        "finally_deployed_timesteps": evaluations[-1]["deployed_timesteps"],
    }


def check_rule(n_episodes: int, validation_episodes: int | None, alpha: float | None, prefix: str = "") -> None:
    """Check the rule's settings for ``n_episodes`` evaluation episodes (None: the default).

    Raises:
        ConfigError: fewer than 2 episodes, alpha outside (0, 1), or a split outside
            [1, n_episodes - 1]; the message names ``prefix`` + the parameter (``viscobal train``
            passes "deploy_").
    """
    if n_episodes < 2:
        raise ConfigError(f"n_episodes must be >= 2 evaluation episodes (validation and test), got {n_episodes}")
    if alpha is not None and not 0.0 < alpha < 1.0:
        raise ConfigError(f"{prefix}alpha must be in (0, 1) (the return interval's 1 - alpha), got {alpha!r}")
    if validation_episodes is not None and not 1 <= validation_episodes <= n_episodes - 1:
        raise ConfigError(
            f"{prefix}validation_episodes must be in [1, {n_episodes - 1}] (of the {n_episodes} evaluation "
            f"episodes; the rest are the test episodes), got {validation_episodes}"
        )


def default_validation_episodes(n_episodes: int) -> int:
    """The default validation episodes of ``n_episodes`` >= 2 evaluation episodes: 70 %, in [1, n - 1]."""
    return min(max(round(DEFAULT_VALIDATION_SHARE * n_episodes), 1), n_episodes - 1)


def analyse(run_dirs: list[str | Path], validation_episodes: int | None = None, alpha: float | None = None) -> dict:
    """``deployment`` for every run (its ``eval.jsonl`` and ``card.json``), the base run once per evaluation env.

    ``validation_episodes`` and ``alpha`` default to the run's: those its card records (the rule
    as ``viscobal train`` applied it), else ``default_validation_episodes`` and ``DEFAULT_ALPHA``.
    """
    from eval.learning_curves import read_eval_log
    from train.callbacks import run_episodes
    from train.residual_vs_base import ZeroResidual, curve_env_kwargs
    from train.run import make_env

    out, bases = {}, {}
    for run_dir in run_dirs:
        rows = read_eval_log(run_dir)
        card = json.loads((Path(run_dir) / CARD_FILE).read_text())
        env_kwargs = curve_env_kwargs(card)
        seeds = tuple(e["seed"] for e in rows[0]["episodes"])
        key = (card["env_id"], json.dumps(env_kwargs, sort_keys=True), seeds)
        if key not in bases:
            bases[key] = run_episodes(ZeroResidual(), make_env(card["env_id"], **env_kwargs), seeds)
        applied = card.get("deployment") or tracker_settings(len(seeds))
        v = applied["validation_episodes"] if validation_episodes is None else validation_episodes
        out[str(run_dir)] = deployment(rows, bases[key], v, applied["alpha"] if alpha is None else alpha)
    return out


def _run_name(run_dir: str | Path) -> str:
    return Path(run_dir).name


def write_curves(out: dict, curves_dir: str | Path) -> dict[str, list[Path]]:
    """``eval.jsonl`` files of the deployed and candidate curves on the test episodes (module docstring)."""
    groups: dict[str, list[Path]] = {"deployed": [], "candidate": []}
    for run_dir, result in out.items():
        for group in groups:
            d = Path(curves_dir) / group / _run_name(run_dir)
            d.mkdir(parents=True, exist_ok=True)
            rows = [{"timesteps": e["timesteps"], **e[f"{group}_test"]} for e in result["evaluations"]]
            (d / "eval.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
            groups[group].append(d)
    return groups


def export(out: dict, export_dir: str | Path) -> list[Path]:
    """Copy each run's finally deployed checkpoint, its statistics and the annotated card (module docstring)."""
    written = []
    for run_dir, result in out.items():
        steps = result["finally_deployed_timesteps"]
        if steps is None:
            print(f"{run_dir}: no checkpoint was accepted; the deployed policy is the base alone (nothing exported)")
            continue
        card = json.loads((Path(run_dir) / CARD_FILE).read_text())
        model, stats, _ = checkpoint_files(Path(run_dir) / CHECKPOINTS_DIR, steps)
        if not model.is_file() and steps == card.get("total_timesteps"):  # the last evaluation: the final model
            model, stats = Path(run_dir) / MODEL_FILE, Path(run_dir) / VECNORMALIZE_FILE
        if not model.is_file():
            raise FileNotFoundError(
                f"{str(model)!r} does not exist: --export needs a checkpoint at every evaluation "
                "(viscobal train --checkpoint-freq equal to --eval-freq)"
            )
        target = Path(export_dir) / _run_name(run_dir)
        command = "python -m train.validated_deployment " + " ".join(sys.argv[1:])
        record = _record(run_dir, steps, result["alpha"], result["validation_episodes"], result["test_episodes"])
        _write_policy(target, model, stats, card, {**record, "command": command})
        written.append(target)
    return written


def _record(run_dir, steps: int, alpha: float, validation_episodes: int, test_episodes: int) -> dict:
    """The rule's record on a deployed policy's card (the command that chose it is added by the caller)."""
    return {
        "rule": RULE,
        "source_run": str(run_dir),
        "checkpoint_timesteps": steps,
        "alpha": alpha,
        "validation_episodes": validation_episodes,
        "test_episodes": test_episodes,
    }


def _write_policy(target: Path, model: Path, stats: Path, card: dict, record: dict) -> None:
    """Copy a checkpoint (``model``, VecNormalize ``stats`` if any) into ``target`` with the annotated ``card``.

    The card's ``env_kwargs`` become the run's evaluation env's (where the policy was validated);
    the training env's go into the record. The card is written last, so a policy directory with
    a card is complete.
    """
    from train.residual_vs_base import curve_env_kwargs

    target.mkdir(parents=True, exist_ok=True)
    (target / CARD_FILE).unlink(missing_ok=True)
    shutil.copyfile(model, target / MODEL_FILE)
    (target / VECNORMALIZE_FILE).unlink(missing_ok=True)
    if stats.is_file():
        shutil.copyfile(stats, target / VECNORMALIZE_FILE)
    card = dict(card)
    training_env_kwargs = card["env_kwargs"]
    card["env_kwargs"] = curve_env_kwargs(card)  # where it was validated
    card["validated_deployment"] = {**record, "training_env_kwargs": training_env_kwargs}
    (target / CARD_FILE).write_text(json.dumps(card, indent=1) + "\n")


def tracker_settings(n_episodes: int, validation_episodes: int | None = None, alpha: float = DEFAULT_ALPHA) -> dict:
    """The settings of a ``DeploymentTracker`` (for a run's card): the rule, alpha, the split, its files.

    Raises:
        ConfigError: settings ``check_rule`` refuses.
    """
    check_rule(n_episodes, validation_episodes, alpha)
    v = default_validation_episodes(n_episodes) if validation_episodes is None else validation_episodes
    return {
        "rule": RULE,
        "alpha": alpha,
        "validation_episodes": v,
        "test_episodes": n_episodes - v,
        "log": DEPLOYMENT_LOG,
        "dir": DEPLOYED,
    }


class DeploymentTracker:
    """The rule during training (module docstring): judge each evaluation as it comes, keep ``deployed/``.

    Args:
        run_dir: the run directory (its ``card.json`` is read when a policy is deployed).
        make_env: builds the run's evaluation env (the base's episodes run in it).
        n_episodes: evaluation episodes per evaluation (>= 2).
        save_checkpoint: writes a checkpoint of the current policy unless one of that step count
            exists; returns its (model, VecNormalize statistics) paths.
        validation_episodes: the first V episodes validate (default ``default_validation_episodes``).
        alpha: the return interval's 1 - alpha.
    """

    def __init__(
        self, run_dir: Path, make_env, n_episodes: int, save_checkpoint, validation_episodes: int | None = None,
        alpha: float = DEFAULT_ALPHA,
    ) -> None:  # fmt: skip
        self.settings = tracker_settings(n_episodes, validation_episodes, alpha)
        self.run_dir = Path(run_dir)
        self.make_env = make_env
        self.save_checkpoint = save_checkpoint
        self.log_path = self.run_dir / DEPLOYMENT_LOG
        self.deployed_dir = self.run_dir / DEPLOYED
        self._base: list[dict] | None = None
        self._deployed: dict | None = None  # the eval row of the deployed policy; None: the base alone

    def start(self, eval_rows: list[dict]) -> None:
        """Start a segment whose evaluation log holds ``eval_rows`` (a fresh run: none).

        Keeps the lines of ``deployment.jsonl`` of those evaluations (a resumed run restarts from
        its newest checkpoint; later lines are dropped as their evaluations are) and brings
        ``deployed/`` to the last accepted of them, from its checkpoint.

        Raises:
            FileNotFoundError: the checkpoint of the last accepted evaluation is gone.
        """
        kept = {row["timesteps"] for row in eval_rows}
        lines = []
        if self.log_path.is_file():
            lines = [json.loads(line) for line in self.log_path.read_text().splitlines()]
        lines = [line for line in lines if line["timesteps"] in kept]
        self.log_path.write_text("".join(json.dumps(line) + "\n" for line in lines))
        steps = lines[-1]["deployed_timesteps"] if lines else None
        by_steps = {row["timesteps"]: row for row in eval_rows}
        self._deployed = None if steps is None else by_steps[steps]
        if steps is None:
            shutil.rmtree(self.deployed_dir, ignore_errors=True)
            return
        card_path = self.deployed_dir / CARD_FILE
        if card_path.is_file():
            if json.loads(card_path.read_text())["validated_deployment"]["checkpoint_timesteps"] == steps:
                return
        model, stats, _ = checkpoint_files(self.run_dir / CHECKPOINTS_DIR, steps)
        if not model.is_file():
            raise FileNotFoundError(
                f"{str(model)!r} does not exist: it is the policy {DEPLOYMENT_LOG} deploys; restore it, or start "
                "the run anew without --resume"
            )
        self._deploy(model, stats, steps)

    def _deploy(self, model: Path, stats: Path, steps: int) -> None:
        card = json.loads((self.run_dir / CARD_FILE).read_text())
        settings = self.settings
        record = _record(
            self.run_dir, steps, settings["alpha"], settings["validation_episodes"], settings["test_episodes"]
        )
        _write_policy(self.deployed_dir, model, stats, card, {**record, "command": card.get("command")})

    def _base_episodes(self, seeds: list[int]) -> list[dict]:
        from train.callbacks import run_episodes
        from train.residual_vs_base import ZeroResidual

        if self._base is None or [e["seed"] for e in self._base] != seeds:
            env = self.make_env()
            try:
                self._base = run_episodes(ZeroResidual(), env, seeds)
            finally:
                env.close()
        return self._base

    def observe(self, row: dict) -> dict[str, float]:
        """``update`` with ``row``; the scalars a ``CostEvalCallback`` records with the evaluation.

        ``deploy/accepted`` (1 or 0), ``deploy/deployed_timesteps`` (-1: the base alone) and
        ``deploy/test_return_minus_base``: the deployed policy's mean return on the test episodes
        minus the base's.
        """
        line = self.update(row)
        test = line["deployed_test"]["return_difference"]["mean"]
        deployed = line["deployed_timesteps"]
        return {
            "deploy/accepted": float(line["validation"]["accepted"]),
            "deploy/deployed_timesteps": -1.0 if deployed is None else float(deployed),
            "deploy/test_return_minus_base": float(test),
        }

    def update(self, row: dict) -> dict:
        """Judge the evaluation ``row`` (an ``eval.jsonl`` row); deploy its policy if accepted.

        Returns the line appended to ``deployment.jsonl``.
        """
        base = self._base_episodes([e["seed"] for e in row["episodes"]])
        verdict, deployed, deployed_test = rule_step(
            base, row, self._deployed, self.settings["validation_episodes"], self.settings["alpha"]
        )
        if verdict["accepted"]:
            model, stats = self.save_checkpoint()
            self._deploy(model, stats, row["timesteps"])
        self._deployed = deployed
        line = {
            "timesteps": row["timesteps"],
            "validation": verdict,
            "deployed_timesteps": None if deployed is None else deployed["timesteps"],
            "deployed_test": deployed_test,
        }
        with self.log_path.open("a") as f:
            f.write(json.dumps(line) + "\n")
        low = verdict["return_difference"]["low"]
        what = "the base alone" if deployed is None else f"the policy of {deployed['timesteps']} steps"
        print(
            f"deployment at {row['timesteps']} steps: candidate {'accepted' if verdict['accepted'] else 'refused'} "
            f"(validation: return interval low {low if low is None else f'{low:+.2f}'}, "
            f"{verdict['falls_where_base_stood']} falls added, "
            f"{verdict['higher_cost_where_both_stood']} costs raised); deployed: {what}",
            flush=True,
        )
        return line


def _print(out: dict) -> None:
    for run_dir, result in out.items():
        base = result["base_test"]
        print(
            f"{run_dir}: validate on {result['validation_episodes']}, test on {result['test_episodes']} episodes; "
            f"the base on the test episodes: return {base['mean_reward']:.1f}, falls {base['fall_rate']:.0%}"
        )
        for e in result["evaluations"]:
            v, d, c = e["validation"], e["deployed_test"], e["candidate_test"]
            print(
                f"  {e['timesteps']:>8}: candidate {'accepted' if v['accepted'] else 'refused '} "
                f"(validation: return diff low {v['return_difference']['low']:+.2f}, "
                f"{v['falls_where_base_stood']} falls added, {v['higher_cost_where_both_stood']} costs raised); "
                f"deployed {d['mean_reward'] - base['mean_reward']:+.1f} ({d['episodes_with_lower_return']} lower, "
                f"{d['falls_where_base_stood']} falls added), candidate {c['mean_reward'] - base['mean_reward']:+.1f} "
                f"({c['episodes_with_lower_return']} lower, {c['falls_where_base_stood']} falls added)"
            )
        print(
            f"  deployed never below the base on the test episodes: {result['deployed_never_below_base']} "
            f"(episode by episode: {result['deployed_never_below_base_episode_by_episode']}); "
            f"the candidates: {result['candidate_never_below_base']}"
        )


def main(argv: list[str]) -> int:
    """The command of the module docstring; prints the analysis and writes what the options ask for."""
    parser = argparse.ArgumentParser(prog="python -m train.validated_deployment", description=__doc__.splitlines()[0])
    parser.add_argument("run_dirs", nargs="+", help="residual training runs (viscobal train's seed-S)")
    parser.add_argument(
        "--validation-episodes", type=count(1), default=None,
        help="the first V evaluation episodes validate, the rest test (default: the run's, from its card; 70 %%)",
    )  # fmt: skip
    parser.add_argument(
        "--alpha", type=float, default=None,
        help="the return interval's 1 - alpha (default: the run's, from its card; 0.05: 95 %%); e.g. 0.05 / "
        "evaluations for Bonferroni's",
    )  # fmt: skip
    parser.add_argument("--json", type=Path, default=None, help="write the whole analysis to this JSON file")
    parser.add_argument("--curves-dir", type=Path, default=None, help="write the two curves' eval.jsonl files here")
    parser.add_argument("--figure", type=Path, default=None, help="draw the two curves into this PNG")
    parser.add_argument("--export", type=Path, default=None, help="copy each run's finally deployed checkpoint here")
    args = parser.parse_args(argv)
    if args.alpha is not None and not 0.0 < args.alpha < 1.0:
        parser.error(f"argument --alpha: must be in (0, 1), got {args.alpha}")
    out = analyse(args.run_dirs, args.validation_episodes, args.alpha)
    _print(out)
    if args.json is not None:
        args.json.write_text(json.dumps(out, indent=1) + "\n")
    if args.figure is not None or args.curves_dir is not None:
        import tempfile

        from eval.learning_curves import plot_learning_curves

        curves_dir = args.curves_dir or Path(tempfile.mkdtemp(prefix="validated-deployment-"))
        groups = write_curves(out, curves_dir)
        if args.figure is not None:
            first = next(iter(out.values()))
            plot_learning_curves(
                {"deployed (validated)": groups["deployed"], "latest checkpoint": groups["candidate"]},
                args.figure,
                title=f"residual agents on {first['test_episodes']} test episodes: "
                "the validated deployment and the latest checkpoint",
                reference=first["base_test"],
            )
    if args.export is not None:
        export(out, args.export)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
