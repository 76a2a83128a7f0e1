"""The reward of ``VisoElasticBalance-v0``, per 1 ms control step, in two forms.

With e = c - c* the CoM error at the start of the step [m] and s the CoM snap [m/s^4] (the
finite difference of the force-based jerk, as the paper's snap cost):

``"bounded"`` (the default)::

    r = w_alive + w_state exp(-|e|^2 / sigma_c^2) + w_snap exp(-|s|^2 / sigma_s^2)   in [0, 1]
    r_fall = -w_fall   once, on the step that ends the episode by a fall, a divergence,
                       an observation outside its envelope or a policy's give-up

with w = (0.5, 0.3, 0.2), w_fall = 100 and sigma_c = 5 mm, sigma_s = 200 m/s^4. Every step
alive earns at least w_alive > 0, so surviving always pays more than falling; the kernels
separate a good controller (|e| ~ 2 mm: 0.85 of w_state; snap ~ 50: 0.94 of w_snap) from a
mediocre one (1 cm: 0.02; snap 500: 0.002).

``"quadratic"`` (the env's first reward)::

    r = w_alive - w_state |e|^2 - w_snap |s|^2,   w = (1, 1e4 / m^2, 1e-6 s^8 / m^2), no fall term

unbounded below (snap dominates: -1.5e9 per step was seen under exploration), kept for
comparison. ``Reward.terms`` returns each term; they sum to the reward and the env puts them in
``info["reward_alive" | "reward_state" | "reward_snap" | "reward_fall"]``.

The terms are computed by one compiled function, ``reward_terms``, on the packed parameters
``Reward.packed`` (``RW_*`` offsets): the env's compiled step (single and batched alike, see
``viscobal_env.env_core``) and ``Reward.terms`` call it, so every path gives the same bits.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from viscobal_env import validation
from viscobal_env.errors import ConfigError
from viscobal_env.jit import kernel

REWARDS = ("bounded", "quadratic")
#: The ``info`` keys of the reward's terms, which sum to the step's reward.
INFO_KEYS = ("reward_alive", "reward_state", "reward_snap", "reward_fall")
DEFAULT_WEIGHTS = {
    "bounded": {"alive": 0.5, "state": 0.3, "snap": 0.2, "fall": 100.0},
    "quadratic": {"alive": 1.0, "state": 1.0e4, "snap": 1.0e-6},
}
DEFAULT_WIDTHS = {"state": 0.005, "snap": 200.0}  # sigma_c [m], sigma_s [m/s^4]
#: Bounds of each weight (a finite weight keeps the reward finite on the bounded state).
WEIGHT_BOUNDS = (0.0, 1e12)
#: Layout of ``Reward.packed``: form (0 bounded, 1 quadratic), weights alive/state/snap,
#: 1/sigma_c^2 [1/m^2], 1/sigma_s^2 [s^8/m^2], fall penalty (positive).
RW_KIND, RW_ALIVE, RW_STATE, RW_SNAP, RW_INV_C2, RW_INV_S2, RW_FALL = range(7)
REWARD_PARAMS_SIZE = 7


@kernel
def reward_terms(params, state_sq, snap_sq):
    """(alive, state, snap) terms of one step from |e|^2 [m^2] and |s|^2 [m^2/s^8] (module docstring)."""
    if params[RW_KIND] == 0.0:
        return (
            params[RW_ALIVE],
            params[RW_STATE] * np.exp(-state_sq * params[RW_INV_C2]),
            params[RW_SNAP] * np.exp(-snap_sq * params[RW_INV_S2]),
        )
    return params[RW_ALIVE], -params[RW_STATE] * state_sq, -params[RW_SNAP] * snap_sq


class Reward:
    """One of ``REWARDS`` with its weights and (bounded form) kernel widths (module docstring)."""

    def __init__(
        self,
        kind: str = "bounded",
        weights: Mapping[str, float] | None = None,
        widths: Mapping[str, float] | None = None,
    ) -> None:
        self.kind = validation.choice("reward", kind, REWARDS)
        low, high = WEIGHT_BOUNDS
        self.weights = dict(DEFAULT_WEIGHTS[self.kind])
        for key, value in validation.mapping("reward_weights", weights, self.weights).items():
            self.weights[key] = validation.real(f"reward_weights[{key!r}]", value, "[per step]", low, high)
        self.widths = dict(DEFAULT_WIDTHS)
        for key, value in validation.mapping("reward_widths", widths, self.widths).items():
            unit = "[m]" if key == "state" else "[m/s^4]"
            self.widths[key] = validation.real(f"reward_widths[{key!r}]", value, unit, 1e-9, 1e12)
        if self.kind == "quadratic" and widths:
            raise ConfigError("reward_widths apply to reward='bounded' only, got reward='quadratic'")
        w = self.weights
        self.packed = np.array(
            [
                float(REWARDS.index(self.kind)), w["alive"], w["state"], w["snap"],
                1.0 / self.widths["state"] ** 2, 1.0 / self.widths["snap"] ** 2, w.get("fall", 0.0),
            ]
        )  # fmt: skip

    def terms(self, state_sq: float, snap_sq: float) -> tuple[float, float, float]:
        """(alive, state, snap) terms of one step from |e|^2 [m^2] and |s|^2 [m^2/s^8]."""
        alive, state, snap = reward_terms(self.packed, float(state_sq), float(snap_sq))
        return float(alive), float(state), float(snap)

    @property
    def fall_penalty(self) -> float:
        """The (positive) penalty of a failed episode's last step; 0 for the quadratic form."""
        return self.weights.get("fall", 0.0)

    def config(self) -> dict:
        """A JSON-serialisable description."""
        return {"reward": self.kind, "reward_weights": dict(self.weights), "reward_widths": dict(self.widths)}
