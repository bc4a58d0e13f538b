"""scipy.optimize.milp through cvxpy (solver "SCIPY"): the fallback MILP solver."""

from __future__ import annotations

import functools
import time
import warnings

from allocator import _lazy_module

cp = _lazy_module("cvxpy")

from allocator.allocation.solvers.base import CVXPY_STATUS, Status

NAME = "SCIPY"
MIP_CAPABLE = True

# scipy.optimize.milp statuses in the allocator's terms.
STATUS_MAP: dict[int, Status] = {
    0: Status.OPTIMAL,
    1: Status.TIME_LIMIT,  # iteration or time limit reached
    2: Status.INFEASIBLE,
    3: Status.ERROR,  # unbounded
    4: Status.ERROR,  # numerical difficulties / other
}

# cvxpy reports milp status 1 as OPTIMAL_INACCURATE (or SOLVER_ERROR without an
# incumbent); either way the solve was cut short, not proven optimal.
_FROM_CVXPY = dict(CVXPY_STATUS, **{"optimal_inaccurate": Status.TIME_LIMIT})


@functools.lru_cache(maxsize=1)
def _installed() -> bool:
    # Probing cvxpy's solver list imports every solver package: do it once.
    try:
        from scipy.optimize import milp  # noqa: F401
    except ImportError:
        return False
    if NAME not in cp.installed_solvers():
        return False
    try:
        # cvxpy routes MILPs to scipy only when scipy is new enough (>= 1.9).
        from cvxpy.reductions.solvers.conic_solvers.scipy_conif import SCIPY
    except ImportError:
        return True
    return bool(getattr(SCIPY, "MIP_CAPABLE", True))


def available() -> bool:
    """Whether scipy.optimize.milp imports and cvxpy lists SCIPY as MIP-capable."""
    return _installed()


def solve(problem: cp.Problem, time_limit: float) -> Status:
    """Solve a cvxpy MILP with scipy's milp (HiGHS inside) at gap 0 within ``time_limit`` s."""
    start = time.perf_counter()
    options = {"time_limit": float(max(time_limit, 1e-3)), "mip_rel_gap": 0.0}
    with warnings.catch_warnings():
        # cvxpy warns on limit statuses; the returned Status carries that news.
        warnings.simplefilter("ignore")
        try:
            problem.solve(solver=NAME, scipy_options=options)
        except (cp.SolverError, ValueError, ArithmeticError):
            return Status.ERROR
    status = _FROM_CVXPY.get(problem.status, Status.ERROR)
    if status is Status.ERROR and time.perf_counter() - start >= time_limit:
        return Status.TIME_LIMIT
    return status
