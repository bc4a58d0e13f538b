"""Exact least-cost allocation by branch and bound on the grade lattice.

The feasible assignments form a down-set of the grade lattice: P is non-increasing in
every variance (Anderson) and variances are non-decreasing in grade, so tightening any
component of a passing assignment keeps it passing. A node of the search is a box of
grade ranges ``lo_j ≤ g_j ≤ hi_j`` (grade indices, 0 = tightest); three facts decide it
with the exact probability, no relaxation needed:

- if the tightest corner ``lo`` fails, no point of the box passes (box empty);
- if ``lo`` with component ``j`` moved to grade ``g`` fails, no point with ``g_j ≥ g``
  passes, so ``hi_j`` falls below ``g`` (propagation, one batched probability call);
- if the cheapest point of the box passes, it is the box's optimum (box solved).

Otherwise the cheapest point fails; it is tightened to a minimal failing point ``y``
inside the box, and every passing point of the box has some ``g_j < y_j``: the box is
split into the disjoint children ``g_1 ≥ y_1, …, g_{j-1} ≥ y_{j-1}, g_j < y_j``.

Bounds are separable. With multipliers ``μ ≥ 0`` on linear necessary cuts
``Σ_j a_kj(g_j) ≤ 1`` (the hull cuts of :mod:`allocator.allocation.hull`), every passing
point of a box costs at least ``Σ_j min_{g ∈ [lo_j, hi_j]} (c_j(g) + Σ_k μ_k a_kj(g)) − Σ_k μ_k``
(Lagrangian relaxation; ``μ = 0`` is the plain range bound). The multipliers are the
duals of the hull-cut LP solved once at the root. With the incumbent's cost ``U``, a grade
whose reduced cost alone lifts the bound to ``U`` is dropped from its range (reduced-cost
fixing), which raises ``lo`` and lets propagation lower the other ranges.

Nodes are explored best bound first, so the certified lower bound is the smallest bound
of the open nodes; the incumbent starts from the greedy repair of the cheapest point.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from typing import Callable

import numpy as np

from allocator.allocation.problem import AllocationProblem
from allocator.allocation.result import AllocationResult

__all__ = ["lattice_search"]

# Relative tolerance under which a bound counts as reaching the incumbent.
_CLOSE = 1e-12
# Progress is reported at most this often (s).
_REPORT_EVERY = 0.5
# Every this many boxes the Lagrangian-cheapest point is repaired into a candidate incumbent
# (a repair costs about as much as 20 boxes).
_REPAIR_EVERY = 32
# Relative margin taken off HiGHS's LP objective (its feasibility tolerances are 1e-7).
_LP_TOLERANCE = 1e-7
# Right-hand-side slack of the hull rows, as in the persistent master.
_SLACK = 1e-9

Progress = Callable[[dict], None]


class _Tables:
    """Per-component cost tables as one padded array ``(T, J, G)``: plain costs and Lagrangian ones."""

    def __init__(self, problem: AllocationProblem, extra: list[tuple[np.ndarray, float]]) -> None:
        J = problem.n_components
        G = max(problem.n_grades)
        base = np.full((J, G), np.inf)
        for j, c in enumerate(problem.costs):
            base[j, :len(c)] = c
        tables, offsets = [base], [0.0]
        for flat_rc, const in extra:
            t = np.full((J, G), np.inf)
            for j in range(J):
                a, b = problem.offsets[j], problem.offsets[j + 1]
                t[j, :b - a] = flat_rc[a:b]
            tables.append(t)
            offsets.append(const)
        self.t = np.stack(tables)  # (T, J, G)
        self.const = np.array(offsets)
        self.grade = np.arange(G)

    def bounds(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per table the box bound ``(T,)`` and the per-component minima ``(T, J)``."""
        inside = (self.grade[None, :] >= lo[:, None]) & (self.grade[None, :] <= hi[:, None])  # (J, G)
        masked = np.where(inside[None], self.t, np.inf)
        mins = masked.min(axis=2)
        return mins.sum(axis=1) + self.const, mins


