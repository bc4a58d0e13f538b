"""Exact least-cost allocation on a persistent HiGHS master with hull, tangent and no-good cuts.

The master is one HiGHS model kept for the whole search (``highspy``): one-hot binaries
per component and grade, and cut rows added as they are found, never rebuilt. Three cut
families, all valid for every assignment that meets the target:

- *hull cuts* ``tr(W Σ_i) ≤ h(w)`` (:mod:`allocator.allocation.hull`), the linear
  outer description of the set of covariances whose ball probability reaches the
  target. The trace cut ``W = I`` is held for every constraint from the start; a failing
  candidate adds the cut of the weight that it violates most, in its own eigenbasis.
- *tangent cuts* (:mod:`allocator.allocation.tangent`): ``log P`` is concave in the
  log-variances, so the tangent plane at a failing candidate bounds it from above and
  cuts the candidate off (unless some probability there is below 1e-6 and the plane is
  taken nearer the tightest grades); unlike the hull cuts these touch the feasible set,
  and a plane holds at every target.
- *monotone no-goods* at minimal failing points (some component must be tighter), as
  in the reference route :mod:`allocator.allocation.exact`.

Each master solve is a lower bound on the least cost (the master is a relaxation), and
each failing candidate is repaired into a passing assignment (tighten greedily, then
loosen greedily), which is an upper bound; it is handed to the next master solve as its
starting solution, so that HiGHS prunes with it from the first node. The search stops
when the master's candidate passes (it is then optimal) or the lower bound reaches the
incumbent's cost; at the time limit it returns the incumbent with its certified lower
bound and gap.

With ``every_solution=True`` every integer-feasible point HiGHS stores on its way to a
master optimum is checked too, through its MIP solution callback, and the failing ones
are cut with the optimum: more cuts per master solve, hence fewer solves. (HiGHS 1.16
declares a lazy-constraint callback but never calls it, so the cuts cannot enter the
tree during the solve itself.)

Cuts live in a :class:`SearchPool` keyed by constraint name, so that they carry over
between targets (Pareto front: hull weights and tangent planes hold at every target, a
no-good from a point whose value is ``p`` at every target above ``p``) and between pose
rounds (a no-good stays valid when constraints are added, a tangent plane of a group's
constraints whenever they stay in one group).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from allocator.allocation.hull import grid_weight_bounds
from allocator.allocation.problem import AllocationProblem
from allocator.allocation.result import AllocationResult
from allocator.allocation.tangent import Tangent, TangentCuts
from allocator.errors import SolverError

__all__ = ["SearchPool", "search", "available"]

# Rows are scaled to a right-hand side of 1; this relative slack keeps rounding in the
# block sums from cutting off an assignment that sits on a bound.
_SLACK = 1e-9
# The incumbent is proven optimal when the master's bound comes within this (relative).
_CLOSE = 1e-12
# Failing points tightened per failing candidate, each along another component order.
_ORDERS = 4
# A candidate is cut by a tangent plane of a group that it fails by more than this (log P).
_VIOLATION = 1e-7

Progress = Callable[[dict], None]


def available() -> bool:
    """Whether highspy imports."""
    try:
        import highspy  # noqa: F401
    except ImportError:
        return False
    return True


def _new_highs():
    import highspy

    # HiGHS prints its banner on fd 1 when the first Highs object of a process is made;
    # the adapter routine sends that one to the null device (stdout stays JSON).
    from allocator.allocation.solvers.highs import banner_swallowed

    banner_swallowed()
    # One thread: on these small masters HiGHS's worker threads cost more than they give
    # (the paper case solves in half the time). HiGHS refuses a thread count that differs
    # from its process-wide scheduler's (model status Not Set), which an earlier solve, e.g.
    # through cvxpy, may have started with more; so the scheduler is reset first (solves
    # in this process are sequential; the next solve with other settings starts its own).
    highspy.Highs.resetGlobalScheduler(True)
    h = highspy.Highs()
    h.setOptionValue("output_flag", False)
    # Gap 0: the search is exact only if every master solve is optimal. The rest was
    # measured on masters of this search (a few hundred binaries, up to a few hundred
    # no-good rows): there HiGHS spent most of its time in heuristics (sub-MIPs, RINS,
    # RENS), in a cut pool of thousands of rows and in strong branching, not in nodes;
    # without them a solve is ~4× faster. Feasibility jump and restarts off as in the
    # cvxpy adapter (solvers/highs.py), presolve off (the master changes every solve).
    options = {"mip_rel_gap": 0.0, "mip_abs_gap": 0.0, "threads": 1, "presolve": "off",
               "mip_heuristic_run_feasibility_jump": False, "mip_allow_restart": False,
               "mip_heuristic_effort": 0.0, "mip_heuristic_run_rins": False, "mip_heuristic_run_rens": False,
               "mip_heuristic_run_root_reduced_cost": False, "mip_pool_soft_limit": 100,
               "mip_pscost_minreliable": 0}
    for key, value in options.items():
        if h.setOptionValue(key, value) != highspy.HighsStatus.kOk and key.endswith("_gap"):
            raise SolverError(f"HiGHS refused option {key} = {value}; the exact search needs it")
    return h


def bind_radius(held: float | None, radius: float, kind: str) -> float:
    """The radius a cut pool holds at: ``radius`` on first use, and the same one after.

    Raises
    ------
    SolverError
        When ``radius`` differs from the one the pool's cuts were made at.
    """
    if held is not None and float(radius) != held:
        raise SolverError(f"cut pool: its cuts hold at radius {held:g} mm, the problem has radius "
                          f"{float(radius):g} mm; allowed: the same radius (pass a new {kind})")
    return float(radius)


@dataclass
class SearchPool:
    """Cuts that stay valid across solves: other targets, more constraints.

    Every cut is tied to the ball radius and to the constraint behind each name: a pool
    serves problems with the same components, grades and radius, whose constraints of the
    same name are the same (a problem with another radius is refused).

    Attributes
    ----------
    hull
        Per constraint name, the ``(weight, eigenbasis)`` pairs of its hull cuts.
    no_goods
        Minimal failing points ``(grade indices, value, constraint names)``: the product
        of the point's probabilities over those constraints (its failing group) was
        ``value``; the point fails wherever they lie inside one group and the target is
        above ``value``.
    tangents
        Tangent planes ``(plane, constraint names)`` of the product of those constraints'
        probabilities; a row wherever they lie in one group.
    """

    hull: dict[str, list[tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    no_goods: list[tuple[np.ndarray, float, frozenset]] = field(default_factory=list)
    tangents: list[tuple[Tangent, frozenset]] = field(default_factory=list)
    radius: float | None = None
    _seen: set = field(default_factory=set, repr=False)

    def bind(self, radius: float) -> None:
        """Tie the pool to ``radius`` on first use; refuse another radius later."""
        self.radius = bind_radius(self.radius, radius, "SearchPool")

    def add_hull(self, name: str, weight: np.ndarray, basis: np.ndarray) -> bool:
        held = self.hull.setdefault(name, [])
        for w, v in held:
            if np.allclose(w, weight) and np.allclose(np.abs(v.T @ basis), np.eye(3), atol=1e-6):
                return False
        held.append((np.asarray(weight, float), np.asarray(basis, float)))
        return True

    def add_no_good(self, point: np.ndarray, value: float, names: frozenset) -> bool:
        key = (point.tobytes(), names)
        if key in self._seen:
            return False
        self._seen.add(key)
        self.no_goods.append((point.copy(), float(value), names))
        return True

    def add_tangent(self, point: np.ndarray, plane: Tangent, names: frozenset) -> bool:
        """Hold the plane of ``names`` at ``point`` (grade indices); False if held already."""
        key = ("tangent", point.tobytes(), names)
        if key in self._seen:
            return False
        self._seen.add(key)
        self.tangents.append((plane, names))
        return True

    def planes_for(self, groups: list[frozenset]) -> list[Tangent]:
        """The planes that hold for a problem whose groups have these constraint names.

        A plane of the product over ``names`` holds wherever ``names`` lie inside one
        group: the group's product is at most theirs.
        """
        return [plane for plane, names in self.tangents if any(names <= g for g in groups)]


class _Master:
    """The persistent HiGHS master problem."""

    def __init__(self, problem: AllocationProblem) -> None:
        import highspy

        self.hs = highspy
        self.problem = problem
        self.offsets = problem.offsets
        self.n = int(self.offsets[-1])
        self.h = _new_highs()
        inf = highspy.kHighsInf
        self.inf = inf
        h = self.h
        h.addVars(self.n, np.zeros(self.n), np.ones(self.n))
        h.changeColsCost(self.n, np.arange(self.n, dtype=np.int32), problem.flat_costs.astype(float))
        h.changeColsIntegrality(self.n, np.arange(self.n, dtype=np.int32),
                                np.full(self.n, highspy.HighsVarType.kInteger.value, dtype=np.uint8))
        J = problem.n_components
        starts = self.offsets[:-1].astype(np.int32)
        h.addRows(J, np.ones(J), np.ones(J), self.n, starts, np.arange(self.n, dtype=np.int32), np.ones(self.n))
        self.rows = 0
        self.nodes = 0

    def decode(self, x: np.ndarray) -> np.ndarray:
        return np.array([int(np.argmax(x[self.offsets[j]:self.offsets[j + 1]]))
                         for j in range(self.problem.n_components)], dtype=np.int64)

    def watch(self, check: Callable[[np.ndarray], None]) -> None:
        """Hand every integer-feasible point HiGHS stores during a solve to ``check``.

        HiGHS 1.16 declares ``kCallbackMipDefineLazyConstraints`` but its MIP solver never
        calls it, and the callback input has no fields for rows, so lazy constraints
        cannot be added inside the tree. ``kCallbackMipSolution`` does report each point
        that becomes or competes for the incumbent; the search checks those with the
        oracle and cuts the failing ones too once the solve ends. Stopping the solve at
        the first failing point (through ``kCallbackMipInterrupt``) was measured and lost:
        about twice the master solves, each from scratch.
        """
        def on_solution(e) -> None:
            check(self.decode(np.asarray(e.data_out.mip_solution)))

        self.h.cbMipSolution.subscribe(on_solution)

    def add_le(self, coeffs: np.ndarray) -> None:
        nz = np.flatnonzero(coeffs)
        self.h.addRow(-self.inf, 1.0 + _SLACK, len(nz), nz.astype(np.int32), coeffs[nz].astype(float))
        self.rows += 1

    def add_row(self, coeffs: np.ndarray, rhs: float) -> bool:
        """``coeffs · x ≤ rhs``, scaled to coefficients of at most 1; False for an empty row (not added)."""
        scale = float(np.abs(coeffs).max())
        if not scale > 0:
            return False
        nz = np.flatnonzero(coeffs)
        self.h.addRow(-self.inf, rhs / scale, len(nz), nz.astype(np.int32), (coeffs[nz] / scale).astype(float))
        self.rows += 1
        return True

    def add_no_good(self, point: np.ndarray) -> None:
        idx = np.concatenate([np.arange(self.offsets[j], self.offsets[j] + int(k)) for j, k in enumerate(point)]
                             ).astype(np.int32)
        self.h.addRow(1.0, self.inf, len(idx), idx, np.ones(len(idx)))
        self.rows += 1

    def solve(self, remaining: float, start: np.ndarray | None = None) -> tuple[str, np.ndarray | None, float]:
        """``(status, candidate, lower bound)``; status ``optimal``, ``time_limit`` or ``error``.

        ``start`` (grade indices) is a point that meets every row, handed to HiGHS as its
        first incumbent. (On the 13-target front of the 20-component robust problem this
        took the front from about 11 s to 9 s.)
        """
        h = self.h
        if start is not None:
            sol = self.hs.HighsSolution()
            x = np.zeros(self.n)
            x[self.offsets[:-1] + start] = 1.0
            sol.col_value = list(x)
            sol.value_valid = True
            h.setSolution(sol)
        h.setOptionValue("time_limit", float(max(remaining, 1e-3)))
        h.run()
        status = h.getModelStatus()
        info = h.getInfo()
        self.nodes += int(max(info.mip_node_count, 0))
        ms = self.hs.HighsModelStatus
        if status == ms.kOptimal:
            return "optimal", self.decode(np.asarray(h.getSolution().col_value)), float(info.objective_function_value)
        if status in (ms.kTimeLimit, ms.kIterationLimit, ms.kInterrupt):
            bound = float(info.mip_dual_bound)
            return "time_limit", None, bound if math.isfinite(bound) else -math.inf
        return "error", None, -math.inf


class _HullRows:
    """Hull-cut rows of one problem at one target."""

    def __init__(self, problem: AllocationProblem) -> None:
        self.problem = problem
        self.weights, self.h = grid_weight_bounds(problem.target, problem.radius)
        self.flat = problem.flat_blocks  # (m, N, 3, 3)
        self.fixed = problem.fixed_blocks

    def row(self, i: int, w: np.ndarray, basis: np.ndarray) -> np.ndarray | None:
        W = (basis * w[None, :]) @ basis.T
        k = int(np.argmin(np.abs(self.weights - w).sum(axis=1)))
        room = float(self.h[k]) - float(np.sum(W * self.fixed[i]))
        if room <= 0:
            return None  # unreachable for every assignment; the tightest check reports it
        if room == math.inf:
            return None  # no bound at this target (hull._LOWEST_TARGET)
        return np.einsum("rs,nrs->n", W, self.flat[i]) / room

    def separate(self, i: int, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The weight the covariance violates most, in its eigenbasis, or None."""
        lam, vecs = np.linalg.eigh(cov)
        lam, vecs = lam[::-1], vecs[:, ::-1]
        ratio = (self.weights @ lam) / self.h
        k = int(np.argmax(ratio))
        if ratio[k] <= 1.0 + 1e-9:
            return None
        return self.weights[k], vecs


