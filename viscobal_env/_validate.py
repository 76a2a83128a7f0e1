"""Input checks shared by every public entry point: errors name the field, the range, the unit."""

from __future__ import annotations

import math

import numpy as np

from viscobal_env.errors import ConfigError, DimensionError


def check_positive(name: str, value: float, unit: str) -> None:
    """Raise ``ConfigError`` unless ``value`` is a finite number > 0."""
    if not _is_real(value) or not math.isfinite(value) or value <= 0:
        raise ConfigError(f"{name} must be a finite number > 0 {unit}, got {value!r}")


def check_nonnegative(name: str, value: float, unit: str) -> None:
    """Raise ``ConfigError`` unless ``value`` is a finite number >= 0."""
    if not _is_real(value) or not math.isfinite(value) or value < 0:
        raise ConfigError(f"{name} must be a finite number >= 0 {unit}, got {value!r}")


def check_finite(name: str, value: float, unit: str) -> None:
    """Raise ``ConfigError`` unless ``value`` is a finite number."""
    if not _is_real(value) or not math.isfinite(value):
        raise ConfigError(f"{name} must be a finite number {unit}, got {value!r}")


def as_vector(name: str, value, size: int, unit: str) -> np.ndarray:
    """Return ``value`` as a finite float64 vector of shape ``(size,)`` or raise."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise DimensionError(f"{name} must have shape ({size},) [{unit}], got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite [{unit}], got {arr.tolist()}")
    return arr


def _is_real(value) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
