"""Domain randomisation of ``VisoElasticBalance-v0``: what varies between episodes, and how.

``Randomization`` is the typed, validated configuration (the env's constructor ranges);
``Randomization.draw(rng, options)`` draws one episode's ``EpisodeFactors`` from it, after
``check_options`` has checked the ``reset`` options that fix some of them. Constructor ranges
and options of the same factor are checked against the same ``FACTOR_BOUNDS``. The draws
happen in one fixed order whatever the options, so a seed gives the same draws with or without
them; a batched env draws each robot's factors with its own generator through the same code.

=================  ==============================  ====================================
factor             drawn from                      option (fixes it for one episode)
=================  ==============================  ====================================
stiffness alpha    log-uniform ``stiffness_range``  ``stiffness`` (or ``scenario``)
damping ratio      uniform ``damping_ratio_range``  ``damping_ratio``
friction mu        uniform ``friction_range``       ``friction``
noise on/off       ``noise_probability``            ``noise`` (or ``scenario``)
noise scale        uniform ``noise_scale_range``    ``noise_scale``
torque filter      fixed ``torque_filter``, or on  ``torque_filter`` (or ``scenario``)
                   with noise if ``filter_with_noise``
Coulomb friction   fixed ``coulomb``, or            ``coulomb`` (or ``scenario``)
                   "published" with
                   ``coulomb_probability``
initial CoM speed  uniform ``init_com_speed_range`` ``init_com_speed``
its direction      +1, or +-1 if random_direction   ``init_direction``
push               ``push_probability``; time,      ``push`` (None or {time, duration,
                   duration, force uniform, sign    force})
=================  ==============================  ====================================
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from viscobal_env import validation
from viscobal_env.config import COULOMB_PRESETS
from viscobal_env.errors import ConfigError
from viscobal_env.scenarios import SCENARIOS, Scenario

#: Bounds of every randomised factor, (low, high, unit).
FACTOR_BOUNDS: dict[str, tuple[float, float, str]] = {
    "stiffness": (1e-4, 100.0, "[-] (alpha, K = alpha 2e5 N/m)"),
    "damping_ratio": (0.0, 10.0, "[-] (zeta, B = 2 zeta sqrt(K))"),
    "friction": (0.0, 10.0, "[-] (Coulomb coefficient mu)"),
    "noise_scale": (0.0, 100.0, "[-] (multiplier of the published sensor noise)"),
    "init_com_speed": (0.0, 2.0, "[m/s]"),
    "push_time": (0.0, 1e3, "[s]"),
    "push_duration": (0.0, 10.0, "[s]"),
    "push_force": (0.0, 1e4, "[N] (magnitude; the sign is drawn or given)"),
}
OPTION_KEYS = (
    "scenario", "stiffness", "damping_ratio", "friction", "noise", "noise_scale", "torque_filter", "coulomb",
    "init_com_speed", "init_direction", "push",
)  # fmt: skip
#: The factors a scenario fixes (``scenario=`` or ``options={"scenario": ...}``).
SCENARIO_FACTORS = ("stiffness", "noise", "torque_filter", "coulomb")
STUDY_COM_SPEED = 0.10896  # [m/s] lateral CoM speed of the study's initial state


@dataclass(frozen=True)
class EpisodeFactors:
    """The conditions of one episode (``info["factors"]`` at reset holds them as a dict)."""

    stiffness: float  # [-] alpha, K = alpha 2e5 N/m
    damping_ratio: float  # [-] zeta
    friction: float  # [-] mu
    noise: bool  # sensor noise on
    noise_scale: float  # [-] multiplier of the published noise
    torque_filter: bool  # 30 Hz torque low-pass
    coulomb: str  # joint Coulomb friction preset
    init_com_speed: float  # [m/s]
    init_direction: int  # +1 or -1
    push: dict[str, float] | None  # {"time" [s], "duration" [s], "force" [N, signed]} or None
    scenario: str | None = None  # the paper's condition, when one was asked for

    def as_dict(self) -> dict[str, Any]:
        """A JSON-serialisable copy."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["push"] = dict(self.push) if self.push is not None else None
        return out


def _range(name: str, value, *, positive: bool = False) -> tuple[float, float]:
    low, high, unit = FACTOR_BOUNDS[name]
    return validation.real_range(f"{name}_range", value, unit, low, high, positive=positive)


