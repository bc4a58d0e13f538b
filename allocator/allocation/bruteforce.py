"""Brute-force enumeration of every grade assignment: the oracle for small instances.

Independent of the exact method's machinery on purpose: covariances are assembled
from the full variance vector ``J_i diag(v) J_iᵀ``, not from the precomputed blocks.
The two differ in the last bits, so that an assignment whose probability equals the
target to the last bit may pass one and fail the other; :func:`solve`, which enumerates
small problems, asks for the blocks (``blocks=True``) and so judges every assignment
exactly as its other searches do.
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
# Entries of the (rows, components, constraints, 3, 3) gather of the blocks per evaluation:
# 32 MB, whatever the problem's size.
_GATHER_ENTRIES = 1 << 22


def enumerate_assignments(problem: AllocationProblem, chunk: int = _CHUNK) -> Iterator[np.ndarray]:
    """All grade-index assignments, in lexicographic order, as ``(b, J)`` chunks."""
    sizes = problem.n_grades
    total = problem.n_assignments
    for lo in range(0, total, chunk):
        flat = np.arange(lo, min(lo + chunk, total))
        yield np.stack(np.unravel_index(flat, sizes), axis=1).astype(np.int64)


def _evaluate(problem: AllocationProblem, idx: np.ndarray, floors: np.ndarray, blocks: bool = False
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The costs above the floors that order a chunk ``(b,)``, their tie tolerances ``(b,)``
    and the probabilities ``(b, m)``."""
    size = np.zeros(idx.shape[0])
    for j in range(problem.n_components):
        size += np.abs(problem.costs[j][idx[:, j]])
    if blocks:
        rows = max(1, _GATHER_ENTRIES // (9 * problem.n_components * problem.n_constraints))
        p = np.concatenate([problem.probabilities(idx[i:i + rows]) for i in range(0, idx.shape[0], rows)])
    else:
        var = np.broadcast_to(problem.fixed_variance, (idx.shape[0], problem.n_parameters)).copy()
        for j in range(problem.n_components):
            var += problem.variances[j][idx[:, j]]
        jac = problem.jacobians
        cov = np.einsum("irk,bk,isk->birs", jac, var, jac)
        p = np.asarray(ball_probability(cov.reshape(-1, 3, 3), problem.radius)).reshape(idx.shape[0], -1)
    # Assignments are ordered by their cost above the cheapest usable grades
    # (AllocationProblem.usable_floors; a grade below its floor never passes), a sum of
    # terms each rounded relative to itself: a fixed cost per component (1e12
    # beside premiums of 1e-10) drops out instead of swallowing the premiums. Costs equal to
    # within 1e-12 are one cost, relative to the smaller of that excess and the costs summed
    # (a fixed cost must not make premiums ties, nor a credit on a grade that never passes
    # make every passing excess large), and so are costs within the excess's own rounding.
    excess = problem.excess(idx, floors)
    return excess, 1e-12 * np.minimum(size, np.abs(excess)) + problem.summation_error(np.abs(excess)), p


def all_optima(problem: AllocationProblem) -> list[dict[str, int]]:
    """Every feasible assignment whose cost equals the least feasible cost.

    Assignments are compared by their cost above the cheapest grades; costs within
    ``1e-12`` of the least count as equal, relative to the smaller of that excess and the
    costs summed (and within the excess's rounding). Empty when no assignment meets the
    target.
    """
    best, best_tie = np.inf, 0.0
    found: list[tuple[float, float, np.ndarray]] = []
    floors = problem.usable_floors()
    for idx in enumerate_assignments(problem):
        cost, tie, p = _evaluate(problem, idx, floors)  # cost above the floors
        ok = problem.combine(p).min(axis=1) >= problem.target
        if not ok.any():
            continue
        r = int(np.flatnonzero(ok)[np.argmin(cost[ok])])
        if cost[r] < best:
            best, best_tie = float(cost[r]), float(tie[r])
        near = ok & (cost <= best + np.maximum(tie, best_tie))
        found.extend(zip(cost[near].tolist(), tie[near].tolist(), idx[near]))
    return [problem.grades_of(row) for c, t, row in found if c <= best + max(t, best_tie)]


def brute_force(problem: AllocationProblem, *, blocks: bool = False) -> AllocationResult | None:
    """The least-cost assignment meeting the target, by trying every assignment.

    Ties (costs equal to within ``1e-12``, relative as in :func:`all_optima`) are broken
    explicitly: the highest smallest-probability wins, then the lexicographically
    first grade indices. Other optima may exist; ``all_optima`` lists them.

    Parameters
    ----------
    problem
        The allocation problem.
    blocks
        Assemble the covariances from the problem's blocks ``J D_jg Jᵀ``, bit for bit as
        :meth:`AllocationProblem.probabilities` and every search does, instead of from the
        full variance vector (the default: an oracle independent of that machinery). The
        two can judge differently only an assignment whose probability is the target to
        within rounding.

    Returns
    -------
    AllocationResult or None
        ``None`` when no assignment meets the target. ``iterations`` is the number
        of assignments evaluated.
    """
    start = time.perf_counter()
    best_cost, best_tie, best_p, best_idx, best_probs = np.inf, 0.0, -np.inf, None, None
    floors = problem.usable_floors()
    for idx in enumerate_assignments(problem):
        cost, tie, p = _evaluate(problem, idx, floors, blocks)  # cost above the floors
        pmin = problem.combine(p).min(axis=1)
        ok = pmin >= problem.target
        if not ok.any():
            continue
        least = int(np.flatnonzero(ok)[np.argmin(cost[ok])])
        tied = np.flatnonzero(ok & (cost <= cost[least] + np.maximum(tie, tie[least])))
        # np.argmax keeps the first (lexicographically smallest) of equal probabilities.
        r = int(tied[np.argmax(pmin[tied])])
        c, t = float(cost[r]), max(float(tie[r]), best_tie)
        if c < best_cost - t or (abs(c - best_cost) <= t and pmin[r] > best_p):
            best_cost, best_tie, best_p, best_idx, best_probs = c, float(tie[r]), float(pmin[r]), idx[r].copy(), p[r]
    if best_idx is None:
        return None
    return AllocationResult(
        grades=problem.grades_of(best_idx),
        cost=float(problem.cost(best_idx)),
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
