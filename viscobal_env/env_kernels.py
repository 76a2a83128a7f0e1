"""Compiled kernels of the Gym task ``VisoElasticBalance-v0``: observation, reward inputs, checks.

``env_control_step`` runs one env control step as one compiled call on a simulator's state row
(the ``viscobal_env.kernels`` layout): action to torques, the physics ``control_step``, the
observation (layout ``viscobal_env.layout``) and the post-step terms (``E_*`` offsets).
Every argument is a flat per-robot buffer.

``env_batch_step`` runs one env step (a whole policy period) of N robots in one compiled call
on the rows of (N, ...) arrays: per robot ``env_robot_step`` -- per 1 ms the push wrench,
the action map (``viscobal_env.actions.action_command``), ``env_control_step``, the running
costs, the termination checks and the reward terms (``viscobal_env.rewards.reward_terms``);
then the (noisy) observation. The single env is the N = 1 case of this call
(``viscobal_env.env_core``), so single and batched robots do the same floating-point work.
``env_batch_step_threaded`` is the same call with the robots spread over threads of numba's
pool (``viscobal_env.thread_pool``).
"""

from __future__ import annotations

import numpy as np
from numba import prange

from viscobal_env.actions import ACTION_PARAMS_SIZE, ACTION_STATE_SIZE, action_command
from viscobal_env.jit import kernel
from viscobal_env.kernels import (
    OFF_PF,
    R_ACOM,
    R_COM,
    R_JCOM,
    R_SUBSTEPS,
    R_VCOM,
    S_DT,
    STATUS_NONFINITE_INPUT,
    STATUS_OK,
    TERMS_SIZE,
    X_CMD,
    X_CONTACT,
    X_DF,
    X_F,
    X_Q,
    X_REPORT,
    X_V,
    control_step,
    rigid_body_terms,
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
from viscobal_env.rewards import REWARD_PARAMS_SIZE, RW_FALL, reward_terms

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


# ---- the whole env step of one robot, and of a batch ------------------------------------------

#: Per-robot work row of ``env_robot_step``: the ``env_control_step`` workspace (``W_*`` above)
#: followed by: simulated time [s]; the push (on flag, start and end time [s], lateral force
#: [N]); control steps of the episode; the running cost sums (sum |c_i - c*|^2, sum of completed
#: |snap|^2, the newest |snap|^2; ``viscobal_env.costs.RunningCosts``); the noise flag and
#: parameters (11 sigmas, encoder quantum, 4 force quanta; ``viscobal_env.sensors``); this step's
#: 11 standard normals; the action-map state row (``viscobal_env.actions``); the command.
W_TIME = ENV_WORK_SIZE
W_PUSH_ON, W_PUSH_T0, W_PUSH_T1, W_PUSH_FORCE = W_TIME + 1, W_TIME + 2, W_TIME + 3, W_TIME + 4
W_STEPS = W_TIME + 5
W_STATE_SUM, W_SNAP_SUM, W_LAST_SNAP = W_TIME + 6, W_TIME + 7, W_TIME + 8
W_NOISY = W_TIME + 9
W_NOISE = W_NOISY + 1  # (16,): sigma (11), encoder quantum, force quanta (L y, L z, R y, R z)
N_SIGMA, N_ENCODER, N_FORCE_QUANTUM, NOISE_PARAMS_SIZE = 0, 11, 12, 16
NORMALS_SIZE = 11  # standard normals drawn for each step of a noisy episode (one per noisy channel)
W_NORMALS = W_NOISE + NOISE_PARAMS_SIZE  # (NORMALS_SIZE,)
W_ACTION = W_NORMALS + NORMALS_SIZE  # (ACTION_STATE_SIZE,)
W_COMMAND = W_ACTION + ACTION_STATE_SIZE  # (4,)
ROBOT_WORK_SIZE = W_COMMAND + 4

#: Per-robot out row of ``env_robot_step``: the ``env_control_step`` terms (``E_*`` above) of
#: the last control step, then the step's results: reward terms (alive, state, snap summed over
#: the period; fall), reward, any action clipped, the last physics status, the termination code
#: (``WHY_*``), terminated, truncated, control steps run.
E_R_ALIVE, E_R_STATE, E_R_SNAP, E_R_FALL, E_REWARD = 24, 25, 26, 27, 28
E_ANY_CLIPPED, E_STATUS, E_WHY, E_TERMINATED, E_TRUNCATED, E_RUN = 29, 30, 31, 32, 33, 34
ROBOT_OUT_SIZE = 35

#: Termination codes: none; diverged simulation; fall (tilt or CoM height); true observation
#: outside its envelope; measured (noisy) observation outside it.
WHY_NONE, WHY_DIVERGED, WHY_FELL, WHY_ENVELOPE, WHY_NOISY_ENVELOPE = 0, 1, 2, 3, 4

#: Shared configuration of ``env_batch_step``: control steps per action (policy period),
#: control steps per episode, fall criteria (max |theta| [rad], min CoM height [m]), then the
#: packed reward (``viscobal_env.rewards``) and action map (``viscobal_env.actions``).
C_PERIOD, C_EPISODE_STEPS, C_MAX_TILT, C_MIN_COM_Z = 0, 1, 2, 3
C_REWARD = 4
C_ACTION = C_REWARD + REWARD_PARAMS_SIZE
CONFIG_SIZE = C_ACTION + ACTION_PARAMS_SIZE


@kernel
def _quantise_down(value, quantum):
    """Quantise downward: value - mod(value, quantum), with NumPy's (Python's) floating modulo."""
    m = np.fmod(value, quantum)
    if m != 0.0:
        if (quantum < 0.0) != (m < 0.0):
            m += quantum
    else:
        m = np.copysign(0.0, quantum)
    return value - m


@kernel
def env_noisy_observation(p, x, noise, normals, log10_alpha, obs):
    """The measured observation under sensor noise (``viscobal_env.sensors.SensorModel.measure``).

    ``noise`` holds the sigmas (11), the encoder quantum and the force quanta (4) (``N_*``
    offsets), ``normals`` the 11 standard normals of this measurement, in the order of
    ``sensors``: base y, base z, base velocity, f (4), f' (4).
    """
    qn = np.empty(8)
    vn = np.empty(7)
    zero_v = np.zeros(7)
    true_terms = np.empty(TERMS_SIZE)
    noisy_terms = np.empty(TERMS_SIZE)
    for i in range(8):
        qn[i] = x[X_Q + i]
    for i in range(7):
        vn[i] = x[X_V + i]
    dq = noise[N_ENCODER]
    for i in range(4, 8):
        qn[i] = _quantise_down(qn[i], dq)
    rigid_body_terms(p, x[X_Q : X_Q + 8], zero_v, False, true_terms)
    rigid_body_terms(p, qn, zero_v, False, noisy_terms)
    # (noisy left-foot pose)^-1 (true pose), in the noisy foot frame (angle theta + phi_lhip)
    angle = np.arctan2(qn[3], qn[2]) + qn[6]
    c = np.cos(angle)
    s = np.sin(angle)
    ey = true_terms[OFF_PF] - noisy_terms[OFF_PF]
    ez = true_terms[OFF_PF + 1] - noisy_terms[OFF_PF + 1]
    qn[0] += c * ey + s * ez + noise[N_SIGMA] * normals[0]
    qn[1] += -s * ey + c * ez + noise[N_SIGMA + 1] * normals[1]
    vn[0] += noise[N_SIGMA + 2] * normals[2]
    for j in range(4):
        obs[OBS_JOINT_POS + j] = qn[4 + j]
    obs[OBS_BASE_POSE] = qn[0]
    obs[OBS_BASE_POSE + 1] = qn[1]
    obs[OBS_BASE_POSE + 2] = np.arctan2(qn[3], qn[2])
    for j in range(3):
        obs[OBS_BASE_VEL + j] = vn[j]
    for j in range(4):
        obs[OBS_JOINT_VEL + j] = vn[3 + j]
        fn = x[X_F + j] + noise[N_SIGMA + 3 + j] * normals[3 + j]
        obs[OBS_FORCES + j] = _quantise_down(fn, noise[N_FORCE_QUANTUM + j])
        obs[OBS_FORCE_RATES + j] = x[X_DF + j] + noise[N_SIGMA + 7 + j] * normals[7 + j]
    obs[OBS_LOG10_ALPHA] = log10_alpha


@kernel
def env_robot_step(p, sp, x, terms, action, work, obs, out, obs32, limits, bounds, box32, cfg):
    """One env step of one robot: ``cfg[C_PERIOD]`` control steps of 1 ms with ``action`` held.

    Each control step: the push wrench if the time is inside the push window, the action map's
    command, ``env_control_step``, the step count, the running costs, the termination checks
    and the reward terms; it stops early on a termination or at the end of the episode. Then
    the observation: ``obs`` the exact one, or the noisy one if the row's noise flag is set
    (from the row's normals, drawn by the caller), and ``obs32`` its float32 copy, checked
    against ``box32`` (the float32 observation space) when noisy. ``out`` receives the results
    (``E_*`` offsets). A non-finite ``action`` (the caller checks first) changes nothing and
    sets ``E_RUN`` to -1.
    """
    for j in range(4):
        if not np.isfinite(action[j]):
            out[E_RUN] = -1.0
            return
    period = int(cfg[C_PERIOD])
    reward_p = cfg[C_REWARD : C_REWARD + REWARD_PARAMS_SIZE]
    action_p = cfg[C_ACTION : C_ACTION + ACTION_PARAMS_SIZE]
    command = work[W_COMMAND : W_COMMAND + 4]
    action_state = work[W_ACTION : W_ACTION + ACTION_STATE_SIZE]
    r_alive = 0.0
    r_state = 0.0
    r_snap = 0.0
    clipped = 0.0
    why = WHY_NONE
    status = STATUS_OK
    run = 0
    for _ in range(period):
        t = work[W_TIME]
        work[W_WRENCH] = 0.0
        if work[W_PUSH_ON] != 0.0 and work[W_PUSH_T0] <= t and t < work[W_PUSH_T1]:
            work[W_WRENCH] = work[W_PUSH_FORCE]
        action_command(action_p, action_state, action, x[X_Q + 4 : X_Q + 8], x[X_V + 3 : X_V + 7], command)
        status = env_control_step(p, sp, x, terms, command, limits, work, obs, bounds, out)
        done = x[X_REPORT + R_SUBSTEPS]  # sub-steps completed
        if status < 0:  # a non-finite command (finite actions give finite commands): nothing ran
            status = STATUS_NONFINITE_INPUT
            done = 0.0
        work[W_TIME] = t + done * sp[S_DT]  # as Simulator.step books it
        work[W_STEPS] += 1.0
        work[W_STATE_SUM] += out[E_STATE_SQ]
        work[W_SNAP_SUM] += work[W_LAST_SNAP]  # sample i completes the snap of sample i - 1
        work[W_LAST_SNAP] = out[E_SNAP_SQ]
        if status != STATUS_OK:
            why = WHY_DIVERGED
        elif not (out[E_TILT] <= cfg[C_MAX_TILT] and out[E_COM_Z] >= cfg[C_MIN_COM_Z]):
            why = WHY_FELL
        elif out[E_IN_BOUNDS] != 1.0:
            why = WHY_ENVELOPE
        alive, state, snap = reward_terms(reward_p, out[E_STATE_SQ], out[E_SNAP_SQ])
        r_alive += alive
        r_state += state
        r_snap += snap
        if out[E_CLIPPED] == 1.0:
            clipped = 1.0
        run += 1
        if why != WHY_NONE or work[W_STEPS] >= cfg[C_EPISODE_STEPS]:
            break
    noisy = work[W_NOISY] != 0.0
    if noisy:
        env_noisy_observation(
            p, x, work[W_NOISE : W_NOISE + NOISE_PARAMS_SIZE], work[W_NORMALS : W_NORMALS + NORMALS_SIZE],
            work[W_LOG10_ALPHA], obs,
        )  # fmt: skip
    inside = True
    for j in range(obs.shape[0]):
        v = np.float32(obs[j])
        obs32[j] = v
        if not (box32[0, j] <= v <= box32[1, j]):
            inside = False
    if noisy and why == WHY_NONE and not inside:
        why = WHY_NOISY_ENVELOPE
    terminated = why != WHY_NONE
    r_fall = -reward_p[RW_FALL] if terminated else 0.0
    out[E_R_ALIVE] = r_alive
    out[E_R_STATE] = r_state
    out[E_R_SNAP] = r_snap
    out[E_R_FALL] = r_fall
    out[E_REWARD] = r_alive + r_state + r_snap + r_fall
    out[E_ANY_CLIPPED] = clipped
    out[E_STATUS] = status
    out[E_WHY] = why
    out[E_TERMINATED] = 1.0 if terminated else 0.0
    out[E_TRUNCATED] = 1.0 if not terminated and work[W_STEPS] >= cfg[C_EPISODE_STEPS] else 0.0
    out[E_RUN] = run


@kernel
def env_batch_step(p, sp, x, terms, actions, mask, work, obs, out, obs32, limits, bounds, box32, cfg):
    """One env step of every robot i with ``mask[i]``: ``env_robot_step`` on row i of each array.

    ``p`` (the packed model), ``limits``, ``bounds`` (the (2, 23) float64 envelope), ``box32``
    (the (2, 23) float32 observation space) and ``cfg`` (``C_*``) are shared; ``sp``, ``x``,
    ``terms``, ``actions`` (N, 4), ``work``, ``obs``, ``out`` and ``obs32`` have one row per robot.
    """
    for i in range(x.shape[0]):
        if mask[i]:
            env_robot_step(
                p, sp[i], x[i], terms[i], actions[i], work[i], obs[i], out[i], obs32[i], limits, bounds, box32, cfg
            )


@kernel(parallel=True)
def env_batch_step_threaded(threads, p, sp, x, terms, actions, mask, work, obs, out, obs32, limits, bounds, box32, cfg):
    """``env_batch_step`` on ``threads`` threads of numba's pool: thread t steps robots t, t + threads, ...

    The robots share nothing a step writes (each has its own rows; ``p``, ``limits``,
    ``bounds``, ``box32`` and ``cfg`` are read only), and each robot's step is the same compiled
    ``env_robot_step`` as in ``env_batch_step``, so the results are the same bits whatever the
    number of threads (``tests/test_vector_env.py``). Interleaving the robots spreads the costlier
    ones (noisy, pushed) over the threads.
    """
    n = x.shape[0]
    for t in prange(threads):
        for i in range(t, n, threads):
            if mask[i]:
                env_robot_step(
                    p, sp[i], x[i], terms[i], actions[i], work[i], obs[i], out[i], obs32[i], limits, bounds, box32, cfg
                )


#: ``load_actions``'s flags: some action entry is NaN or infinite; some robot has no episode.
ACTIONS_NONFINITE, ACTIONS_PENDING = 1, 2
#: The action dtypes ``load_actions`` takes, in C order (others go through NumPy).
ACTION_DTYPES = (np.dtype(np.float32), np.dtype(np.float64))


@kernel
def load_actions(src, dst, pending):
    """Copy the (N, 4) actions ``src`` (float32 or float64) into the envs' float64 buffer ``dst``.

    Returns what the step must look into before stepping: 0 if every entry is finite and no
    ``pending[i]`` is set (the common case), else the sum of ``ACTIONS_NONFINITE`` (some entry is
    NaN or infinite) and ``ACTIONS_PENDING`` (some robot has no episode). One compiled call in
    place of NumPy's copy, finiteness test and two reductions.
    """
    flags = 0
    for i in range(src.shape[0]):
        for j in range(src.shape[1]):
            value = np.float64(src[i, j])
            dst[i, j] = value
            if not np.isfinite(value):
                flags |= ACTIONS_NONFINITE
        if pending[i]:
            flags |= ACTIONS_PENDING
    return flags


@kernel
def vector_step_outcomes(out, stepped, live, decisions, max_steps, rewards, terminated, truncated, done):
    """The vector env's per-robot results of a step, in one pass after ``env_batch_step``.

    For each robot i: rewards[i] = out[i, E_REWARD] and terminated[i] = out[i, E_TERMINATED] = 1
    if ``stepped[i]`` (else 0 and False); decisions[i] += 1 if ``live[i]`` (the env steps of its
    episode); truncated[i] = out[i, E_TRUNCATED] = 1 (if stepped) or, with ``max_steps`` > 0,
    decisions[i] >= max_steps; done[i] = terminated[i] or truncated[i]. Returns the number of
    robots done.
    """
    n_done = 0
    for i in range(out.shape[0]):
        if stepped[i]:
            rewards[i] = out[i, E_REWARD]
            terminated[i] = out[i, E_TERMINATED] == 1.0
            truncated[i] = out[i, E_TRUNCATED] == 1.0
        else:
            rewards[i] = 0.0
            terminated[i] = False
            truncated[i] = False
        if live[i]:
            decisions[i] += 1
        if max_steps > 0 and decisions[i] >= max_steps:
            truncated[i] = True
        done[i] = terminated[i] or truncated[i]
        if done[i]:
            n_done += 1
    return n_done
