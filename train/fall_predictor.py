"""Fit the residual gate's fall predictor (``agents.fall_predictor``) on the base controller alone.

    python -m train.fall_predictor agents/predictors/tsid-adm-hard.json --episodes 3000 --jobs 2

runs TSID-Adm alone (the residual env with a zero residual and no gate) for ``episodes``
episodes of a distribution (default: the hard conditions of ``agents/trained/residual-ppo-gated``'s
card; ``--env-kwargs`` another), reset seeds ``FIRST_SEED + k`` (disjoint from every training,
evaluation and comparison seed), and records one **decision** per episode in which the base's
estimated CoM error passes e_on (``--e-on``, default 35 mm, the shipped gate's): the features at
the end of the first policy step that ends above it, labelled by whether the episode then ends
early (a fall or a failed base controller). Episodes where that step is the last are left out (a
decision there changes nothing).

**Fit**: class-balanced logistic regression with an L2 penalty ``L2`` on the standardised features
(mean and standard deviation of the decisions), minimised by L-BFGS:

    min_w,b  mean_i s_i [log(1 + e^{z_i}) - y_i z_i] + L2 |w|^2,   z_i = w . x_i + b,
    s_i = 1 / (2 * share of y_i's class).

**Threshold**: the gate may open only where the base falls, so the threshold is the largest logit
of a decision in which the base stood, taken over both the fitted model and the out-of-fold logits
of a ``FOLDS``-fold cross-validation (episodes shuffled with a fixed seed): on the data every
recovery stays shut, and on fresh episodes the out-of-fold part keeps the margin honest. The
file's ``"training"`` entry records the data, the counts and the cross-validation: its AUC (a fall
decision scoring above a recovery one), the falls flagged out of fold at the out-of-fold threshold
and at the 95th percentile of the recoveries (1 in 20 recoveries would open the gate).

``--check NAME --first-seed S`` runs a fitted predictor's decisions on fresh episodes of its own
distribution instead (no fit): how many falls and recoveries it flags there.

Deterministic (fixed seeds, one data order); 3000 episodes take ~25 min of one core (measured:
1500 of them in 740 s on one core, the standing episodes being the long ones), so ``--jobs 2``
halves it.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from agents.fall_predictor import FallPredictor, frame, stacked
from train.arguments import KwargsAction, count
from train.residual_sensitivity import GATED_CARD

FIRST_SEED = 100_000  # reset seeds FIRST_SEED .. FIRST_SEED + episodes - 1
FRAMES = 10  # frames per decision
FRAME_STRIDE = 3  # policy steps between frames: 10 frames span 270 ms at the 10 ms policy period
L2 = 1e-2
GATE_OPTIONS = ("gate_com_error", "gate_predictor")
FOLDS = 5


def _base_alone_env(env_kwargs: dict):
    """The residual env of ``env_kwargs`` without its gate: stepped with a zero residual, the base alone."""
    from agents.residual import VisoElasticBalanceResidualEnv

    return VisoElasticBalanceResidualEnv(**{k: v for k, v in env_kwargs.items() if k not in GATE_OPTIONS})


def decisions(env_kwargs: dict, seeds: list[int], e_on: float) -> list[dict]:
    """The decision of each episode of ``seeds`` whose base CoM error passes ``e_on`` (module docstring)."""
    env = _base_alone_env(env_kwargs)
    zero = np.zeros(4, dtype=np.float32)
    rows = []
    for seed in seeds:
        env.reset(seed=seed)
        base = env.inner.base
        frames: list[np.ndarray] = []
        decision = None
        terminated = truncated = False
        while not (terminated or truncated):
            obs, _, terminated, truncated, _ = env.step(zero)
            frames.append(frame(obs, base))
            if decision is None and base.com_error() > e_on:
                decision = (len(frames), stacked(frames, FRAMES, FRAME_STRIDE), terminated or truncated)
        if decision is not None and not decision[2]:
            factors = env.inner.env.unwrapped.factors
            rows.append({"seed": seed, "fell": bool(terminated), "features": decision[1],
                         "decision_s": decision[0] * env.policy_period * env.control_period,
                         "end_s": len(frames) * env.policy_period * env.control_period,
                         "coulomb": factors.coulomb, "push": factors.push is not None})  # fmt: skip
    return rows


def _chunk(args) -> list[dict]:
    return decisions(*args)


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = L2) -> tuple[np.ndarray, float]:
    """(w, b) of the class-balanced L2 logistic regression of the module docstring."""
    n, d = x.shape
    if y.min() == y.max():
        raise ValueError("a logistic fit needs both outcomes (falls and recoveries) in its data")
    weight = np.where(y > 0, 0.5 / y.mean(), 0.5 / (1.0 - y.mean()))

    def loss(theta):
        z = x @ theta[:-1] + theta[-1]
        p = 0.5 * (1.0 + np.tanh(0.5 * z))  # the logistic function, without overflow
        residual = weight * (p - y)
        value = np.mean(weight * (np.logaddexp(0.0, z) - y * z)) + l2 * theta[:-1] @ theta[:-1]
        return value, np.concatenate([x.T @ residual / n + 2.0 * l2 * theta[:-1], [residual.mean()]])

    result = minimize(loss, np.zeros(d + 1), jac=True, method="L-BFGS-B", options={"maxiter": 2000})
    if not result.success:
        raise RuntimeError(f"fall predictor fit did not converge: {result.message}")
    return result.x[:-1], float(result.x[-1])


def _auc(fall: np.ndarray, stood: np.ndarray) -> float:
    """P(a fall's logit > a recovery's), ties half."""
    return float(np.mean(fall[:, None] > stood[None, :]) + 0.5 * np.mean(fall[:, None] == stood[None, :]))


def fit(rows: list[dict], e_on: float, policy_period: int, provenance: dict) -> FallPredictor:
    """The predictor of the module docstring from ``decisions`` rows."""
    x = np.array([r["features"] for r in rows])
    y = np.array([r["fell"] for r in rows], dtype=np.float64)
    if y.min() == y.max():
        raise ValueError("the fall predictor needs decisions of both outcomes (falls and recoveries)")
    mean, scale = x.mean(axis=0), x.std(axis=0)
    scale[scale == 0.0] = 1.0  # a constant feature (e.g. the stiffness of a fixed ground) carries nothing
    z = (x - mean) / scale
    fold = np.random.default_rng(0).permutation(len(y)) % FOLDS
    out_of_fold = np.empty(len(y))
    for k in range(FOLDS):
        w, b = fit_logistic(z[fold != k], y[fold != k])
        out_of_fold[fold == k] = z[fold == k] @ w + b
    w, b = fit_logistic(z, y)
    fitted = z @ w + b
    stood = y == 0.0
    threshold = float(max(fitted[stood].max(), out_of_fold[stood].max()))
    oof_fall, oof_stood = out_of_fold[~stood], out_of_fold[stood]
    training = {
        **provenance,
        "decisions": len(y), "falls": int(y.sum()), "recoveries": int(stood.sum()),
        "recoveries_with_coulomb": sum(1 for r in rows if not r["fell"] and r["coulomb"] != "off"),
        "falls_flagged": int(np.sum(fitted[~stood] > threshold)),
        "recovery_seeds": [r["seed"] for r in rows if not r["fell"]],
        "flagged_fall_seeds": [r["seed"] for r, z_i in zip(rows, fitted, strict=True) if r["fell"] and z_i > threshold],
        "cross_validation": {
            "folds": FOLDS, "auc": round(_auc(oof_fall, oof_stood), 4),
            "falls_flagged_with_no_recovery_flagged": int(np.sum(oof_fall > oof_stood.max())),
            "falls_flagged_with_5_percent_of_recoveries_flagged": int(np.sum(oof_fall > np.quantile(oof_stood, 0.95))),
        },
    }  # fmt: skip
    return FallPredictor(FRAMES, FRAME_STRIDE, policy_period, e_on, mean, scale, w, b, threshold, training)


def collect(env_kwargs: dict, seeds: list[int], e_on: float, jobs: int) -> list[dict]:
    """``decisions`` over ``seeds`` in ``jobs`` processes, in seed order."""
    chunks = [(env_kwargs, seeds[j::jobs], e_on) for j in range(jobs)]
    if jobs == 1:
        parts = [_chunk(chunks[0])]
    else:
        from multiprocessing import get_context

        with get_context("spawn").Pool(jobs) as pool:
            parts = pool.map(_chunk, chunks)
    return sorted((r for part in parts for r in part), key=lambda r: r["seed"])


def check(predictor: FallPredictor, rows: list[dict]) -> dict:
    """The predictor's decisions on ``decisions`` rows it was not fitted on, against the base's outcomes."""
    flagged = [r for r in rows if predictor.logit(r["features"]) > predictor.threshold]
    return {
        "decisions": len(rows),
        "falls": sum(r["fell"] for r in rows),
        "recoveries": sum(not r["fell"] for r in rows),
        "falls_flagged": sum(r["fell"] for r in flagged),
        "recoveries_flagged": sum(not r["fell"] for r in flagged),
        "recovery_seeds_flagged": [r["seed"] for r in flagged if not r["fell"]],
    }


def main(argv: list[str]) -> int:
    """``python -m train.fall_predictor OUT.json [--episodes N] [--jobs J] [--e-on M] [--env-kwargs K=V ...]``.

    With ``--check NAME --first-seed S``: no fit; the decisions of predictor NAME (a name or a
    .json path) on ``episodes`` fresh episodes from reset seed S of its own distribution, printed.
    """
    parser = argparse.ArgumentParser(prog="python -m train.fall_predictor", description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, nargs="?")
    parser.add_argument("--episodes", type=count(1), default=3000)
    parser.add_argument("--jobs", type=count(1), default=1)
    parser.add_argument("--e-on", type=float, default=0.035, help="the gate's e_on [m]")
    parser.add_argument(
        "--env-kwargs", nargs="+", action=KwargsAction, metavar="K=V", default=None,
        help="the residual env's settings (KEY=VALUE in JSON, or JSON objects), instead of the gated card's",
    )  # fmt: skip
    parser.add_argument("--check", default=None, help="a fitted predictor to check on fresh episodes")
    parser.add_argument("--first-seed", type=int, default=None, help="the first reset seed of --check's episodes")
    args = parser.parse_args(argv)
    if args.check is not None:
        predictor = FallPredictor.load(args.check)
        if args.first_seed is None or args.first_seed < FIRST_SEED + predictor.training.get("episodes", 0):
            parser.error("--check needs --first-seed past the predictor's own seeds")
        seeds = list(range(args.first_seed, args.first_seed + args.episodes))
        rows = collect(predictor.training["env_kwargs"], seeds, predictor.e_on, args.jobs)
        print(json.dumps({"predictor": args.check, "episodes": args.episodes, "first_seed": args.first_seed,
                          **check(predictor, rows)}, indent=1))  # fmt: skip
        return 0
    if args.out is None:
        parser.error("give the output .json (or --check NAME)")
    env_kwargs = args.env_kwargs if args.env_kwargs is not None else json.loads(GATED_CARD.read_text())["env_kwargs"]
    start = time.perf_counter()
    rows = collect(env_kwargs, list(range(FIRST_SEED, FIRST_SEED + args.episodes)), args.e_on, args.jobs)
    period = _base_alone_env(env_kwargs).policy_period
    provenance = {"command": "python -m train.fall_predictor " + " ".join(argv), "env_kwargs": env_kwargs,
                  "episodes": args.episodes, "first_seed": FIRST_SEED, "l2": L2,
                  "collect_wall_s": round(time.perf_counter() - start, 1)}  # fmt: skip
    predictor = fit(rows, args.e_on, period, provenance)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(predictor.to_dict(), indent=1) + "\n")
    print(json.dumps({k: v for k, v in predictor.training.items() if k != "env_kwargs"}, indent=1))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
