"""``VisoElasticBalanceResidual-v0``: learn a residual torque on top of a model-based controller.

``ResidualControllerWrapper`` runs a base controller (default TSID-Adm) through
``ControllerPolicy`` on every 1 ms observation and applies

    action_env = clip(a_base + scale * r, -1, 1)

where a_base = tau_base / limit and r is the agent's residual a in [-1, 1], held for
``policy_period`` ms (default 10) and low-pass filtered at ``smoothing_hz`` (default 10 Hz;
``None`` turns the filter off); the residual torque is at most ``scale`` times the torque
limits (default 0.01: 3 N m at the hips, 15 N at the knees). The defaults are set so that
uniform random exploration does not destabilise the base on soft and medium ground
(``tests/test_env.py``): a white 5 % residual at 1 kHz took TSID-Adm's snap cost on soft
ground from 48 to 2.8e4 m/s^4; held 10 ms, filtered at 10 Hz and at 1 % the runs stand with a
state cost of 6-9 mm and a snap cost of 300 (soft) to 2000 (medium) m/s^4. At 2 % a held random
residual already makes medium ground fall within 4 s. On stiff ground TSID-Adm withstands no
persistent random residual at all: 0.1 % (0.3 N m, 1.5 N) made every gain set fall within
0.9 s for some seed -- the sensitivity behind the paper's stiff-noisy failures; there the
residual has to learn a stabilising correction from the start. Rewards are summed over the
period.

**Gate** (``gate_com_error=(e_on, e_full)`` [m], default None: no gate). TSID-Adm cannot share
its authority in its nominal regime: a constant hip torque of 0.05 % of the limit (0.15 N m)
topples it on stiff ground (alpha = 1) within 0.4 s, 1 % does on medium ground (alpha = 0.03),
and a random held residual of 0.1 % (std 0.02 at scale 0.05) raised its state cost on medium
ground from 2.8 to 4.1 mm (``docs/residual.md``). With a gate the residual's authority is

    g = clip((|c_hat - c*| - e_on) / (e_full - e_on), 0, 1),   action_env = clip(a_base + g scale r, -1, 1)

with |c_hat - c*| the base controller's own estimated CoM error at that millisecond: 0 while the
base holds the CoM within e_on (the torques are then the base's, bit for bit), the full
residual from e_full on, a linear ramp between. ``info["residual_gate"]`` is the mean g over
the step's period and ``info["residual_gate_max"]`` the episode's largest g so far.

**Predicted-fall gate** (``gate_predictor``, a predictor name or .json path, default None; needs
``gate_com_error``). The CoM-error gate also opens in the episodes the base recovers from alone
(``docs/residual.md`` section 4). With a ``agents.fall_predictor.FallPredictor`` the gate stays
shut (g = 0) until the end of the first policy step that ends with |c_hat - c*| > e_on; there
the predictor decides once, on the frames of the policy steps so far: fall predicted, and g
follows the ramp above for the rest of the episode; recovery predicted, and g stays 0 to the end
(the episode is then the base's bit for bit). The predictor must have been fitted for the same
e_on and policy period. ``info["gate_decision"]`` is None before the decision and then
{"time" [s], "logit", "fall_predicted"}.

The base gain set follows the ground (``BASE_GAIN_SCHEDULE``, on the nominal stiffness of the
episode): TSID-Adm set 2 (w_u = 1e-8) on soft ground (alpha < 0.03), set 4 (1e-10) on medium
ground (alpha < 0.3) and set 5 (1e-11) on stiffer ground: in the reproduction of the paper's
grid these are the sets stable on both the noiseless and the noisy version of their ground
(where one exists) with the lowest state cost. The base estimates its state as in the study:
through the momentum EKF in an episode with sensor noise, from the exact state otherwise
(``estimator="by-noise"``, the default; "kinematic" or "ekf" fix one for every episode).
A stiffness the gain file lacks costs no LQR solve at reset: the LQR gains do not depend on
the ground and are solved once per process (``controllers.lqr_tuning.lqr_gains``); a new
stiffness only sets TSID-Adm's K_f. A reset and first step on a new ground take 1.8-1.9 ms
(``viscobal bench env``'s ``residual_env_reset``); while every new stiffness re-solved the 21
Riccati equations they took 21-23 ms alone and 0.2-0.35 s with three trainings on the 2 cores.

**Compiled periods.** A step's whole period is ONE compiled call (``residual_period``): per
millisecond the measurement from the observation, the estimate (the exact state, or the momentum
EKF's step in a noisy episode), ``tsid_adm_step``, the base action, the gate, the residual's
filter, the combination and the env's ``env_robot_step`` with the env's noise draws, the same
compiled functions on the same buffers as the Python loop below, so the same bits
(``tests/test_residual_period.py`` runs both on the same episodes). A noisy episode's draws come
from the env's generator as the loop draws them: the period's at once, the generator set back
if fewer milliseconds ran. The gate's |c_hat - c*| is Python's ``math.hypot``, which the kernel
reproduces (``agents.python_math.python_hypot``) on CPython 3.10-3.13; elsewhere gated
periods keep the loop. ``viscobal bench env``: ``residual_env_step`` 251 -> 105 us (noiseless),
noisy and gated periods 2x faster than the loop (docs/performance.md). The episode's first
millisecond (the base starts), a base other than TSID-Adm, the "osqp" backend and human
rendering also keep the loop.
Any other case, or a failing base controller's millisecond, goes through the loop:

Each millisecond the wrapper gets the base's action from ``ControllerPolicy.act`` and steps the
bare env with ``step_quiet``; the env's info is built once per period, for its last millisecond
(the info of the step; the reward terms are summed from ``last_reward_terms``); the base's
action and the residual are combined by one compiled call (``residual_torques``). Same bits as
through ``predict`` and ``step``; what each of these cost and saved is in docs/performance.md
(``viscobal bench env``'s ``residual_env_step``).

``info["base_controller"]`` at reset records the base configuration (JSON-serialisable) and each
step's ``info["base_action"]`` the base action of its last millisecond. If the base controller
fails (its QP has no solution), the episode terminates there without stepping the robot:
``info["termination_reason"]`` = "controller-failed: ..." names the failure, the reward is
minus the fall penalty. Nothing is raised, so a training run survives it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from agents.controller_policy import (
    INV_LIMITS,
    MEASUREMENT_SIZE,
    ControllerPolicy,
    clip_unit,
    measurement_vector,
    unit_action,
)
from agents.fall_predictor import FallPredictor, frame
from agents.python_math import REPRODUCES_MATH_HYPOT, python_hypot
from controllers import kernels as ck
from controllers.ekf import STATUS_OK as EKF_OK
from controllers.ekf import ekf_step
from controllers.estimation import E_COM, kinematic_estimate
from viscobal_env import env_kernels as ek
from viscobal_env.actions import ActionMap, action_command
from viscobal_env.biped_env import VisoElasticBalanceEnv, as_action
from viscobal_env.config import CONTROL_PERIOD
from viscobal_env.env_core import OBS_BOUNDS64, OBS_BOX32
from viscobal_env.errors import ConfigError
from viscobal_env.jit import kernel
from viscobal_env.rewards import INFO_KEYS as REWARD_INFO_KEYS
from viscobal_env.validation import integer, is_real, mapping, real_range

#: TSID-Adm's gain set by ground: (alpha upper bound, gain index), see the module docstring.
BASE_GAIN_SCHEDULE = ((0.03, 2), (0.3, 4), (100.0, 5))
DEFAULT_BASE = {"controller": "tsid-adm", "gain_index": BASE_GAIN_SCHEDULE, "estimator": "by-noise", "alpha": None}
#: Base estimator choices: ControllerPolicy's, or "by-noise" (the study's: the momentum EKF in a
#: noisy episode, the exact state otherwise; ``eval.grid.estimator_for``).
BASE_ESTIMATORS = ("by-noise", "kinematic", "ekf")
#: Env options the residual env sets itself (the base controller needs raw torques every 1 ms).
OWNED_ENV_OPTIONS = ("action_mode", "action_scale", "target_range", "action_smoothing", "policy_period")


@kernel
def residual_torques(base, authority, residual):
    """The torques the robot gets, in limit units: clip(base + authority clip(residual, -1, 1), -1, 1).

    ``base`` is the base controller's (4,) action (float32), ``authority`` = gate x residual
    scale, ``residual`` the smoothed (4,) residual action. The same operations in the same order
    as ``np.clip(base + authority * np.clip(residual, -1, 1), -1, 1)`` (the base widened to float64
    first, NaN kept by either clip), so the same bits, in one compiled call instead of several
    NumPy ones each millisecond.
    """
    out = np.empty(4)
    for j in range(4):
        out[j] = clip_unit(np.float64(base[j]) + authority * clip_unit(residual[j]))
    return out


#: Where the torques are in TSID-Adm's parameter-and-state array (``TsidAdm.kernel_arguments``).
_TSID_ADM_TAU = ck.TA_SIZE + ck.TAS_TAU
#: ``residual_period``'s "failed" codes for a millisecond it leaves to the Python loop before
#: running anything of it: an observation ``measurement_vector`` refuses (the loop then raises as
#: ``measurement_from_observation`` does) and a momentum-EKF step that fails (``ekf_step``'s status
#: is not OK; it commits nothing, so the loop's own step of that millisecond fails alike: the base
#: gives up with an ``EstimatorFailure`` and the episode ends).
MEASUREMENT_REFUSED = -1
ESTIMATE_REFUSED = -2
#: ``residual_period``'s gate modes: the residual always acts (no gate), the gate held shut for the
#: period (a predictor that has not predicted a fall), the CoM-error ramp (``_gate``).
GATE_NONE, GATE_SHUT, GATE_RAMP = 0, 1, 2


@kernel
def residual_gate(gate_mode, estimate, com_ref, e_on, e_full):
    """``ResidualControllerWrapper._gate`` in a kernel, bit for bit.

    ``gate_mode`` ``GATE_NONE``: 1; ``GATE_SHUT``: 0; ``GATE_RAMP``: clip((|c_hat - c*| - e_on) /
    (e_full - e_on), 0, 1), with c_hat the estimate vector's CoM and c* ``com_ref`` [m].
    """
    if gate_mode == GATE_NONE:
        return 1.0
    if gate_mode == GATE_SHUT:
        return 0.0
    error = python_hypot(estimate[E_COM] - com_ref[0], estimate[E_COM + 1] - com_ref[1])
    gate = (error - e_on) / (e_full - e_on)
    if 0.0 > gate:  # Python's min(max(gate, 0.0), 1.0): the first argument unless the second beats it
        gate = 0.0
    if 1.0 < gate:
        gate = 1.0
    return gate


@kernel
def residual_period(
    n_ms, est_model, est_terms, estimate, ekf_ws, first_step, ctrl_params, fd_mats, fd_vecs, fd_ints, mats, vecs,
    ints, com_ref, gate_mode, e_on, e_full, smoother_params, smoother_state, residual, authority,
    p, sp, x, terms, actions, work, obs, out, obs32, limits, bounds, box32, cfg, normals,
    meas, zeros, smoothed, base, sums,
):  # fmt: skip
    """Up to ``n_ms`` milliseconds of the residual env, in one call.

    Per millisecond k, what the wrapper's Python loop does through ``ControllerPolicy.act``,
    ``_finish_millisecond`` and ``step_quiet``: the measurement from robot 0's float32
    observation ``obs32[0]`` (``measurement_vector``); the estimate: ``kinematic_estimate`` if
    ``ekf_ws`` is empty, else the momentum EKF's ``ekf_step`` on ``ekf_ws`` at t = (``first_step``
    + k) ``CONTROL_PERIOD`` with u = 0 (TSID-Adm's); ``ck.tsid_adm_step`` (STAGE_ALL) and the base
    action ``unit_action`` into ``base``; the gate g (``residual_gate``: 1 with no gate, 0 held
    shut, or ``_gate``'s ramp on |c_hat - ``com_ref``| by ``python_hypot``); the residual's
    filter ``action_command`` into ``smoothed``; the torques into ``actions[0]``: the base's
    own if g = 0, else ``residual_torques`` with g ``authority`` (the residual scale); and
    ``env_robot_step`` on row 0 of the env's arrays, with the noise draws ``normals[k]``
    (``ek.NORMALS_SIZE``) in the env workspace first if ``normals`` has rows (a noisy episode:
    the draws the env's ``run`` would make). ``sums`` (7,) gets the reward terms
    (alive, state, snap, fall) and the reward added, and the gate's sum and running maximum in
    ``sums[5]`` and ``sums[6]``. It stops after a millisecond that ends the episode, before the
    base action of one whose QP failed, before anything of one whose observation
    ``measurement_vector`` refuses or whose EKF step fails.

    Returns:
        (milliseconds completed, the failed step (0: none; 1 or 2: the failing millisecond's
        ``tsid_adm_step`` ran but nothing after it; ``MEASUREMENT_REFUSED`` or
        ``ESTIMATE_REFUSED``: nothing of it ran), the last estimate's angular momentum and base angle).
    """
    ang_mom = 0.0
    theta = 0.0
    filtered = ekf_ws.size > 0
    noisy = normals.shape[0] > 0
    no_input = np.zeros(4)  # TSID-Adm gives the EKF no input (u = 0)
    for k in range(n_ms):
        if not measurement_vector(obs32[0], meas):
            return k, MEASUREMENT_REFUSED, ang_mom, theta
        q = meas[0:8]
        v = meas[8:15]
        f = meas[15:19]
        if filtered:
            t = (first_step + k) * CONTROL_PERIOD  # [s] the measurement's time, as ControllerPolicy.torques
            status, l_k, theta_k = ekf_step(ekf_ws, est_model, q, v, f, no_input, t, est_terms)
            if status != EKF_OK:
                return k, ESTIMATE_REFUSED, ang_mom, theta
            ang_mom, theta = l_k, theta_k
        else:
            ang_mom, theta = kinematic_estimate(est_model, q, v, f, meas[19:23], est_terms, estimate)
        failed = ck.tsid_adm_step(
            ck.STAGE_ALL, est_terms, estimate, q, v, f, ctrl_params, fd_mats, fd_vecs, fd_ints, mats, vecs, ints
        )
        if failed:
            return k, failed, ang_mom, theta
        base[:] = unit_action(ctrl_params[_TSID_ADM_TAU : _TSID_ADM_TAU + 4], INV_LIMITS)
        gate = residual_gate(gate_mode, estimate, com_ref, e_on, e_full)
        action_command(smoother_params, smoother_state, residual, zeros, zeros, smoothed)
        if gate == 0.0:
            for j in range(4):
                actions[0, j] = np.float64(base[j])
        else:
            actions[0, :] = residual_torques(base, gate * authority, smoothed)
        if noisy:
            work[0, ek.W_NORMALS : ek.W_NORMALS + ek.NORMALS_SIZE] = normals[k]
        ek.env_robot_step(
            p, sp[0], x[0], terms[0], actions[0], work[0], obs[0], out[0], obs32[0], limits, bounds, box32, cfg
        )
        for j in range(4):
            sums[j] += out[0, ek.E_R_ALIVE + j]
        sums[4] += out[0, ek.E_REWARD]
        sums[5] += gate
        if gate > sums[6]:
            sums[6] = gate
        if out[0, ek.E_TERMINATED] == 1.0 or out[0, ek.E_TRUNCATED] == 1.0:
            return k + 1, 0, ang_mom, theta
    return n_ms, 0, ang_mom, theta


def _check_gate(gate) -> tuple[float, float]:
    """``gate_com_error`` as (e_on, e_full) [m] with 0 <= e_on < e_full <= 1, or ``ConfigError``."""
    e_on, e_full = real_range("gate_com_error", gate, "[m] (base CoM error: gate closed, fully open)", 0.0, 1.0)
    if not e_on < e_full:
        raise ConfigError(f"gate_com_error must have e_on < e_full [m], got {gate!r}")
    return e_on, e_full


def _check_base_env(env) -> None:
    """``env`` must be a bare ``VisoElasticBalanceEnv`` with raw torques, no smoothing and a 1 ms period."""
    if not isinstance(env, VisoElasticBalanceEnv):
        raise ConfigError(
            "env must be a bare VisoElasticBalanceEnv (the wrapper steps it every millisecond through "
            f"step_quiet; no Gymnasium wrappers in between), got {env!r}"
        )
    actions = env.actions
    if actions.mode != "torque" or actions.smoothing != "none" or env.policy_period != 1:
        raise ConfigError(
            "env must take raw torques every 1 ms (action_mode 'torque', action_smoothing 'none', "
            f"policy_period 1: the base controller's commands), got action_mode {actions.mode!r}, "
            f"action_smoothing {actions.smoothing!r}, policy_period {env.policy_period}"
        )


class ResidualControllerWrapper(gym.Wrapper):
    """Adds a scaled, held and filtered residual action to a base controller's (module docstring).

    Args:
        env: a bare ``VisoElasticBalanceEnv`` (no wrappers) with raw torque actions (no
            smoothing) and a 1 ms policy period; anything else raises ``ConfigError``.
        base_controller: {"controller", "gain_index", "estimator", "alpha"} for
            ``ControllerPolicy`` (estimator also "by-noise", see the module docstring); missing
            keys take ``DEFAULT_BASE``.
        residual_scale: the residual's share of the torque limits, in (0, 1].
        policy_period: control steps of 1 ms per residual action, in [1, 1000].
        smoothing_hz: cut-off of the residual's 1 kHz low-pass [Hz], or None for none.
        gate_com_error: (e_on, e_full) [m], 0 <= e_on < e_full <= 1, the gate on the base's
            estimated CoM error (module docstring), or None (the residual always acts).
        gate_predictor: a ``FallPredictor`` name or .json path (module docstring), or None.
    """

    def __init__(
        self,
        env: gym.Env,
        base_controller: dict[str, Any] | None = None,
        residual_scale: float = 0.01,
        policy_period: int = 10,
        smoothing_hz: float | None = 10.0,
        gate_com_error: tuple[float, float] | None = None,
        gate_predictor: str | None = None,
    ):
        _check_base_env(env)
        super().__init__(env)
        config = {**DEFAULT_BASE, **mapping("base_controller", base_controller, DEFAULT_BASE)}
        if not is_real(residual_scale) or not 0.0 < residual_scale <= 1.0:
            raise ConfigError(
                f"residual_scale must be a finite number in (0, 1] (share of the torque limits), got {residual_scale!r}"
            )
        estimator = config["estimator"]
        if estimator not in BASE_ESTIMATORS:
            raise ConfigError(f"base_controller estimator must be one of {list(BASE_ESTIMATORS)}, got {estimator!r}")
        estimators = ("kinematic", "ekf") if estimator == "by-noise" else (estimator,)
        self._bases = {
            name: ControllerPolicy(config["controller"], config["gain_index"], estimator=name, alpha=config["alpha"])
            for name in estimators
        }
        self.estimator = estimator
        self.base = self._bases[estimators[0]]
        self.base_config = {**self.base.config(), "estimator": estimator}
        self.residual_scale = float(residual_scale)
        self.policy_period = integer("policy_period (control steps per residual action)", policy_period, 1, 1000)
        if smoothing_hz is None:
            self._smoother = ActionMap("torque", smoothing="none", dt=CONTROL_PERIOD)
        else:
            self._smoother = ActionMap("torque", smoothing="lowpass", smoothing_hz=smoothing_hz, dt=CONTROL_PERIOD)
        self.smoothing_hz = smoothing_hz
        self._meas = np.empty(MEASUREMENT_SIZE)  # residual_period's measurement buffer: (q, v, f, df)
        self._zeros = np.zeros(4)  # the joint states the residual's filter does not read
        self.gate_com_error = None if gate_com_error is None else _check_gate(gate_com_error)
        self.gate_predictor = gate_predictor
        self._predictor = None if gate_predictor is None else self._check_predictor(gate_predictor)
        # policy-step frames the predictor reads back (its oldest is frames - 1 strides before the newest)
        predictor = self._predictor
        self._frames_kept = 0 if predictor is None else (predictor.frames - 1) * predictor.frame_stride + 1
        self._gate_max = 0.0
        self._obs = None
        self._frames: list[np.ndarray] = []
        self._decision: dict[str, Any] | None = None

    def _check_predictor(self, name: str) -> FallPredictor:
        """The ``FallPredictor`` of ``gate_predictor``, fitted for this gate's e_on and policy period."""
        if self.gate_com_error is None:
            raise ConfigError(
                f"gate_predictor must come with gate_com_error (the ramp the gate follows once opened, [m]), "
                f"got gate_predictor {name!r} and gate_com_error None"
            )
        predictor = FallPredictor.load(name)
        if abs(predictor.e_on - self.gate_com_error[0]) > 1e-12:
            raise ConfigError(
                f"gate_com_error's e_on must be the CoM error gate_predictor {name!r} decides at "
                f"({predictor.e_on} m), got {self.gate_com_error[0]} m"
            )
        if predictor.policy_period != self.policy_period:
            raise ConfigError(
                f"policy_period must be the one gate_predictor {name!r} was fitted at "
                f"({predictor.policy_period} control steps), got {self.policy_period}"
            )
        return predictor

    def reset(self, **kwargs):
        """Reset the env, the residual filter and the base controller (and its EKF)."""
        obs, info = self.env.reset(**kwargs)
        if self.estimator == "by-noise":
            self.base = self._bases["ekf" if self.env.unwrapped.factors.noise else "kinematic"]
        self._obs = obs
        self._first = True
        self._smoother.reset(np.zeros(4), np.zeros(4), np.zeros(4))
        self._gate_max = 0.0
        self._frames = []
        self._decision = None
        info = {
            **info,
            "base_controller": {**self.base_config, "episode_estimator": self.base.estimator},
            "residual_scale": self.residual_scale,
            "policy_period": self.policy_period,
            "smoothing_hz": self.smoothing_hz,
            "gate_com_error": None if self.gate_com_error is None else list(self.gate_com_error),
            "gate_predictor": self.gate_predictor,
        }
        return obs, info

    def _finish_millisecond(self, action: np.ndarray, base: np.ndarray, sums: list[float]) -> tuple:
        """One millisecond once the base's action is known: the residual's filter, the gate, the env step.

        A failed base controller's action is all-NaN, which the env takes as its give-up signal; a
        closed gate gives the base's torques themselves (already in [-1, 1]; no arithmetic on
        them). Adds the reward terms and the reward to ``sums``; returns (obs, terminated,
        truncated, gate).
        """
        residual = self._smoother.command(action, None, None)
        gate = self._gate()
        total = base if gate == 0.0 else residual_torques(base, gate * self.residual_scale, residual)
        obs, reward, terminated, truncated = self.env.step_quiet(total)
        self._obs = obs
        for j, term in enumerate(self.env.last_reward_terms()):
            sums[j] += term
        sums[4] += reward
        return obs, terminated, truncated, gate

    def _compiled_period(self, action: np.ndarray, sums: list[float]) -> tuple | None:
        """The period as one compiled call (``residual_period``, module docstring), when it applies.

        None (nothing ran) unless: the episode's first millisecond done, the episode under way,
        no human rendering, a base that ``ControllerPolicy.compiled_steps`` serves, and no gate
        or a gate whose norm this interpreter's ``math.hypot`` gives as ``python_hypot`` does.
        Else (milliseconds completed, ``residual_period``'s failed code, the base action of the
        last millisecond it computed one for, terminated, truncated, the gate's sum and maximum
        over the milliseconds completed), with ``sums`` added to and the base, the filter, the
        env and the env's generator booked as the Python loop books them (a failed millisecond
        is left to the caller).

        A noisy episode's draws: the period's, at once (``RobotBatch.draw_noise_ahead``), and the
        generator left as the loop would leave it (``RobotBatch.keep_noise``).
        """
        env = self.env
        if self._first or not env.episode_running or env.render_mode == "human":
            return None
        if self.gate_com_error is None:
            gate_mode, (e_on, e_full) = GATE_NONE, (0.0, 1.0)
        elif not REPRODUCES_MATH_HYPOT:
            return None
        else:
            gate_mode, (e_on, e_full) = (GATE_SHUT if self._held_shut() else GATE_RAMP), self.gate_com_error
        arrays = self.base.compiled_steps()
        if arrays is None:
            return None
        estimator, controller, com_ref = arrays
        core = env.core
        period = self.policy_period
        normals, noise_token = core.draw_noise_ahead(0, period)
        smoother, smoother_state, smoothed = self._smoother.kernel_arguments()
        base = np.empty(4, dtype=np.float32)
        period_sums = np.zeros(7)
        n, failed, ang_mom, theta = residual_period(
            period, *estimator, *controller, com_ref, gate_mode, e_on, e_full, smoother, smoother_state,
            np.ascontiguousarray(action, dtype=np.float64), 1.0 * self.residual_scale,
            core.model.packed, core.sp, core.x, core.terms, core.actions, core.work, core.obs, core.out, core.obs32,
            core.torque_limits, OBS_BOUNDS64, OBS_BOX32, core.cfg, normals, self._meas, self._zeros, smoothed, base,
            period_sums,
        )  # fmt: skip
        core.keep_noise(0, noise_token, n, period)
        self.base.count_steps(n, ang_mom, theta, n + (failed > 0))  # a failed QP's millisecond estimated first
        for j in range(5):
            sums[j] += float(period_sums[j])
        terminated = truncated = False
        if n:
            self._obs = core.obs32[0].copy()
            terminated, truncated = bool(core.out[0, ek.E_TERMINATED] == 1.0), bool(core.out[0, ek.E_TRUNCATED] == 1.0)
            env.book_core_step(terminated or truncated)
        return n, failed, base, terminated, truncated, float(period_sums[5]), float(period_sums[6])

    def _gate(self) -> float:
        """The residual's authority g in [0, 1] at this millisecond (module docstring)."""
        if self.gate_com_error is None:
            return 1.0
        if self.base.failures[0] is not None:
            return 0.0
        if self._held_shut():
            return 0.0
        e_on, e_full = self.gate_com_error
        return min(max((self.base.com_error() - e_on) / (e_full - e_on), 0.0), 1.0)

    def _held_shut(self) -> bool:
        """True while a predictor holds the gate shut: it has not decided yet, or it predicted a recovery."""
        return self._predictor is not None and not (self._decision is not None and self._decision["fall_predicted"])

    def _decide(self, obs: np.ndarray, time: float, ended: bool) -> None:
        """Record this policy step's frame; at the first that ends above e_on, the predictor's decision."""
        self._frames.append(frame(obs, self.base))
        del self._frames[: -self._frames_kept]
        if self._decision is None and not ended and self.base.com_error() > self.gate_com_error[0]:
            fall, logit = self._predictor.predicts_fall(self._frames)
            self._decision = {"time": time, "logit": logit, "fall_predicted": fall}

    def step(self, action):
        """Hold the residual for ``policy_period`` ms on top of the base; rewards summed."""
        action = as_action(action)
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite (4 residual torques in [-1, 1]), got {action.tolist()}")
        env = self.env  # the bare VisoElasticBalanceEnv (checked at construction)
        totals = [0.0] * 5  # the period's reward terms (rewards.INFO_KEYS: alive, state, snap, fall), the reward
        gate_sum = gate_peak = 0.0
        steps = 0
        start, pending_base = 0, None
        obs, terminated, truncated = self._obs, False, False
        compiled = self._compiled_period(action, totals)
        if compiled is not None:  # steps milliseconds ran compiled
            steps, failed, base, terminated, truncated, gate_sum, gate_peak = compiled
            if steps:
                obs = self._obs
            if failed in (MEASUREMENT_REFUSED, ESTIMATE_REFUSED):  # millisecond `steps` is run below from its start
                start = steps
            elif failed:  # millisecond `steps` failed in the base's QP: finished below, as act() would
                start, pending_base = steps, self.base.fail_step(failed)
            else:
                start = self.policy_period
        for _ in range(start, self.policy_period):
            if pending_base is None:
                base = self.base.act(self._obs, self._first)
            else:
                base, pending_base = pending_base, None
            self._first = False
            obs, terminated, truncated, gate = self._finish_millisecond(action, base, totals)
            gate_sum += gate
            gate_peak = max(gate_peak, gate)
            steps += 1
            if terminated or truncated:
                break
        alive, state, snap, fall, total_reward = totals
        info = env.last_step_info()
        sums = dict(zip(REWARD_INFO_KEYS, (alive, state, snap, fall), strict=True))
        self._gate_max = max(self._gate_max, gate_peak)
        if self._predictor is not None:
            self._decide(obs, info["time"], terminated or truncated)
        info = {
            **info,
            **sums,
            "base_action": base,
            "residual_clipped": bool(np.any(np.abs(action) > 1.0)),
            "residual_gate": gate_sum / steps,
            "residual_gate_max": self._gate_max,
        }
        if self._predictor is not None:
            info["gate_decision"] = self._decision
        failure = self.base.failures[0]
        if failure is not None:
            info["termination_reason"] = f"controller-failed: base controller {failure}"
        return obs, total_reward, terminated, truncated, info


class VisoElasticBalanceResidualEnv(gym.Env):
    """The registered residual env: ``VisoElasticBalance-v0`` inside ``ResidualControllerWrapper``.

    A plain ``gym.Env`` that owns the wrapped env (so that it is its own ``unwrapped``, as
    Gymnasium's checker expects of a registered env). Keyword arguments: ``base_controller``,
    ``residual_scale``, ``policy_period``, ``smoothing_hz``, ``gate_com_error``, ``gate_predictor`` (see the wrapper)
    and every ``VisoElasticBalanceEnv`` argument except ``OWNED_ENV_OPTIONS``.
    """

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 50}

    def __init__(
        self,
        base_controller: dict[str, Any] | None = None,
        residual_scale: float = 0.01,
        policy_period: int = 10,
        smoothing_hz: float | None = 10.0,
        gate_com_error: tuple[float, float] | None = None,
        gate_predictor: str | None = None,
        **env_kwargs,
    ):
        owned = sorted(set(env_kwargs) & set(OWNED_ENV_OPTIONS))
        if owned:
            raise ConfigError(
                f"the residual env sets {list(OWNED_ENV_OPTIONS)} itself (its base needs raw torques every 1 ms); "
                f"got {owned}: use residual_scale, policy_period and smoothing_hz instead"
            )
        self.inner = ResidualControllerWrapper(
            VisoElasticBalanceEnv(**env_kwargs), base_controller, residual_scale, policy_period, smoothing_hz,
            gate_com_error, gate_predictor,
        )  # fmt: skip
        base = self.inner.env
        self.action_space = base.action_space
        self.observation_space = base.observation_space
        self.metadata = base.metadata
        self.render_mode = base.render_mode
        self.observation_structure = base.observation_structure

    @property
    def policy_period(self) -> int:
        """Control steps per residual action (the residual's, not the base env's 1)."""
        return self.inner.policy_period

    @property
    def control_period(self) -> float:
        """The base env's control period [s]."""
        return self.inner.env.control_period

    @property
    def randomization(self):
        """The base env's ``Randomization`` (the grounds and conditions the residual meets)."""
        return self.inner.env.randomization

    def set_randomization(self, **changes):
        """The base env's ``set_randomization``: change the randomisation from the next reset on."""
        return self.inner.env.set_randomization(**changes)

    def reset(self, *, seed: int | None = None, options=None):
        """Reset the base env (seeded) and the base controller."""
        super().reset(seed=seed)
        if self.spec is not None and self.spec.max_episode_steps is not None:
            self.inner.env.spec = self.spec  # the base env reports the costs at the same limit
        return self.inner.reset(seed=seed, options=options)

    def step(self, action):
        """One control step with the residual action."""
        return self.inner.step(action)

    def render(self):
        """Render the base env."""
        return self.inner.env.render()

    def close(self) -> None:
        """Close the base env."""
        self.inner.close()
