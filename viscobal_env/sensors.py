"""What the robot senses: the measurement record and the sensor-noise model (docs/model.md §4.2).

The noise model corrupts the simulator's true (q, v, f, f') the way the published code did:

1. encoders: joint positions quantised *downward*, q_j <- q_j - mod(q_j, dq) (the same quantum
   for the prismatic knees, in metres); joint velocities are noise-free;
2. base position: the left-foot kinematic error caused by the quantisation, i.e. the
   translation of (foot pose at noisy q)^-1 (foot pose at true q), is added to the base (y, z),
   then N(0, sigma_fy)/K_y and N(0, sigma_fz)/K_z (deflection-estimation error);
3. base velocity: v[0] (the base lateral velocity, not its angular rate) += N(0, sigma_gyro);
4. forces: f += N(0, sigma) per component, then quantised downward per axis;
5. force derivatives: f' += N(0, sigma / 1e-3).

All draws come from the caller's ``numpy.random.Generator``, 11 standard normals per call in
this order: base y, base z, base velocity, f (4), f' (4).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from viscobal_env.config import CONTROL_PERIOD
from viscobal_env.model import BipedModel, ModelTerms
from viscobal_env.validation import check_nonnegative, check_positive


@dataclass(frozen=True)
class Measurement:
    """One control step's input to a controller (physical units, copies, never views).

    Attributes:
        t: time [s].
        q: configuration (8,) [m, rad] (see ``viscobal_env.robot`` for the layout).
        v: generalised velocity (7,) [m/s, rad/s].
        f: contact forces (L y, L z, R y, R z) (4,) [N].
        df: their time derivatives (4,) [N/s].
    """

    t: float
    q: np.ndarray
    v: np.ndarray
    f: np.ndarray
    df: np.ndarray


@dataclass(frozen=True, kw_only=True)
class NoiseParams:
    """Sensor noise magnitudes. Defaults are the published code's; ``paper_table3()`` the paper's."""

    encoder_quantum: float = 8.1812e-5  # [rad or m] joint-encoder resolution
    force_sigma_y: float = 1.0  # [N] tangential force noise (the paper's Table 3: 1.3e-2)
    force_sigma_z: float = 1.0  # [N] normal force noise
    force_quantum_y: float = 0.0183  # [N] tangential force resolution
    force_quantum_z: float = 0.073  # [N] normal force resolution
    gyro_sigma: float = 6.37104149715e-3  # [m/s] noise on the base lateral velocity v[0]
    scale: float = 1.0  # [-] multiplies every sigma (not the quanta); 0 leaves only quantisation

    def __post_init__(self) -> None:
        for field in dataclasses.fields(self):
            value = getattr(self, field.name)
            if field.name.endswith("quantum"):
                check_positive(field.name, value, "[rad, m or N]")
            else:
                check_nonnegative(field.name, value, "[N, m/s or -]")

    @classmethod
    def paper_table3(cls) -> NoiseParams:
        """The paper's Table 3 values.

        They differ from the code in sigma_fy; the gyro quantum of 1e-3 in the table was never
        applied by the code and is not modelled here either.
        """
        return cls(force_sigma_y=1.3e-2, encoder_quantum=8.2e-5, force_quantum_y=1.8e-2, gyro_sigma=6.4e-3)

    def sigmas(self, contact_stiffness: float) -> np.ndarray:
        """The 11 standard deviations of one measurement's Gaussian noise, ``scale`` included.

        In draw order: base y, z [m] (the force noise over the contact stiffness K [N/m]), base
        lateral velocity [m/s], the 4 forces [N], the 4 force rates [N/s] (force noise over the
        control period).
        """
        return self.scale * np.array(
            [
                self.force_sigma_y / contact_stiffness,
                self.force_sigma_z / contact_stiffness,
                self.gyro_sigma,
                self.force_sigma_y,
                self.force_sigma_z,
                self.force_sigma_y,
                self.force_sigma_z,
                self.force_sigma_y / CONTROL_PERIOD,
                self.force_sigma_z / CONTROL_PERIOD,
                self.force_sigma_y / CONTROL_PERIOD,
                self.force_sigma_z / CONTROL_PERIOD,
            ]
        )


class SensorModel:
    """Applies ``NoiseParams`` to true states.

    Args:
        params: noise magnitudes.
        model: the robot model (for the foot kinematics of the base-position error).
        contact_stiffness: K [N/m] used to turn force noise into deflection (base) noise.
    """

    def __init__(self, params: NoiseParams, model: BipedModel, contact_stiffness: float) -> None:
        check_positive("contact_stiffness", contact_stiffness, "[N/m]")
        self.params = params
        self.model = model
        self.contact_stiffness = contact_stiffness
        self._true_terms = ModelTerms()
        self._noisy_terms = ModelTerms()
        p = params
        self._sigma = p.sigmas(contact_stiffness)
        self._force_quantum = np.array([p.force_quantum_y, p.force_quantum_z] * 2)

    def measure(self, t: float, q, v, f, df, rng: np.random.Generator) -> Measurement:
        """A noisy ``Measurement`` of the true state (t, q, v, f, df); inputs are not modified."""
        qn = np.array(q, dtype=np.float64)
        vn = np.array(v, dtype=np.float64)
        dq = self.params.encoder_quantum
        qn[4:] -= np.mod(qn[4:], dq)
        zero_v = np.zeros(7)
        pt = self.model.compute(np.asarray(q, dtype=np.float64), zero_v, self._true_terms, full=False).foot_pos
        pn = self.model.compute(qn, zero_v, self._noisy_terms, full=False).foot_pos
        # (noisy left-foot pose)^-1 (true pose): the error expressed in the noisy foot frame,
        # whose angle is theta + phi_lhip.
        angle = np.arctan2(qn[3], qn[2]) + qn[6]
        c, s = np.cos(angle), np.sin(angle)
        ey, ez = pt[0] - pn[0], pt[1] - pn[1]
        noise = self._sigma * rng.standard_normal(11)
        qn[0] += c * ey + s * ez + noise[0]
        qn[1] += -s * ey + c * ez + noise[1]
        vn[0] += noise[2]
        fn = np.array(f, dtype=np.float64) + noise[3:7]
        fn -= np.mod(fn, self._force_quantum)
        dfn = np.array(df, dtype=np.float64) + noise[7:11]
        return Measurement(t=float(t), q=qn, v=vn, f=fn, df=dfn)


def exact_measurement(t: float, q, v, f, df) -> Measurement:
    """A noise-free ``Measurement`` (copies of the true state)."""
    return Measurement(
        t=float(t),
        q=np.array(q, dtype=np.float64),
        v=np.array(v, dtype=np.float64),
        f=np.array(f, dtype=np.float64),
        df=np.array(df, dtype=np.float64),
    )
