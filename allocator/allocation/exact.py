"""Exact least-cost grade allocation: a MILP master with probability-oracle cuts.

The master problem holds one-hot binaries ``x_jg`` (component ``j`` takes its ``g``-th
candidate grade), the objective ``Σ c_jg x_jg`` and two kinds of valid cuts:

- *necessary cuts* ``uᵀΣ_i(x)u ≤ c_nec`` for unit directions ``u``: every assignment that
  meets the target satisfies them (``P(‖e‖ ≤ r) ≥ p`` implies ``P(|uᵀe| ≤ r) ≥ p``), and
  they are linear in ``x`` because ``Σ_i`` is a sum of blocks. An initial set is added
  up front; more are added lazily at the top eigenvector of failing candidates.
- *monotone no-good cuts* ``Σ_j Σ_{g<g*_j} x_jg ≥ 1``: some component must be tighter than
  in a failing point ``g*``. By Anderson's inequality P is non-increasing in every
  variance, and variances are non-decreasing in grade, so every assignment that is
  componentwise at least as loose as ``g*`` fails too; the cut removes only infeasible
  points. ``g*`` is the failing candidate tightened greedily, component by component,
  while it still fails: a minimal failing point (every one-step tightening passes),
  whose cut removes as much as one cut can. Several component orders give several
  minimal failing points, hence several cuts per failing candidate.

Each master optimum (gap 0) is checked with the exact probability at every constraint.
Since the cuts removed only infeasible points, the first candidate that passes is a
least-cost feasible assignment.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from types import ModuleType
from typing import Callable

from allocator import _lazy_module

cp = _lazy_module("cvxpy")
import numpy as np

from allocator.allocation.problem import AllocationProblem
from allocator.allocation.result import AllocationResult
from allocator.allocation.search import bind_radius, minimal_failing_points
from allocator.allocation.solvers import Status, solver_chain
from allocator.errors import InfeasibleError, SolverError
from allocator.prob import necessary_variance_bound

__all__ = ["solve", "CutPool", "infeasibility_error", "METHODS"]

# Quasi-random directions on the upper unit hemisphere (uᵀΣu is even in u):
# a Fibonacci lattice, fixed so that results do not depend on any seed. Few: every
# necessary cut is a dense row, and beyond the axes and the eigenvectors at the
# tightest and loosest grades more rows slowed the master more than they saved solves.
_N_FIXED_DIRECTIONS = 4
# Relative slack on the right-hand side of necessary cuts so that rounding in the
# block sums can never cut off an assignment sitting on the bound.
_NECESSARY_SLACK = 1e-9
# Directions closer than this (|u·v|) to one already held are not added again.
_SAME_DIRECTION = 1.0 - 1e-6


def _fibonacci_hemisphere(count: int) -> np.ndarray:
    k = np.arange(count) + 0.5
    z = k / count  # uniform in (0, 1): upper hemisphere
    phi = math.pi * (3.0 - math.sqrt(5.0)) * np.arange(count)
    rho = np.sqrt(1.0 - z * z)
    return np.stack([rho * np.cos(phi), rho * np.sin(phi), z], axis=1)


@dataclass
class CutPool:
    """Cuts that stay valid across solves of one problem (one radius) at different targets.

    Directions are valid at every target (the necessary bound is recomputed from the
    target). A no-good derived from a point whose smallest probability is ``p`` is
    valid for every target above ``p``.
    """

    directions: dict[int, list[np.ndarray]] = field(default_factory=dict)
    no_goods: list[tuple[np.ndarray, float]] = field(default_factory=list)
    radius: float | None = None

    def bind(self, radius: float) -> None:
        """Tie the pool to ``radius`` on first use; refuse another radius later."""
        self.radius = bind_radius(self.radius, radius, "CutPool")

    def add_direction(self, constraint: int, u: np.ndarray) -> bool:
        """Add a unit direction for a constraint; False when an equal one is held."""
        u = np.asarray(u, dtype=float)
        u = u / np.linalg.norm(u)
        held = self.directions.setdefault(constraint, [])
        if any(abs(float(v @ u)) > _SAME_DIRECTION for v in held):
            return False
        held.append(u)
        return True

    def add_no_good(self, indices: np.ndarray, probability: float) -> bool:
        """Add a minimal failing point; False when it is already held."""
        idx = np.asarray(indices, dtype=np.int64).copy()
        if any(np.array_equal(idx, held) for held, _ in self.no_goods):
            return False
        self.no_goods.append((idx, float(probability)))
        return True


def _necessary_bound(problem: AllocationProblem) -> float:
    """``c_nec`` at the target less 1e-13 (less 1e-9 of it below 1e-4).

    The probability the searches check is accurate to a few ulps of 1 (about 4e-15) near
    P = 1, where the relative slack of 1e-9 on the cuts' right-hand side moves P by far
    less: at the target itself a cut could remove an assignment the check passes (seen at
    1 − P ≈ 2.6e-11). ``inf`` (no cut) at targets too small for the bound to be a float.
    """
    t = problem.target
    return float(necessary_variance_bound(t - min(1e-13, 1e-9 * t), problem.radius))


class _Master:
    """The MILP master: one-hot binaries plus the cuts currently held."""

    def __init__(self, problem: AllocationProblem, c_nec: float) -> None:
        self.problem = problem
        self.c_nec = c_nec
        self.offsets = problem.offsets
        self.n_vars = int(self.offsets[-1])
        self.costs = problem.flat_costs
        self.flat_blocks = problem.flat_blocks  # (m, N, 3, 3)
        self.nec_rows: list[np.ndarray] = []
        self.ng_rows: list[np.ndarray] = []
        onehot = np.zeros((problem.n_components, self.n_vars))
        for j in range(problem.n_components):
            onehot[j, self.offsets[j]:self.offsets[j + 1]] = 1.0
        self.onehot = onehot

    def add_necessary(self, constraint: int, u: np.ndarray) -> None:
        q = np.einsum("r,nrs,s->n", u, self.flat_blocks[constraint], u)
        q0 = float(u @ self.problem.fixed_blocks[constraint] @ u)
        room = self.c_nec - q0
        if room <= 0:
            # Unreachable for every assignment; the tightest-grade check reports it first.
            room = 1e-300
        # Scaled so the right-hand side is 1: the rows are then well conditioned even
        # when variances are ~1e-6 mm².
        self.nec_rows.append(q / room)

    def add_no_good(self, indices: np.ndarray) -> None:
        row = np.zeros(self.n_vars)
        for j, k in enumerate(indices):
            row[self.offsets[j]:self.offsets[j] + int(k)] = 1.0
        self.ng_rows.append(row)

    def build(self) -> tuple[cp.Problem, cp.Variable]:
        x = cp.Variable(self.n_vars, boolean=True)
        cons = [self.onehot @ x == 1]
        if self.nec_rows:
            cons.append(np.array(self.nec_rows) @ x <= 1.0 + _NECESSARY_SLACK)
        if self.ng_rows:
            cons.append(np.array(self.ng_rows) @ x >= 1)
        return cp.Problem(cp.Minimize(self.costs @ x), cons), x

    def decode(self, x: cp.Variable) -> np.ndarray | None:
        if x.value is None:
            return None
        val = np.asarray(x.value, dtype=float)
        idx = np.empty(self.problem.n_components, dtype=np.int64)
        for j in range(self.problem.n_components):
            block = val[self.offsets[j]:self.offsets[j + 1]]
            idx[j] = int(np.argmax(block))
            if block[idx[j]] < 0.5:
                return None
        return idx


def _top_eigenvector(cov: np.ndarray) -> np.ndarray:
    _, vecs = np.linalg.eigh(cov)
    return vecs[:, -1]


def _strengthening_orders(n_comp: int, most: int = 8) -> list[list[int]]:
    # Different orders reach different minimal failing points and each gives a valid
    # cut. Cyclic rotations of the component order (each component gets to be tightened
    # first once) cut the number of master solves well below one order or forward +
    # reverse on 5×8-grade instances; the oracle calls they cost are batched and cheap.
    shifts = np.unique(np.linspace(0, n_comp, num=min(n_comp, most), endpoint=False).astype(int))
    return [[int(j) for j in np.roll(np.arange(n_comp), -k)] for k in shifts]


def infeasibility_error(problem: AllocationProblem, probs_tightest: np.ndarray) -> InfeasibleError:
    """The error for an unreachable target, naming the best probability and what binds."""
    worst = int(np.argmin(probs_tightest))
    best = float(probs_tightest[worst])
    shares = problem.variance_shares(problem.tightest(), worst)
    top = sorted(shares.items(), key=lambda kv: -kv[1])[:3]
    share_text = ", ".join(f"{name} {100 * s:.1f}%" for name, s in top)
    err = InfeasibleError(
        f"target P >= {problem.target:.6g} within r = {problem.radius:.6g} mm is unreachable: "
        f"the tightest grades reach P = {best:.6g} at constraint '{problem.constraint_names[worst]}' "
        f"(variance shares there: {share_text}); lower the target, widen the radius or offer "
        "tighter grades for the components named"
    )
    err.best_probability = best  # type: ignore[attr-defined]
    err.constraint = problem.constraint_names[worst]  # type: ignore[attr-defined]
    err.shares = shares  # type: ignore[attr-defined]
    return err


def _initial_directions(problem: AllocationProblem, pool: CutPool) -> None:
    fixed = _fibonacci_hemisphere(_N_FIXED_DIRECTIONS)
    cov_t = problem.covariances(problem.tightest())
    cov_l = problem.covariances(problem.loosest())
    for i in range(problem.n_constraints):
        for u in np.eye(3):
            pool.add_direction(i, u)
        for cov in (cov_t[i], cov_l[i]):
            for u in np.linalg.eigh(cov)[1].T:
                pool.add_direction(i, u)
        for u in fixed:
            pool.add_direction(i, u)


def _solve_master(
    chain: list[ModuleType], prob: cp.Problem, remaining: float, iteration: int, tried: list[str]
) -> tuple[Status, ModuleType]:
    """Solve one master problem, falling back along the solver chain on errors."""
    last = Status.ERROR
    for k, adapter in enumerate(chain):
        status = adapter.solve(prob, remaining)
        if status is Status.OPTIMAL:
            return status, adapter
        tried.append(f"{adapter.NAME}: {status.value} at master solve {iteration}")
        if status is Status.TIME_LIMIT:
            return status, adapter
        last = status
    return last, chain[-1]


def _solve(
    problem: AllocationProblem,
    *,
    solver: str,
    time_limit: float,
    strengthen: bool,
    pool: CutPool | None,
) -> AllocationResult:
    start = time.perf_counter()
    if not (isinstance(time_limit, (int, float)) and time_limit > 0):
        raise SolverError(f"time_limit = {time_limit!r} s; allowed: a number of seconds > 0")
    chain = solver_chain(solver)

    probs_t = problem.probabilities(problem.tightest())
    if problem.combine(probs_t).min() < problem.target:
        raise infeasibility_error(problem, probs_t)

    pool = CutPool() if pool is None else pool
    pool.bind(problem.radius)
    master = _Master(problem, _necessary_bound(problem))
    counts = {"initial": 0, "eigen": 0, "no_good": 0}

    _initial_directions(problem, pool)
    for i, dirs in pool.directions.items():
        for u in dirs:
            master.add_necessary(i, u)
            counts["initial"] += 1
    for idx, p_fail in pool.no_goods:
        if p_fail < problem.target:
            master.add_no_good(idx)
            counts["no_good"] += 1

    n_comp = problem.n_components
    orders = _strengthening_orders(n_comp) if strengthen else []
    used: list[str] = []
    tried: list[str] = []
    iteration = 0
    while True:
        remaining = time_limit - (time.perf_counter() - start)
        if remaining <= 0:
            raise SolverError(
                f"allocation stopped at the time limit of {time_limit:g} s after {iteration} master "
                f"solves and {counts['no_good']} no-good cuts; raise time_limit"
            )
        iteration += 1
        prob, x = master.build()
        status, adapter = _solve_master(chain, prob, remaining, iteration, tried)
        if status is Status.TIME_LIMIT:
            raise SolverError(
                f"MILP master hit the time limit of {time_limit:g} s at solve {iteration} "
                f"({'; '.join(tried)}); raise time_limit"
            )
        cand = master.decode(x) if status is Status.OPTIMAL else None
        if cand is None:
            what = "; ".join(tried) if tried else f"{adapter.NAME}: no integral solution"
            raise SolverError(
                f"MILP master failed at solve {iteration} ({what}); the tightest grades pass, so the "
                "master cannot be infeasible: check the problem scaling or try solver='SCIPY'"
            )
        if not used or used[-1] != adapter.NAME:
            used.append(adapter.NAME)

        probs = problem.probabilities(cand)
        p_min = float(problem.combine(probs).min())
        if p_min >= problem.target:
            return AllocationResult(
                grades=problem.grades_of(cand),
                cost=float(problem.cost(cand)),
                probability=p_min,
                probabilities=dict(zip(problem.constraint_names, map(float, probs))),
                optimal=True,
                iterations=iteration,
                cuts=counts,
                solve_time_s=time.perf_counter() - start,
                solver=">".join(used),
                status="optimal",
                target=problem.target,
                radius=problem.radius,
            )

        # Failing candidate: no-goods at minimal failing points, then eigen cuts.
        cov = problem.covariances(cand)
        failing_points = [(cand, p_min)]
        if strengthen:
            points, values = minimal_failing_points(problem, cand, [np.asarray(o) for o in orders])
            failing_points = list(zip(points, values.min(axis=1).tolist()))
        added = False
        for point, p_fail in failing_points:
            if pool.add_no_good(point, p_fail):
                master.add_no_good(point)
                counts["no_good"] += 1
                added = True
        if not added:
            # The candidate is already excluded by a held no-good: only rounding in the
            # master can produce this, and the loop would not progress.
            raise SolverError(
                f"MILP master returned an excluded candidate at solve {iteration} "
                f"({'; '.join(tried) or used[-1]}); try solver='SCIPY'"
            )
        # Eigen cuts at the candidate only: cuts at the minimal failing points too gave
        # no fewer master solves and, as dense rows, made each solve slower (≈2.7× in
        # total on 8-component instances).
        for i in np.flatnonzero(probs < problem.target):
            u = _top_eigenvector(cov[i])
            if pool.add_direction(int(i), u):
                master.add_necessary(int(i), u)
                counts["eigen"] += 1


# The searches `solve` can run (its `method`).
METHODS = ("auto", "highspy", "solutions", "lattice", "tangent", "cvxpy")


def _prefer_lattice(problem: AllocationProblem, pool: object | None) -> bool:
    """Whether ``method="auto"`` takes the lattice branch and bound.

    Measured in experiments/bench_allocation_scale.py: the lattice search wins on the
    random instances at every size and on the paper case, where every component acts on
    every constraint; the persistent master wins on the robust 20-component shoe-last
    problem, where each component acts on a quarter of the constraints (one station's)
    and the per-constraint hull rows of its MILP bound it far better than the lattice
    search's separable bounds. Runs that hand in a cut pool (Pareto fronts, pose rounds)
    keep the master, whose cuts the lattice search does not use.
    """
    if pool is not None:
        return False
    acts = np.array([[float(np.abs(b[i]).max()) > 0.0 for i in range(problem.n_constraints)]
                     for b in problem.blocks])
    return float(acts.mean()) >= _LATTICE_DENSITY


# Share of (component, constraint) pairs with a non-zero covariance block from which
# ``method="auto"`` runs the lattice search.
_LATTICE_DENSITY = 0.5

# Components from which ``method="auto"`` takes the LP branch and bound on tangent cuts
# rather than the lattice search (where the latter would be chosen). Measured in
# experiments/bench_allocation_scale.py: on 10 components the lattice search's cheap boxes
# prove faster; on 20 and 30 the tangent search proves more instances, and on 20–40 it
# leaves a worst gap 3–9× smaller at the time limit. 15 lies between the measured sizes.
_TANGENT_FROM = 15

# Probability evaluations (assignments × constraints) below which ``method="auto"``
# enumerates: ~2 µs each in batches, i.e. ~20 ms, about one master solve.
_ENUMERATE_BELOW = 10_000


# The magnitude of the costs that matter is brought into [1, 2^40]: the masters compare
# costs with tolerances that are absolute near zero (HiGHS's dual feasibility, 1e-7; the
# closing margin's floor, 1e-9), which with costs summing to 1e-9 let them claim optima up
# to 3.3 times the least cost, and HiGHS takes a cost of 1e20 for infinite.
_COST_CEILING_EXPONENT = 40
# Costs are also normalised where the fixed costs Σ_j |min_g c_jg| are at least 2^20, exceed
# 2^10 times the costs' spread Σ_j (max_g c_jg − min_g c_jg), or exceed 2^16 times the
# smallest step between two of a component's costs: the closing margins are relative to the
# total, and with 1e8 on every component and premiums of ~10 the tangent search had closed
# boxes 0.49 short of the least cost. The spread alone misses a fixed cost beside a grade
# priced out of reach (which makes the spread large: 1e4 per component beside premiums of
# 1e-5 and one grade at 1e3 had the tangent search claim optima 3.75e-5 dear), hence the
# step; and the sum of |min_g c_jg|, not |Σ_j min_g c_jg|, since fixed costs of +1e15 and
# −1e15 cancel in the total but not in the solvers' coefficients. The benchmark problems
# and the built-in models have fixed costs of at most ~740 steps and stay off this path.
_OFFSET_RATIO = 2.0**10
_STEP_RATIO = 2.0**16
_LARGE_TOTAL = 2.0**20


@dataclass(frozen=True)
class _Units:
    """How the totals the solvers see map back to the problem's: ``c = c' · 2^-exponent + shift``,
    ``shift`` the sum of the per-component floors taken off (or 0); ``slack`` is the rounding
    of that addition and of the problem's own sums, taken off a lower bound and added to an
    upper one, so that each stays on its side of the float cost of every optimum."""

    exponent: int
    shift: float
    slack: float

    def total(self, value: float, lower: bool = True) -> float:
        """A total in the problem's units, the slack taken off for a lower bound (``lower``)
        and added for an upper bound, so that each stays on its side of the float costs."""
        return math.ldexp(value, -self.exponent) + self.shift + (-self.slack if lower else self.slack)


MAX_WORKERS = 64
"""Most processes of one search (``workers``): each is a forked copy of the problem, and the
boxes of one search do not keep more than a few dozen busy."""


def _needs_normalising(problem: AllocationProblem, low: float) -> bool:
    if low < 1.0 or problem.cost_scale > 2.0 ** _COST_CEILING_EXPONENT:
        return True
    floors = problem.cost_floors()
    fixed = sum(np.abs(floors).tolist())
    if fixed >= _LARGE_TOTAL:
        return True
    spread = sum(float(np.max(c)) - f for c, f in zip(problem.costs, floors.tolist()))
    steps = [np.diff(np.unique(c)) for c in problem.costs]
    step = min((float(np.min(d)) for d in steps if d.size), default=math.inf)
    return fixed > _OFFSET_RATIO * spread or fixed > _STEP_RATIO * step


def _normalised(problem: AllocationProblem, floors: np.ndarray, room: float
                ) -> tuple[AllocationProblem, _Units] | None:
    """The problem with the costs the solvers see, and how their totals map back.

    ``floors`` are the least costs of usable grades (:meth:`AllocationProblem.usable_floors`),
    ``L`` their sum, and ``room`` the excess ``U − L`` (:meth:`AllocationProblem.excess`)
    above the cheapest grades of a passing assignment dearer than that, of cost ``U``, so
    that every optimum costs between ``L`` and ``U``. A grade dearer
    than its component's cheapest by more than ``U − L`` can never be part of an optimum;
    its cost is capped at ``2 (U − L)`` above that cheapest (which keeps it out of every
    optimum and makes every cost a lower bound of the true one, so bounds stay certified).
    Where ``Σ|floor|`` exceeds 2^10 times ``U − L`` (a large fixed cost per component) costs are
    measured from each component's cheapest grade: a constant per component, the same
    optima, and tolerances relative to the premiums instead of the fixed cost. The costs
    are then scaled by the power of two that brings the size of the totals an optimum can
    have (``max(|L|, |U|)``, or ``U − L`` when measured from the cheapest grades) into
    [1, 2^40]; a grade priced out of reach does not set the scale. ``None`` when none of
    this changes anything.
    """
    low = float(sum(floors))
    # Σ|floor|, not |L|: floors of +1e15 and −1e15 cancel in L but would reach the solvers.
    magnitude = sum(abs(f) for f in floors)
    shifted = magnitude > _OFFSET_RATIO * room
    # A grade below its floor never passes: raised to the floor, it changes no passing cost.
    if shifted:
        capped = tuple(np.clip(c - floor, 0.0, 2.0 * room) for c, floor in zip(problem.costs, floors))
    else:
        capped = tuple(np.clip(c, floor, floor + 2.0 * room) for c, floor in zip(problem.costs, floors))
    size = room if shifted else max(abs(low), abs(low + room))
    exponent = math.frexp(size)[1]  # size = m·2^exponent, 0.5 ≤ m < 1
    exponent = 1 - exponent if size < 1.0 else min(0, _COST_CEILING_EXPONENT - exponent)
    if not shifted and exponent == 0 and all(np.array_equal(a, b) for a, b in zip(capped, problem.costs)):
        return None
    costs = tuple(np.ldexp(c, exponent) for c in capped)
    if not shifted:
        return dataclasses.replace(problem, costs=costs), _Units(exponent, 0.0, 0.0)
    # |c| summed over an optimum's grades is at most Σ|floor| + (U − L).
    magnitude += room
    slack = problem.summation_error(magnitude) + math.ulp(magnitude)
    return dataclasses.replace(problem, costs=costs), _Units(exponent, low, slack)


def _restored(result: AllocationResult, problem: AllocationProblem, units: _Units) -> AllocationResult:
    """A result of the normalised problem in ``problem``'s costs (recomputed, not rescaled:
    a scaled cost may have left the floating-point range)."""
    cost = float(problem.cost(problem.indices_of(result.grades)))
    bound = min(cost, units.total(result.lower_bound))
    if result.optimal:
        return dataclasses.replace(result, cost=cost, lower_bound=cost, gap=0.0)
    gap = (cost - bound) / max(abs(cost), 1e-300) if math.isfinite(bound) else result.gap
    return dataclasses.replace(result, cost=cost, lower_bound=bound, gap=gap)


def _unscaled_progress(progress: Callable[[dict], None] | None, units: _Units) -> Callable[[dict], None] | None:
    if progress is None:
        return None
    keys = {"lower_bound": True, "upper_bound": False}
    return lambda state: progress({**state, **{k: units.total(state[k], low) for k, low in keys.items() if k in state}})


KNOWN_OPTIMUM = "none (no assignment is cheaper)"
"""``AllocationResult.solver`` of a result that needed no search (:func:`known_optimum`)."""


def known_optimum(problem: AllocationProblem, point: np.ndarray, start: float | None = None) -> AllocationResult:
    """``point``, a passing assignment that no other can beat, as a proven optimum.

    :func:`solve` returns it for the cheapest grades when they pass, and for a passing
    assignment that costs ``Σ_j min_g c_jg``: no search is needed (at targets such as 1e-300
    the searches' bounds would not even be floats). ``start`` is the ``time.perf_counter()``
    the solve began at (default now).
    """
    start = time.perf_counter() if start is None else start
    point = np.asarray(point, dtype=np.int64)
    probs = problem.probabilities(point)
    cost = float(problem.cost(point))
    return AllocationResult(
        grades=problem.grades_of(point), cost=cost, probability=float(problem.combine(probs).min()),
        probabilities=dict(zip(problem.constraint_names, map(float, probs))), optimal=True, iterations=0,
        cuts={}, solve_time_s=time.perf_counter() - start, solver=KNOWN_OPTIMUM,
        status="optimal", target=problem.target, radius=problem.radius, lower_bound=cost, gap=0.0)


def solve(
    problem: AllocationProblem,
    *,
    solver: str = "HIGHS",
    time_limit: float = 60.0,
    strengthen: bool = True,
    method: str = "auto",
    pool: object | None = None,
    progress: object | None = None,
    workers: int = 1,
) -> AllocationResult:
    """Least-cost grade assignment meeting ``min_i P_i ≥ target``, proven optimal.

    Parameters
    ----------
    problem
        The allocation problem.
    solver
        MILP solver for the master: ``"HIGHS"`` (default) or ``"SCIPY"``. With the cvxpy
        route, when it fails or is not installed, the other one is used and
        ``result.solver`` says so.
    time_limit
        Wall-clock limit for the whole solve (s).
    strengthen
        Tighten each failing candidate to minimal failing points before cutting it
        (fewer master solves); without it the candidate itself is cut (cvxpy route).
    method
        ``"auto"`` (default): batched enumeration for problems of at most 10⁴
        probability evaluations, else the persistent HiGHS master with hull cuts
        (:mod:`allocator.allocation.search`) when ``solver="HIGHS"`` and highspy is
        installed, else the cvxpy route. ``"highspy"`` forces the former; ``"solutions"`` the
        same master with every integer-feasible point HiGHS stores on its way to each
        optimum checked by the oracle and cut when it fails too (lazy constraints emulated
        through the MIP solution callback: HiGHS 1.16 never calls its lazy-constraint
        callback); ``"lattice"`` the branch and bound on the grade lattice
        (:mod:`allocator.allocation.lattice`: boxes decided by the exact probability at
        their corners, Lagrangian and LP bounds; ``auto``'s choice when no cut pool is
        given and most components act on most constraints); ``"cvxpy"`` the
        solver-independent reference route (master rebuilt through cvxpy each iteration);
        ``"tangent"`` the LP branch and bound on tangent and hull cuts
        (:mod:`allocator.allocation.branching`: ``log P`` is concave in the log-variances,
        so its tangent planes are valid rows that touch the feasible set; ``auto``'s choice
        where it would take the lattice search and there are at least 15 components).
    pool
        A :class:`~allocator.allocation.search.SearchPool` of cuts from earlier solves
        (highspy route only).
    progress
        Called with the search state after every master solve (highspy route only).
    workers
        Processes for the tangent branch and bound (``method="tangent"``, or ``"auto"``
        where it takes it): ``k − 1`` forked helpers expand boxes beside this process
        (:mod:`allocator.allocation.workers`); the result does not depend on timing except
        at the time limit. The other searches run in this process.

    When the cheapest grades pass they are returned without a search. Costs in any unit:
    where the cheapest grades' total is below 1, or some costs exceed 2^40 in all, or the
    fixed costs ``Σ_j |min_g c_jg|`` are at least 2^20 or exceed 2^10 times the spread of the
    costs or 2^16 times the smallest step between two grades' costs (a large fixed cost per
    component), grades that no optimum can use are priced down to just out of reach, costs
    are measured from each component's cheapest usable grade where fixed costs dwarf the
    premiums, and the costs are scaled by the power of two that brings the premiums an
    optimum can have into [1, 2^40], so that the solvers' tolerances, absolute near zero
    and relative to the total, stay small beside the premiums and no cost reaches HiGHS's
    infinity (1e20). The result's cost is recomputed in the problem's own units. Proven
    optimal holds to the searches' relative margins (the tangent search closes a box whose
    bound is within 1e-9 of the incumbent's), not to the last bit.

    Returns
    -------
    AllocationResult
        ``optimal=True`` when proven. The highspy route returns the best assignment found
        at the time limit with ``optimal=False``, ``status="time_limit"``, a certified
        ``lower_bound`` and the ``gap``; the cvxpy route raises there.

    Raises
    ------
    InfeasibleError
        When even the tightest grades miss the target; the message names the best
        probability, the constraint where it is reached and the components that bind.
    SolverError
        When the master solver fails, the method is unknown, or (cvxpy route) the time
        limit is reached.
    """
    from allocator.allocation import search

    started = time.perf_counter()
    if method not in METHODS:
        raise SolverError(f"method = {method!r}; allowed: {', '.join(repr(m) for m in METHODS)}")
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or not 1 <= workers <= MAX_WORKERS:
        raise SolverError(f"workers = {workers!r}; allowed: a whole number of processes from 1 to {MAX_WORKERS}")
    use_highspy = method in ("highspy", "solutions", "lattice", "tangent") or (
        method == "auto" and str(solver).upper() == "HIGHS" and search.available() and strengthen)
    if use_highspy and not (isinstance(time_limit, (int, float)) and time_limit > 0):
        raise SolverError(f"time_limit = {time_limit!r} s; allowed: a number of seconds > 0")
    probs_t = problem.probabilities(problem.tightest())
    if problem.combine(probs_t).min() < problem.target:
        raise infeasibility_error(problem, probs_t)
    cheapest = problem.cheapest()
    if problem.meets_target(cheapest):
        return known_optimum(problem, cheapest, started)
    low = float(problem.cost(cheapest))
    if _needs_normalising(problem, low):
        first = search._repair(problem, cheapest)
        floors = problem.usable_floors()
        room = float(problem.excess(first, floors))
        if room <= 0.0:
            return known_optimum(problem, first, started)
        normalised = _normalised(problem, floors, room)
        if normalised is not None:
            found = _route(normalised[0], use_highspy, solver=solver, time_limit=time_limit,
                           strengthen=strengthen, method=method, pool=pool,
                           progress=_unscaled_progress(progress, normalised[1]), workers=workers)
            return _restored(found, problem, normalised[1])
    return _route(problem, use_highspy, solver=solver, time_limit=time_limit, strengthen=strengthen,
                  method=method, pool=pool, progress=progress, workers=workers)


def _route(problem: AllocationProblem, use_highspy: bool, *, solver: str, time_limit: float, strengthen: bool,
           method: str, pool: object | None, progress: object | None, workers: int) -> AllocationResult:
    """The search :func:`solve` chose, on a problem whose tightest grades pass."""
    from allocator.allocation import search

    if not use_highspy:
        return _solve(problem, solver=solver, time_limit=time_limit, strengthen=strengthen,
                      pool=pool if isinstance(pool, CutPool) else None)
    if method == "auto" and problem.n_assignments * problem.n_constraints <= _ENUMERATE_BELOW:
        # Enumeration in batches is itself a proof and beats any master at this size.
        from allocator.allocation.bruteforce import brute_force

        # The blocks, as every other route: a target met to the last bit is met alike.
        found = brute_force(problem, blocks=True)
        if found is not None:
            return found
    dense = method == "auto" and _prefer_lattice(problem, pool)
    if method == "tangent" or (dense and problem.n_components >= _TANGENT_FROM):
        from allocator.allocation.branching import tangent_search

        return tangent_search(problem, time_limit=time_limit, progress=progress, workers=int(workers))
    if method == "lattice" or dense:
        from allocator.allocation.lattice import lattice_search

        return lattice_search(problem, time_limit=time_limit, progress=progress)
    return search.search(problem, time_limit=time_limit,
                         pool=pool if isinstance(pool, search.SearchPool) else None, progress=progress,
                         every_solution=method == "solutions")
