"""Compiled kernels of the Gym task ``VisoElasticBalance-v0``: observation, reward inputs, checks.

``env_control_step`` runs one env step as one compiled call on a simulator's state row (the
``viscobal_env.kernels`` layout): action to torques, the physics ``control_step``, the
observation (layout ``viscobal_env.layout``) and the post-step terms (``E_*`` offsets).
Every argument is a flat per-robot buffer, so a batched env runs it over rows of (N, ...) arrays.
"""

from __future__ import annotations

import numpy as np

from viscobal_env.jit import kernel
from viscobal_env.kernels import (
    R_ACOM,
    R_COM,
    R_JCOM,
    R_VCOM,
    X_CMD,
    X_CONTACT,
    X_DF,
    X_F,
    X_Q,
    X_REPORT,
    X_V,
    control_step,
    set_base_command,
)
from viscobal_env.layout import (
    OBS_BASE_POSE,
    OBS_BASE_VEL,
    OBS_FORCE_RATES,
    OBS_FORCES,
    OBS_JOINT_POS,
    OBS_JOINT_VEL,
    OBS_LOG10_ALPHA,
)

E_STATE_SQ, E_SNAP_Y, E_SNAP_Z, E_SNAP_SQ, E_TILT, E_COM_Z, E_IN_BOUNDS = range(7)
E_SAT = 7  # (2,) friction-cone saturation, left, right (1/0)
E_CONTACT = 9  # (2,) in contact, left, right (1/0)
E_COM, E_VCOM, E_ACOM, E_JCOM = 11, 13, 15, 17  # (2,) each: the CoM state after the step
E_FORCES = 19  # (4,) contact forces
E_CLIPPED = 23  # 1 if the action was clipped to [-1, 1]
ENV_OUT_SIZE = 24


@kernel
def env_observation(x, log10_alpha, obs):
    """The exact (noise-free) observation of ``VisoElasticBalance-v0`` (``viscobal_env.layout``)."""
    for j in range(4):
        obs[OBS_JOINT_POS + j] = x[X_Q + 4 + j]
    obs[OBS_BASE_POSE] = x[X_Q]
    obs[OBS_BASE_POSE + 1] = x[X_Q + 1]
    obs[OBS_BASE_POSE + 2] = np.arctan2(x[X_Q + 3], x[X_Q + 2])
    for j in range(3):
        obs[OBS_BASE_VEL + j] = x[X_V + j]
    for j in range(4):
        obs[OBS_JOINT_VEL + j] = x[X_V + 3 + j]
        obs[OBS_FORCES + j] = x[X_F + j]
        obs[OBS_FORCE_RATES + j] = x[X_DF + j]
    obs[OBS_LOG10_ALPHA] = log10_alpha


@kernel
def env_step_terms(x, com_before, com_ref, jerk_prev, mu, dt, obs, obs_low, obs_high, out):
    """Reward inputs and checks after a control step; updates ``jerk_prev`` to the new jerk.

    out (``E_*`` offsets): |c_before - c*|^2, snap (y, z) = (j - j_prev) / dt, |snap|^2, base
    tilt |theta|, CoM height, observation inside [obs_low, obs_high] (1/0), friction-cone
    saturation per foot (1/0: in contact, f_z > 0 and |f_y| >= mu f_z), contact flags, the CoM
    position, velocity, acceleration and jerk, and the contact forces.
    """
    rep = X_REPORT
    out[E_STATE_SQ] = (com_before[0] - com_ref[0]) ** 2 + (com_before[1] - com_ref[1]) ** 2
    sy = (x[rep + R_JCOM] - jerk_prev[0]) / dt
    sz = (x[rep + R_JCOM + 1] - jerk_prev[1]) / dt
    jerk_prev[0] = x[rep + R_JCOM]
    jerk_prev[1] = x[rep + R_JCOM + 1]
    out[E_SNAP_Y] = sy
    out[E_SNAP_Z] = sz
    out[E_SNAP_SQ] = sy * sy + sz * sz
    out[E_TILT] = abs(np.arctan2(x[X_Q + 3], x[X_Q + 2]))
    out[E_COM_Z] = x[rep + R_COM + 1]
    inside = 1.0
    for i in range(obs.shape[0]):
        if not (obs_low[i] <= obs[i] <= obs_high[i]):
            inside = 0.0
    out[E_IN_BOUNDS] = inside
    for foot in range(2):
        fy = x[X_F + 2 * foot]
        fz = x[X_F + 2 * foot + 1]
        on = x[X_CONTACT + foot] > 0.0 and fz > 0.0 and abs(fy) >= mu * fz * (1.0 - 1e-9)
        out[E_SAT + foot] = 1.0 if on else 0.0
        out[E_CONTACT + foot] = x[X_CONTACT + foot]
    for j in range(2):
        out[E_COM + j] = x[rep + R_COM + j]
        out[E_VCOM + j] = x[rep + R_VCOM + j]
        out[E_ACOM + j] = x[rep + R_ACOM + j]
        out[E_JCOM + j] = x[rep + R_JCOM + j]
    for j in range(4):
        out[E_FORCES + j] = x[X_F + j]


@kernel
def env_action_torques(action, limits, tau):
    """Write clip(action, -1, 1) * limits into tau; return 1 if clipped, -1 if non-finite, else 0."""
    clipped = 0
    for i in range(4):
        a = float(action[i])
        if not np.isfinite(a):
            return -1
        if a > 1.0:
            a = 1.0
            clipped = 1
        elif a < -1.0:
            a = -1.0
            clipped = 1
        tau[i] = a * limits[i]
    return clipped


#: Env workspace layout for ``env_control_step``: CoM reference (2), previous jerk (2), push
#: wrench (3: world F_y, F_z [N], M_x [N m]), log10 alpha, friction coefficient, control period.
W_COM_REF, W_JERK, W_WRENCH, W_LOG10_ALPHA, W_MU, W_DT = 0, 2, 4, 7, 8, 9
ENV_WORK_SIZE = 10


@kernel
def env_control_step(p, sp, x, terms, action, limits, work, obs, bounds, out):
    """One env step in one call: action -> command, ``control_step``, observation, post-step terms.

    The command is clip(action, -1, 1) * limits on the joints and the world wrench on the base
    (``set_base_command``). ``work`` is the env workspace
    (``W_*`` offsets; its previous jerk is updated), ``bounds`` the (2, 23) observation
    envelope. ``obs`` receives the exact observation (``env_observation``) and ``out`` the
    ``env_step_terms`` block, plus ``E_CLIPPED``.

    Returns:
        -1 for a non-finite action (nothing is changed), else the ``control_step`` status.
    """
    for i in range(4):
        if not np.isfinite(action[i]):
            return -1
    clipped = env_action_torques(action, limits, x[X_CMD + 3 : X_CMD + 7])
    set_base_command(x, work[W_WRENCH : W_WRENCH + 3])
    com_before = np.empty(2)
    com_before[0] = x[X_REPORT + R_COM]
    com_before[1] = x[X_REPORT + R_COM + 1]
    status = control_step(p, sp, x, terms)
    env_observation(x, work[W_LOG10_ALPHA], obs)
    env_step_terms(
        x, com_before, work[W_COM_REF : W_COM_REF + 2], work[W_JERK : W_JERK + 2], work[W_MU], work[W_DT], obs,
        bounds[0], bounds[1], out,
    )  # fmt: skip
    out[E_CLIPPED] = clipped
    return status
