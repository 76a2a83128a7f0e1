"""Input checks shared by every public entry point: errors name the field, the range, the unit."""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from viscobal_env.errors import ConfigError, DimensionError


def check_positive(name: str, value: float, unit: str) -> None:
    """Raise ``ConfigError`` unless ``value`` is a finite number > 0."""
    if not is_real(value) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{name} must be a finite number > 0 {unit}, got {value!r}")


def check_nonnegative(name: str, value: float, unit: str) -> None:
    """Raise ``ConfigError`` unless ``value`` is a finite number >= 0."""
    if not is_real(value) or not math.isfinite(value) or value < 0:
        raise ConfigError(f"{name} must be a finite number >= 0 {unit}, got {value!r}")


def check_finite(name: str, value: float, unit: str) -> None:
    """Raise ``ConfigError`` unless ``value`` is a finite number."""
    if not is_real(value) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number {unit}, got {value!r}")


def as_vector(name: str, value, size: int, unit: str) -> np.ndarray:
    """Return ``value`` as a finite float64 vector of shape ``(size,)`` or raise."""
    if isinstance(value, (str, bytes)):
        raise DimensionError(f"{name} must be {size} numbers [{unit}], got {value!r}")
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{name} must be {size} real numbers [{unit}], got {value!r} ({exc})") from None
    if arr.shape != (size,):
        raise DimensionError(f"{name} must have shape ({size},) [{unit}], got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite [{unit}], got {arr.tolist()}")
    return arr


def is_real(value) -> bool:
    """True for Python and NumPy integers and floats, False for bools and everything else."""
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)


def real(name: str, value, unit: str, low: float = -math.inf, high: float = math.inf) -> float:
    """``value`` as a float, or ``ConfigError`` unless it is a finite real number in [low, high].

    Python and NumPy integers and floats are accepted (``np.float32(0.1)`` included); bools,
    strings, complex numbers and containers are not.
    """
    if not is_real(value) or not math.isfinite(value) or not low <= value <= high:
        raise ConfigError(f"{name} must be a finite number in [{low:g}, {high:g}] {unit}, got {value!r}")
    return float(value)


def flag(name: str, value) -> bool:
    """``value`` as a bool, or ``ConfigError`` unless it is a Python or NumPy bool (no truthiness)."""
    if not isinstance(value, (bool, np.bool_)):
        raise ConfigError(f"{name} must be True or False, got {value!r}")
    return bool(value)


def choice(name: str, value, choices) -> str:
    """``value`` if it is one of the strings ``choices``, else ``ConfigError`` listing them."""
    if not isinstance(value, str) or value not in choices:
        raise ConfigError(f"{name} must be one of {sorted(choices)}, got {value!r}")
    return value


def real_range(name: str, value, unit: str, low: float, high: float, *, positive: bool = False) -> tuple[float, float]:
    """A (min, max) pair of finite reals with low <= min <= max <= high (min > 0 if ``positive``)."""
    expected = f"a (min, max) pair with {low:g} {'<' if positive and low <= 0 else '<='} min <= max <= {high:g} {unit}"
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ConfigError(f"{name} must be {expected}, got {value!r}")
    a, b = value[0], value[1]
    if not (is_real(a) and is_real(b) and math.isfinite(a) and math.isfinite(b)):
        raise ConfigError(f"{name} must be {expected}, got {value!r}")
    if not (low <= a <= b <= high) or (positive and a <= 0):
        raise ConfigError(f"{name} must be {expected}, got {value!r}")
    return float(a), float(b)


def probability(name: str, value) -> float:
    """``value`` as a float in [0, 1], or ``ConfigError``."""
    return real(name, value, "(a probability)", 0.0, 1.0)


def integer(name: str, value, low: int, high: int | None = None) -> int:
    """``value`` as an int in [low, high] (Python or NumPy integer, not bool), or ``ConfigError``."""
    if (
        isinstance(value, bool)
        or not isinstance(value, (int, np.integer))
        or value < low
        or (high is not None and value > high)
    ):
        bound = f"in [{low}, {high}]" if high is not None else f">= {low}"
        raise ConfigError(f"{name} must be an integer {bound}, got {value!r}")
    return int(value)


def mapping(name: str, value, keys) -> dict:
    """``value`` as a dict whose keys are all among the strings ``keys`` (None gives {})."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{name} must be a dict (or None) with keys among {sorted(keys)}, got {value!r}")
    unknown = [key for key in value if not isinstance(key, str) or key not in keys]
    if unknown:
        raise ConfigError(f"{name} keys must be among {sorted(keys)}, got unknown key(s) {unknown!r}")
    return dict(value)


def real_array(name: str, value, shape: tuple[int, ...], meaning: str) -> np.ndarray:
    """``value`` as a C-contiguous float64 array of ``shape`` (NaN and inf are the caller's to check).

    Any real dtype is accepted (and converted); ``meaning`` says what the entries are.

    Raises:
        TypeError: the entries are not real numbers (bool, complex, strings, objects, None).
        ValueError: ``value`` is not array-like, or its shape is not ``shape``.
    """
    if type(value) is np.ndarray and value.dtype == np.float64 and value.flags.c_contiguous:
        arr = value
    else:
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be an array of shape {shape} ({meaning}), got {value!r} ({exc})") from None
        if arr.dtype.kind not in "fiu":
            raise TypeError(
                f"{name} must hold real numbers (a float array of shape {shape}: {meaning}), "
                f"got dtype {arr.dtype} ({value!r})"
            )
        arr = np.ascontiguousarray(arr, dtype=np.float64)
    if arr.shape != shape:
        raise ValueError(f"{name} must have shape {shape} ({meaning}), got shape {arr.shape}")
    return arr
