"""When the robot counts as fallen: the episode-ending criteria shared by the env and the experiments."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viscobal_env.validation import check_positive


@dataclass(frozen=True, kw_only=True)
class FallCriteria:
    """When an episode counts as a fall (the robot is lost even if the physics is finite)."""

    max_base_tilt: float = 0.7  # [rad] |theta| beyond this is a fall
    min_com_height: float = 0.25  # [m] CoM below this is a fall (nominal 0.41-0.53 m standing)

    def __post_init__(self) -> None:
        check_positive("max_base_tilt", self.max_base_tilt, "[rad]")
        check_positive("min_com_height", self.min_com_height, "[m]")

    def why_fallen(self, q: np.ndarray, com_z: float) -> str:
        """Why the robot counts as fallen at (q, CoM height), or "" if it has not fallen."""
        tilt = abs(float(np.arctan2(q[3], q[2])))
        if tilt > self.max_base_tilt:
            return f"base tilt {tilt:.3f} rad > max_base_tilt {self.max_base_tilt} rad"
        if com_z < self.min_com_height:
            return f"CoM height {com_z:.3f} m < min_com_height {self.min_com_height} m"
        return ""
