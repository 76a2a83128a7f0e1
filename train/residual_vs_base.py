"""A residual agent against its base controller alone, on the same episodes of its training distribution.

    python -m train.residual_vs_base 30 agents/trained/residual-ppo/seed-0 agents/trained/residual-ppo/seed-1
    python -m train.residual_vs_base 30 RUN_DIR --env-kwargs '{"residual_scale": 0.2, ...}'
    python -m train.residual_vs_base 30 RUN_DIR --env-kwargs '{...}' gate_predictor='"tsid-adm-hard"'
    python -m train.residual_vs_base 100 RUN_DIR ... --figure curves.png
    python -m train.residual_vs_base 200 RUN_DIR ... --first-episode 100

runs the residual env of the first agent's card (its training distribution; ``--env-kwargs``
another, as JSON objects and KEY=VALUE tokens like ``viscobal train``'s, later keys winning) for
``n`` fresh episodes (episode k has the reset seed ``EVAL_SEED_BASE + 10000 + k``, k = 0..n-1, or
from ``--first-episode`` K on, K..K+n-1, to extend an earlier comparison without
redoing it; none of them a training or evaluation episode) once with a zero residual -- the
base controller alone -- and once per agent, every agent in that one env, and prints per
policy: the fall rate, the mean return, the mean state cost of the episodes that stood, the
median snap cost, and per agent the episodes where it fell while the base stood (and the
reverse), those where its return is lower, those where its gate opened (a gated residual:
elsewhere it is the base bit for bit; with a predicted-fall gate also its decisions, the
predicted falls and how many of them the base stood, and the predicted recoveries the base fell
in), and, over the episodes both stood, how many have a higher state or snap cost and the
largest ratio of each to the base's. ``never_worse`` is the verdict of that check, episode by
episode: no fall where the base stood, no lower return, and, where both stood, neither cost
higher than the base's; ``worse_episodes`` lists the episodes that break it, each with both
outcomes. This is the check behind "never worse than its base" in README.md.

``paired`` asks the same of the episode set rather than of each episode: the agent-minus-base
difference per episode, its mean and a 95 % paired bootstrap interval (percentile, 10,000
resamples of the episodes from a fixed seed): the return over all episodes, the fall indicator
over all episodes, and, where both stood, log(agent cost / base cost) for the state and the snap
cost (reported as the geometric-mean ratio and its interval). ``worse_beyond_noise`` names the
measures whose whole interval lies on the worse side (lower return; more falls; a cost ratio
above 1).

``beyond_rounding`` repeats the episode-by-episode check against the base's **rounding
envelope**: besides the base alone, its two "rounding twins" run every episode, the base with a
constant residual of +1e-9 and -1e-9 of the residual's range on every joint (2e-10 of the
torque limits at ``residual_scale`` 0.2, acting where a gate opens): physically nothing, a stand-in
for the rounding differences of another machine's libraries, which the dynamics amplify alike
(on 30 of these episodes constant residuals of 1e-9, 1e-7 and 1e-5 moved the return by more
than 0.1 % in about as many episodes: 4-5, 4 and 5-7). These episodes are chaotic: on 100 episodes of
the gated residual's training distribution the twins move the return by more than 0.1 % in 26,
lower it in 44 and move the snap cost of a standing episode by -2.2 % to +0.6 % (README.md), so
an episode-by-episode verdict against the one base realisation hinges on rounding.
``base_rounding_spread`` reports that spread; ``beyond_rounding`` counts an episode as worse only
where the agent is worse than every realisation (a fall where all three stood, a return below
all three, a cost above all three where all stood), with its ``worse_episodes`` and
``never_worse``.

``learning_curve`` reads the same question along training: each evaluation of the run's
``eval.jsonl`` (its fixed evaluation episodes, ``train.callbacks``) against the base alone on
those episodes (recomputed here, in the env the run was evaluated in: the card's evaluation
env settings, ``viscobal train --eval-env-kwargs``, else its training env's): the fall rates, the mean
returns, and the evaluation episodes with a lower return or a fall where the base stood.
``curve_never_below_base`` holds if no evaluation has a higher fall rate or a lower mean return
than the base's; ``curve_never_below_base_beyond_rounding`` if none has a higher fall rate
than every realisation of the base (itself and its two rounding twins) or a lower mean return
than every one (``base_rounding_range``). ``--figure PNG`` draws the runs' learning curves
(``eval.learning_curves``), one line per parent directory (an algorithm's seeds), with the base
alone on the first run's evaluation episodes as the dashed reference.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from train.arguments import KwargsAction, count


class ConstantResidual:
    """A constant residual on every joint (of its range, in [-1, 1]), with ``LearnedPolicy``'s ``predict``."""

    def __init__(self, value: float) -> None:
        self.action = np.full(4, value, dtype=np.float32)

    def predict(self, observation, state=None, episode_start=None, deterministic: bool = True):
        """The constant residual torques."""
        return self.action.copy(), None


