"""Why a controller could not produce torques: whatever runs it (an experiment, a policy) ends there."""


class ControllerFailure(RuntimeError):
    """A controller could not produce torques (e.g. its QP failed); the episode ends there."""


class SolverError(ControllerFailure):
    """A QP could not be solved; ``status`` names why (OSQP's status string or ``"kkt singular"``).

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
