"""The reduced biped's model: every quantity a controller or the simulator needs at a state.

``BipedModel`` holds the constant parameters; ``ModelTerms`` is a preallocated workspace with
named views (M, h, Jc, ...) filled in one compiled call by ``BipedModel.compute``. Each user
(simulator, each controller) owns its own ``ModelTerms``, so no cached kinematics are shared.

Example:
    >>> from viscobal_env.model import BipedModel
    >>> from viscobal_env.robot import reference_configuration
    >>> model = BipedModel()
    >>> terms = model.terms(reference_configuration(), np.zeros(7))
    >>> round(float(terms.com[1]), 4)
    0.5302
"""

from __future__ import annotations

import numpy as np

from viscobal_env import kernels as k
from viscobal_env.robot import NQ, NU, NV, BipedParams, reference_configuration
from viscobal_env.validation import as_vector


def check_configuration(q) -> np.ndarray:
    """``q`` as a finite float64 (8,) whose (q[2], q[3]) is a unit vector, or raise.

    Raises:
        DimensionError: q is not (8,).
        ValueError: q is not finite, or (q[2], q[3]) is not a unit vector (to 1e-6).
    """
    q = as_vector("q", q, NQ, "m, rad")
    norm = float(np.hypot(q[2], q[3]))
    if abs(norm - 1.0) > 1e-6:
        raise ValueError(f"q[2:4] must be (cos theta, sin theta) with norm 1, got norm {norm:.9g}")
    return q


class ModelTerms:
    """Named views of the flat workspace filled by ``rigid_body_terms``.

    Attributes (world axes; contact rows ordered (L y, L z, R y, R z)):
        M: joint-space inertia matrix, (7, 7).
        h: Coriolis, centrifugal and gravity terms, (7,); the dynamics read
            ``M v' + h = S^T tau + Jc^T f``.
        Jc: contact (ankle) Jacobian, (4, 7).
        Jc_dot_v: contact drift, (4,) [m/s^2].
        foot_pos, foot_vel: ankle positions [m] and velocities [m/s], (4,).
        com, com_vel: CoM position [m] and velocity [m/s], (2,) (only if computed ``full``).
        J_com, com_drift: CoM Jacobian (2, 7) and drift (2,) [m/s^2].
        A_ang: centroidal angular-momentum row (7,); ``A_ang[2]`` is the published
            ``robotInertia`` [kg m^2].
        ang_mom: angular momentum about the CoM [kg m^2/s]; ang_mom_drift: dA_ang v [N m].
    """

    def __init__(self) -> None:
        self.buffer = np.zeros(k.TERMS_SIZE)
        self._make_views()

    def __getstate__(self) -> dict:
        return {"buffer": self.buffer}

    def __setstate__(self, state: dict) -> None:
        # the named arrays are views of the buffer: rebuild them instead of unpickling copies
        self.buffer = state["buffer"]
        self._make_views()

    def _make_views(self) -> None:
        b = self.buffer
        self.M = b[k.OFF_M : k.OFF_M + 49].reshape(7, 7)
        self.h = b[k.OFF_H : k.OFF_H + 7]
        self.Jc = b[k.OFF_JC : k.OFF_JC + 28].reshape(4, 7)
        self.Jc_dot_v = b[k.OFF_DJC : k.OFF_DJC + 4]
        self.foot_pos = b[k.OFF_PF : k.OFF_PF + 4]
        self.foot_vel = b[k.OFF_VF : k.OFF_VF + 4]
        self.com = b[k.OFF_COM : k.OFF_COM + 2]
        self.com_vel = b[k.OFF_VCOM : k.OFF_VCOM + 2]
        self.J_com = b[k.OFF_JCOM : k.OFF_JCOM + 14].reshape(2, 7)
        self.com_drift = b[k.OFF_DCOM : k.OFF_DCOM + 2]
        self.A_ang = b[k.OFF_AG : k.OFF_AG + 7]

    @property
    def ang_mom(self) -> float:
        """Centroidal angular momentum about world X [kg m^2/s]."""
        return float(self.buffer[k.OFF_L])

    @property
    def ang_mom_drift(self) -> float:
        """dA_ang/dt v, the angular-momentum rate at zero acceleration [N m]."""
        return float(self.buffer[k.OFF_DAGV])

    @property
    def robot_inertia(self) -> float:
        """dL/d(theta'), the angular "position" scale of every controller [kg m^2]."""
        return float(self.A_ang[2])

    def copy(self) -> ModelTerms:
        """An independent copy (a fresh workspace holding the same values)."""
        other = ModelTerms()
        other.buffer[:] = self.buffer
        return other


