"""Brute-force enumeration of every grade assignment: the oracle for small instances.

Independent of the exact method's machinery on purpose: covariances are assembled
from the full variance vector ``J_i diag(v) J_iᵀ``, not from the precomputed blocks.
"""

from __future__ import annotations

import time
from typing import Iterator

import numpy as np

from allocator.allocation.problem import AllocationProblem
from allocator.allocation.result import AllocationResult
from allocator.prob import ball_probability

__all__ = ["brute_force", "enumerate_assignments", "all_optima"]

_CHUNK = 1 << 14


def enumerate_assignments(problem: AllocationProblem, chunk: int = _CHUNK) -> Iterator[np.ndarray]:
    """All grade-index assignments, in lexicographic order, as ``(b, J)`` chunks."""
    sizes = problem.n_grades
    total = problem.n_assignments
    for lo in range(0, total, chunk):
        flat = np.arange(lo, min(lo + chunk, total))
        yield np.stack(np.unravel_index(flat, sizes), axis=1).astype(np.int64)


def _evaluate(problem: AllocationProblem, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Costs ``(b,)`` and probabilities ``(b, m)`` of a chunk of assignments."""
    var = np.broadcast_to(problem.fixed_variance, (idx.shape[0], problem.n_parameters)).copy()
    cost = np.zeros(idx.shape[0])
    for j in range(problem.n_components):
        var += problem.variances[j][idx[:, j]]
        cost += problem.costs[j][idx[:, j]]
    jac = problem.jacobians
    cov = np.einsum("irk,bk,isk->birs", jac, var, jac)
    p = np.asarray(ball_probability(cov.reshape(-1, 3, 3), problem.radius)).reshape(idx.shape[0], -1)
    return cost, p


def _tie_tolerance(problem: AllocationProblem) -> float:
    # Costs that differ only by summation rounding are the same cost. The rounding follows
    # the summands' size, not 1, so that costs far below 1 keep their order.
    return 1e-12 * problem.cost_scale


def all_optima(problem: AllocationProblem) -> list[dict[str, int]]:
    """Every feasible assignment whose cost equals the least feasible cost.

    Costs within ``1e-12·Σ_j max_g |c_jg|`` of the least count as equal. Empty when no
    assignment meets the target.
    """
    best, tie = np.inf, _tie_tolerance(problem)
    found: list[tuple[float, np.ndarray]] = []
    for idx in enumerate_assignments(problem):
        cost, p = _evaluate(problem, idx)
        ok = problem.combine(p).min(axis=1) >= problem.target
        if not ok.any():
            continue
        best = min(best, float(cost[ok].min()))
        near = ok & (cost <= best + tie)
        found.extend(zip(cost[near].tolist(), idx[near]))
    return [problem.grades_of(row) for c, row in found if c <= best + tie]


def brute_force(problem: AllocationProblem) -> AllocationResult | None:
    """The least-cost assignment meeting the target, by trying every assignment.

    Ties (costs equal to ``1e-12·Σ_j max_g |c_jg|``) are broken explicitly: the highest
    smallest-probability wins, then the lexicographically first grade indices. Other
    optima may exist; ``all_optima`` lists them.

    Returns
    -------
    AllocationResult or None
        ``None`` when no assignment meets the target. ``iterations`` is the number
        of assignments evaluated.
    """
    start = time.perf_counter()
    best_cost, best_p, best_idx, best_probs = np.inf, -np.inf, None, None
    tie = _tie_tolerance(problem)
    for idx in enumerate_assignments(problem):
        cost, p = _evaluate(problem, idx)
        pmin = problem.combine(p).min(axis=1)
        ok = pmin >= problem.target
        if not ok.any():
            continue
        c_min = float(cost[ok].min())
        tied = np.flatnonzero(ok & (cost <= c_min + tie))
        # np.argmax keeps the first (lexicographically smallest) of equal probabilities.
        r = int(tied[np.argmax(pmin[tied])])
        c = float(cost[r])
        if c < best_cost - tie or (abs(c - best_cost) <= tie and pmin[r] > best_p):
            best_cost, best_p, best_idx, best_probs = c, float(pmin[r]), idx[r].copy(), p[r]
    if best_idx is None:
        return None
    return AllocationResult(
        grades=problem.grades_of(best_idx),
        cost=best_cost,
        probability=best_p,
        probabilities=dict(zip(problem.constraint_names, map(float, best_probs))),
        optimal=True,
        iterations=problem.n_assignments,
        cuts={},
        solve_time_s=time.perf_counter() - start,
        solver="brute-force",
        status="optimal",
        target=problem.target,
        radius=problem.radius,
    )