class ZeroResidual(ConstantResidual):
    """The base controller alone: a zero residual."""

    def __init__(self) -> None:
        super().__init__(0.0)


#: The base's rounding twins (module docstring): constant residuals of the residual's range.
ROUNDING_RESIDUALS = (1e-9, -1e-9)


def base_realisations(env, seeds) -> tuple[list[dict], list[list[dict]]]:
    """The base alone and its rounding twins on the episodes of ``seeds``: (base, [twin, ...])."""
    from train.callbacks import run_episodes

    base = run_episodes(ZeroResidual(), env, seeds)
    return base, [run_episodes(ConstantResidual(value), env, seeds) for value in ROUNDING_RESIDUALS]


def summary(episodes: list[dict]) -> dict:
    """Fall rate, mean return, mean state cost [m] and median snap cost [m/s^4] of the episodes that stood."""
    stood = [e for e in episodes if not e["terminated"]]
    return {
        "falls": float(np.mean([e["terminated"] for e in episodes])),
        "mean_return": float(np.mean([e["return"] for e in episodes])),
        "mean_state_cost_m": float(np.mean([e["state_cost_m"] for e in stood])) if stood else float("nan"),
        "median_snap_cost_m_s4": float(np.median([e["snap_cost_m_s4"] for e in stood])) if stood else float("nan"),
    }


def _outcome(episode: dict) -> dict:
    keys = ("return", "length", "terminated", "state_cost_m", "snap_cost_m_s4", "residual_gate_max")
    return {key: episode[key] for key in keys}


#: The ways one episode can be worse than the base's (``_worse``).
FELL, LOWER_RETURN = "fell where the base stood", "lower return"
HIGHER_STATE, HIGHER_SNAP = "higher state cost", "higher snap cost"
#: The count of each reason in a verdict (the same keys in the strict row and ``beyond_rounding``).
COUNT_KEYS = {
    FELL: "falls_where_base_stood",
    LOWER_RETURN: "episodes_with_lower_return",
    HIGHER_STATE: "higher_state_cost_where_both_stood",
    HIGHER_SNAP: "higher_snap_cost_where_both_stood",
}


def envelope(realisations: list[dict]) -> dict:
    """The base's outcomes of one episode over its realisations: the base alone, or with its twins.

    Returns the lowest return, whether every realisation stood and, if so, the highest state
    [m] and snap [m/s^4] cost; with one realisation, that episode's own outcome.
    """
    stood = not any(r["terminated"] for r in realisations)
    return {
        "return_low": min(r["return"] for r in realisations),
        "all_stood": stood,
        "state_cost_high": max(r["state_cost_m"] for r in realisations) if stood else None,
        "snap_cost_high": max(r["snap_cost_m_s4"] for r in realisations) if stood else None,
    }


def _worse(base: dict, mine: dict) -> list[str]:
    """How ``mine`` is worse than the base's ``envelope`` on one episode (empty: not worse); the one rule."""
    why = []
    if mine["terminated"] and base["all_stood"]:
        why.append(FELL)
    if mine["return"] < base["return_low"]:
        why.append(LOWER_RETURN)
    if base["all_stood"] and not mine["terminated"]:
        if mine["state_cost_m"] > base["state_cost_high"]:
            why.append(HIGHER_STATE)
        if mine["snap_cost_m_s4"] > base["snap_cost_high"]:
            why.append(HIGHER_SNAP)
    return why