class BipedModel:
    """Constant model of the reduced biped; evaluates its terms with a compiled closed form.

    Args:
        params: geometry and inertia; defaults to the published model with the proposals of
            docs/model.md §1.4.
    """

    nq = NQ
    nv = NV
    nu = NU

    def __init__(self, params: BipedParams | None = None) -> None:
        self.params = params if params is not None else BipedParams()
        self.packed = self.params.to_array()
        self.mass = self.params.total_mass
        self.gravity = self.params.gravity
        #: Selection matrix S (4 x 7): actuated joints are v[3:7].
        self.S = np.hstack([np.zeros((4, 3)), np.eye(4)])
        self._reference_feet: np.ndarray | None = None

    @property
    def reference_foot_positions(self) -> np.ndarray:
        """The ankles (L y, L z, R y, R z) [m] at ``reference_configuration()``, a copy.

        The contact springs' rest points; computed on first use and kept (every simulator of
        this model and every reset of the env read it).
        """
        if self._reference_feet is None:
            self._reference_feet = self.terms(reference_configuration(), np.zeros(NV)).foot_pos.copy()
        return self._reference_feet.copy()

    def compute(self, q: np.ndarray, v: np.ndarray, out: ModelTerms, full: bool = True) -> ModelTerms:
        """Fill ``out`` with the terms at (q, v); no checks (hot path, arrays must be float64).

        Args:
            q: configuration, shape (8,).
            v: generalised velocity, shape (7,).
            out: workspace to fill.
            full: also compute the CoM and centroidal-momentum terms.
        """
        k.rigid_body_terms(self.packed, q, v, full, out.buffer)
        return out

    def terms(self, q, v) -> ModelTerms:
        """Checked, allocating variant of ``compute``: validates (q, v), returns fresh terms.

        Raises:
            DimensionError: q is not (8,) or v not (7,).
            ValueError: q or v is not finite, or (q[2], q[3]) is not a unit vector.
        """
        q = check_configuration(q)
        v = as_vector("v", v, NV, "m/s, rad/s")
        return self.compute(q, v, ModelTerms(), full=True)

    def integrate(self, q, dq) -> np.ndarray:
        """Q (+) dq on the configuration manifold (the planar joint's SE(2) update)."""
        q = as_vector("q", q, NQ, "m, rad")
        dq = as_vector("dq", dq, NV, "m, rad")
        out = np.empty(NQ)
        k.integrate_configuration(q, dq, out)
        return out

    def static_torques(self, q, f) -> np.ndarray:
        """Joint torques that hold (q, v = 0) still against gravity given contact forces f.

        Returns the actuated rows of ``h(q, 0) - Jc^T f`` [N m, N], joint order
        (rhip, rknee, lhip, lknee). The base rows balance only if f does (Newton-Euler).
        """
        q = check_configuration(q)
        return self.compute_static_torques(q, as_vector("f", f, 4, "N"), ModelTerms())

    def compute_static_torques(self, q: np.ndarray, f: np.ndarray, work: ModelTerms) -> np.ndarray:
        """``static_torques`` without checks (hot path): q (8,) and f (4,) float64; fills ``work`` at (q, 0)."""
        self.compute(q, np.zeros(NV), work, full=True)
        return (work.h - work.Jc.T @ f)[3:]

    def null_space_velocity(self, q, v) -> np.ndarray:
        """Project v on the null space of the contact Jacobian: (I - Jc^+ Jc) v (Euclidean)."""
        terms = self.terms(q, v)
        Jc = terms.Jc
        return v - np.linalg.pinv(Jc) @ (Jc @ v)

    def mechanical_energy(self, q, v) -> float:
        """Kinetic plus gravitational energy (zero height at z = 0) [J]."""
        terms = self.terms(q, v)
        v = np.asarray(v, dtype=np.float64)
        return 0.5 * float(v @ terms.M @ v) + self.mass * self.gravity * float(terms.com[1])
