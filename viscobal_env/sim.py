"""The visco-elastic contact simulator: one compiled call per 1 ms control step.

Physics (docs/model.md §2): rigid-body dynamics of the reduced biped, point feet on
linear spring-dampers (``kernels.contact_forces``), integrated with ``n_substeps`` sub-steps
of a semi-implicit scheme (``kernels.control_step``); optional 30 Hz torque filter, joint
Coulomb friction and passive joint springs inside the sub-steps; an external wrench on the
base for pushes.

Example:
    >>> from viscobal_env.sim import Simulator
    >>> sim = Simulator()
    >>> sim.reset()
    >>> ok = sim.step(sim.static_torques())
    >>> ok, sim.time
    (True, 0.001)
"""

from __future__ import annotations

import math

import numpy as np

from viscobal_env import kernels as k
from viscobal_env.config import INTEGRATORS, SimConfig
from viscobal_env.errors import DimensionError, SimulationDiverged
from viscobal_env.model import BipedModel, ModelTerms, check_configuration
from viscobal_env.robot import NQ, NV, STUDY_Q0, STUDY_V0
from viscobal_env.validation import as_vector

_STATUS_TEXT = {
    k.STATUS_NONFINITE_STATE: "the state became non-finite",
    k.STATUS_FORCE_BOUND: "a contact force exceeded max_contact_force",
    k.STATUS_NONFINITE_INPUT: "the command was non-finite",
}


def divergence_text(status: int, time: float, steps: int, substeps_done: int) -> str:
    """The text of a divergence: what happened (``status``), when, at which control and sub-step.

    ``time`` [s] and ``steps`` are the simulated time and control-step count after the step that
    diverged, ``substeps_done`` its completed sub-steps (``report[R_SUBSTEPS]``).
    """
    return f"{_STATUS_TEXT[status]} at t = {time:.4f} s (control step {steps}, sub-step {substeps_done + 1})"


def study_initial_state(model: BipedModel, config: SimConfig) -> tuple[np.ndarray, np.ndarray]:
    """The paper's initial state (docs/model.md §2.7).

    The start configuration of the published study with the base lowered by m g / (2 K_z), so
    that the springs carry the weight, and its start velocity projected on the contact null
    space, v0 <- (I - Jc^+ Jc) v0, so that the feet are still and the CoM moves at about
    0.1 m/s laterally: the "push".

    Returns:
        (q0 [8], v0 [7]).
    """
    q = study_initial_configuration(model, config)
    return q, study_initial_velocity(model, q)


def study_initial_configuration(model: BipedModel, config: SimConfig) -> np.ndarray:
    """The study's start configuration with the base lowered by m g / (2 K_z) [8]."""
    q = STUDY_Q0.copy()
    q[1] -= 0.5 * model.mass * model.gravity / config.stiffness
    return q


def study_initial_velocity(model: BipedModel, q: np.ndarray) -> np.ndarray:
    """The study's start velocity projected on the contact null space at ``q`` [7].

    The same on every ground: the contact Jacobian does not depend on the base height, the only
    coordinate the ground changes (``tests/test_sim.py`` checks the bits over alpha), so a caller
    resetting on many grounds may compute it once.
    """
    return model.null_space_velocity(q, STUDY_V0)


def _sim_params(cfg: SimConfig) -> np.ndarray:
    """The parameter vector (``kernels`` ``S_*`` layout) of the physics of ``cfg``."""
    sp = np.zeros(k.SIM_PARAMS_SIZE)
    sp[k.S_KY] = sp[k.S_KZ] = cfg.stiffness
    sp[k.S_BY] = sp[k.S_BZ] = cfg.damping
    sp[k.S_MU] = cfg.friction_coefficient if cfg.slip else -1.0
    sp[k.S_DT] = cfg.sub_dt
    sp[k.S_NSUB] = cfg.n_substeps
    sp[k.S_FILTER_TAU] = (
        1.0 / (2.0 * math.pi * cfg.torque_filter_cutoff_hz) if cfg.torque_filter_cutoff_hz is not None else -1.0
    )
    sp[k.S_COULOMB : k.S_COULOMB + 4] = cfg.coulomb_friction
    sp[k.S_FORCE_BOUND] = cfg.max_contact_force
    sp[k.S_FORCE_LAG] = 1.0 if cfg.force_lag else 0.0
    sp[k.S_SPRING_K : k.S_SPRING_K + 4] = cfg.joint_spring_stiffness
    sp[k.S_SPRING_REST : k.S_SPRING_REST + 4] = cfg.joint_spring_rest
    sp[k.S_POS_WEIGHT] = INTEGRATORS[cfg.integrator]
    return sp


