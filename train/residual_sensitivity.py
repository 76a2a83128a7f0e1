"""How much residual TSID-Adm tolerates, and how far its CoM error goes: the measurements behind the gate.

    python -m train.residual_sensitivity docs/residual.md

runs five experiments on ``VisoElasticBalanceResidual-v0`` (TSID-Adm with the residual env's
ground-scheduled gain sets) and writes their tables as Markdown:

1. **Constant offsets**: a residual held at +-m of one joint's torque limit for a whole 6 s
   episode (the study's initial push, no other disturbance), on five grounds, noiseless and
   with the published noise and 30 Hz torque filter; falls out of the 8 joint-sign cases.
2. **Random held residuals**: a residual drawn N(0, std^2) per joint every 10 ms at
   ``residual_scale`` 0.05 (the residual env's hold and 10 Hz filter), against the base alone
   (std 0): state and snap cost of one episode each.
3. **The base's CoM error on the training distribution** (ppo.yml's residual entry, without the
   gate): per episode the largest estimated CoM error |c_hat - c*| and, for falls, that error
   0.5, 0.3 and 0.1 s before the fall.
4. **Can a gate tell the base's recoveries from its falls?** On the hard conditions the gated
   residual trains on (``agents/trained/residual-ppo-gated``'s card), the base alone: per
   signal -- the estimated CoM error |c_hat - c*|, the lateral capture-point error
   |e_y + c_hat'_y / omega| (omega = sqrt(g / 0.55 m), the CoM height) and the lateral CoM speed
   |c_hat'_y| -- its largest value over the episodes the base stands (a gate that never opens
   in them must open above it) and the share of the falls in which it passes that value before
   the fall, at least 0.3 and 0.5 s before.
5. **The predicted-fall gate on the same episodes**: the residual env's ``gate_predictor``
   (``PREDICTOR``, fitted by ``train.fall_predictor`` on other reset seeds) decides once, when the
   CoM error passes e_on; here the env runs with that gate and a zero residual (the base bit for
   bit) and its ``info["gate_decision"]`` is read: the falls it opens the gate for, how long
   before the fall, and the recoveries it would open it in (false alarms).

Deterministic (fixed reset seeds); ~5 min on one core.
"""

from __future__ import annotations

import itertools
import json
import math
import sys
from pathlib import Path

import numpy as np

ALPHAS = (0.01, 0.03, 0.1, 0.3, 1.0)
GROUNDS = tuple(itertools.product(ALPHAS, (False, True)))  # (alpha, sensor noise with the 30 Hz filter)
OFFSETS = (0.0005, 0.002, 0.01)  # share of the joint's torque limit
STDS = (0.0, 0.02, 0.14)  # residual std, in units of the residual range
JOINTS = ("right hip", "right knee", "left hip", "left knee")
SEED = 1
N_DISTRIBUTION_EPISODES = 60
DISTRIBUTION_SEEDS = 500  # first reset seed of experiment 3
N_HARD_EPISODES = 100  # experiment 4, reset seeds HARD_SEEDS ...
HARD_SEEDS = 700
HARD_SEED_RANGE = range(HARD_SEEDS, HARD_SEEDS + N_HARD_EPISODES)
GATED_CARD = Path(__file__).parents[1] / "agents" / "trained" / "residual-ppo-gated" / "seed-0" / "card.json"
LIP_OMEGA = (9.81 / 0.55) ** 0.5  # [1/s] the linear inverted pendulum's frequency at the CoM height
PREDICTOR = "tsid-adm-hard"  # experiment 5's predictor, a shipped one
SIGNALS = ("CoM error [mm]", "lateral capture-point error [mm]", "lateral CoM speed [mm/s]")


def _episode(env, residual, options=None, seed=SEED) -> dict:
    """Run one episode with ``residual()`` as each step's residual action; its fall, length [s] and costs."""
    env.reset(seed=seed, options=options)
    errors = []
    steps = 0
    terminated = truncated = False
    while not (terminated or truncated):
        _, _, terminated, truncated, info = env.step(residual())
        errors.append(env.inner.base.com_error())
        steps += 1
    return {
        "fell": bool(terminated),
        "duration_s": steps * env.inner.policy_period * 1e-3,
        "state_cost_m": info["episode_state_cost"],
        "snap_cost_m_s4": info["episode_snap_cost"],
        "com_errors_m": np.array(errors),
    }


def _ground(alpha: float, noise: bool) -> dict:
    return {"stiffness": alpha, "noise": noise, "torque_filter": noise, "push": None}