def rounding_spread(base: list[dict], twins: list[list[dict]]) -> dict:
    """How far the base's rounding twins move its episodes (``base_rounding_spread``)."""
    rows = list(zip(base, *twins, strict=True))
    stood = [r for r in rows if not any(e["terminated"] for e in r)]

    def ratio_range(key: str) -> list[float] | None:
        ratios = [e[key] / r[0][key] for r in stood for e in r[1:]]
        return [min(ratios), max(ratios)] if ratios else None

    return {
        "twin_residuals": list(ROUNDING_RESIDUALS),
        "outcome_differs": sum(len({e["terminated"] for e in r}) > 1 for r in rows),
        "return_differs_over_0_1_percent": sum(
            any(abs(e["return"] - r[0]["return"]) > 1e-3 * abs(r[0]["return"]) for e in r[1:]) for r in rows
        ),
        "a_twin_returns_less": sum(any(e["return"] < r[0]["return"] for e in r[1:]) for r in rows),
        "all_stood": len(stood),
        "state_cost_ratio_range": ratio_range("state_cost_m"),
        "snap_cost_ratio_range": ratio_range("snap_cost_m_s4"),
    }


def _verdict(envelopes: list[dict], mine: list[dict], shown: list[dict]) -> dict:
    """The episode-by-episode check of ``mine`` against the base's ``envelopes``.

    Returns the count of each reason (``COUNT_KEYS``), ``worse_episodes`` (each with the
    ``shown`` base entry of its episode and the agent's outcome) and ``never_worse``.
    """
    whys = [_worse(e, m) for e, m in zip(envelopes, mine, strict=True)]
    worse = [
        {"seed": m["seed"], "why": why, "base": b, "agent": _outcome(m)}
        for b, m, why in zip(shown, mine, whys, strict=True)
        if why
    ]
    counts = {key: _count(whys, reason) for reason, key in COUNT_KEYS.items()}
    return {**counts, "worse_episodes": worse, "never_worse": not worse}


def _count(whys: list[list[str]], reason: str) -> int:
    return sum(reason in why for why in whys)


#: Resamples and seed of the paired bootstrap (module docstring).
BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED = 10_000, 0


def paired_interval(differences, alpha: float = 0.05) -> dict:
    """Mean of per-episode differences and its 1 - ``alpha`` (two-sided) percentile bootstrap interval.

    The bounds are the alpha / 2 and 1 - alpha / 2 quantiles of the resampled means (None if empty).
    """
    d = np.asarray(differences, dtype=float)
    if d.size == 0:
        return {"n": 0, "mean": None, "low": None, "high": None}
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    means = d[rng.integers(0, d.size, size=(BOOTSTRAP_RESAMPLES, d.size))].mean(axis=1)
    low, high = np.quantile(means, [alpha / 2.0, 1.0 - alpha / 2.0])  # 0.025, 0.975 exactly at the default
    return {"n": int(d.size), "mean": float(d.mean()), "low": float(low), "high": float(high)}


def _ratio(interval: dict) -> dict:
    """A paired interval of log ratios as geometric-mean ratios."""
    if interval["n"] == 0:
        return interval
    return {"n": interval["n"], **{k: float(np.exp(interval[k])) for k in ("mean", "low", "high")}}


def paired(pairs: list[tuple[dict, dict]]) -> dict:
    """The paired measures of the module docstring over (base, agent) episode pairs."""
    both = [(b, m) for b, m in pairs if not (b["terminated"] or m["terminated"])]
    out = {
        "return_difference": paired_interval([m["return"] - b["return"] for b, m in pairs]),
        "fall_difference": paired_interval([float(m["terminated"]) - float(b["terminated"]) for b, m in pairs]),
        "state_cost_ratio_where_both_stood": _ratio(
            paired_interval([np.log(m["state_cost_m"] / b["state_cost_m"]) for b, m in both])
        ),
        "snap_cost_ratio_where_both_stood": _ratio(
            paired_interval([np.log(m["snap_cost_m_s4"] / b["snap_cost_m_s4"]) for b, m in both])
        ),
    }
    worse = []
    if out["return_difference"]["high"] is not None and out["return_difference"]["high"] < 0.0:
        worse.append("return")
    if out["fall_difference"]["low"] is not None and out["fall_difference"]["low"] > 0.0:
        worse.append("falls")
    for name in ("state_cost_ratio_where_both_stood", "snap_cost_ratio_where_both_stood"):
        if out[name]["low"] is not None and out[name]["low"] > 1.0:
            worse.append(name.partition("_ratio")[0])
    out["worse_beyond_noise"] = worse
    return out


def curve_env_kwargs(card: dict) -> dict:
    """The kwargs of the env a run's learning curve was evaluated in: its card's evaluation env, else its training env.

    (Not ``eval.agent_episode.evaluation_env_kwargs``, which takes the training distribution out.)
    """
    return card.get("eval", {}).get("env_kwargs", card["env_kwargs"])


