"""Simulator configuration: contact law, time stepping, torque pipeline (docs/model.md §2)."""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from viscobal_env.errors import ConfigError
from viscobal_env.validation import check_finite, check_nonnegative, check_positive

#: The control period of the study [s]: one controller call, one ``Simulator.step``, one env step.
CONTROL_PERIOD = 1.0e-3
#: Contact stiffness per foot and axis at alpha = 1 [N/m]: K = alpha * NOMINAL_STIFFNESS.
NOMINAL_STIFFNESS = 2.0e5

#: Stiffness multipliers alpha of the paper's three grounds: K = alpha * 2e5 N/m.
STIFFNESS_PRESETS: dict[str, float] = {"soft": 0.01, "medium": 0.1, "stiff": 1.0}

#: Joint Coulomb friction (rhip [N m], rknee [N], lhip [N m], lknee [N]).
#: "published": what every published figure simulated. The published code configured
#: 0.4 * (1, 10, 1, 10) but indexed it shifted by one, so hips got 4 N m and knees 0.4 N.
#: "intended": the configured values as the code's comment and the paper state them.
COULOMB_PRESETS: dict[str, tuple[float, float, float, float]] = {
    "off": (0.0, 0.0, 0.0, 0.0),
    "published": (4.0, 0.4, 4.0, 0.4),
    "intended": (0.4, 4.0, 0.4, 4.0),
}


#: Sub-step schemes: v+ = v + dt v', q+ = q (+) dt (v + w dt v') with weight w.
#: "published" (w = 1/2) is the authors' scheme; it is not symplectic: on an undamped
#: oscillator of frequency omega its energy grows at the rate dt omega^2 / 2 per second.
#: "symplectic" (w = 1, i.e. q+ = q (+) dt v+) keeps the energy of conservative systems bounded.
INTEGRATORS: dict[str, float] = {"published": 0.5, "symplectic": 1.0}