def constant_offsets() -> list[dict]:
    """Experiment 1: one row per (alpha, noise, magnitude) with the falls of the 8 joint-sign cases."""
    from agents.residual import VisoElasticBalanceResidualEnv

    env = VisoElasticBalanceResidualEnv(residual_scale=1.0)
    rows = []
    for (alpha, noise), magnitude in itertools.product(GROUNDS, OFFSETS):
        falls = []
        for joint, sign in itertools.product(range(4), (1.0, -1.0)):
            action = np.zeros(4, dtype=np.float32)
            action[joint] = sign * magnitude
            run = _episode(env, lambda a=action: a, _ground(alpha, noise))
            if run["fell"]:
                falls.append((JOINTS[joint], sign, run["duration_s"]))
        rows.append({"alpha": alpha, "noise": noise, "magnitude": magnitude, "falls": falls})
    return rows


def random_residuals() -> list[dict]:
    """Experiment 2: one row per (alpha, noise, std), the base alone at std 0."""
    from agents.residual import VisoElasticBalanceResidualEnv

    env = VisoElasticBalanceResidualEnv(residual_scale=0.05)
    rows = []
    for (alpha, noise), std in itertools.product(GROUNDS, STDS):
        rng = np.random.default_rng(SEED)
        run = _episode(env, lambda r=rng, s=std: (s * r.standard_normal(4)).astype(np.float32), _ground(alpha, noise))
        rows.append({"alpha": alpha, "noise": noise, "std": std, "fell": run["fell"],
                     "duration_s": run["duration_s"], "state_cost_m": run["state_cost_m"],
                     "snap_cost_m_s4": run["snap_cost_m_s4"]})  # fmt: skip
    return rows


def base_com_errors(env_kwargs: dict) -> list[dict]:
    """Experiment 3: TSID-Adm alone on ``env_kwargs``'s distribution (gate removed)."""
    from agents.residual import VisoElasticBalanceResidualEnv

    kwargs = {k: v for k, v in env_kwargs.items() if k != "gate_com_error"}
    env = VisoElasticBalanceResidualEnv(**kwargs)
    zero = np.zeros(4, dtype=np.float32)
    rows = []
    for seed in range(DISTRIBUTION_SEEDS, DISTRIBUTION_SEEDS + N_DISTRIBUTION_EPISODES):
        run = _episode(env, lambda: zero, None, seed)
        e = run["com_errors_m"]
        factors = env.inner.env.unwrapped.factors
        before = [float(e[max(0, len(e) - k)]) for k in (50, 30, 10)] if run["fell"] else None
        rows.append({
            "seed": seed, "alpha": factors.stiffness, "noise": factors.noise, "coulomb": factors.coulomb,
            "push": factors.push is not None, "fell": run["fell"], "duration_s": run["duration_s"],
            "max_error_m": float(e.max()), "error_before_fall_m": before,
        })  # fmt: skip
    return rows


def gate_signals(env_kwargs: dict, predictor: str = PREDICTOR, seeds=HARD_SEED_RANGE) -> dict:
    """Experiments 4 and 5: the base alone on ``env_kwargs``'s distribution, with the predicted-fall gate.

    The env is ``env_kwargs``'s with ``gate_predictor=predictor``, stepped with a zero residual, so
    that each episode is the base's whatever the gate does. Returns the policy period [s], the
    gate's e_on [m] and per episode its fall, its length [s], the three signals (``SIGNALS``, in m
    and m/s) at the end of every policy period and the predictor's decision (None if the CoM error
    never passed e_on before the last step).
    """
    from agents.residual import VisoElasticBalanceResidualEnv

    env = VisoElasticBalanceResidualEnv(**{**env_kwargs, "gate_predictor": predictor})
    zero = np.zeros(4, dtype=np.float32)
    period_s = env.policy_period * env.control_period
    rows = []
    for seed in seeds:
        env.reset(seed=seed)
        base = env.inner.base  # the episode's base controller (the reset builds it for the ground)
        signals = []
        terminated = truncated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, info = env.step(zero)
            offset = base.com_offset()
            speed_y = float(base.com_velocity()[0])
            signals.append((math.hypot(offset[0], offset[1]), abs(offset[0] + speed_y / LIP_OMEGA), abs(speed_y)))
        rows.append({"seed": seed, "fell": bool(terminated), "duration_s": len(signals) * period_s,
                     "signals": np.array(signals), "decision": info["gate_decision"]})  # fmt: skip
    e_on = env_kwargs["gate_com_error"][0]
    return {"period_s": period_s, "gate_on_m": e_on, "predictor": predictor, "episodes": rows}


