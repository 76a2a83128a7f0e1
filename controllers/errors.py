"""Why a controller could not produce torques: whatever runs it (an experiment, a policy) ends there."""

from __future__ import annotations

import numpy as np


class ControllerFailure(RuntimeError):
    """A controller could not produce torques (e.g. its QP failed); the episode ends there."""


class EstimatorFailure(ControllerFailure, FloatingPointError):
    """The state estimator's step failed numerically: the controller has no estimate to act on.

    The momentum EKF's state or covariance became non-finite, or its innovation covariance is not
    positive definite. Also a ``FloatingPointError``, what the EKF raised before it was a
    ``ControllerFailure``.
    """


class SolverError(ControllerFailure):
    """A QP could not be solved; ``status`` names why.

    With the default active-set backend only invalid data get here ("non-finite data",
    "rank-deficient equalities", "not positive definite"); with ``backend="osqp"``, OSQP's
    status string or "active set not verified". Infeasible constraints raise ``QPInfeasible``.

    Attributes:
        status: solver status, e.g. ``"primal infeasible"``, ``"maximum iterations reached"``.
        iterations: iterations spent before the failure; None for the direct KKT solve.
    """

    def __init__(self, status: str, iterations: int | None = None, detail: str = "") -> None:
        self.status = status
        self.iterations = iterations
        message = f"QP solve failed with status {status!r}"
        if iterations is not None:
            message += f" after {iterations} iterations"
        super().__init__(f"{message}: {detail}" if detail else message)


class QPInfeasible(SolverError):
    """The QP's constraints have no common point (status ``"infeasible"``).

    The message is ``"qp-infeasible: <group>"`` (then the rows involved), so a run that ends
    on it reads "qp-infeasible: friction cone left foot at t = ...".

    Attributes:
        group: constraint group of the inequality row the solver could not satisfy.
        groups: the distinct groups of every inequality row in the certificate.
        rows: indices of the inequality rows in the certificate (weight above 1e-12).
        certificate: (y_eq, y_in), shapes (n_eq,) and (n_in,): C^T y_eq + G^T y_in = 0, y_in >= 0
            on upper and <= 0 on lower bounds, and d^T y_eq + sum_i y_i b_i < 0 (b_i the bound
            y_i refers to); max |y_in| = 1. A positive combination of the rows cannot hold.
        iterations: solver iterations before the certificate was found.
    """

    def __init__(
        self,
        group: str,
        groups: tuple[str, ...],
        rows: tuple[int, ...],
        certificate: tuple[np.ndarray, np.ndarray],
        iterations: int,
    ) -> None:
        self.status = "infeasible"
        self.iterations = iterations
        self.group = group
        self.groups = groups
        self.rows = rows
        self.certificate = certificate
        others = [g for g in groups if g != group]
        detail = f"inequality rows {list(rows)}" + (f", with {', '.join(others)}" if others else "")
        # ControllerFailure's constructor directly: the message is not SolverError's "QP solve failed".
        super(SolverError, self).__init__(f"qp-infeasible: {group} ({detail}; Farkas certificate)")
