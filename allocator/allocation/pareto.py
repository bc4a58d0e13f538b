"""Cost against probability: the least-cost front and the best probability for a budget.

Both reuse one cut pool across exact solves: necessary-cut directions hold at every
target, and a no-good from a point whose smallest probability is ``p`` holds at every
target above ``p``.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Iterable

import numpy as np

from allocator.allocation import search
from allocator.allocation.exact import CutPool, known_optimum, solve
from allocator.allocation.problem import AllocationProblem
from allocator.allocation.result import AllocationResult
from allocator.errors import AllocatorError, InfeasibleError

__all__ = ["ParetoPoint", "BudgetResult", "pareto_front", "best_probability_within_budget"]

# Largest target the problem accepts (targets live in the open interval (0, 1)).
_TOP = float(np.nextafter(1.0, 0.0))
_LEAST = math.ulp(0.0)  # the smallest positive target


@dataclass
class ParetoPoint:
    """The least-cost assignment at one probability target.

    Attributes
    ----------
    target
        The probability target.
    feasible
        Whether any assignment meets it.
    result
        The exact result, or None when infeasible.
    best_probability
        When infeasible, the best probability the tightest grades reach.
    """

    target: float
    feasible: bool
    result: AllocationResult | None
    best_probability: float | None = None

    @property
    def cost(self) -> float:
        """Least cost (``inf`` when infeasible)."""
        return self.result.cost if self.result is not None else math.inf

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dictionary."""
        return {
            "target": float(self.target),
            "feasible": self.feasible,
            "cost": None if self.result is None else float(self.result.cost),
            "probability": None if self.result is None else float(self.result.probability),
            "grades": None if self.result is None else dict(self.result.grades),
            "best_probability": self.best_probability,
            "result": None if self.result is None else self.result.to_dict(),
        }