def _predictor_lines(gates: dict) -> list[str]:
    """Section 5 of the document (``gate_signals``'s decisions)."""
    from agents.fall_predictor import FallPredictor

    rows = gates["episodes"]
    decided = [r for r in rows if r["decision"] is not None]
    falls, recoveries = [r for r in decided if r["fell"]], [r for r in decided if not r["fell"]]
    opened_falls = sum(r["decision"]["fall_predicted"] for r in falls)
    opened_recoveries = sum(r["decision"]["fall_predicted"] for r in recoveries)
    leads = sorted(r["duration_s"] - r["decision"]["time"] for r in falls if r["decision"]["fall_predicted"])
    e_on_mm, period_ms = 1e3 * gates["gate_on_m"], 1e3 * gates["period_s"]
    model = FallPredictor.load(gates["predictor"])
    history_ms = (model.frames - 1) * model.frame_stride * period_ms
    lines = [
        "",
        "## 5. The predicted-fall gate on the same episodes",
        "",
        f'The residual env\'s `gate_predictor="{gates["predictor"]}"` (`agents/predictors/`, fitted by',
        "`train.fall_predictor` on other episodes of this distribution) decides once, at the end of the",
        f"first {period_ms:.0f} ms step whose CoM error ends above {e_on_mm:.0f} mm, from {history_ms:.0f} ms of",
        "observations and of the base's CoM estimate; the gate then opens (fall predicted) or stays shut",
        f"for the episode. On the {len(rows)} episodes above it decided in {len(decided)}: {len(falls)} the base",
        f"then fell in, {len(recoveries)} it recovered from.",
        "",
        "| | decisions | gate opened (fall predicted) | gate kept shut |",
        "|---|---|---|---|",
        f"| base fell | {len(falls)} | {opened_falls} | {len(falls) - opened_falls} |",
        f"| base recovered | {len(recoveries)} | {opened_recoveries} | {len(recoveries) - opened_recoveries} |",
        "",
    ]
    if leads:
        lines.append(
            f"Where it opened and the base fell, the fall came {np.median(leads):.2f} s after the decision "
            f"(median; {leads[0]:.2f}-{leads[-1]:.2f} s). The CoM-error gate alone opens in all of them."
        )
    return lines


def _gate_lines(gates: dict) -> list[str]:
    """Section 4 of the document (``gate_signals``'s result)."""
    period_s, rows = gates["period_s"], gates["episodes"]
    stood = [r["signals"] for r in rows if not r["fell"]]
    fell = [r["signals"] for r in rows if r["fell"]]
    lines = [
        "",
        "## 4. Can a gate tell TSID-Adm's recoveries from its falls?",
        "",
        f"{len(rows)} episodes (reset seeds {rows[0]['seed']}-{rows[-1]['seed']}) of the hard conditions of",
        "`agents/trained/residual-ppo-gated` (its card's distribution), the base alone, every 10 ms:",
        f"it stood in {len(stood)} and fell in {len(fell)}. A gate that never opens where the base",
        "stands must open above the signal's largest value there; the falls in which the signal",
        "passes that value, and how early:",
        "",
        "| signal | largest where it stood | falls it passes it in | >= 0.3 s before | >= 0.5 s before |",
        "|---|---|---|---|---|",
    ]
    for j, name in enumerate(SIGNALS):
        top = max(s[:, j].max() for s in stood)
        leads = []
        for s in fell:
            over = np.flatnonzero(s[:, j] > top)
            leads.append((len(s) - over[0]) * period_s if over.size else -1.0)
        leads = np.array(leads)
        lines.append(
            f"| {name} | {1e3 * top:.0f} | {np.sum(leads >= 0)}/{len(fell)} | {np.sum(leads >= 0.3)} | "
            f"{np.sum(leads >= 0.5)} |"
        )
    peaks = sorted(1e3 * s[:, 0].max() for s in stood)
    e_on_mm = 1e3 * gates["gate_on_m"]
    lines += [
        "",
        "CoM error |c_hat - c*| = |(e_y, e_z)|, capture-point error |e_y + c_hat'_y / omega|. The largest CoM",
        f"error of each episode it stood [mm]: {', '.join(f'{p:.0f}' for p in peaks)}; the gate's {e_on_mm:.0f} mm",
        f"opens in {sum(p > e_on_mm for p in peaks)} of them.",
    ]
    return lines


