"""A learned fall predictor for the residual env's gate: will the base controller fall from here?

The CoM-error gate of ``agents.residual`` opens wherever the base's estimated CoM error passes
e_on, also in the episodes TSID-Adm would recover from alone. A ``FallPredictor`` decides once,
at that moment, whether the base is heading for a fall; the gate then opens as before (fall
predicted) or stays shut for the rest of the episode (recovery predicted), so that an episode the
base recovers from is, unless the predictor errs, the base's bit for bit.

**Inputs** (what the residual's wrapper has on a robot, no simulator state): one *frame* per
policy step, taken at its end,

    frame = (observation (23, as the policy sees it, noisy when noise is on),
             c_hat - c* (2) [m], c_hat' (2) [m/s]: the base controller's own CoM estimate),

and the predictor's features are ``frames`` frames ``frame_stride`` policy steps apart, newest
first, ending at the decision step (earlier than the episode's first frame: its first frame).

**Model**: logistic regression on standardised features,

    z = w . (x - mean) / scale + b,   fall predicted  <=>  z > threshold,

fitted and thresholded by ``train.fall_predictor`` (which records its data, cross-validation and
the choice of threshold in the file's ``"training"`` entry). Files are JSON; the shipped ones live
in ``agents/predictors/`` and are named by their stem (``"tsid-adm-hard"``).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from viscobal_env.errors import ConfigError

#: Values per frame: the 23 observations, the base's estimated CoM offset (y, z) and velocity (y, z).
FRAME_SIZE = 27
#: Where the shipped predictors live.
PREDICTOR_DIR = Path(__file__).resolve().parent / "predictors"
#: Keys of a predictor file (``"training"`` is provenance, free-form).
FIELDS = ("frames", "frame_stride", "policy_period", "e_on", "mean", "scale", "weights", "bias", "threshold")


def frame(observation: np.ndarray, base) -> np.ndarray:
    """One frame (module docstring) from the policy's observation and the base ``ControllerPolicy``."""
    return np.concatenate([np.asarray(observation, dtype=np.float64).ravel(), base.com_offset(), base.com_velocity()])


def stacked(frames: list[np.ndarray], n_frames: int, stride: int) -> np.ndarray:
    """The features at the newest of ``frames`` (oldest first): ``n_frames`` frames ``stride`` apart, newest first."""
    last = len(frames) - 1
    return np.concatenate([frames[max(last - j * stride, 0)] for j in range(n_frames)])


def _vector(name: str, value, size: int, positive: bool = False) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (size,) or not np.all(np.isfinite(array)) or (positive and not np.all(array > 0.0)):
        kind = "positive finite" if positive else "finite"
        raise ConfigError(f"fall predictor {name} must be {size} {kind} numbers, got shape {array.shape}")
    return array


class FallPredictor:
    """Logistic fall predictor on stacked frames (module docstring).

    Args:
        frames: frames per feature vector, >= 1.
        frame_stride: policy steps between frames, >= 1.
        policy_period: the residual env's policy period it was fitted at [control steps of 1 ms].
        e_on: the CoM error [m] at which it decides (the gate's e_on it was fitted for).
        mean, scale: the standardisation of the frames * 27 features (scale > 0).
        weights, bias: the logistic model on standardised features.
        threshold: z above which a fall is predicted.
        training: provenance (free-form, JSON-serialisable).
    """

    def __init__(self, frames, frame_stride, policy_period, e_on, mean, scale, weights, bias, threshold, training=None):
        for name, value in (("frames", frames), ("frame_stride", frame_stride), ("policy_period", policy_period)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ConfigError(f"fall predictor {name} must be an integer >= 1, got {value!r}")
        size = frames * FRAME_SIZE
        self.frames, self.frame_stride, self.policy_period = frames, frame_stride, policy_period
        self.mean = _vector("mean", mean, size)
        self.scale = _vector("scale", scale, size, positive=True)
        self.weights = _vector("weights", weights, size)
        for name, value in (("e_on", e_on), ("bias", bias), ("threshold", threshold)):
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
                raise ConfigError(f"fall predictor {name} must be a finite number, got {value!r}")
        self.e_on, self.bias, self.threshold = float(e_on), float(bias), float(threshold)
        self.training = training if training is not None else {}

    @classmethod
    def load(cls, name_or_path: str) -> FallPredictor:
        """A shipped predictor by name (``agents/predictors/<name>.json``) or a JSON file by path."""
        if not isinstance(name_or_path, str):
            raise ConfigError(f"gate_predictor must be a predictor name or a .json path, got {name_or_path!r}")
        path = Path(name_or_path) if name_or_path.endswith(".json") else PREDICTOR_DIR / f"{name_or_path}.json"
        if not path.is_file():
            shipped = sorted(p.stem for p in PREDICTOR_DIR.glob("*.json"))
            raise ConfigError(
                f"gate_predictor must name a shipped predictor {shipped} or a .json file, got {name_or_path!r} "
                f"(no file {path})"
            )
        data = json.loads(path.read_text())
        missing = [key for key in FIELDS if key not in data]
        if missing:
            raise ConfigError(f"fall predictor file {path} lacks {missing}")
        return cls(**{key: data[key] for key in FIELDS}, training=data.get("training"))

    def to_dict(self) -> dict[str, Any]:
        """The JSON form that ``load`` reads."""
        out: dict[str, Any] = {"frames": self.frames, "frame_stride": self.frame_stride,
                               "policy_period": self.policy_period, "e_on": self.e_on}  # fmt: skip
        out.update({key: getattr(self, key).tolist() for key in ("mean", "scale", "weights")})
        out.update({"bias": self.bias, "threshold": self.threshold, "training": self.training})
        return out

    def logit(self, features: np.ndarray) -> float:
        """The logit z = w . (x - mean) / scale + b of one feature vector (or of each row of a matrix)."""
        return ((np.asarray(features) - self.mean) / self.scale) @ self.weights + self.bias

    def predicts_fall(self, frames: list[np.ndarray]) -> tuple[bool, float]:
        """(z > threshold, z) at the newest of ``frames`` (oldest first)."""
        z = float(self.logit(stacked(frames, self.frames, self.frame_stride)))
        return z > self.threshold, z