class Simulator:
    """Simulates the biped on visco-elastic ground.

    Args:
        config: physics and stepping; defaults to ``SimConfig()``.
        model: the rigid-body model; defaults to ``BipedModel()``.

    State after ``reset`` (read-only views, updated in place by ``step``): ``q`` [8], ``v``
    [7], contact forces ``f`` [4] (L y, L z, R y, R z) [N], their derivative ``df`` [N/s]
    (the published -K p', no damping part), and ``report``-derived CoM quantities.
    """

    def __init__(self, config: SimConfig | None = None, model: BipedModel | None = None) -> None:
        self.model = model if model is not None else BipedModel()
        self._x = np.zeros(k.STATE_SIZE)
        self._make_views()
        self.terms = ModelTerms()
        self._static_terms = ModelTerms()  # the workspace of ``static_torques``
        self.rest_positions = self.model.reference_foot_positions
        self.time = 0.0
        self.steps = 0
        self.diverged = False
        self.divergence_reason = ""
        self.configure(config if config is not None else SimConfig())

    def configure(self, config: SimConfig) -> None:
        """Give this simulator the physics of ``config`` (same model); it must be ``reset`` before stepping.

        The constructor sets its physics here too, so a reconfigured simulator is a new one of
        ``config`` once reset: what a task that resets one simulator on a new ground at each
        episode calls instead of building a new ``Simulator`` (``viscobal_env.env_core``).
        """
        if not isinstance(config, SimConfig):
            raise TypeError(f"config must be a SimConfig, got {type(config).__name__}")
        self.config = config
        self._sp = _sim_params(config)
        self._is_reset = False

    _VIEWS = (
        "_q",
        "_v",
        "_f",
        "_df",
        "_rest",
        "_in_contact",
        "_filter",
        "_cmd",
        "_report",
        "q",
        "v",
        "f",
        "df",
        "report",
    )

    def __getstate__(self) -> dict:
        return {key: value for key, value in self.__dict__.items() if key not in self._VIEWS}

    def __setstate__(self, state: dict) -> None:
        # the state arrays are views of one buffer: rebuild them instead of unpickling copies
        self.__dict__.update(state)
        self._make_views()

    def _make_views(self) -> None:
        x = self._x
        self._q = x[k.X_Q : k.X_Q + NQ]
        self._v = x[k.X_V : k.X_V + NV]
        self._f = x[k.X_F : k.X_F + 4]
        self._df = x[k.X_DF : k.X_DF + 4]
        #: Spring rest positions p0 (L y, L z, R y, R z) [m]: the ankles at the reference posture.
        self._rest = x[k.X_REST : k.X_REST + 4]
        self._in_contact = x[k.X_CONTACT : k.X_CONTACT + 2]
        self._filter = x[k.X_FILTER : k.X_FILTER + 15]
        self._cmd = x[k.X_CMD : k.X_CMD + 7]
        self._report = x[k.X_REPORT : k.X_REPORT + k.REPORT_SIZE]
        self.q = _readonly(self._q)
        self.v = _readonly(self._v)
        self.f = _readonly(self._f)
        self.df = _readonly(self._df)
        self.report = _readonly(self._report)

    # ---- episode control ----------------------------------------------------------------------
    def reset(self, q=None, v=None) -> None:
        """Start an episode at (q, v); both default to ``study_initial_state``.

        The contact force is the contact law at (q, v); its derivative starts at 0, as
        published. The spring rest positions are the ankles at the reference posture.

        Raises:
            DimensionError, ValueError: q is not a finite (8,) with unit (cos, sin), or v not (7,).
        """
        if q is None or v is None:
            q0, v0 = study_initial_state(self.model, self.config)
            q = q0 if q is None else q
            v = v0 if v is None else v
        q = check_configuration(q)
        v = as_vector("v", v, NV, "m/s, rad/s")
        self._q[:] = q
        self._v[:] = v
        self._rest[:] = self.rest_positions
        self.model.compute(self._q, self._v, self.terms, full=True)
        pf = self.terms.foot_pos
        self._in_contact[:] = [pf[1] <= self._rest[1], pf[3] <= self._rest[3]]
        k.contact_forces(pf, self.terms.foot_vel, self._rest, self._in_contact, self._sp, self._f, self._df)
        self._df[:] = 0.0
        self._filter[:] = 0.0
        self._report[:] = 0.0
        self._report[k.R_COM : k.R_COM + 2] = self.terms.com
        self._report[k.R_VCOM : k.R_VCOM + 2] = self.terms.com_vel
        self._report[k.R_ACOM : k.R_ACOM + 2] = self.contact_com_acceleration()
        self._report[k.R_L] = self.terms.ang_mom
        self.time = 0.0
        self.steps = 0
        self.diverged = False
        self.divergence_reason = ""
        self._is_reset = True

    def step(self, tau: np.ndarray, base_wrench: np.ndarray | None = None) -> bool:
        """Advance one control period with joint torques ``tau`` held constant.

        Args:
            tau: joint torques (rhip [N m], rknee [N], lhip [N m], lknee [N]), shape (4,).
            base_wrench: optional push on the base origin, world (F_y [N], F_z [N], M_x [N m]).

        Returns:
            True if the step completed; False if it diverged (non-finite state or a contact
            force past ``max_contact_force``): the state then holds the last finite sub-step,
            ``divergence_reason`` says what happened, and further steps raise until ``reset``.

        Raises:
            SimulationDiverged: stepping after a divergence, or before ``reset``.
            DimensionError, ValueError: tau or base_wrench of the wrong shape or non-finite.
        """
        self.check_steppable()
        if type(tau) is not np.ndarray or tau.dtype != np.float64:
            tau = np.asarray(tau, dtype=np.float64)
        if tau.shape != (4,):
            raise DimensionError(f"tau must have shape (4,) [N m, N, N m, N], got shape {tau.shape}")
        cmd = self._cmd
        cmd[3:] = tau
        if base_wrench is None:
            cmd[0] = cmd[1] = cmd[2] = 0.0
        else:
            k.set_base_command(self._x, as_vector("base_wrench", base_wrench, 3, "N, N, N m"))
        status = k.control_step(self.model.packed, self._sp, self._x, self.terms.buffer)
        if status == k.STATUS_NONFINITE_INPUT:
            name = "tau" if not np.all(np.isfinite(tau)) else "base_wrench"
            raise ValueError(f"{name} must be finite, got {cmd[3:].tolist() if name == 'tau' else cmd[:3].tolist()}")
        return self._finish_step(status)

    def check_steppable(self) -> None:
        """Raise ``SimulationDiverged`` unless the simulator may step (reset, not diverged)."""
        if self.diverged or not self._is_reset:
            raise SimulationDiverged(
                f"cannot step: {self.divergence_reason or 'the simulator was never reset'}; call reset()"
            )

    def advance(self, step_kernel, *args) -> int:
        """One control step through a compiled ``step_kernel(p, sp, x, terms, *args) -> status``.

        This is the seam for tasks that run the physics inside a larger compiled call (the Gym
        env's ``env_kernels.env_control_step``): ``step_kernel`` gets the packed model
        parameters, this simulator's parameter vector, its state row and model-terms buffer
        (the ``kernels`` layouts, all flat per-robot arrays) and must either call
        ``kernels.control_step`` on them exactly once or return a negative status without
        touching the state (an input it rejects). The simulator then books the step (time, step
        count, divergence) as ``step`` does.

        Returns:
            The kernel's status: negative = rejected, nothing changed; ``kernels.STATUS_OK``;
            or a divergence status (then ``diverged`` is True and ``divergence_reason`` says why).

        Raises:
            SimulationDiverged: stepping after a divergence, or before ``reset``.
        """
        self.check_steppable()
        status = step_kernel(self.model.packed, self._sp, self._x, self.terms.buffer, *args)
        if status >= 0:
            self._finish_step(status)
        return status

    def observe(self, kernel, *args):
        """Run a compiled read-only ``kernel(x, *args)`` on the state row (e.g. an observation)."""
        return kernel(self._x, *args)

    def _finish_step(self, status: int) -> bool:
        """Bookkeeping after a compiled control step (time, step count, divergence).

        Returns False if the step diverged.
        """
        done = int(self._report[k.R_SUBSTEPS])
        self.time += done * self.config.sub_dt
        self.steps += 1
        if status != k.STATUS_OK:
            self.diverged = True
            self.divergence_reason = divergence_text(status, self.time, self.steps, done)
            return False
        return True

    def copy_state(self, sp: np.ndarray, x: np.ndarray, terms: np.ndarray) -> None:
        """Copy the three flat buffers a step kernel works on into ``sp``, ``x`` and ``terms``.

        They are what ``advance`` hands its kernel: this simulator's parameter vector
        (``SIM_PARAMS_SIZE``), state row (``STATE_SIZE``) and model-terms buffer (``TERMS_SIZE``).
        A task that steps many robots in one compiled call (``viscobal_env.env_core``) resets
        each robot here and copies it into its rows of (N, ...) arrays; the copies then evolve
        on their own (this simulator's ``time``, ``steps`` and state no longer follow them).
        """
        sp[:] = self._sp
        x[:] = self._x
        terms[:] = self.terms.buffer

    @property
    def contact_anchors(self) -> np.ndarray:
        """Current spring rest positions p0 (L y, L z, R y, R z) [m], a copy; set at touchdown."""
        return self._rest.copy()

    # ---- derived measurements -------------------------------------------------------------------
    @property
    def in_contact(self) -> np.ndarray:
        """Contact flags (left, right)."""
        return self._in_contact.astype(bool)

    def contact_com_acceleration(self) -> np.ndarray:
        """CoM acceleration implied by the contact forces, sum(f)/m + g [m/s^2]."""
        m = self.model.mass
        return np.array([(self._f[0] + self._f[2]) / m, (self._f[1] + self._f[3]) / m - self.model.gravity])

    def static_torques(self) -> np.ndarray:
        """Joint torques balancing gravity against the current contact forces at v = 0."""
        return self.model.compute_static_torques(self._q, self._f, self._static_terms)

    def spring_energy(self) -> float:
        """Elastic energy stored in the contact springs, 1/2 K |p - p0|^2 for feet in contact [J]."""
        pf = self.terms.foot_pos
        d = pf - self._rest
        e = 0.0
        for foot in range(2):
            if self._in_contact[foot]:
                e += 0.5 * self.config.stiffness * (d[2 * foot] ** 2 + d[2 * foot + 1] ** 2)
        return e

    def joint_spring_energy(self) -> float:
        """Elastic energy of the passive joint springs [J]."""
        ks = np.asarray(self.config.joint_spring_stiffness)
        rest = np.asarray(self.config.joint_spring_rest)
        return float(0.5 * np.sum(ks * (self._q[4:] - rest) ** 2))

    def total_energy(self) -> float:
        """Kinetic + gravitational + contact-spring + joint-spring energy [J]."""
        return self.model.mechanical_energy(self._q, self._v) + self.spring_energy() + self.joint_spring_energy()


def _readonly(arr: np.ndarray) -> np.ndarray:
    view = arr.view()
    view.flags.writeable = False
    return view
