"""A model-light standing controller: joint PD around the initial posture plus static torques.

    tau = tau_0 + K_p (q_j,0 - q_j) - K_d q_j'

tau_0 balances gravity against the contact forces measured at reset (``static_torques``);
K_p = kp_scale diag(M0)_j and K_d = kd_scale diag(M0)_j scale with the joint-space inertia at
the start configuration, the high-gain joint PD of the published Adm-Ctrl (1e4 and 200: about
100 rad/s, critically damped). It holds the posture and ignores balance, so it stands on stiff
ground and falls on soft ground, where the rotational stiffness of the two contacts
(2 K 0.095^2 N m/rad) is below the gravitational toppling stiffness (m g c_z ~ 245 N m/rad).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from viscobal_env.model import BipedModel
from viscobal_env.sensors import Measurement
from viscobal_env.validation import check_nonnegative


@dataclass(frozen=True, kw_only=True)
class JointPDGains:
    """Joint PD gains as multiples of the joint-space inertia diag(M0)_j."""

    kp_scale: float = 1.0e4  # [1/s^2] K_p = kp_scale diag(M0)
    kd_scale: float = 200.0  # [1/s] K_d = kd_scale diag(M0)

    def __post_init__(self) -> None:
        check_nonnegative("kp_scale", self.kp_scale, "[1/s^2]")
        check_nonnegative("kd_scale", self.kd_scale, "[1/s]")


class StandingJointPD:
    """Holds the joints at their reset posture (see the module docstring)."""

    name = "joint-pd"

    def __init__(self, model: BipedModel | None = None, gains: JointPDGains | None = None) -> None:
        self.model = model if model is not None else BipedModel()
        self.gains = gains if gains is not None else JointPDGains()
        self._q_ref = np.zeros(4)
        self._tau0 = np.zeros(4)
        self._kp = np.zeros(4)
        self._kd = np.zeros(4)

    def reset(self, meas: Measurement) -> None:
        """Take the measured posture as reference and compute the static torques there."""
        diag = np.diag(self.model.terms(meas.q, np.zeros(7)).M)[3:]
        self._kp = self.gains.kp_scale * diag
        self._kd = self.gains.kd_scale * diag
        self._q_ref = np.array(meas.q[4:], dtype=np.float64)
        self._tau0 = self.model.static_torques(meas.q, meas.f)

    def compute(self, meas: Measurement) -> np.ndarray:
        """Return tau_0 + K_p (q_ref - q) - K_d v."""
        return self._tau0 + self._kp * (self._q_ref - meas.q[4:]) - self._kd * meas.v[3:]
