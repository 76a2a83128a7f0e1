"""The layouts of ``VisoElasticBalance-v0``'s observation and action vectors, defined once.

The env, its compiled kernels (``viscobal_env.env_kernels``) and the controller policies
(``agents.controller_policy``) all read them from here.

Observation (23 entries, float32; units in the comments):
"""

from __future__ import annotations

import math

import numpy as np

OBS_JOINT_POS = 0  # (4,) joint encoders rhip [rad], rknee [m], lhip [rad], lknee [m]
OBS_BASE_POSE = 4  # (3,) base y, z in the world [m], base angle theta [rad]
OBS_BASE_VEL = 7  # (3,) base linear velocity in the base frame [m/s], base angular rate [rad/s]
OBS_JOINT_VEL = 10  # (4,) joint velocities [rad/s, m/s]
OBS_FORCES = 14  # (4,) contact forces (L y, L z, R y, R z) [N]
OBS_FORCE_RATES = 18  # (4,) their derivatives, the simulator's -K p' [N/s]
OBS_LOG10_ALPHA = 22  # log10 of the nominal stiffness multiplier alpha, K = alpha 2e5 N/m [-]
OBS_SIZE = 23

#: Observation layout: name -> slice.
OBSERVATION_STRUCTURE: dict[str, slice] = {
    "joint_pos": slice(OBS_JOINT_POS, OBS_JOINT_POS + 4),
    "base_pose": slice(OBS_BASE_POSE, OBS_BASE_POSE + 3),
    "base_vel": slice(OBS_BASE_VEL, OBS_BASE_VEL + 3),
    "joint_vel": slice(OBS_JOINT_VEL, OBS_JOINT_VEL + 4),
    "contact_forces": slice(OBS_FORCES, OBS_FORCES + 4),
    "contact_force_rates": slice(OBS_FORCE_RATES, OBS_FORCE_RATES + 4),
    "log10_stiffness": slice(OBS_LOG10_ALPHA, OBS_LOG10_ALPHA + 1),
}

#: Physical envelope of the observations (a state outside it ends the episode).
OBS_HIGH = np.array(
    [10.0, 10.0, 10.0, 10.0]  # joint positions [rad, m]
    + [100.0, 100.0, math.pi]  # base y, z [m], theta [rad]
    + [1e3] * 7  # velocities [m/s, rad/s]
    + [1.0e5] * 4  # contact forces [N] (the simulator's max_contact_force)
    + [1.0e9] * 4  # force rates [N/s]
    + [2.0],  # log10 alpha
    dtype=np.float32,
)
OBS_LOW = -OBS_HIGH
OBS_LOW[OBS_LOG10_ALPHA] = -4.0

#: Action: 4 joint torques, each at +-1 equal to (rhip [N m], rknee [N], lhip [N m], lknee [N]).
TORQUE_LIMITS = np.array([300.0, 1500.0, 300.0, 1500.0])
ACTION_SIZE = 4