def curve_against_base(run_dir: str | Path, agent, base_runs: dict | None = None) -> dict:
    """The run's evaluations along training against the base alone on the same episodes (module docstring).

    ``base_runs`` caches the base's episodes and its rounding twins' across runs with the same
    env settings and evaluation seeds (``compare`` passes one dict for all its runs).
    """
    import gymnasium as gym

    from train.callbacks import summarize

    rows = [json.loads(line) for line in (Path(run_dir) / "eval.jsonl").read_text().splitlines()]
    seeds = tuple(e["seed"] for e in rows[0]["episodes"])
    env_kwargs = curve_env_kwargs(agent.card)
    key = (agent.env_id, json.dumps(env_kwargs, sort_keys=True), seeds)
    base_runs = {} if base_runs is None else base_runs
    if key not in base_runs:
        base_runs[key] = base_realisations(gym.make(agent.env_id, **env_kwargs), seeds)
    base, twins = base_runs[key]
    base_row = summarize(base)  # the base as an eval.jsonl row (without timesteps)
    realisations = [base_row, *map(summarize, twins)]
    rounding = [envelope(list(r)) for r in zip(base, *twins, strict=True)]
    curve = []
    for row in rows:
        pairs = list(zip(base, row["episodes"], strict=True))
        whys = [_worse(envelope([b]), m) for b, m in pairs]
        beyond = [_worse(r, m) for r, m in zip(rounding, row["episodes"], strict=True)]
        curve.append(
            {
                "timesteps": row["timesteps"],
                "fall_rate": row["fall_rate"],
                "mean_return": row["mean_reward"],
                "episodes_with_lower_return": _count(whys, LOWER_RETURN),
                "falls_where_base_stood": _count(whys, FELL),
                "episodes_with_lower_return_beyond_rounding": _count(beyond, LOWER_RETURN),
                "return_difference": paired_interval([m["return"] - b["return"] for b, m in pairs]),
            }
        )
    falls, mean_return = base_row["fall_rate"], base_row["mean_reward"]
    falls_high = max(r["fall_rate"] for r in realisations)
    return_low = min(r["mean_reward"] for r in realisations)
    return {
        "base_fall_rate": falls,
        "base_mean_return": mean_return,
        "base_evaluation": base_row,
        "base_rounding_range": {
            "fall_rate": [min(r["fall_rate"] for r in realisations), falls_high],
            "mean_return": [return_low, max(r["mean_reward"] for r in realisations)],
        },
        "evaluations": curve,
        "curve_never_below_base": all(c["fall_rate"] <= falls and c["mean_return"] >= mean_return for c in curve),
        "curve_never_below_base_beyond_rounding": all(
            c["fall_rate"] <= falls_high and c["mean_return"] >= return_low for c in curve
        ),
    }


def episode_seeds(n_episodes: int, first_episode: int = 0) -> list[int]:
    """The reset seeds of episodes ``first_episode`` .. ``first_episode + n_episodes - 1`` (module docstring)."""
    from train.callbacks import EVAL_SEED_BASE

    return [EVAL_SEED_BASE + 10_000 + k for k in range(first_episode, first_episode + n_episodes)]