@dataclass(frozen=True)
class Randomization:
    """What varies between episodes (module docstring); every field is checked at construction.

    Raises:
        ConfigError: a range outside ``FACTOR_BOUNDS`` or not a (min, max) pair of reals, a
            probability outside [0, 1], a flag that is not a bool, an unknown preset or
            scenario, or a scenario combined with a factor it fixes.
    """

    stiffness_range: tuple[float, float] = (0.01, 1.0)
    damping_ratio_range: tuple[float, float] = (0.3, 0.3)
    friction_range: tuple[float, float] = (0.3, 0.3)
    noise_probability: float = 0.0
    noise_scale_range: tuple[float, float] = (1.0, 1.0)
    torque_filter: bool = False
    #: a noisy episode also gets the 30 Hz torque filter, as the paper's noisy conditions
    filter_with_noise: bool = False
    coulomb: str = "off"
    #: chance of an episode with the published joint Coulomb friction (else ``coulomb``)
    coulomb_probability: float = 0.0
    init_com_speed_range: tuple[float, float] = (STUDY_COM_SPEED, STUDY_COM_SPEED)
    random_direction: bool = False
    push_probability: float = 0.0
    push_time_range: tuple[float, float] = (0.5, 3.0)
    push_duration_range: tuple[float, float] = (0.05, 0.2)
    push_force_range: tuple[float, float] = (50.0, 200.0)
    scenario: str | None = None

    def __post_init__(self) -> None:
        checked = {
            "stiffness_range": _range("stiffness", self.stiffness_range, positive=True),
            "damping_ratio_range": _range("damping_ratio", self.damping_ratio_range),
            "friction_range": _range("friction", self.friction_range),
            "noise_scale_range": _range("noise_scale", self.noise_scale_range),
            "init_com_speed_range": _range("init_com_speed", self.init_com_speed_range),
            "push_time_range": _range("push_time", self.push_time_range),
            "push_duration_range": _range("push_duration", self.push_duration_range),
            "push_force_range": _range("push_force", self.push_force_range),
            "noise_probability": validation.probability("noise_probability", self.noise_probability),
            "push_probability": validation.probability("push_probability", self.push_probability),
            "coulomb_probability": validation.probability("coulomb_probability", self.coulomb_probability),
            "filter_with_noise": validation.flag("filter_with_noise", self.filter_with_noise),
            "torque_filter": validation.flag("torque_filter", self.torque_filter),
            "random_direction": validation.flag("random_direction", self.random_direction),
            "coulomb": validation.choice("coulomb", self.coulomb, COULOMB_PRESETS),
        }
        if checked["coulomb_probability"] > 0.0 and checked["coulomb"] != "off":
            raise ConfigError(
                f"coulomb_probability > 0 draws between 'published' and 'off'; coulomb must then be 'off', "
                f"got coulomb={checked['coulomb']!r}"
            )
        if self.scenario is not None:
            validation.choice("scenario", self.scenario, SCENARIOS)
            fixed = {
                "stiffness_range": checked["stiffness_range"] != (0.01, 1.0),
                "noise_probability": checked["noise_probability"] != 0.0,
                "torque_filter": checked["torque_filter"],
                "coulomb": checked["coulomb"] != "off",
                "coulomb_probability": checked["coulomb_probability"] != 0.0,
                "filter_with_noise": checked["filter_with_noise"],
            }
            clash = [name for name, given in fixed.items() if given]
            if clash:
                raise ConfigError(
                    f"scenario={self.scenario!r} fixes {', '.join(SCENARIO_FACTORS)}; do not also pass {clash}"
                )
        for name, value in checked.items():
            object.__setattr__(self, name, value)

    def with_changes(self, **changes: Any) -> Randomization:
        """A copy with ``changes`` (fields of this class) applied, checked as at construction.

        Raises:
            ConfigError: a name that is not a field, or a value the constructor refuses.
        """
        fields = [f.name for f in dataclasses.fields(self)]
        unknown = sorted(set(changes) - set(fields))
        if unknown:
            raise ConfigError(f"randomisation changes must be fields of Randomization {fields}, got {unknown}")
        return dataclasses.replace(self, **changes)

    def draw(self, rng: np.random.Generator, options: dict[str, Any] | None = None) -> EpisodeFactors:
        """One episode's factors: drawn, then fixed by the scenario and by ``options``.

        ``options`` must come from ``check_options``. The scenario of ``options`` wins over
        this configuration's; the other options then fix their factors.
        """
        options = options or {}
        lo, hi = np.log(self.stiffness_range)
        f: dict[str, Any] = {
            "stiffness": float(np.exp(rng.uniform(lo, hi))),
            "damping_ratio": float(rng.uniform(*self.damping_ratio_range)),
            "friction": float(rng.uniform(*self.friction_range)),
            "noise": bool(rng.uniform() < self.noise_probability),
            "noise_scale": float(rng.uniform(*self.noise_scale_range)),
            "torque_filter": self.torque_filter,
            "coulomb": self.coulomb,
            "init_com_speed": float(rng.uniform(*self.init_com_speed_range)),
            "init_direction": int(rng.choice([-1, 1])) if self.random_direction else 1,
            "push": None,
        }
        if rng.uniform() < self.push_probability:
            f["push"] = {
                "time": float(rng.uniform(*self.push_time_range)),
                "duration": float(rng.uniform(*self.push_duration_range)),
                "force": float(rng.uniform(*self.push_force_range) * rng.choice([-1.0, 1.0])),
            }
        # drawn last and only when asked for, so the draws of the settings above stay the same
        if self.coulomb_probability > 0.0 and rng.uniform() < self.coulomb_probability:
            f["coulomb"] = "published"
        if self.filter_with_noise and f["noise"]:
            f["torque_filter"] = True
        sc: Scenario | None = options.get("scenario", SCENARIOS[self.scenario] if self.scenario else None)
        if sc is not None:
            f.update(
                stiffness=sc.alpha,
                noise=sc.noisy,
                torque_filter=sc.noisy,
                coulomb="published" if sc.coulomb else "off",
                scenario=sc.name,
            )
        f.update((key, value) for key, value in options.items() if key != "scenario")
        return EpisodeFactors(**f)