class OneHotLP:
    """A HiGHS LP over the grade one-hot vector (bounds [0, 1], cost, one row per component
    summing to 1), whose columns outside a box can be fixed to 0."""

    def _open(self, problem: AllocationProblem) -> None:
        import highspy

        from allocator.allocation import search as _search

        self.hs = highspy
        self.problem = problem
        self.n = n = int(problem.offsets[-1])
        self.cols = np.arange(n, dtype=np.int32)
        self.flat_grade = np.concatenate([np.arange(g) for g in problem.n_grades])
        self.flat_comp = np.repeat(np.arange(problem.n_components), problem.n_grades)
        self.retries = 0  # cold restarts after an undecided warm start (see solve)
        self.h = h = _search._new_highs()
        # Devex pricing in the dual simplex: these LPs are re-solved thousands of times from
        # the last basis, a few pivots each, where HiGHS's default (steepest edge) spends more
        # on its weights than it saves in pivots. (20 x 6, seeds 0, 2, 7, the same boxes and
        # solves: 16.3 against 18.4 s in all; Dantzig 17.3 s, primal simplex 22.2 s.)
        h.setOptionValue("simplex_dual_edge_weight_strategy", 1)
        h.addVars(n, np.zeros(n), np.ones(n))
        h.changeColsCost(n, self.cols, problem.flat_costs.astype(float))
        J = self.J = problem.n_components
        h.addRows(J, np.ones(J), np.ones(J), n, problem.offsets[:-1].astype(np.int32), self.cols, np.ones(n))

    def solve(self) -> "highspy.HighsModelStatus":
        """Run HiGHS from the last basis; once more from scratch if it ends undecided.

        Returns HiGHS's model status. (A warm start can end with status Unknown, e.g. after
        a bound change that makes the LP infeasible; a cold start then decides it.)
        """
        ms = self.hs.HighsModelStatus
        self.h.run()
        status = self.h.getModelStatus()
        if status not in (ms.kOptimal, ms.kInfeasible):
            self.retries += 1
            self.h.clearSolver()
            self.h.run()
            status = self.h.getModelStatus()
        return status

    def inside(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """Per one-hot column, whether its grade lies in the box ``lo ≤ g ≤ hi``."""
        g, c = self.flat_grade, self.flat_comp
        return (g >= lo[c]) & (g <= hi[c])

    def restrict(self, lo: np.ndarray, hi: np.ndarray) -> None:
        """Fix to 0 the columns of grades outside ``lo ≤ g ≤ hi``; free the others."""
        self.h.changeColsBounds(self.n, self.cols, np.zeros(self.n), self.inside(lo, hi).astype(float))


class _BoxLP(OneHotLP):
    """The hull-cut LP relaxation, kept in one HiGHS model and re-solved over boxes.

    Rows: one-hot per component and ``tr(W Σ_i) ≤ h(w)`` for the trace and, in the
    eigenbasis of the first incumbent, every tabulated weight, at every constraint.
    A box fixes the columns outside its ranges to 0; the LP optimum is then a lower
    bound on every passing point of the box (HiGHS's objective, less its tolerance).
    """

    def __init__(self, problem: AllocationProblem, incumbent: np.ndarray) -> None:
        from allocator.allocation import search as _search

        self.ok = False
        if not _search.available():
            return
        rows = hull_rows(problem, incumbent)
        if not rows:
            return
        self._open(problem)
        h, inf = self.h, self.hs.kHighsInf
        self.costs = problem.flat_costs.astype(float)
        self.A = np.array(rows)
        for row in self.A:
            nz = np.flatnonzero(row)
            h.addRow(-inf, 1.0 + _SLACK, len(nz), nz.astype(np.int32), row[nz].astype(float))
        self.solves = 0
        self.ok = True

    def bound(self, lo: np.ndarray, hi: np.ndarray) -> float | None:
        """LP lower bound over the box; ``None`` when no point of the box meets the cuts."""
        self.restrict(lo, hi)
        status = self.solve()
        self.solves += 1
        ms = self.hs.HighsModelStatus
        if status == ms.kInfeasible:
            return None
        if status != ms.kOptimal:
            return -math.inf
        value = float(self.h.getInfo().objective_function_value)
        return value - _LP_TOLERANCE * max(1.0, abs(value))

    def tables(self) -> list[tuple[np.ndarray, float]]:
        """Lagrangian cost tables from the duals of the root LP (solved by the first ``bound``)."""
        dual = np.asarray(self.h.getSolution().row_dual)[self.J:]
        mu = np.maximum(-dual, 0.0)  # HiGHS: ≤-rows of a minimisation have non-positive duals
        if not np.any(mu > 0):
            return []
        # The rows hold up to 1 + _SLACK for passing points, hence the constant.
        return [(self.costs + mu @ self.A, -(1.0 + _SLACK) * float(mu.sum()))]


def hull_rows(problem: AllocationProblem, incumbent: np.ndarray) -> list[np.ndarray]:
    """Hull rows ``a·x ≤ 1`` (one-hot ``x``): the trace at every constraint, and every
    tabulated weight in the eigenbasis of the incumbent's covariance there."""
    from allocator.allocation import search as _search

    hull = _search._HullRows(problem)
    rows: list[np.ndarray] = []
    covs = problem.covariances(incumbent)
    eye = np.eye(3)
    for i in range(problem.n_constraints):
        _, vecs = np.linalg.eigh(covs[i])
        vecs = vecs[:, ::-1]
        for w, basis in [(np.ones(3), eye)] + [(w, vecs) for w in hull.weights]:
            row = hull.row(i, w, basis)
            if row is not None:
                rows.append(row)
    return rows


def reduce_box(lo: np.ndarray, hi: np.ndarray, passes: Callable[[np.ndarray], np.ndarray]) -> bool:
    """Shrink ``hi`` in place with the exact probability; False when the box holds no passing point.

    The box is empty when its tightest corner ``lo`` fails; otherwise ``hi_j`` falls to the
    loosest grade that passes with the other components at ``lo`` (one batched call; by
    monotonicity the passing grades of a component are a prefix of its range).
    """
    if not passes(lo[None, :])[0]:
        return False
    span = hi - lo
    movable = np.flatnonzero(span > 0)
    if not len(movable):
        return True
    reps = span[movable]
    comp = np.repeat(movable, reps)
    grade = np.concatenate([np.arange(lo[j] + 1, hi[j] + 1) for j in movable])
    cand = np.repeat(lo[None, :], len(comp), axis=0)
    cand[np.arange(len(comp)), comp] = grade
    ok = passes(cand)
    at = 0
    for j, r in zip(movable, reps):
        fail = np.flatnonzero(~ok[at:at + r])
        at += r
        if len(fail):
            hi[j] = lo[j] + int(fail[0])
    return True


def _minimal_failing(problem: AllocationProblem, point: np.ndarray, lo: np.ndarray,
                     order: np.ndarray) -> np.ndarray:
    """Tighten a failing ``point`` inside the box, component by component in ``order``.

    Each component in turn moves to the tightest grade ``≥ lo_j`` at which the point
    still fails (the greedy minimal failing point). Most components go all the way to
    ``lo``; the points with the first ``k`` components of the order at ``lo`` are
    evaluated in one batch, and by monotonicity the failing ones are a prefix, so one
    round settles every component up to the first that must stay above ``lo`` and a
    second batch finds that one's grade: two calls per component left above ``lo``.
    """
    g = point.copy()
    rest = [int(j) for j in order if g[j] > lo[j]]
    while rest:
        cand = np.repeat(g[None, :], len(rest), axis=0)
        for k, j in enumerate(rest):
            cand[k:, j] = lo[j]
        fails = ~problem.meets_target(cand)
        passing = np.flatnonzero(~fails)
        settled = len(rest) if not len(passing) else int(passing[0])
        for j in rest[:settled]:
            g[j] = lo[j]
        if settled == len(rest):
            break
        j = rest[settled]
        cur = int(g[j])
        # Grades lo_j + 1 … cur - 1 (lo_j itself passes): the tightest that still fails.
        if cur - lo[j] > 1:
            cand = np.repeat(g[None, :], cur - lo[j] - 1, axis=0)
            cand[:, j] = np.arange(lo[j] + 1, cur)
            fails = ~problem.meets_target(cand)
            k = cur
            while k > lo[j] + 1 and fails[k - 2 - lo[j]]:
                k -= 1
            g[j] = k
        rest = rest[settled + 1:]
    return g


def _greedy(problem: AllocationProblem, point: np.ndarray) -> np.ndarray:
    from allocator.allocation.search import _repair

    return _repair(problem, point)


def lattice_search(
    problem: AllocationProblem,
    *,
    time_limit: float = 60.0,
    progress: Progress | None = None,
) -> AllocationResult:
    """Least-cost assignment with ``min`` group value ``≥ target`` by branch and bound on the lattice.

    The caller has checked that the tightest grades meet the target.

    Parameters
    ----------
    problem
        The allocation problem.
    time_limit
        Wall-clock limit (s).
    progress
        Called about twice a second with the search state (``elapsed_s``,
        ``lower_bound``, ``upper_bound``, ``nodes``, ``open``, ``evaluations`` (assignments
        whose probability was computed), ``master_solves`` (the box LP's solves) and
        ``cuts``, for the same display as the master-based search).

    Returns
    -------
    AllocationResult
        ``optimal=True`` when proven; otherwise ``status="time_limit"`` with the incumbent,
        the certified ``lower_bound`` (smallest bound of the open boxes) and the ``gap``.
    """
    start = time.perf_counter()
    target = problem.target
    n_grades = np.array(problem.n_grades, dtype=np.int64)
    J = problem.n_components
    cheapest = problem.cheapest()

    best = _greedy(problem, cheapest)
    best_cost = float(problem.cost(best))
    lp = _BoxLP(problem, best)
    root_lp = lp.bound(problem.tightest(), n_grades - 1) if lp.ok else -math.inf
    if root_lp is None:
        root_lp = -math.inf  # cannot happen (the incumbent meets the cuts); bound nothing
    tables = _Tables(problem, lp.tables() if lp.ok and math.isfinite(root_lp) else [])
    counts = {"hull": len(lp.A) if lp.ok else 0}
    nodes = 0
    evaluations = 0

    def passes(points: np.ndarray) -> np.ndarray:
        nonlocal evaluations
        evaluations += len(points)
        return problem.meets_target(points)

    def tighten(lo: np.ndarray, hi: np.ndarray) -> tuple[float, np.ndarray] | None:
        """Propagate a box to its fixpoint; ``(bound, mins)`` or None when it holds nothing better."""
        lo_moved = True
        while True:
            if lo_moved:
                if not reduce_box(lo, hi, passes):
                    return None
                lo_moved = False
            bound, mins = tables.bounds(lo, hi)
            top = float(bound.max())
            if top >= best_cost - _CLOSE * max(1.0, abs(best_cost)):
                return None
            # Reduced-cost fixing at both ends of every range, for every table.
            room = best_cost - (bound[:, None] - mins)  # (T, J): what component j may cost
            allowed = np.all(tables.t < room[:, :, None] - 1e-12 * max(1.0, abs(best_cost)), axis=0)  # (J, G)
            changed = False
            for j in range(J):
                a, b = int(lo[j]), int(hi[j])
                while a <= b and not allowed[j, a]:
                    a += 1
                while b >= a and not allowed[j, b]:
                    b -= 1
                if a > b:
                    return None
                if a != lo[j]:
                    lo[j] = a
                    lo_moved = True
                if b != hi[j]:
                    hi[j] = b
                    changed = True
            if not (lo_moved or changed):
                return top, mins

    # Open boxes (bound, tie, lo, hi, stage). A child enters with the cheap bound of its
    # ranges (stage 0); when it comes to the top it is propagated (stage 1), then bounded by
    # the box LP (stage 2), and re-queued whenever its bound rose: boxes left in the heap
    # when the bound reaches the incumbent are never worked on.
    heap: list[tuple[float, int, np.ndarray, np.ndarray, int]] = []
    tie = itertools.count()
    last_report = start
    status = "optimal"

    def close(bound: float) -> bool:
        return bound >= best_cost - _CLOSE * max(1.0, abs(best_cost))

    lo0, hi0 = problem.tightest(), n_grades - 1
    root = tighten(lo0, hi0)
    if root is not None:
        heapq.heappush(heap, (max(root[0], root_lp), next(tie), lo0, hi0, 2 if lp.ok else 1))
    while heap:
        if time.perf_counter() - start >= time_limit:
            status = "time_limit"
            break
        bound, _, lo, hi, stage = heapq.heappop(heap)
        if close(bound):
            heap.clear()
            break
        if stage == 0:
            out = tighten(lo, hi)
            if out is not None:
                heapq.heappush(heap, (max(bound, out[0]), next(tie), lo, hi, 2 if not lp.ok else 1))
            continue
        if stage == 1:
            value = lp.bound(lo, hi)
            if value is not None and not close(value):
                heapq.heappush(heap, (max(bound, value), next(tie), lo, hi, 2))
            continue
        nodes += 1
        # Cheapest point of the box (ties at the tightest grade, the likelier to pass).
        inside = (tables.grade[None, :] >= lo[:, None]) & (tables.grade[None, :] <= hi[:, None])
        plain = np.where(inside, tables.t[0], np.inf)
        x = np.argmin(plain, axis=1).astype(np.int64)
        if passes(x[None, :])[0]:
            cost = float(problem.cost(x))
            if cost < best_cost:
                best, best_cost = x, cost
            continue  # the box's least cost is reached at x
        # A Lagrangian-cheapest point, repaired, may improve the incumbent.
        if len(tables.t) > 1 and nodes % _REPAIR_EVERY == 1:
            lag = np.argmin(np.where(inside, tables.t[-1], np.inf), axis=1).astype(np.int64)
            fixed = _greedy(problem, lag)
            cost = float(problem.cost(fixed))
            if cost < best_cost:
                best, best_cost = fixed, cost
        # Tighten first where tightening is cheap, so that the failing point keeps its
        # expensive components loose and the children's bounds rise.
        step = np.array([problem.costs[j][lo[j]] - problem.costs[j][x[j]] for j in range(J)])
        y = _minimal_failing(problem, x, lo, np.argsort(step, kind="stable"))
        prefix_lo = lo.copy()
        for j in np.flatnonzero(y > lo):
            c_lo, c_hi = prefix_lo.copy(), hi.copy()
            c_hi[j] = y[j] - 1
            c_bound = float(tables.bounds(c_lo, c_hi)[0].max())
            if not close(c_bound):
                heapq.heappush(heap, (c_bound, next(tie), c_lo, c_hi, 0))
            prefix_lo[j] = y[j]
        now = time.perf_counter()
        if progress is not None and now - last_report >= _REPORT_EVERY:
            last_report = now
            progress({"elapsed_s": now - start, "lower_bound": heap[0][0] if heap else best_cost,
                      "upper_bound": best_cost, "nodes": nodes, "open": len(heap), "evaluations": evaluations,
                      "master_solves": lp.solves if lp.ok else 0,
                      "cuts": dict(counts)})

    lower = best_cost if (status == "optimal" or not heap) else min(best_cost, heap[0][0])
    if status == "time_limit" and not heap:
        status = "optimal"
    optimal = status == "optimal"
    elapsed = time.perf_counter() - start
    probs = problem.probabilities(best)
    gap = 0.0 if optimal else (best_cost - lower) / max(abs(best_cost), 1e-12)
    return AllocationResult(
        grades=problem.grades_of(best),
        cost=best_cost,
        probability=float(problem.combine(probs).min()),
        probabilities=dict(zip(problem.constraint_names, map(float, probs))),
        optimal=optimal,
        iterations=lp.solves if lp.ok else 0,  # the box LP's solves; no MILP master
        cuts=counts,
        solve_time_s=elapsed,
        solver="lattice-bb",
        status=status,
        target=target,
        radius=problem.radius,
        lower_bound=float(lower),
        gap=float(gap),
        nodes=int(nodes),
    )