def minimal_failing_points(problem: AllocationProblem, point: np.ndarray,
                           orders: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Minimal failing points below a failing ``point``, one per component order.

    Along each order, component by component, the component moves to the tightest grade
    at which the point still fails; all orders advance together,
    so every step is one batched probability call instead of one per order.

    Returns the points ``(O, J)`` and their group values ``(O, groups)``.
    """
    order = np.asarray(orders)
    n_orders = order.shape[0]
    g = np.repeat(point[None, :], n_orders, axis=0)
    rows_all = np.arange(n_orders)
    for step in range(order.shape[1]):
        comp = order[:, step]
        cur = g[rows_all, comp]
        if not cur.any():
            continue
        rows = np.repeat(rows_all, cur)
        grades = np.concatenate([np.arange(c) for c in cur])
        cand = g[rows].copy()
        cand[np.arange(len(rows)), comp[rows]] = grades
        fails = ~problem.meets_target(cand)
        start = 0
        for o in range(n_orders):
            k = int(cur[o])
            seg = fails[start:start + k]
            start += k
            # Start of the trailing run of failures (robust to rounding at the boundary).
            while k > 0 and seg[k - 1]:
                k -= 1
            g[o, comp[o]] = k
    return g, np.atleast_2d(problem.combine(problem.probabilities(g)))


def _repair(problem: AllocationProblem, point: np.ndarray) -> np.ndarray:
    """A passing assignment near ``point``: tighten greedily, then loosen greedily."""
    t = problem.target
    g = point.copy()
    costs = problem.costs
    while True:
        value = float(problem.min_probability(g))
        if value >= t:
            break
        movable = np.flatnonzero(g > 0)
        cand = np.repeat(g[None, :], len(movable), axis=0)
        cand[np.arange(len(movable)), movable] -= 1
        gain = problem.min_probability(cand) - value
        extra = np.array([costs[j][g[j] - 1] - costs[j][g[j]] for j in movable])
        # Largest gain per unit of extra cost (any gain at all when a step is free).
        score = gain / np.maximum(extra, 1e-12)
        g = cand[int(np.argmax(score))]
    n_grades = np.array(problem.n_grades)
    while True:
        movable = np.flatnonzero(g < n_grades - 1)
        if not len(movable):
            break
        cand = np.repeat(g[None, :], len(movable), axis=0)
        cand[np.arange(len(movable)), movable] += 1
        saving = np.array([costs[j][g[j]] - costs[j][g[j] + 1] for j in movable])
        ok = problem.meets_target(cand) & (saving > 0)
        if not ok.any():
            break
        g = cand[int(np.argmax(np.where(ok, saving, -np.inf)))]
    return g


def _orders(n_comp: int) -> list[np.ndarray]:
    # Cyclic rotations of the component order, as in the cvxpy route: each reaches
    # another minimal failing point, hence another cut.
    shifts = np.unique(np.linspace(0, n_comp, num=min(n_comp, _ORDERS), endpoint=False).astype(int))
    return [np.roll(np.arange(n_comp), -k) for k in shifts]


def search(
    problem: AllocationProblem,
    *,
    time_limit: float = 60.0,
    pool: SearchPool | None = None,
    progress: Progress | None = None,
    every_solution: bool = False,
) -> AllocationResult:
    """Least-cost assignment with ``min`` group value ``≥ target``, or the best found by the time limit.

    The caller has checked that the tightest grades meet the target.

    Parameters
    ----------
    problem
        The allocation problem.
    time_limit
        Wall-clock limit (s).
    pool
        Cuts from earlier solves of a problem with the same components and grades
        (other targets, fewer constraints); new cuts are added to it.
    progress
        Called after every master solve with the search state (``elapsed_s``,
        ``lower_bound``, ``upper_bound``, ``master_solves``, ``cuts``).
    every_solution
        Also check every integer-feasible point HiGHS stores on its way to each master
        optimum, and cut those that fail too (more cuts per master solve, fewer solves).

    Returns
    -------
    AllocationResult
        ``optimal=True`` when proven; otherwise ``status="time_limit"`` with the incumbent,
        ``lower_bound`` and ``gap``.
    """
    start = time.perf_counter()
    pool = SearchPool() if pool is None else pool
    pool.bind(problem.radius)
    names = problem.constraint_names
    index = {nm: i for i, nm in enumerate(names)}
    master = _Master(problem)
    hull = _HullRows(problem)
    tangent = TangentCuts(problem)
    group_names = [frozenset(names[i] for i in np.flatnonzero(tangent.group == g)) for g in range(tangent.n_groups)]
    counts = {"hull": 0, "tangent": 0, "no_good": 0}

    # Trace cut at every constraint, then everything the pool holds for these names.
    eye = np.eye(3)
    for nm in names:
        pool.add_hull(nm, np.ones(3), eye)
    for nm, held in pool.hull.items():
        if nm in index:
            for w, basis in held:
                row = hull.row(index[nm], w, basis)
                if row is not None:
                    master.add_le(row)
                    counts["hull"] += 1
    for point, value, where in pool.no_goods:
        if value < problem.target and any(where <= g for g in group_names):
            master.add_no_good(point)
            counts["no_good"] += 1
    for plane in pool.planes_for(group_names):
        counts["tangent"] += master.add_row(*tangent.finish(plane))

    best = problem.tightest()
    best_cost = float(problem.cost(best))
    # Every component at its cheapest grade: the trivial bound, until a master solve.
    lower = float(sum(problem.cost_floors().tolist()))
    orders = _orders(problem.n_components)
    solves = 0
    status = "optimal"

    def report() -> None:
        if progress is not None:
            progress({"elapsed_s": time.perf_counter() - start, "lower_bound": lower, "upper_bound": best_cost,
                      "master_solves": solves, "cuts": dict(counts), "nodes": master.nodes})

    def close() -> bool:
        return lower >= best_cost - _CLOSE * max(1.0, abs(best_cost))

    def cut_at(cand: np.ndarray, probs: np.ndarray) -> int:
        """Repair a failing candidate into the incumbent and add its cuts; the number added."""
        nonlocal best, best_cost
        fixed = _repair(problem, cand)
        c_fixed = float(problem.cost(fixed))
        if c_fixed < best_cost:
            best, best_cost = fixed, c_fixed
        if close():
            return 0
        added = 0
        points, values = minimal_failing_points(problem, cand, orders)
        for point, value in zip(points, values):
            worst = int(np.argmin(value))
            if pool.add_no_good(point, float(value[worst]), group_names[worst]):
                master.add_no_good(point)
                counts["no_good"] += 1
                added += 1
        for plane in tangent.tangents(tangent.onehot(cand), tolerance=_VIOLATION):
            if pool.add_tangent(cand, plane, group_names[plane.group]) and master.add_row(*tangent.finish(plane)):
                counts["tangent"] += 1
                added += 1
        covs = problem.covariances(cand)
        for i in np.flatnonzero(probs < problem.target):
            cut = hull.separate(int(i), covs[i])
            if cut is not None and pool.add_hull(names[i], *cut):
                row = hull.row(int(i), *cut)
                if row is not None:
                    master.add_le(row)
                    counts["hull"] += 1
                    added += 1
        return added

    # Failing points HiGHS stored on its way to each optimum (every_solution): cut as well.
    failing: list[tuple[np.ndarray, np.ndarray]] = []
    if every_solution:
        def check(point: np.ndarray) -> None:
            probs = problem.probabilities(point)
            if problem.combine(probs).min() < problem.target:
                failing.append((point.copy(), probs))

        master.watch(check)

    while True:
        remaining = time_limit - (time.perf_counter() - start)
        if remaining <= 0:
            status = "time_limit"
            break
        solves += 1
        failing.clear()
        state, cand, bound = master.solve(remaining, best)
        if state == "time_limit":
            lower = max(lower, bound)
            status = "time_limit"
            break
        if state == "error":
            raise SolverError(f"HiGHS master failed at solve {solves} (model status "
                              f"{master.h.modelStatusToString(master.h.getModelStatus())}); try method='cvxpy'")
        lower = max(lower, bound)
        probs = problem.probabilities(cand)
        groups = problem.combine(probs)
        if groups.min() >= problem.target:
            best, best_cost = cand, float(problem.cost(cand))
            lower = best_cost
            report()
            break
        if close():
            report()
            break
        held = len(pool.no_goods)
        added = cut_at(cand, probs)
        fresh = [p for p, _, _ in pool.no_goods[held:]]
        seen = {cand.tobytes()}
        for point, pp in failing:
            if close() or time.perf_counter() - start >= time_limit:
                break
            if point.tobytes() in seen or any(np.all(point >= g) for g in fresh):
                continue  # the cuts added this round already exclude it
            seen.add(point.tobytes())
            held = len(pool.no_goods)
            added += cut_at(point, pp)
            fresh.extend(p for p, _, _ in pool.no_goods[held:])
        if close():
            report()
            break
        if not added:
            raise SolverError(f"HiGHS master returned an excluded candidate at solve {solves}; try method='cvxpy'")
        report()

    elapsed = time.perf_counter() - start
    probs = problem.probabilities(best)
    optimal = status == "optimal"
    if optimal:
        # Proven within the closing margin, as the other searches report it: lower bound
        # and cost agree (a master bound of 13.49999999999993 beside a cost of 13.5 read
        # as a gap that the result's gap of 0 denies).
        lower = best_cost
    gap = 0.0 if optimal else (best_cost - lower) / max(abs(best_cost), 1e-12)
    return AllocationResult(
        grades=problem.grades_of(best),
        cost=best_cost,
        probability=float(problem.combine(probs).min()),
        probabilities=dict(zip(names, map(float, probs))),
        optimal=optimal,
        iterations=solves,
        cuts=dict(counts),
        solve_time_s=elapsed,
        solver="HIGHS-persistent-solutions" if every_solution else "HIGHS-persistent",
        status=status,
        target=problem.target,
        radius=problem.radius,
        lower_bound=float(lower),
        gap=float(gap),
        nodes=int(master.nodes),
    )
