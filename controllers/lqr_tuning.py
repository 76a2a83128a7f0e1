"""Offline LQR design of the balance gains of the four controllers (docs/model.md §5).

Every tuned controller reduces, per CoM axis (and for the angular momentum, with the same
gains), to a scalar chain of n integrators driven by the top derivative of the tracking error
e = c - c*:

    x = (e, e', ..., e^(n-1)),    x' = A x + B u,    u = e^(n),
    A = [[0, I_(n-1)], [0, 0]],   B = (0, ..., 0, 1),

with the linear state feedback u = -K x. The gains minimise the infinite-horizon cost

    J = integral over t >= 0 of (x' Q x + u' R u) dt,    Q = diag(1, 0, ..., 0),  R = w_u,

i.e. K = R^-1 B' S with S the stabilising solution of the continuous algebraic Riccati
equation A' S + S A - S B R^-1 B' S + Q = 0 (``control.lqr``). With only the position
weighted, the closed-loop poles lie on the Butterworth pattern of radius w_u^(-1/(2n)).

- TSID-Flex-K: n = 4, x = (e, e', e'', e'''), u = snap; (K_p, K_d, K_a, K_j) = K.
- TSID-Adm: the same 4th-order K, mapped to the position-form admittance gains (section 5.2).
- TSID-Rigid: n = 2, x = (e, e'), u = e''; (K_p, K_d) = K.
- Adm-Ctrl: hand-tuned, no LQR (paper Appendix A.2).

Gains are designed here, written to a versioned JSON file, and loaded by the controllers;
nothing in this module runs inside a control loop.

References:
    Flayols, Del Prete, Khadiv, Mansard, Righetti, "Reactive Balance Control for Legged Robots
    under Visco-Elastic Contacts", Applied Sciences 11(1), 2021, Appendix A.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Any

import control
import numpy as np
import scipy.linalg

from viscobal_env import __version__
from viscobal_env.errors import ConfigError
from viscobal_env.validation import as_vector, check_nonnegative, check_positive

#: w_u sweep of TSID-Flex-K and TSID-Adm: 1e-6, 1e-7, ..., 1e-12 [s^8].
FLEX_K_WU = np.logspace(-6, -12, 7)
#: w_u sweep of TSID-Rigid: 10^-1.5 ... 10^-3.5 [s^4].
TSID_RIGID_WU = np.logspace(-1.5, -3.5, 7)
#: Contact stiffness per foot and axis at alpha = 1 [N/m]; K = alpha * NOMINAL_STIFFNESS.
NOMINAL_STIFFNESS = 2.0e5
#: Stiffness multipliers alpha of the paper's three grounds.
STIFFNESS_MULTIPLIERS = (0.01, 0.1, 1.0)
#: Force-gain constant c = K K_f of TSID-Adm [-].
TSID_ADM_FORCE_GAIN_CONSTANT = 100.0
#: Version of the JSON layout written by ``write_gain_file``.
FORMAT_VERSION = 1


def _gain(unit: str, **kwargs: Any) -> Any:
    """A gain field: its unit is kept as metadata for the range check in ``__post_init__``."""
    return field(metadata={"unit": unit}, **kwargs)


class _Gains:
    """Shared behaviour of the gain records: range check and the flat-array form."""

    def __post_init__(self) -> None:
        for f in self._gain_fields():
            check_positive(f.name, getattr(self, f.name), f"[{f.metadata['unit']}]")

    @classmethod
    def _gain_fields(cls) -> list[dataclasses.Field]:
        return [f for f in dataclasses.fields(cls) if f.name != "design"]

    def to_array(self) -> np.ndarray:
        """The gains in field order, shape (number of gains,)."""
        return np.array([getattr(self, f.name) for f in self._gain_fields()], dtype=np.float64)

    @classmethod
    def from_array(cls, values: Sequence[float] | np.ndarray, *, design: dict[str, Any] | None = None):
        """Build the record from gains in field order (the inverse of ``to_array``).

        Args:
            values: the gains in field order, shape (number of gains,).
            design: how the gains were obtained; ``None`` keeps the class default.

        Raises:
            DimensionError: ``values`` has the wrong shape.
            ValueError: a gain is not finite and > 0.
        """
        names = [f.name for f in cls._gain_fields()]
        arr = as_vector(f"{cls.__name__} gains {tuple(names)}", values, len(names), "see the field units")
        kwargs: dict[str, Any] = {name: float(v) for name, v in zip(names, arr, strict=True)}
        if design is not None:
            kwargs["design"] = dict(design)
        return cls(**kwargs)

    def as_dict(self) -> dict[str, float]:
        """The gains by field name (without the design record)."""
        return {f.name: getattr(self, f.name) for f in self._gain_fields()}


@dataclass(frozen=True, kw_only=True)
class TsidRigidGains(_Gains):
    """CoM PD gains of TSID-Rigid: c''_d = -K_p (c - c*) - K_d (c' - c*')."""

    kp: float = _gain("1/s^2")  # [1/s^2] position gain K_p
    kd: float = _gain("1/s")  # [1/s] velocity gain K_d
    design: dict[str, Any] = field(default_factory=dict, hash=False)  # how the gains were obtained


@dataclass(frozen=True, kw_only=True)
class TsidFlexKGains(_Gains):
    """CoM snap gains of TSID-Flex-K: c''''_d = -K_p e - K_d e' - K_a e'' - K_j e'''."""

    kp: float = _gain("1/s^4")  # [1/s^4] position gain K_p
    kd: float = _gain("1/s^3")  # [1/s^3] velocity gain K_d
    ka: float = _gain("1/s^2")  # [1/s^2] acceleration gain K_a
    kj: float = _gain("1/s")  # [1/s] jerk gain K_j
    design: dict[str, Any] = field(default_factory=dict, hash=False)  # how the gains were obtained


@dataclass(frozen=True, kw_only=True)
class TsidAdmGains(_Gains):
    """Gains of TSID-Adm (position-form admittance, docs/model.md §3.3).

    p_d = p_0 - K_f (f_d - f),  p''* = K_p^adm (p_d - p) - K_d^adm p',  and the desired
    forces f_d track c''_d = -K_p^m e - K_d^m e'. ``kf`` is one scalar applied to all four
    force components (y and z of both feet), because the ground has K_y = K_z = K: it is
    K_f = c / K with c = 100, so it is the only gain that depends on the stiffness. The
    published 10-slot array repeated it four times; ``to_array`` stores it once.
    """

    kp_adm: float = _gain("1/s^2")  # [1/s^2] admittance position gain K_p^adm
    kd_adm: float = _gain("1/s")  # [1/s] admittance velocity gain K_d^adm
    kp_mom: float = _gain("1/s^2")  # [1/s^2] momentum position gain K_p^m
    kd_mom: float = _gain("1/s")  # [1/s] momentum velocity gain K_d^m
    kf: float = _gain("m/N")  # [m/N] force gain K_f = c / K
    design: dict[str, Any] = field(default_factory=dict, hash=False)  # how the gains were obtained


def _hand_tuned_design() -> dict[str, Any]:
    return {"method": "hand-tuned", "Q": None, "R": None, "w_u": None}


@dataclass(frozen=True, kw_only=True)
class AdmCtrlGains(_Gains):
    """Hand-tuned gains of Adm-Ctrl, the same for every stiffness (docs/model.md §3.2).

    c''_d = -K_p^m e - K_d^m e';  p'_d = -K_f (f_d - f);  joint PD with
    K_p^pos = kp_bar diag(M0) and K_d^pos = kd_bar diag(M0). ``to_array`` gives the
    published 6-entry layout (K_p^m, K_d^m, kp_bar, kd_bar, K_f,y, K_f,z).
    """

    kp_mom: float = _gain("1/s^2", default=30.6694018561)  # [1/s^2] momentum position gain K_p^m
    kd_mom: float = _gain("1/s", default=10.2970910213)  # [1/s] momentum velocity gain K_d^m
    kp_bar: float = _gain("1/s^2", default=1.0e4)  # [1/s^2] joint PD stiffness per unit inertia
    kd_bar: float = _gain("1/s", default=200.0)  # [1/s] joint PD damping per unit inertia
    kf_y: float = _gain("m/(N s)", default=8.0e-3)  # [m/(N s)] tangential admittance gain
    kf_z: float = _gain("m/(N s)", default=8.0e-3)  # [m/(N s)] normal admittance gain
    design: dict[str, Any] = field(default_factory=_hand_tuned_design, hash=False)  # how the gains were obtained


Gains = TsidRigidGains | TsidFlexKGains | TsidAdmGains | AdmCtrlGains

#: Controller name (as in the published scripts) -> its gain record.
CONTROLLER_GAINS: dict[str, type] = {
    "tsid_rigid": TsidRigidGains,
    "adm_ctrl": AdmCtrlGains,
    "tsid_adm": TsidAdmGains,
    "tsid_flex_k": TsidFlexKGains,
}


@dataclass(frozen=True, kw_only=True)
class GainSet:
    """One gain set of the tuning study: the gains designed for ground stiffness alpha."""

    alpha: float  # [-] stiffness multiplier, K = alpha * 2e5 N/m
    gains: Gains

    def __post_init__(self) -> None:
        check_positive("alpha", self.alpha, "[-] (K = alpha * 2e5 N/m)")

    @property
    def w_u(self) -> float | None:
        """The LQR input weight the gains were designed with (None if hand-tuned)."""
        return self.gains.design.get("w_u")


def _check_order(order: int) -> None:
    if isinstance(order, bool) or not isinstance(order, (int, np.integer)) or order < 1:
        raise ConfigError(f"order must be an integer >= 1 [-], got {order!r}")


def integrator_chain(order: int) -> tuple[np.ndarray, np.ndarray]:
    """State-space matrices of a chain of ``order`` integrators.

    x = (e, e', ..., e^(order-1)), x' = A x + B u with u = e^(order): A has ones on its first
    superdiagonal and B = (0, ..., 0, 1).

    Args:
        order: number of integrators n >= 1.

    Returns:
        (A, B), shapes (n, n) and (n, 1).

    Raises:
        ValueError: ``order`` is not an integer >= 1.
    """
    _check_order(order)
    a = np.eye(order, k=1)
    b = np.zeros((order, 1))
    b[-1, 0] = 1.0
    return a, b


def lqr_gains(order: int, *, w_u: float, state_weights: Sequence[float] | None = None) -> np.ndarray:
    """Continuous-time LQR gain of an integrator chain.

    Minimises J = integral of (x' Q x + w_u u^2) dt subject to x' = A x + B u (see
    ``integrator_chain``), with Q = diag(state_weights), by ``control.lqr``. With
    Q = diag(1, 0, ..., 0) the closed-loop poles are the n-th order Butterworth poles of radius
    w_u^(-1/(2n)); for n = 1 and Q = q the gain is K = sqrt(q / w_u).

    Args:
        order: number of integrators n >= 1.
        w_u: input weight R > 0 [s^(2n)] (it makes e^2 and w_u u^2 commensurate).
        state_weights: diagonal of Q, shape (n,), each >= 0; default (1, 0, ..., 0).

    Returns:
        K, shape (n,): the feedback u = -K x.

    Raises:
        ValueError: ``order``, ``w_u`` or ``state_weights`` is out of range.
    """
    _check_order(order)
    check_positive("w_u", w_u, f"[s^{2 * order}]")
    if state_weights is None:
        weights = np.zeros(order)
        weights[0] = 1.0
    else:
        weights = as_vector("state_weights", state_weights, order, "diag(Q)")
        for i, w in enumerate(weights):
            check_nonnegative(f"state_weights[{i}]", float(w), "[-]")
    return _solved_lqr(int(order), float(w_u), tuple(float(w) for w in weights)).copy()


@lru_cache(maxsize=256)
def _solved_lqr(order: int, w_u: float, weights: tuple[float, ...]) -> np.ndarray:
    """``lqr_gains``' solution, once per process for each (order, w_u, Q).

    The chains do not depend on the ground, so neither does K: a controller designed for a new
    stiffness (only TSID-Adm's K_f = c / K changes) reuses it instead of solving the Riccati
    equation again, with the same bits.
    """
    a, b = integrator_chain(order)
    k, _, _ = control.lqr(a, b, np.diag(weights), np.array([[w_u]]))
    return np.asarray(k, dtype=np.float64).ravel()


def _lqr_design(order: int, w_u: float) -> dict[str, Any]:
    q = np.zeros((order, order))
    q[0, 0] = 1.0
    return {"method": "lqr", "order": order, "Q": q.tolist(), "R": [[float(w_u)]], "w_u": float(w_u)}


def design_flex_k(w_u: float) -> TsidFlexKGains:
    """TSID-Flex-K gains: the 4th-order LQR gain used as is, (K_p, K_d, K_a, K_j) = K.

    Args:
        w_u: input weight R > 0 [s^8] on the CoM snap.

    Raises:
        ValueError: ``w_u`` is not finite and > 0.
    """
    return TsidFlexKGains.from_array(lqr_gains(4, w_u=w_u), design=_lqr_design(4, w_u))


def design_tsid_rigid(w_u: float) -> TsidRigidGains:
    """TSID-Rigid gains: the double-integrator LQR gain, (K_p, K_d) = K.

    Args:
        w_u: input weight R > 0 [s^4] on the CoM acceleration.

    Raises:
        ValueError: ``w_u`` is not finite and > 0.
    """
    return TsidRigidGains.from_array(lqr_gains(2, w_u=w_u), design=_lqr_design(2, w_u))


def design_tsid_adm(w_u: float, *, stiffness: float, c: float = TSID_ADM_FORCE_GAIN_CONSTANT) -> TsidAdmGains:
    """TSID-Adm gains from the 4th-order LQR gain K = (K1, K2, K3, K4) (docs/model.md §5.2).

    With the position-form admittance, B ~ 0 and inactive friction cones, the CoM obeys
    c'''' = -c K_p^adm (K_p^m e + K_d^m e') - (1 + c) K_p^adm c'' - K_d^adm c''' with
    c = K K_f. Matching this to u = -K x gives

        K_d^adm = K4,  K_p^adm = K3 / (1 + c),  K_d^m = K2 / (c K_p^adm),  K_p^m = K1 / (c K_p^adm),

    and K_f = c / K.

    Args:
        w_u: input weight R > 0 [s^8] on the CoM snap.
        stiffness: contact stiffness K > 0 per foot and axis [N/m] (alpha * 2e5), not alpha.
        c: force-gain constant c = K K_f > 0 [-].

    Raises:
        ValueError: ``w_u``, ``stiffness`` or ``c`` is not finite and > 0.
    """
    check_positive("stiffness", stiffness, "[N/m] (contact stiffness K = alpha * 2e5, not alpha)")
    check_positive("c", c, "[-] (c = K K_f)")
    k1, k2, k3, k4 = lqr_gains(4, w_u=w_u)
    kp_adm = k3 / (1.0 + c)
    design = {**_lqr_design(4, w_u), "method": "lqr+tsid-adm-mapping", "c": float(c), "stiffness": float(stiffness)}
    return TsidAdmGains(
        kp_adm=float(kp_adm),
        kd_adm=float(k4),
        kp_mom=float(k1 / (c * kp_adm)),
        kd_mom=float(k2 / (c * kp_adm)),
        kf=float(c / stiffness),
        design=design,
    )


def design_adm_ctrl() -> AdmCtrlGains:
    """Adm-Ctrl gains: the published hand-tuned set (no linear model to tune on)."""
    return AdmCtrlGains()


def closed_loop_poles(order: int, gains: Sequence[float] | np.ndarray) -> np.ndarray:
    """Eigenvalues of A - B K for the integrator chain of ``order`` under u = -K x.

    Args:
        order: number of integrators n >= 1.
        gains: K, shape (n,).

    Returns:
        The n closed-loop poles [rad/s], complex.

    Raises:
        ValueError: ``order`` is out of range or ``gains`` has the wrong shape or is not finite.
    """
    a, b = integrator_chain(order)
    k = as_vector("gains", gains, order, "K of u = -K x")
    return np.linalg.eigvals(a - b @ k[None, :])


def _simulate(gains: np.ndarray, x0: np.ndarray, dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Closed-loop samples x_k, k = 0..n-1, and inputs u_k = -K x_k."""
    a, b = integrator_chain(gains.size)
    step = scipy.linalg.expm(dt * (a - b @ gains[None, :]))
    x = np.empty((n, gains.size))
    x[0] = x0
    for i in range(1, n):
        x[i] = step @ x[i - 1]
    return x, -x @ gains


def _rms(signal: np.ndarray, dt: float) -> float:
    """sqrt((1/T) sum_k dt s_k^2) with T = (number of samples) dt."""
    return math.sqrt(float(np.sum(dt * signal**2)) / (signal.size * dt))


def _check_sampling(dt: float, n: int) -> None:
    check_positive("dt", dt, "[s]")
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 2:
        raise ConfigError(f"n must be an integer >= 2 [samples], got {n!r}")


def expected_costs(
    gains: Sequence[float] | np.ndarray,
    *,
    x0: Sequence[float] = (0.0, 0.1, 0.0, 0.0),
    dt: float = 1.0e-3,
    n: int = 6000,
) -> dict[str, float]:
    """Costs the linear model predicts for a 4th-order gain (docs/model.md §5.3 and 6.3).

    The closed loop x' = (A - B K) x is sampled exactly, x_{k+1} = expm(dt (A - B K)) x_k,
    for k = 0..n-1 from x_0 = x0, and with T = n dt:

        state cost = sqrt((1/T) sum_k dt e_k^2),    snap cost = sqrt((1/T) sum_k dt u_k^2),
        peak jerk = max_k |e'''_k|,

    where u_k = -K x_k is the snap the feedback commands. Taking u from the feedback, rather
    than re-deriving it by forward differences of the jerk as the simulator logs are analysed,
    is what reproduces the table of section 5.3: the forward difference lags and lowers the
    snap cost by 0.5-2 % (83.7 instead of 84.8 at w_u = 1e-10). Summing over n or n + 1
    samples changes nothing visible: the response has decayed by t = 6 s for every w_u.

    Args:
        gains: K = (K_p, K_d, K_a, K_j), shape (4,).
        x0: initial state (e [m], e' [m/s], e'' [m/s^2], e''' [m/s^3]).
        dt: sampling period > 0 [s].
        n: number of samples >= 2.

    Returns:
        ``state_cost`` [m], ``snap_cost`` [m/s^4] and ``peak_jerk`` [m/s^3].

    Raises:
        ValueError: an argument has the wrong shape or is out of range.
    """
    k = as_vector("gains", gains, 4, "K = (K_p [1/s^4], K_d [1/s^3], K_a [1/s^2], K_j [1/s])")
    x_init = as_vector("x0", x0, 4, "m, m/s, m/s^2, m/s^3")
    _check_sampling(dt, n)
    x, u = _simulate(k, x_init, dt, n)
    return {"state_cost": _rms(x[:, 0], dt), "snap_cost": _rms(u, dt), "peak_jerk": float(np.max(np.abs(x[:, 3])))}


def expected_costs_rigid(
    gains: Sequence[float] | np.ndarray,
    *,
    x0: Sequence[float] = (0.0, 0.1),
    dt: float = 1.0e-3,
    n: int = 6000,
) -> dict[str, float]:
    """The same as ``expected_costs`` for the double integrator of TSID-Rigid.

    The input is the CoM acceleration u_k = -K x_k, so the model predicts an acceleration
    cost sqrt((1/T) sum_k dt u_k^2) and a peak acceleration max_k |u_k| (the rigid model has
    no jerk or snap state).

    Args:
        gains: K = (K_p, K_d), shape (2,).
        x0: initial state (e [m], e' [m/s]).
        dt: sampling period > 0 [s].
        n: number of samples >= 2.

    Returns:
        ``state_cost`` [m], ``acc_cost`` [m/s^2] and ``peak_acc`` [m/s^2].

    Raises:
        ValueError: an argument has the wrong shape or is out of range.
    """
    k = as_vector("gains", gains, 2, "K = (K_p [1/s^2], K_d [1/s])")
    x_init = as_vector("x0", x0, 2, "m, m/s")
    _check_sampling(dt, n)
    x, u = _simulate(k, x_init, dt, n)
    return {"state_cost": _rms(x[:, 0], dt), "acc_cost": _rms(u, dt), "peak_acc": float(np.max(np.abs(u)))}


def tune_all(stiffness_multipliers: Sequence[float] = STIFFNESS_MULTIPLIERS) -> dict[str, list[GainSet]]:
    """Every gain set of the study, per controller, ordered by alpha then by w_u.

    Per alpha: 7 TSID-Rigid sets (``TSID_RIGID_WU``), 1 Adm-Ctrl set, 7 TSID-Adm and
    7 TSID-Flex-K sets (``FLEX_K_WU``). Only TSID-Adm's K_f depends on alpha; the other sets
    are repeated per alpha, as the published gain files were.

    Args:
        stiffness_multipliers: the alphas > 0, K = alpha * 2e5 N/m.

    Returns:
        Controller name (keys of ``CONTROLLER_GAINS``) -> list of ``GainSet``.

    Raises:
        ValueError: an alpha is not finite and > 0.
    """
    table: dict[str, list[GainSet]] = {name: [] for name in CONTROLLER_GAINS}
    for alpha in stiffness_multipliers:
        check_positive("stiffness multiplier alpha", alpha, "[-] (K = alpha * 2e5 N/m)")
        table["tsid_rigid"] += [GainSet(alpha=float(alpha), gains=design_tsid_rigid(w)) for w in TSID_RIGID_WU]
        table["adm_ctrl"].append(GainSet(alpha=float(alpha), gains=design_adm_ctrl()))
        stiffness = alpha * NOMINAL_STIFFNESS
        table["tsid_adm"] += [
            GainSet(alpha=float(alpha), gains=design_tsid_adm(w, stiffness=stiffness)) for w in FLEX_K_WU
        ]
        table["tsid_flex_k"] += [GainSet(alpha=float(alpha), gains=design_flex_k(w)) for w in FLEX_K_WU]
    return table


def write_gain_file(path: str | Path, *, stiffness_multipliers: Sequence[float] = STIFFNESS_MULTIPLIERS) -> Path:
    """Write ``tune_all(stiffness_multipliers)`` as a versioned JSON gain file.

    Layout: ``{"format_version": 1, "generator": ..., "nominal_stiffness": 2e5,
    "<controller>": [{"alpha": ..., "gains": {name: value}, "design": {...}}, ...], ...}``
    with one list per key of ``CONTROLLER_GAINS``; ``design`` holds method, Q, R and w_u.

    Args:
        path: the file to write; missing parent directories are created.
        stiffness_multipliers: the alphas > 0 to design for.

    Returns:
        The path written.
    """
    path = Path(path)
    doc: dict[str, Any] = {
        "format_version": FORMAT_VERSION,
        "generator": f"viscobal {__version__} controllers.lqr_tuning",
        "nominal_stiffness": NOMINAL_STIFFNESS,
    }
    for name, sets in tune_all(stiffness_multipliers).items():
        doc[name] = [{"alpha": s.alpha, "gains": s.gains.as_dict(), "design": s.gains.design} for s in sets]
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def load_gain_file(path: str | Path) -> dict[str, list[GainSet]]:
    """Read a gain file written by ``write_gain_file``.

    Args:
        path: the JSON gain file.

    Returns:
        Controller name -> list of ``GainSet``, as ``tune_all`` returns it.

    Raises:
        ValueError: the format version is not 1, a controller list is missing, a gain name is
            unknown or a gain is out of range.
    """
    path = Path(path)
    doc = json.loads(path.read_text())
    version = doc.get("format_version")
    if version != FORMAT_VERSION:
        raise ConfigError(f"{path}: format_version must be {FORMAT_VERSION}, got {version!r}")
    missing = [name for name in CONTROLLER_GAINS if name not in doc]
    if missing:
        raise ConfigError(f"{path}: missing controller gain lists {missing}; expected {list(CONTROLLER_GAINS)}")
    return {name: [_gain_set_from_json(path, name, entry) for entry in doc[name]] for name in CONTROLLER_GAINS}


def _gain_set_from_json(path: Path, name: str, entry: dict[str, Any]) -> GainSet:
    cls = CONTROLLER_GAINS[name]
    expected = [f.name for f in cls._gain_fields()]
    if sorted(entry["gains"]) != sorted(expected):
        raise ConfigError(f"{path}: {name} gains must be named {expected}, got {sorted(entry['gains'])}")
    return GainSet(alpha=entry["alpha"], gains=cls(**entry["gains"], design=entry["design"]))


def _table(title: str, header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    widths = [max(len(cell) for cell in column) for column in zip(header, *rows, strict=True)]
    lines = [title, "  ".join(h.rjust(w) for h, w in zip(header, widths, strict=True))]
    lines.append("  ".join("-" * w for w in widths))
    lines += ["  ".join(cell.rjust(w) for cell, w in zip(row, widths, strict=True)) for row in rows]
    return "\n".join(lines)


def format_tables(*, stiffness_multipliers: Sequence[float] = STIFFNESS_MULTIPLIERS) -> str:
    """The gain tables (docs/model.md §5.1, 5.2) and the expected costs (5.3) as plain text.

    Args:
        stiffness_multipliers: the alphas > 0 whose TSID-Adm force gain K_f is listed.
    """
    flex_rows, adm_rows, flex_cost_rows = [], [], []
    for w in FLEX_K_WU:
        k = design_flex_k(w).to_array()
        radius = np.max(np.abs(closed_loop_poles(4, k)))
        flex_rows.append([f"{w:.3g}", *(f"{v:.6g}" for v in k), f"{radius:.4g}"])
        adm = design_tsid_adm(w, stiffness=NOMINAL_STIFFNESS)
        adm_rows.append([f"{w:.3g}", *(f"{getattr(adm, n):.6g}" for n in ("kp_adm", "kd_adm", "kp_mom", "kd_mom"))])
        cost = expected_costs(k)
        flex_cost_rows.append([f"{w:.3g}", *(f"{cost[n]:.3g}" for n in ("state_cost", "snap_cost", "peak_jerk"))])
    rigid_rows, rigid_cost_rows = [], []
    for w in TSID_RIGID_WU:
        k = design_tsid_rigid(w).to_array()
        rigid_rows.append([f"{w:.5g}", *(f"{v:.6g}" for v in k)])
        cost = expected_costs_rigid(k)
        rigid_cost_rows.append([f"{w:.5g}", *(f"{cost[n]:.3g}" for n in ("state_cost", "acc_cost", "peak_acc"))])
    kf = [
        f"{design_tsid_adm(FLEX_K_WU[0], stiffness=a * NOMINAL_STIFFNESS).kf:.3g} (alpha = {a:g})"
        for a in stiffness_multipliers
    ]
    adm_ctrl = [f"{name} = {value:.12g}" for name, value in design_adm_ctrl().as_dict().items()]
    blocks = [
        _table(
            "TSID-Flex-K: 4th-order integrator LQR, Q = diag(1, 0, 0, 0), R = w_u",
            ["w_u [s^8]", "K_p [1/s^4]", "K_d [1/s^3]", "K_a [1/s^2]", "K_j [1/s]", "pole radius [rad/s]"],
            flex_rows,
        ),
        _table(
            "TSID-Rigid: double-integrator LQR, Q = diag(1, 0), R = w_u",
            ["w_u [s^4]", "K_p [1/s^2]", "K_d [1/s]"],
            rigid_rows,
        ),
        _table(
            f"TSID-Adm: 4th-order LQR mapped with c = K K_f = {TSID_ADM_FORCE_GAIN_CONSTANT:g}",
            ["w_u [s^8]", "K_p^adm [1/s^2]", "K_d^adm [1/s]", "K_p^m [1/s^2]", "K_d^m [1/s]"],
            adm_rows,
        ),
        "TSID-Adm force gain K_f = c / K [m/N]: " + ", ".join(kf),
        "Adm-Ctrl (hand-tuned, every alpha): " + ", ".join(adm_ctrl),
        _table(
            "Expected costs of the 4th-order design, x0 = (0, 0.1, 0, 0), dt = 1 ms, 6000 samples",
            ["w_u [s^8]", "state cost [m]", "snap cost [m/s^4]", "peak jerk [m/s^3]"],
            flex_cost_rows,
        ),
        _table(
            "Expected costs of the TSID-Rigid design, x0 = (0, 0.1), dt = 1 ms, 6000 samples",
            ["w_u [s^4]", "state cost [m]", "acc cost [m/s^2]", "peak acc [m/s^2]"],
            rigid_cost_rows,
        ),
    ]
    return "\n\n".join(blocks) + "\n"
