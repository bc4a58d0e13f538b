"""HiGHS through cvxpy: the primary MILP solver (solved to gap 0)."""

from __future__ import annotations

import functools
import os
import sys
import warnings

from allocator import _lazy_module

cp = _lazy_module("cvxpy")

from allocator.allocation.solvers.base import CVXPY_STATUS, Status

NAME = "HIGHS"
MIP_CAPABLE = True

# HiGHS model statuses (highspy.HighsModelStatus names) in the allocator's terms.
# cvxpy folds them into its own statuses; STATUS_MAP documents the native meaning and
# CVXPY_STATUS is what is read back.
STATUS_MAP: dict[str, Status] = {
    "kOptimal": Status.OPTIMAL,
    "kInfeasible": Status.INFEASIBLE,
    "kTimeLimit": Status.TIME_LIMIT,
    "kIterationLimit": Status.TIME_LIMIT,
    "kSolutionLimit": Status.TIME_LIMIT,
    "kObjectiveBound": Status.ERROR,
    "kObjectiveTarget": Status.ERROR,
    "kUnboundedOrInfeasible": Status.ERROR,
    "kUnbounded": Status.ERROR,
    "kNotset": Status.ERROR,
    "kModelError": Status.ERROR,
    "kSolveError": Status.ERROR,
}

# Gap 0 (relative and absolute): the cutting-plane loop is exact only if every master
# solve is optimal, not merely within a tolerance.
# Feasibility jump off: with HiGHS 1.16 that heuristic was seen spinning forever, far
# past time_limit, on masters with ~1000 dense cut rows (reproduced standalone; every
# other option left as is still hung, this one alone cured it). Restarts off: they
# re-run the heuristic and cost more than they save on these small masters.
OPTIONS: dict[str, object] = {
    "mip_rel_gap": 0.0,
    "mip_abs_gap": 0.0,
    "mip_heuristic_run_feasibility_jump": False,
    "mip_allow_restart": False,
}


@functools.lru_cache(maxsize=1)
def _installed() -> bool:
    # Probing cvxpy's solver list imports every solver package: do it once.
    if not banner_swallowed():
        return False
    return NAME in cp.installed_solvers()


@functools.lru_cache(maxsize=1)
def banner_swallowed() -> bool:
    """Make the process's first Highs object with its banner sent to the null device.

    HiGHS prints its copyright banner on file descriptor 1 when the first Highs object
    of a process is made; that one is made with fd 1 pointed at the null device, so
    stdout stays machine-readable (``--json``) and stderr keeps to one line per error.
    False when highspy does not import. (Apart from :func:`available`: the highspy
    searches need no cvxpy, whose import and solver probe take most of a second.)
    """
    try:
        import highspy
    except ImportError:
        return False
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        highspy.Highs()
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)
    return True


@functools.lru_cache(maxsize=1)
def _supported_options() -> dict[str, object]:
    # Older HiGHS builds lack some options; setting an unknown one makes cvxpy raise,
    # which would push every solve onto the fallback. The gap options exist in all.
    import highspy

    probe = highspy.Highs()
    probe.setOptionValue("output_flag", False)
    return {k: v for k, v in OPTIONS.items()
            if k.startswith("mip_") and k.endswith("_gap")
            or probe.setOptionValue(k, v) == highspy.HighsStatus.kOk}


def available() -> bool:
    """Whether highspy imports and cvxpy lists HIGHS."""
    return _installed()


def solve(problem: cp.Problem, time_limit: float) -> Status:
    """Solve a cvxpy MILP with HiGHS at gap 0 within ``time_limit`` seconds."""
    _installed()  # makes the first Highs object, so its banner goes to stderr
    with warnings.catch_warnings():
        # cvxpy warns on limit statuses; the returned Status carries that news.
        warnings.simplefilter("ignore")
        try:
            problem.solve(solver=NAME, time_limit=float(max(time_limit, 1e-3)), **_supported_options())
        except (cp.SolverError, ValueError, ArithmeticError):
            return Status.ERROR
    return CVXPY_STATUS.get(problem.status, Status.ERROR)