@dataclass
class BudgetResult:
    """The highest probability reachable within a cost budget.

    Attributes
    ----------
    budget
        The cost budget.
    probability
        Highest smallest-probability of any assignment costing at most ``budget``.
    result
        The least-cost assignment reaching ``probability``.
    solves
        Exact solves used.
    certified
        True when a final solve at ``probability + resolution`` showed that nothing
        better fits the budget (always, unless ``max_solves`` was reached).
    resolution
        Probability step of that final check: probabilities closer than this to the
        answer are not distinguished.
    solve_time_s
        Wall-clock time (s).
    """

    budget: float
    probability: float
    result: AllocationResult
    solves: int
    certified: bool
    resolution: float
    solve_time_s: float

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dictionary."""
        return {
            "budget": float(self.budget),
            "probability": float(self.probability),
            "cost": float(self.result.cost),
            "grades": dict(self.result.grades),
            "solves": int(self.solves),
            "certified": bool(self.certified),
            "resolution": float(self.resolution),
            "solve_time_s": float(self.solve_time_s),
            "result": self.result.to_dict(),
        }


def _check_target(t: Any) -> float:
    if isinstance(t, bool) or not isinstance(t, (int, float, np.floating)) or not (0.0 < float(t) < 1.0):
        raise AllocatorError(f"Pareto target {t!r}; allowed: probabilities in (0, 1)")
    return float(t)


def pareto_front(
    problem: AllocationProblem,
    targets: Iterable[float],
    *,
    solver: str = "HIGHS",
    time_limit: float = 60.0,
    progress: Callable[[dict], None] | None = None,
) -> list[ParetoPoint]:
    """Least cost against the probability target, one exact optimum per target.

    Targets are solved in ascending order; when the optimum at one target already
    reaches the next, it is the optimum there too (the feasible set only shrinks) and
    no solve is needed.

    Parameters
    ----------
    problem
        The allocation problem (its own target is ignored).
    targets
        Probability targets in (0, 1).
    solver, time_limit
        As for ``solve`` (``time_limit`` per target).
    progress
        Called with the search state after every master solve, plus ``"target"``.

    Returns
    -------
    list of ParetoPoint
        In ascending target order; unreachable targets have ``feasible=False`` and the
        best probability the tightest grades reach.
    """
    ts = sorted({_check_target(t) for t in targets})
    p_max = float(problem.min_probability(problem.tightest()))
    # One cut pool for the whole front: the persistent-HiGHS route's when it runs.
    persistent = str(solver).upper() == "HIGHS" and search.available()
    pool: object = search.SearchPool() if persistent else CutPool()
    out: list[ParetoPoint] = []
    last: AllocationResult | None = None
    for t in ts:
        if t > p_max:
            out.append(ParetoPoint(t, False, None, best_probability=p_max))
            continue
        if last is not None and last.probability >= t:
            res = AllocationResult(**{**last.__dict__, "target": t, "iterations": 0, "cuts": {},
                                      "solve_time_s": 0.0})
        else:
            step = None if progress is None else (lambda state, t=t: progress({**state, "target": t}))
            res = solve(problem.with_target(t), solver=solver, time_limit=time_limit, pool=pool, progress=step)
        out.append(ParetoPoint(t, True, res))
        last = res
    return out


def best_probability_within_budget(
    problem: AllocationProblem,
    budget: float,
    *,
    solver: str = "HIGHS",
    time_limit: float = 60.0,
    resolution: float = 1e-12,
    max_solves: int = 200,
) -> BudgetResult:
    """The highest probability reachable by an assignment costing at most ``budget``.

    Let ``f(t)`` be the least cost at target ``t`` (an exact solve): ``f`` is a
    non-decreasing staircase and the answer ``P*`` is the largest ``t`` with
    ``f(t) ≤ budget``. The search keeps ``lo`` = a probability reached within budget
    (jumping to the achieved probability after each solve, so it lands on a step) and
    ``hi`` = a target known to be over budget, bisects between them and ends with a
    solve at ``lo + resolution`` that must be over budget: that certifies ``lo``.

    Parameters
    ----------
    problem
        The allocation problem (its own target is ignored).
    budget
        Cost budget.
    solver, time_limit
        As for ``solve`` (``time_limit`` per exact solve).
    resolution
        Probabilities closer than this are not distinguished.
    max_solves
        Safety limit on exact solves; ``certified`` is False if it is reached.

    Returns
    -------
    BudgetResult

    Raises
    ------
    InfeasibleError
        When the budget is below the least cost of any assignment.
    """
    start = time.perf_counter()
    if not (isinstance(budget, (int, float, np.floating)) and math.isfinite(budget)):
        raise AllocatorError(f"budget {budget!r}; allowed: a finite cost")
    budget = float(budget)
    # Within the summation's rounding, which follows the size of the costs summed, not 1
    # (costs in any unit); a relative 1e-12 of that size let 0.74 over a budget of 3e12 pass.
    def fits(res: AllocationResult) -> bool:
        held = sum(abs(float(c[k])) for c, k in zip(problem.costs, problem.indices_of(res.grades)))
        return res.cost <= budget + problem.summation_error(max(abs(budget), held))
    persistent = str(solver).upper() == "HIGHS" and search.available()
    pool: object = search.SearchPool() if persistent else CutPool()
    solves = 0

    def solve_at(t: float) -> AllocationResult | None:
        nonlocal solves
        solves += 1
        try:
            return solve(problem.with_target(min(max(t, _LEAST), _TOP)), solver=solver,
                         time_limit=time_limit, pool=pool)
        except InfeasibleError:
            return None

    p_min = float(problem.min_probability(problem.loosest()))
    p_max = float(problem.min_probability(problem.tightest()))
    # Every assignment reaches the loosest one's probability, so this is the cheapest overall.
    # (A hair below it: the loosest assignment's own P, evaluated again inside the search,
    # may come out an ulp lower on another machine's floating-point kernels.) Where that P
    # underflows to 0 no target is that low; the cheapest grades are the answer there too.
    if p_min > 0.0:
        best = solve_at(p_min * (1.0 - 1e-12))
    else:
        best = dataclasses.replace(known_optimum(problem, problem.cheapest()), target=0.0)
    if best is None or not fits(best):
        least = best.cost if best is not None else math.nan
        raise InfeasibleError(
            f"budget {budget:.6g} is below the least cost {least:.6g} of any grade assignment; "
            "raise the budget or offer cheaper grades"
        )
    lo, hi = best.probability, p_max + 2 * resolution
    certified = False
    while solves < max_solves:
        if lo >= min(p_max, _TOP):
            certified = True
            break
        # Bisect while the bracket is wide; then step just above lo (each step either
        # certifies lo or lands on the next stair), so few solves are spent near the end.
        gap_small = hi - lo <= max(1e-4, 4 * resolution)
        t = lo + resolution if gap_small else 0.5 * (lo + hi)
        res = solve_at(t)
        if res is not None and fits(res):
            best, lo = res, res.probability
        else:
            hi = t
            if gap_small:
                certified = True
                break
    return BudgetResult(
        budget=budget,
        probability=best.probability,
        result=best,
        solves=solves,
        certified=certified,
        resolution=resolution,
        solve_time_s=time.perf_counter() - start,
    )
