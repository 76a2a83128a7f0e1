"""Geometry and inertia of the reduced planar HRP-2 biped (docs/model.md §1).

Coordinates (all in the world Y-Z plane, Z up, rotations positive about world +X so that
+Y turns toward +Z):

======  =====================================  ==========================================
index   q (nq = 8)                             v (nv = 7)
======  =====================================  ==========================================
0, 1    base origin (y, z) in world [m]        base linear velocity in the *base frame*
                                               [m/s] (pinocchio's planar-joint convention)
2, 3    (cos theta, sin theta) of the base     2: base angular rate [rad/s]
4, 5    right hip angle [rad], right knee [m]  3, 4: right hip [rad/s], right knee [m/s]
6, 7    left hip angle [rad], left knee [m]    5, 6: left hip [rad/s], left knee [m/s]
======  =====================================  ==========================================

Joint (and torque) order is right leg first; contact-force order is left foot first,
``f = (f_y^L, f_z^L, f_y^R, f_z^R)``. Both orders are the published code's.

The kinematic chain per leg: base -> hip (revolute about X, placed at (+-hip_half_width,
hip_z) in the base frame) -> thigh body -> knee (prismatic along the thigh's Z, placed at
(+-knee_y, knee_z) in the hip frame, the joint value adds to Z) -> shank body -> ankle point
(0, ankle_z) in the knee frame. The ankle is the contact point. Right is the -Y side.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from viscobal_env.validation import check_finite, check_nonnegative, check_positive

#: Total mass of the published model, pinocchio ``data.mass[0]`` [kg] (docs/model.md §1.3).
PUBLISHED_TOTAL_MASS = 47.21657633
#: Sourced hrp2_14 link masses [kg] (docs/model.md §1.4).
THIGH_MASS = 2.07632
SHANK_MASS = 1.74762
#: Base height of the model's reference configuration ``robot.q0`` [m].
REFERENCE_BASE_HEIGHT = 0.569638

#: Start configuration of the study (conf_common.py), before the base is lowered onto the springs.
STUDY_Q0 = np.array([2.019e-4, 5.6963e-1, 1.000, -1.033e-3, 6.799e-4, -1.008e-4, 6.800e-4, 9.811e-5])
#: Start velocity of the study before its projection on the contact null space.
STUDY_V0 = np.array([9.470e-2, 1.234e-5, -6.430e-3, -2.164e-1, -8.863e-3, -2.164e-1, 8.950e-3])

NQ = 8
NV = 7
NU = 4


@dataclass(frozen=True, kw_only=True)
class BipedParams:
    """Every geometric and inertial parameter of the reduced biped.

    Status of each value (docs/model.md §1.4): *sourced* means taken from the published code
    or the hrp2_14 link masses, *inferred* means deduced from identities in the published
    numbers, *proposed* means not public and chosen so that the model CoM height at the
    reference posture is about 0.53 m, as all the study's controllers assume.
    Left-leg lateral offsets are the negatives of the right leg's (mirror symmetry).
    """

    base_mass: float = PUBLISHED_TOTAL_MASS - 2 * THIGH_MASS - 2 * SHANK_MASS  # [kg] sourced (difference)
    base_inertia: float = 1.15  # [kg m^2] about the COM, world X; proposed (HRP-2 upper-body yaw inertia)
    base_com_y: float = 0.0  # [m] in the base frame; proposed (HRP-2 forward offset, unknown)
    base_com_z: float = 0.0  # [m] in the base frame; inferred (axis quirk, docs/model.md §1.3)
    thigh_mass: float = THIGH_MASS  # [kg] sourced
    thigh_inertia: float = 0.02  # [kg m^2] about the COM; proposed
    thigh_com_y: float = 0.0  # [m] outward (right: -Y) in the hip frame; proposed
    thigh_com_z: float = -0.12  # [m] in the hip frame; proposed
    shank_mass: float = SHANK_MASS  # [kg] sourced
    shank_inertia: float = 0.015  # [kg m^2] about the COM; proposed
    shank_com_y: float = 0.0  # [m] outward in the knee frame; proposed
    shank_com_z: float = -0.12  # [m] in the knee frame; proposed
    hip_half_width: float = 0.095  # [m] |y| of each hip in the base frame; sourced
    hip_z: float = 0.0  # [m] hip height in the base frame; inferred
    knee_y: float = 0.0  # [m] outward knee offset in the hip frame; proposed (alternative 0.035)
    knee_z: float = -0.269638  # [m] knee position in the hip frame at zero knee travel; sourced
    ankle_z: float = -0.3  # [m] ankle (contact point) in the knee frame; sourced
    gravity: float = 9.81  # [m/s^2] magnitude, acting along -Z; sourced

    def __post_init__(self) -> None:
        for name in ("base_mass", "thigh_mass", "shank_mass", "gravity"):
            check_positive(name, getattr(self, name), "[kg or m/s^2]")
        for name in ("base_inertia", "thigh_inertia", "shank_inertia"):
            check_nonnegative(name, getattr(self, name), "[kg m^2]")
        for field in dataclasses.fields(self):
            check_finite(field.name, getattr(self, field.name), "")

    @property
    def total_mass(self) -> float:
        """Mass of the whole robot [kg]."""
        return self.base_mass + 2 * self.thigh_mass + 2 * self.shank_mass

    def to_array(self) -> np.ndarray:
        """Pack the parameters in the field order expected by the compiled kernels."""
        return np.array([getattr(self, f.name) for f in dataclasses.fields(self)], dtype=np.float64)


def reference_configuration() -> np.ndarray:
    """The model's reference configuration ``robot.q0``: upright base, all joints at zero.

    The base height is ``REFERENCE_BASE_HEIGHT`` (0.569638 m), which puts the ankles at z = 0
    with the sourced geometry. The contact springs' rest positions are the ankles here.
    """
    q = np.zeros(NQ)
    q[1] = REFERENCE_BASE_HEIGHT
    q[2] = 1.0
    return q