def _option(name: str, value, *, positive: bool = False) -> float:
    low, high, unit = FACTOR_BOUNDS[name]
    v = validation.real(f"option {name}", value, unit, low, high)
    if positive and v <= 0.0:
        raise ConfigError(f"option {name} must be a finite number in ({low:g}, {high:g}] {unit}, got {value!r}")
    return v


def check_push(value) -> dict[str, float] | None:
    """A push option: None, or {"time" [s], "duration" [s], "force" [N, signed]} within ``FACTOR_BOUNDS``."""
    if value is None:
        return None
    keys = ("time", "duration", "force")
    if not isinstance(value, Mapping) or set(value) != set(keys):
        raise ConfigError(
            f"option push must be None or a dict with keys time [s], duration [s], force [N], got {value!r}"
        )
    push = {}
    for key in keys:
        low, high, unit = FACTOR_BOUNDS[f"push_{key}"]
        push[key] = validation.real(f"option push[{key!r}]", value[key], unit, -high if key == "force" else low, high)
    return push


def check_options(options) -> dict[str, Any]:
    """Validate ``reset(options=...)``: known keys, typed and bounded like the constructor's ranges.

    Returns the options with numbers as floats, flags as bools and the scenario as its record.

    Raises:
        ConfigError: ``options`` is not a dict, a key is unknown, or a value has the wrong type or
            lies outside ``FACTOR_BOUNDS`` (the message names the option, the range and the unit).
    """
    opts = validation.mapping("reset options", options, OPTION_KEYS)
    out: dict[str, Any] = {}
    for key, value in opts.items():
        if key == "scenario":
            out[key] = SCENARIOS[validation.choice("option scenario", value, SCENARIOS)]
        elif key in ("noise", "torque_filter"):
            out[key] = validation.flag(f"option {key}", value)
        elif key == "coulomb":
            out[key] = validation.choice("option coulomb", value, COULOMB_PRESETS)
        elif key == "init_direction":
            if not validation.is_real(value) or value not in (-1, 1):
                raise ConfigError(f"option init_direction must be +1 or -1, got {value!r}")
            out[key] = int(value)
        elif key == "push":
            out[key] = check_push(value)
        else:
            out[key] = _option(key, value, positive=key == "stiffness")
    return out