def compare(
    run_dirs: list[str | Path], n_episodes: int, env_kwargs: dict | None = None, first_episode: int = 0
) -> dict:
    """The base alone and each residual agent of ``run_dirs`` on the same ``n_episodes`` episodes.

    The episodes are drawn from ``env_kwargs`` (the residual env's arguments), by default the
    first agent's own: its training distribution; they are episodes ``first_episode`` on.
    """
    import gymnasium as gym
    import torch

    import viscobal_env  # noqa: F401  (registers the ids)
    from agents.loader import load_agent
    from train.callbacks import run_episodes

    torch.set_num_threads(1)
    agents = [load_agent(d) for d in run_dirs]
    env = gym.make(agents[0].env_id, **(agents[0].env_kwargs if env_kwargs is None else env_kwargs))
    seeds = episode_seeds(n_episodes, first_episode)
    base, twins = base_realisations(env, seeds)
    rounding = [envelope(list(r)) for r in zip(base, *twins, strict=True)]
    out = {
        "episodes": n_episodes,
        "first_episode": first_episode,
        "env_kwargs": env_kwargs or agents[0].env_kwargs,
        "base": summary(base),
        "base_rounding_spread": rounding_spread(base, twins),
    }
    base_runs: dict = {}  # the base on each set of evaluation episodes, shared by the runs' curves
    for run_dir, agent in zip(run_dirs, agents, strict=True):
        mine = run_episodes(agent, env, seeds)
        pairs = list(zip(base, mine, strict=True))
        strict = _verdict([envelope([b]) for b in base], mine, [_outcome(b) for b in base])
        both = [(b, m) for b, m in pairs if not (b["terminated"] or m["terminated"])]
        out[str(run_dir)] = row = {
            **summary(mine),
            "falls_where_base_stood": strict["falls_where_base_stood"],
            "stands_where_base_fell": sum(b["terminated"] and not m["terminated"] for b, m in pairs),
            "episodes_with_lower_return": strict["episodes_with_lower_return"],
            "episodes_the_gate_opened": sum((m["residual_gate_max"] or 0.0) > 0.0 for m in mine),
            **_decisions(base, mine),
            "both_stood": len(both),
            "higher_state_cost_where_both_stood": strict["higher_state_cost_where_both_stood"],
            "higher_snap_cost_where_both_stood": strict["higher_snap_cost_where_both_stood"],
            "largest_state_cost_ratio_where_both_stood": max(
                (m["state_cost_m"] / b["state_cost_m"] for b, m in both), default=float("nan")
            ),
            "largest_snap_cost_ratio_where_both_stood": max(
                (m["snap_cost_m_s4"] / b["snap_cost_m_s4"] for b, m in both), default=float("nan")
            ),
            "worse_episodes": strict["worse_episodes"],
            "never_worse": strict["never_worse"],
            "beyond_rounding": _verdict(rounding, mine, rounding),
        }
        row["paired"] = paired(pairs)
        if (Path(run_dir) / "eval.jsonl").is_file():
            row["learning_curve"] = curve_against_base(run_dir, agent, base_runs)
    return out


def _decisions(base: list[dict], mine: list[dict]) -> dict:
    """A predicted-fall gate's decisions (``agents.residual``) against the base's outcomes ({} without one)."""
    decided = [(b, m["gate_decision"]) for b, m in zip(base, mine, strict=True) if m["gate_decision"] is not None]
    if not decided:
        return {}
    fall = [b for b, d in decided if d["fall_predicted"]]
    return {
        "gate_decisions": len(decided),
        "predicted_falls": len(fall),
        "predicted_falls_where_base_stood": sum(not b["terminated"] for b in fall),
        "predicted_recoveries_where_base_fell": sum(b["terminated"] for b, d in decided if not d["fall_predicted"]),
    }


def plot_curves(run_dirs: list[str | Path], out: dict, path: str | Path) -> Path:
    """The learning curves of ``run_dirs`` by parent directory, the base of ``out`` (``compare``) as reference."""
    from eval.learning_curves import plot_learning_curves

    groups: dict[str, list[Path]] = {}
    for run_dir in run_dirs:
        groups.setdefault(str(Path(run_dir).parent), []).append(Path(run_dir))
    first = out[str(run_dirs[0])]["learning_curve"]["base_evaluation"]
    return plot_learning_curves(
        groups, path, title="residual agents against their base on the evaluation episodes", reference=first
    )


def main(argv: list[str]) -> int:
    """``python -m train.residual_vs_base N RUN_DIR ... [--env-kwargs K=V ...] [--figure PNG] [--first-episode K]``."""
    parser = argparse.ArgumentParser(prog="python -m train.residual_vs_base", description=__doc__.splitlines()[0])
    parser.add_argument("episodes", type=count(1), help="the number of episodes N")
    parser.add_argument("run_dirs", nargs="+", help="residual training runs (viscobal train's seed-S)")
    parser.add_argument(
        "--env-kwargs", nargs="+", action=KwargsAction, metavar="K=V", default=None,
        help="the residual env's settings (KEY=VALUE in JSON, or JSON objects), instead of the first card's",
    )  # fmt: skip
    parser.add_argument("--figure", type=Path, default=None, help="draw the runs' learning curves into this PNG")
    parser.add_argument("--first-episode", type=count(0), default=0, help="compare on episodes K..K+N-1")
    args = parser.parse_args(argv)
    out = compare(args.run_dirs, args.episodes, args.env_kwargs, args.first_episode)
    if args.figure is not None:
        plot_curves(args.run_dirs, out, args.figure)
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
