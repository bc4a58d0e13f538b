"""What every MILP solver adapter provides, and the statuses the allocator understands."""

from __future__ import annotations

import enum
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:  # cvxpy costs ~0.8 s to import; the adapters import it when they solve
    import cvxpy as cp

__all__ = ["Status", "SolverAdapter", "CVXPY_STATUS"]


class Status(enum.Enum):
    """Outcome of one MILP solve, in the allocator's terms."""

    OPTIMAL = "optimal"
    INFEASIBLE = "infeasible"
    TIME_LIMIT = "time_limit"
    ERROR = "error"


# cvxpy's own statuses after its solver interface has translated the native one;
# adapters refine this where the native meaning is known (e.g. SCIPY's "inaccurate"
# only happens at an iteration or time limit).
# The keys are the values of cvxpy's status constants (cp.OPTIMAL, …, written out so that this
# module does not import cvxpy; tests/test_startup.py checks them against cvxpy).
CVXPY_STATUS: dict[str, Status] = {
    "optimal": Status.OPTIMAL,
    "infeasible": Status.INFEASIBLE,
    "infeasible_inaccurate": Status.INFEASIBLE,
    "user_limit": Status.TIME_LIMIT,
    "optimal_inaccurate": Status.ERROR,
    "unbounded": Status.ERROR,
    "unbounded_inaccurate": Status.ERROR,
    "infeasible_or_unbounded": Status.ERROR,
    "solver_error": Status.ERROR,
}


class SolverAdapter(Protocol):
    """A solver module: ``NAME``, ``MIP_CAPABLE``, ``available()``, ``solve()``."""

    NAME: str
    MIP_CAPABLE: bool

    def available(self) -> bool:
        """Whether the solver can be imported and cvxpy knows it."""

    def solve(self, problem: cp.Problem, time_limit: float) -> Status:
        """Solve ``problem`` to proven optimality (gap 0) within ``time_limit`` seconds."""
