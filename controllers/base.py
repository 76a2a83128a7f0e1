"""The controller interface: reset at episode start, then one call per 1 ms control step."""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from viscobal_env.sensors import Measurement


@runtime_checkable
class Controller(Protocol):
    """A feedback law from measurements to joint torques.

    ``compute`` returns (rhip [N m], rknee [N], lhip [N m], lknee [N]), shape (4,). A
    controller owns its model workspace and internal state; ``reset`` clears that state.
    """

    def reset(self, meas: Measurement) -> None:
        """Start an episode from the first measurement."""
        ...

    def compute(self, meas: Measurement) -> np.ndarray:
        """Joint torques for this control step."""
        ...