def parse_stiffness(value: str | float) -> float:
    """Stiffness multiplier alpha from a preset name (soft, medium, stiff) or a number > 0."""
    if isinstance(value, str):
        key = value.strip().lower()
        if key in STIFFNESS_PRESETS:
            return STIFFNESS_PRESETS[key]
        try:
            alpha = float(key)
        except ValueError:
            raise ConfigError(
                f"stiffness must be one of {sorted(STIFFNESS_PRESETS)} or a multiplier > 0, got {value!r}"
            ) from None
    else:
        alpha = value
    check_positive("stiffness multiplier alpha", alpha, "(K = alpha * 2e5 N/m)")
    return float(alpha)


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    """Everything that defines the simulated physics and its time stepping.

    Defaults reproduce the published noiseless runs on stiff ground (alpha = 1).
    Derived quantities (stiffness, damping, sub-step) are properties, never stored.
    """

    stiffness_multiplier: float = 1.0  # [-] alpha; K = alpha * nominal_stiffness
    nominal_stiffness: float = NOMINAL_STIFFNESS  # [N/m] per foot and axis at alpha = 1
    damping_ratio: float = 0.3  # [-] zeta in B = 2 zeta sqrt(K) (no mass term, as published)
    friction_coefficient: float = 0.3  # [-] mu of the slip saturation |f_y| <= mu f_z
    slip: bool = True  # saturate the tangential force at the friction cone
    control_period: float = CONTROL_PERIOD  # [s] one call of Simulator.step
    n_substeps: int = 10  # [-] integration sub-steps per control period
    torque_filter_cutoff_hz: float | None = None  # [Hz] first-order torque low-pass; None = off
    joint_coulomb: str | tuple[float, float, float, float] = "off"  # preset name or 4 values
    integrator: str = "published"  # "published" (midpoint position update) or "symplectic"
    force_lag: bool = True  # published: each sub-step uses the previous sub-step's force
    max_contact_force: float = 1.0e5  # [N] any |f| beyond this marks the step diverged
    joint_spring_stiffness: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # [N m/rad, N/m]
    joint_spring_rest: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # [rad, m]

    def __post_init__(self) -> None:
        check_positive("stiffness_multiplier", self.stiffness_multiplier, "[-]")
        check_positive("nominal_stiffness", self.nominal_stiffness, "[N/m]")
        check_nonnegative("damping_ratio", self.damping_ratio, "[-]")
        check_nonnegative("friction_coefficient", self.friction_coefficient, "[-]")
        check_positive("control_period", self.control_period, "[s]")
        if isinstance(self.n_substeps, bool) or not isinstance(self.n_substeps, (int, np.integer)):
            raise ConfigError(f"n_substeps must be an integer >= 1, got {self.n_substeps!r}")
        if self.n_substeps < 1:
            raise ConfigError(f"n_substeps must be an integer >= 1, got {self.n_substeps}")
        if self.torque_filter_cutoff_hz is not None:
            check_positive("torque_filter_cutoff_hz", self.torque_filter_cutoff_hz, "[Hz] (or None for off)")
        check_positive("max_contact_force", self.max_contact_force, "[N]")
        if self.integrator not in INTEGRATORS:
            raise ConfigError(f"integrator must be one of {sorted(INTEGRATORS)}, got {self.integrator!r}")
        _ = self.coulomb_friction  # validates the preset or values
        for name in ("joint_spring_stiffness", "joint_spring_rest"):
            values = getattr(self, name)
            if len(values) != 4:
                raise ConfigError(f"{name} must have 4 entries (rhip, rknee, lhip, lknee), got {values!r}")
            for value in values:
                check_finite(name, value, "[N m/rad, N/m or rad, m]")
        for value in self.joint_spring_stiffness:
            check_nonnegative("joint_spring_stiffness", value, "[N m/rad, N/m]")
        self._warn_if_coarse()

    @property
    def stiffness(self) -> float:
        """Contact stiffness K per foot and axis [N/m]."""
        return self.stiffness_multiplier * self.nominal_stiffness

    @property
    def damping(self) -> float:
        """Contact damping B = 2 zeta sqrt(K) [N s/m] (the paper's definition, no mass)."""
        return 2.0 * self.damping_ratio * math.sqrt(self.stiffness)

    @property
    def sub_dt(self) -> float:
        """Integration sub-step [s]."""
        return self.control_period / self.n_substeps

    @property
    def coulomb_friction(self) -> tuple[float, float, float, float]:
        """Joint Coulomb friction magnitudes (rhip [N m], rknee [N], lhip [N m], lknee [N])."""
        value = self.joint_coulomb
        if isinstance(value, str):
            if value not in COULOMB_PRESETS:
                raise ConfigError(f"joint_coulomb must be one of {sorted(COULOMB_PRESETS)} or 4 values, got {value!r}")
            return COULOMB_PRESETS[value]
        values = tuple(float(x) for x in value)
        if len(values) != 4:
            raise ConfigError(f"joint_coulomb must have 4 entries (rhip, rknee, lhip, lknee), got {value!r}")
        for x in values:
            check_nonnegative("joint_coulomb", x, "[N m, N]")
        return values  # type: ignore[return-value]

    def to_dict(self) -> dict[str, Any]:
        """Plain-data form (JSON-serialisable)."""
        out = dataclasses.asdict(self)
        for key, value in out.items():
            if isinstance(value, tuple):
                out[key] = list(value)
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> SimConfig:
        """Inverse of ``to_dict``; unknown keys raise ``ConfigError`` naming them."""
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ConfigError(f"unknown SimConfig keys {unknown}; valid keys are {sorted(names)}")
        kwargs = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        return cls(**kwargs)

    def replace(self, **changes: Any) -> SimConfig:
        """A copy with some fields changed (validated)."""
        return self.from_dict({**self.to_dict(), **changes})

    def _warn_if_coarse(self) -> None:
        # The stiffest mode is a foot (shank, 1.75 kg) on its contact spring; explicit stepping
        # needs omega * dt well below 1 to stay accurate.
        omega = math.sqrt(self.stiffness / 1.74762)
        if omega * self.sub_dt > 0.3:
            warnings.warn(
                f"sub-step {self.sub_dt:.3g} s is coarse for K = {self.stiffness:.3g} N/m "
                f"(omega * dt = {omega * self.sub_dt:.2f} > 0.3): expect inaccurate or unstable contacts; "
                "raise n_substeps",
                stacklevel=3,
            )