def markdown(offsets: list[dict], randoms: list[dict], errors: list[dict], gates: dict) -> str:
    """The five sections (module docstring) as a Markdown document."""
    lines = [
        "# How much residual TSID-Adm tolerates",
        "",
        "Generated by `python -m train.residual_sensitivity docs/residual.md` (deterministic; the",
        "experiments are described in that module). They set the residual env's gate",
        "(`gate_com_error`, `agents/residual.py`) and the thresholds of the gated residual tried in",
        "`train/hyperparams/ppo.yml`.",
        "",
        "## 1. Constant residual offsets",
        "",
        "Falls out of 8 episodes (4 joints x 2 signs) with a residual held at the given share of",
        "the joint's torque limit (hips 300 N m, knees 1500 N) for 6 s; \\* marks the grounds where",
        "the base alone falls (std 0 in table 2).",
        "",
        "| alpha | noise | " + " | ".join(f"{100 * m:g} %" for m in OFFSETS) + " |",
        "|---|---|" + "---|" * len(OFFSETS),
    ]
    by_offset = {(r["alpha"], r["noise"], r["magnitude"]): r["falls"] for r in offsets}
    by_std = {(r["alpha"], r["noise"], r["std"]): r for r in randoms}
    for alpha, noise in GROUNDS:
        cells = []
        for m in OFFSETS:
            falls = by_offset[(alpha, noise, m)]
            text = f"{len(falls)}/8"
            if falls:
                joints = sorted({name.split()[1] for name, _, _ in falls})
                text += f" ({', '.join(joints)}; first at {min(t for _, _, t in falls):.2f} s)"
            cells.append(text)
        star = "\\*" if by_std[(alpha, noise, 0.0)]["fell"] else ""
        lines.append(f"| {alpha:g} | {'yes' if noise else 'no'}{star} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## 2. Random held residuals",
        "",
        "A residual drawn N(0, std^2) per joint every 10 ms, held and low-passed at 10 Hz, at",
        "`residual_scale` 0.05 (std 0.02 = 0.1 % of the torque limits); std 0 is the base alone.",
        "State cost [mm] / snap cost [m/s^4], F = fell.",
        "",
        "| alpha | noise | " + " | ".join(f"std {s:g}" for s in STDS) + " |",
        "|---|---|" + "---|" * len(STDS),
    ]
    for alpha, noise in GROUNDS:
        cells = []
        for std in STDS:
            r = by_std[(alpha, noise, std)]
            fell = f" F at {r['duration_s']:.2f} s" if r["fell"] else ""
            cells.append(f"{1e3 * r['state_cost_m']:.2f} / {r['snap_cost_m_s4']:.0f}{fell}")
        lines.append(f"| {alpha:g} | {'yes' if noise else 'no'} | " + " | ".join(cells) + " |")
    stood = [r for r in errors if not r["fell"]]
    fell = [r for r in errors if r["fell"]]
    peaks = np.array([r["max_error_m"] for r in stood])
    lines += [
        "",
        "## 3. TSID-Adm's estimated CoM error on the training distribution",
        "",
        f"{len(errors)} episodes (reset seeds {DISTRIBUTION_SEEDS}-{DISTRIBUTION_SEEDS + len(errors) - 1}) of the",
        "residual entry's distribution in `train/hyperparams/ppo.yml`, the base alone:",
        f"it stood in {len(stood)} and fell in {len(fell)}.",
        "",
        f"- Stood: the largest |c_hat - c*| of an episode was {1e3 * np.median(peaks):.1f} mm (median),",
        f"  {1e3 * np.percentile(peaks, 90):.1f} mm (90th percentile), {1e3 * peaks.max():.1f} mm (largest).",
        "- Fell: |c_hat - c*| 0.5, 0.3 and 0.1 s before the fall:",
        "",
        "| seed | alpha | noise | Coulomb | push | fell at [s] | 0.5 s before [mm] | 0.3 s | 0.1 s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in fell:
        e = [f"{1e3 * x:.1f}" for x in r["error_before_fall_m"]]
        lines.append(
            f"| {r['seed']} | {r['alpha']:.3f} | {'yes' if r['noise'] else 'no'} | {r['coulomb']} | "
            f"{'yes' if r['push'] else 'no'} | {r['duration_s']:.2f} | " + " | ".join(e) + " |"
        )
    lines += _gate_lines(gates)
    lines += _predictor_lines(gates)
    return "\n".join(lines) + "\n"


def main(argv: list[str]) -> int:
    """``python -m train.residual_sensitivity OUT.md``."""
    if len(argv) != 1:
        print("usage: python -m train.residual_sensitivity OUT.md", file=sys.stderr)
        return 2
    from train.hyperparameters import ALGORITHMS, load_hyperparams

    env_kwargs = load_hyperparams(ALGORITHMS["residual-ppo"]).env_kwargs
    hard = json.loads(GATED_CARD.read_text())["env_kwargs"]
    text = markdown(constant_offsets(), random_residuals(), base_com_errors(env_kwargs), gate_signals(hard))
    Path(argv[0]).write_text(text)
    print(f"wrote {argv[0]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
