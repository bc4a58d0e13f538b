"""Exact least-cost allocation by LP branch and bound on tangent and hull cuts.

The relaxation is one HiGHS LP over the grade one-hot vector per process, kept for the
whole search (its cut rows are stored over per-component aux columns, see
:meth:`_CutLP._open_aux`), with two families of rows that every passing assignment
satisfies:

- tangent cuts (:mod:`allocator.allocation.tangent`): ``log P`` is concave in the
  log-variances, so its tangent planes bound it from above; a fractional one-hot vector
  stands for the geometric mean of its grades' variances;
- hull cuts (:mod:`allocator.allocation.hull`): linear in the variances, i.e. the
  arithmetic mean; weaker at the boundary (they admit rank-one covariances) but they
  price a mixture of grades by the mean variance, which the tangent cuts do not.

Together they bound a box of grade ranges from below. New tangent cuts are placed at
the boundary point between the box's tightest corner (inside the feasible set) and the
LP optimum (Kronqvist, Lundell & Westerlund 2016, extended supporting hyperplanes), which
touches the feasible set and so cuts deeper than the tangent at the LP point.

A node is a box ``lo ≤ g ≤ hi`` (grade indices). It is first reduced with the exact
probability, as in :mod:`allocator.allocation.lattice` (the box is empty when ``lo``
fails; ``hi_j`` falls to the loosest grade that passes with the others at ``lo``). A box
left with few points is settled by checking those cheaper than the incumbent in order of
cost; otherwise its cheapest point is tried, then its LP is solved. An integral LP optimum
that passes is the box's optimum; one that fails (by less than its tangent row can
separate) has its up-cone split off as in the lattice search. Otherwise the search
branches at the mean of a fractional component's LP grades: of the two components whose
LP weights straddle the widest cost ranges, the one whose children's LP bounds rise most
(strong branching; the children enter with those bounds). Boxes go best bound first, so
at a time limit the smallest open bound is a certified lower bound.

Rows that stay slack, tangent or hull, are dropped from the LP after a while (they remain
valid; they are only not needed), so that a solve keeps to a few hundred rows.
"""

from __future__ import annotations

import heapq
import itertools
import math
import time
from typing import Callable

import numpy as np

from allocator.allocation.lattice import OneHotLP, _minimal_failing, hull_rows, reduce_box
from allocator.allocation.problem import AllocationProblem
from allocator.allocation.result import AllocationResult
from allocator.allocation.search import _repair
from allocator.allocation.tangent import TangentCuts
from allocator.errors import SolverError

__all__ = ["tangent_search"]

Progress = Callable[[dict], None]
Solution = tuple[float, np.ndarray, np.ndarray]
"""An LP optimum: HiGHS's objective value, the one-hot point and its reduced costs."""

# Relative margin taken off HiGHS's LP objective (its feasibility tolerances are 1e-7).
_LP_TOLERANCE = 1e-7
# Right-hand-side slack of the hull rows, as in the other searches.
_SLACK = 1e-9
# A bound within this (relative) of the incumbent closes a box.
_CLOSE = 1e-9
# Separation: violations below this (log P) are left; rounds at the root and per box.
# (On 20 × 6 a root of 30 rounds proved the hard seeds as fast as 200 and 11 easy ones in
# 12.2 s against 15.6 s, single ones up to 3× faster: the boxes separate what the root leaves.)
_VIOLATION = 1e-7
_ROOT_ROUNDS = 30
_NODE_ROUNDS = 2
# Points per batched grid, and grids, when bracketing the boundary on the segment
# tightest corner → LP point (5 or 15 points, or 3 grids of 5, took 2–50 % longer on 20 × 6).
_LINE_POINTS = 9
_LINE_GRIDS = 2
# A row, tangent or hull, slack for this many consecutive solves is dropped. (Dropping
# idle hull rows as well: 40 × 24, seeds 0–3 at 10 s, 22.7 against 29.7 ms a box. Rows
# kept longer cost time per solve but bound the deep boxes better: 20 × 6, seeds 0–19 at
# 10 s in one process, 50.1 s in all for 120 against 53.8 s for 40 (median 1.30 against
# 1.19 s), and with two processes all 20 proven against 19; 40 × 24, seeds 2–5, worst gap
# 7.6 % for 160, 8.0 % for 80, 8.4 % for 40 and 8.2 % for 320.)
_MAX_IDLE = 120
_REPORT_EVERY = 0.5
# The LP optimum is rounded and repaired into a candidate incumbent every _REPAIR_EVERY
# boxes; each round with a repair in which the incumbent does not improve doubles the
# interval, up to _REPAIR_MAX, and one in which it does resets it. (The incumbent is
# mostly found early, and a repair of 40 components × 24 constraints costs as much as a
# box. 40 × 24, seeds 2–7 at 10 s: 14.5 against 16.5 ms a box for a fixed 8, with the
# same gaps to ±0.5 %; 20 × 6, seeds 0–11: 39.2 s against 41.2 s.)
_REPAIR_EVERY = 8
_REPAIR_MAX = 32
# Candidates of the strong branching. (20 × 6, seeds 0–9, 10 s: 2 proved 8 of 10 in 43 s
# in all, against 7 of 10 in 46 s for the widest spread alone; 4 and 8 cost more in LP
# solves than they saved in boxes; pseudo-costs from the probes chose worse splits.)
_STRONG = 2
# Cut rows over per-component aux columns instead of the one-hot columns (see
# _CutLP._open_aux; 20 × 6, seeds 0–19 at 10 s, same boxes: 8.3 against 10.9 ms a box).
_SPARSE = True
# A reduced box of at most this many points is settled by enumerating them (_cheapest_passing)
# instead of by its LP. (20 × 6, seeds 0–19 at 10 s, best of two interleaved runs: 44.2 s in
# all for 3 000 and 42.6 s for 30 000 against 50.1 s without, with 10 % and 19 % fewer
# boxes; an enumerated box checks ~30–250 points. 100 000 took longer on the hardest seed,
# 7: 19.7 against 15.8 s for 10 000.)
_ENUMERATE = 10_000
# Points per exact check of an enumeration: the covariances of a batch take
# batch × components × constraints × 72 bytes (35 MB at 256 × 80 × 24).
_BATCH = 256


class _CutLP(OneHotLP):
    """The LP relaxation with hull and tangent rows, re-solved over boxes.

    ``tangent_rows=False`` keeps the hull rows only (no tangent rows at the incumbent); the
    separation in :meth:`bound` is then left to ``rounds``.
    """

    def __init__(self, problem: AllocationProblem, incumbent: np.ndarray, tangent_rows: bool = True) -> None:
        self._open(problem)
        self._open_aux(problem)
        # Per cut row: whether it is a tangent row (those are kept in records), solves slack.
        self.is_tangent = np.zeros(0, dtype=bool)
        self.idle = np.zeros(0, dtype=np.int64)
        # The tangent rows as added (one-hot coefficients, right-hand side), in row order:
        # a helper process's LP starts from them.
        self.records: list[tuple[np.ndarray, float]] = []
        self.tangent = TangentCuts(problem)
        self.added = {"hull": 0, "tangent": 0}
        self.dropped = 0
        for row in hull_rows(problem, incumbent):
            self._add(row, 1.0 + _SLACK, "hull")
        if tangent_rows:
            for a, b in self.tangent.cuts(self.tangent.onehot(incumbent), violated_only=False):
                self._add(a, b, "tangent")
        self.solves = 0

    def _open_aux(self, problem: AllocationProblem) -> None:
        """Aux columns ``y = Qᵀ x_j`` per component and row kind, so that cut rows are sparse.

        A cut row is dense in the one-hot columns (every grade of every component), and
        HiGHS's time per solve grows with the rows' nonzeros, not with its simplex
        iterations (a re-solve without a single iteration cost 0.7 ms on 20 components
        × ~150 rows, against 0.18 ms with the rows over one aux column per component).
        A tangent row's coefficients over component ``j``'s grades are a constant plus a
        combination of its centred log-variance columns, a hull row's a combination of
        its variance columns; each span gets an orthonormal basis ``Q`` (usually of
        rank 1: a grade scales all the component's variances alike), and ``a_jᵀ x_j =
        mean(a_j) + (Qᵀ a_j)ᵀ y`` on the one-hot rows.
        """
        h, n, offsets = self.h, self.n, problem.offsets
        J = problem.n_components
        self.sizes = np.diff(offsets)
        # Per row kind: the block-diagonal basis (n, R), each component's aux columns'
        # range in it, and which components are compressed.
        self.basis: dict[str, np.ndarray] = {}
        self.aux_range: dict[str, np.ndarray] = {}
        self.compressed: dict[str, np.ndarray] = {}
        column = n
        for kind in ("tangent", "hull"):
            blocks, ranges, on = [], np.zeros(J + 1, dtype=np.int64), np.zeros(J, dtype=bool)
            for j, var in enumerate(problem.variances):
                own = var[:, (var > 0).any(axis=0)]
                span = np.log(np.where(own > 0, own, 1.0)) if kind == "tangent" else own
                span = span - span.mean(axis=0)
                q = np.zeros((len(var), 0))
                if span.size:
                    u, sv, _ = np.linalg.svd(span, full_matrices=False)
                    q = u[:, sv > 1e-10 * max(float(sv.max()), 1e-300)]
                if not _SPARSE or q.shape[1] == 0 or q.shape[1] >= len(var) - 1:
                    q = np.zeros((len(var), 0))  # nothing to gain: the row keeps the one-hot columns
                on[j] = q.shape[1] > 0
                r = q.shape[1]
                cols = np.arange(column, column + r, dtype=np.int32)
                if r:
                    h.addVars(r, np.full(r, -self.hs.kHighsInf), np.full(r, self.hs.kHighsInf))
                    grades = np.arange(offsets[j], offsets[j + 1], dtype=np.int32)
                    for t in range(r):
                        idx = np.concatenate([grades, cols[t:t + 1]])
                        h.addRow(0.0, 0.0, len(idx), idx, np.concatenate([q[:, t], [-1.0]]))
                blocks.append(q)
                ranges[j + 1] = ranges[j] + r
                column += r
            basis = np.zeros((n, int(ranges[-1])))
            for j, q in enumerate(blocks):
                basis[offsets[j]:offsets[j + 1], ranges[j]:ranges[j + 1]] = q
            self.basis[kind], self.aux_range[kind], self.compressed[kind] = basis, ranges, on
        self.aux_start = {"tangent": n, "hull": n + int(self.aux_range["tangent"][-1])}
        self.fixed_rows = int(h.getNumRow())

    def _add(self, row: np.ndarray, rhs: float, kind: str) -> None:
        """Add ``row · x ≤ rhs``, over the aux columns where the row lies in their span."""
        offsets, sizes = self.problem.offsets, self.sizes
        basis, on = self.basis[kind], self.compressed[kind]
        original = rhs
        mean = np.add.reduceat(row, offsets[:-1]) / sizes
        beta = basis.T @ row  # Q ⟂ 1, so Qᵀ(a − mean) = Qᵀa
        residual = np.abs(row - np.repeat(mean, sizes) - basis @ beta)
        worst = np.maximum.reduceat(residual, offsets[:-1])
        largest = np.maximum.reduceat(np.abs(row), offsets[:-1])
        # A residual at rounding level is moved to the right-hand side (one grade per
        # component with x ∈ [0, 1], so it shifts the row by at most its largest entry); a
        # larger one (a grade of variance zero in a tangent row) keeps the one-hot columns.
        fit = on & (worst <= 1e-9 * np.maximum(largest, 1e-300))
        rhs = float(rhs - mean[fit].sum() + worst[fit].sum())
        dense = np.repeat(~fit, sizes)
        ranges = self.aux_range[kind]
        aux = np.repeat(fit, np.diff(ranges))
        idx = np.concatenate([np.flatnonzero(dense), self.aux_start[kind] + np.flatnonzero(aux)])
        val = np.concatenate([row[dense], beta[aux]])
        keep = val != 0.0
        idx, val = idx[keep].astype(np.int32), val[keep].astype(float)
        scale = float(np.abs(val).max()) if len(val) else 0.0
        if not scale > 0:
            return
        self.h.addRow(-self.hs.kHighsInf, rhs / scale, len(idx), idx, val / scale)
        if kind == "tangent":
            self.records.append((row, float(original)))
        self.is_tangent = np.append(self.is_tangent, kind == "tangent")
        self.idle = np.append(self.idle, 0)
        self.added[kind] += 1

    def _boundary_cuts(self, x: np.ndarray, inner: np.ndarray, phi_0: float) -> list[tuple[np.ndarray, float]]:
        """Tangent cuts at the boundary point between the one-hot ``inner`` and ``x``.

        ``phi_0`` is the smallest group value ``log P − log p`` at ``inner``; where it is
        not positive, the cuts are taken at ``x`` itself.
        """
        tc = self.tangent
        phi_x = tc.log_values(x) - tc.log_target
        failing = np.flatnonzero(phi_x < 0)
        if phi_x.min() >= -_VIOLATION:
            return []
        if phi_0 <= 0:
            return tc.cuts(x, tolerance=_VIOLATION)
        # φ(t) = min over groups of log P − log p at (1 − t) inner + t x is concave in t
        # (the point's log-variances are linear in t), so it lies above its chord: the
        # chord's root passes. Groups that pass at x pass along the whole segment, so only
        # the failing ones are evaluated; two batched grids bracket the boundary.
        lo, hi = phi_0 / (phi_0 - float(phi_x.min())), 1.0
        for _ in range(_LINE_GRIDS):
            t = np.linspace(lo, hi, _LINE_POINTS + 2)[1:-1]
            pts = (1.0 - t)[:, None] * inner[None, :] + t[:, None] * x[None, :]
            ok = tc.meets(pts, failing)
            fail = np.flatnonzero(~ok)  # concave along the segment: the passing t are a prefix
            first = int(fail[0]) if len(fail) else len(t)
            lo, hi = (float(t[first - 1]) if first > 0 else lo), (float(t[first]) if first < len(t) else hi)
        point = (1.0 - hi) * inner + hi * x
        # Cuts of every group active there (the boundary point fails by a hair).
        return tc.cuts(point, tolerance=0.0, groups=failing) or tc.cuts(x, tolerance=_VIOLATION, groups=failing)

    def _purge(self) -> None:
        dual = np.asarray(self.h.getSolution().row_dual)[self.fixed_rows:]
        idle = np.where(np.abs(dual) > 1e-12, 0, self.idle + 1)
        drop = np.flatnonzero(idle > _MAX_IDLE)
        if len(drop):
            rows = (drop + self.fixed_rows).astype(np.int32)
            self.h.deleteRows(len(rows), rows)
            keep = np.ones(len(idle), dtype=bool)
            keep[drop] = False
            tangent_kept = keep[self.is_tangent]
            self.records = [r for r, k in zip(self.records, tangent_kept) if k]
            idle, self.is_tangent = idle[keep], self.is_tangent[keep]
            self.dropped += len(drop)
        self.idle = idle

    def bound(self, lo: np.ndarray, hi: np.ndarray, rounds: int, deadline: float = math.inf,
              start: Solution | None = None, bar: float = math.inf
              ) -> tuple[float, np.ndarray | None, np.ndarray | None] | None:
        """LP bound over the box, its optimum and reduced costs; ``None`` when no point of the box meets the rows.

        When HiGHS ends without an optimum the bound is ``-inf`` and there is no optimum.
        Separation stops at ``deadline`` (a ``time.perf_counter()`` value) and once the
        bound reaches ``bar`` (the cost that closes the box). ``start`` is an LP
        optimum over a box containing this one, as :meth:`probe` returns it, from this
        LP or another process's (every row of either is valid, so its value and reduced
        costs bound this box too); its point lies in the box, so separation starts there
        instead of with a solve.
        """
        self.restrict(lo, hi)
        ms = self.hs.HighsModelStatus
        x = None
        value = -math.inf
        inner: tuple[np.ndarray, float] | None = None
        for round_ in range(rounds + 1):
            if round_ == 0 and start is not None:
                # Every row, added or dropped since, is valid, so the start's value and
                # reduced costs bound the box as they did the probed one.
                value, x, reduced = start
            else:
                status = self.solve()
                self.solves += 1
                if status == ms.kInfeasible:
                    return None
                if status != ms.kOptimal:
                    return -math.inf, None, None
                value, x, reduced = self._optimum()
                self._purge()
            if round_ == rounds or time.perf_counter() >= deadline:
                break
            if _lowered(value) >= bar:
                # The box is closed: its rows would only serve other boxes. (Separating on
                # regardless: 20 x 6, seeds 0, 2, 6, 7, 12 at 30 s, 27.4 against 26.0 s, and
                # more boxes on each.)
                break
            if inner is None:
                # The segment starts at the box's tightest corner, which passes (the box
                # was reduced): its boundary point lies in the box, near the points the
                # box still has to rule out. (From the tightest assignment of the whole
                # problem instead: 20 x 6, seeds 0-19 at 30 s, 51.7 against 49.5 s in all,
                # seeds 0, 2, 6, 7, 12 37.4 against 32.6 s; 20 x 24, seeds 0-9 at 15 s,
                # 42.0 against 37.2 s; 40 x 24, seeds 0-3 at 10 s, mean gap 3.2 % against 3.1 %.)
                corner = self.tangent.onehot(lo)
                inner = corner, float((self.tangent.log_values(corner) - self.tangent.log_target).min())
            found = self._boundary_cuts(x, *inner)
            if not found:
                break
            for a, b in found:
                self._add(a, b, "tangent")
        return _lowered(value), x, reduced

    def probe(self, lo: np.ndarray, hi: np.ndarray) -> tuple[float, Solution | None]:
        """The LP bound over a box with the rows as they are (no separation), and its optimum.

        The bound is ``inf`` when no point of the box meets the rows, ``-inf`` when HiGHS
        ends without an optimum; the optimum (value, point, reduced costs, as
        :meth:`bound` takes it for ``start``) is ``None`` then.
        """
        self.restrict(lo, hi)
        status = self.solve()
        self.solves += 1
        ms = self.hs.HighsModelStatus
        if status == ms.kInfeasible:
            return math.inf, None
        if status != ms.kOptimal:
            return -math.inf, None
        optimum = self._optimum()
        return _lowered(optimum[0]), optimum

    def _optimum(self) -> Solution:
        """HiGHS's optimum as it stands: objective value, one-hot point, reduced costs."""
        sol = self.h.getSolution()
        return (float(self.h.getInfo().objective_function_value), np.asarray(sol.col_value)[:self.n].copy(),
                np.asarray(sol.col_dual)[:self.n].copy())

    def within(self, x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> bool:
        """Whether the one-hot point ``x`` puts weight only on grades of the box ``lo … hi``."""
        return not (x[~self.inside(lo, hi)] > 1e-9).any()

    @property
    def rows(self) -> int:
        return len(self.idle)


def _forcing_costs(x: np.ndarray, reduced: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Per one-hot column, a lower bound on the LP bound's rise when its grade is forced.

    LP duality gives ``c·x' ≥ z + Σ_{x_g = 0} d_g x'_g + Σ_{x_g = 1} |d_g| (1 − x'_g)`` for
    every ``x'`` of the box (``d`` the reduced costs). Forcing a grade at 0 sets its
    component's other grades to 0, so a grade held at its upper bound 1 (``d ≤ 0``) adds
    its ``|d|`` too. (A dual solution in which that grade is basic carries the same amount
    in the component's row dual; the aux rows make HiGHS return the other kind.)
    """
    held = np.where((x > 1.0 - 1e-9) & (reduced < 0), -reduced, 0.0)
    return reduced + np.repeat(np.add.reduceat(held, offsets[:-1]), np.diff(offsets))


def _spread(segs: list[np.ndarray], costs: tuple[np.ndarray, ...]) -> np.ndarray:
    """Per component, the LP's mean absolute cost deviation from its mean cost.

    The component whose LP weights straddle the widest cost range: branching there
    removes the largest part of the bound's mixing. (Measured against the spread in grade
    index and against the most fractional weight: on 20 components × 6 constraints the
    gap left at 8 s was 1.7 % against 3.8 % and 5.9 %.)
    """
    return np.array([float(s @ np.abs(c - s @ c)) for s, c in zip(segs, costs)])


def _lowered(value: float) -> float:
    """An LP objective less HiGHS's tolerance: the bound the search may rely on."""
    return value - _LP_TOLERANCE * max(1.0, abs(value))


def _bar(incumbent: float) -> float:
    """The cost a bound must reach to close a box against ``incumbent`` (within _CLOSE)."""
    return incumbent - _CLOSE * max(1.0, abs(incumbent)) if math.isfinite(incumbent) else incumbent


Box = tuple[float, np.ndarray, np.ndarray, int, bool, "Solution | None"]
"""An open box: bound, ``lo``, ``hi``, separation rounds, whether ``lo`` moved since its
last reduction (the reduction depends on ``lo`` only, so a child that keeps it skips it),
and the LP optimum its strong-branching probe found (``None`` if none)."""


class _Expander:
    """Expands one box at a time: reduction, cheapest point, LP bound, fixing, branching.

    The search's own process holds one, and each helper process
    (:mod:`allocator.allocation.workers`) another over its own LP.
    """

    def __init__(self, problem: AllocationProblem, lp: _CutLP) -> None:
        self.problem, self.lp = problem, lp
        self.evaluations = 0
        J = problem.n_components
        self.grade_range = np.arange(max(problem.n_grades))
        self.plain = np.full((J, len(self.grade_range)), np.inf)
        for j, c in enumerate(problem.costs):
            self.plain[j, :len(c)] = c

    def passes(self, points: np.ndarray) -> np.ndarray:
        self.evaluations += len(points)
        return self.problem.meets_target(points)

    def _cheapest_passing(self, lo: np.ndarray, hi: np.ndarray, below: float, deadline: float = math.inf
                          ) -> tuple[np.ndarray | None, bool]:
        """The cheapest passing point of the box among those that cost less than ``below``.

        Every such point is listed and checked in order of cost, in batches of 1 (the box's
        cheapest), 8, 64, then _BATCH: the first that passes is the answer. Returns the
        point (``None`` when no point of the box beats ``below``) and whether the check
        finished; it stops unfinished, with ``None``, at ``deadline``.
        """
        # The grid over the components whose range is wider than one grade only (at most
        # log2 of the box's size; an array cannot have a dimension per component).
        wide = np.flatnonzero(hi > lo)
        shape = tuple(int(k) for k in hi[wide] - lo[wide] + 1)
        grid = np.indices(shape).reshape(len(wide), -1).T if len(wide) else np.zeros((1, 0), dtype=np.int64)
        points = np.repeat(lo[None, :], len(grid), axis=0)
        points[:, wide] += grid
        cost = self.problem.cost(points)
        keep = np.flatnonzero(cost < below)
        points = points[keep[np.argsort(cost[keep], kind="stable")]]
        start, size = 0, 1
        while start < len(points):
            if start and time.perf_counter() >= deadline:
                return None, False
            batch = points[start:start + size]
            ok = self.passes(batch)
            if ok.any():
                return batch[int(np.argmax(ok))].copy(), True
            start, size = start + size, min(8 * size, _BATCH)
        return None, True

    def expand(self, box: Box, best_cost: float, repair: bool, deadline: float
               ) -> tuple[list[Box], list[np.ndarray]]:
        """The children of ``box`` and the assignments that passed in it.

        ``best_cost`` is the incumbent's cost (lowered here by what the box finds);
        ``repair`` asks for the rounded LP optimum to be repaired into a candidate.
        """
        problem, lp, passes = self.problem, self.lp, self.passes
        J, offsets, costs = problem.n_components, problem.offsets, problem.costs
        bound, lo, hi, rounds, moved, start = box
        lo, hi = lo.copy(), hi.copy()
        children: list[Box] = []
        found: list[np.ndarray] = []

        def close(value: float) -> bool:
            return value >= _bar(best_cost)

        def consider(point: np.ndarray) -> None:
            nonlocal best_cost
            found.append(point.copy())
            best_cost = min(best_cost, float(problem.cost(point)))

        if moved and not reduce_box(lo, hi, passes):
            return children, found
        if float(np.prod((hi - lo + 1).astype(float))) <= _ENUMERATE:
            point, finished = self._cheapest_passing(lo, hi, _bar(best_cost), deadline)
            if point is not None:
                consider(point)
            elif not finished:
                children.append((bound, lo, hi, rounds, False, None))  # stays open at the time limit
            return children, found
        inside = (self.grade_range[None, :] >= lo[:, None]) & (self.grade_range[None, :] <= hi[:, None])
        x_cheap = np.argmin(np.where(inside, self.plain, np.inf), axis=1).astype(np.int64)
        if passes(x_cheap[None, :])[0]:
            consider(x_cheap)  # the box's least cost
            return children, found
        if start is not None and not lp.within(start[1], lo, hi):
            start = None  # the reduction moved the box off the probe's optimum
        out = lp.bound(lo, hi, rounds, deadline, start, _bar(best_cost))
        if out is None:
            return children, found
        lp_value, x, reduced = out
        value = max(lp_value, bound)
        if close(value):
            return children, found
        if x is None:
            # No LP optimum to branch on: halve the widest range. (It has two grades at
            # least: with every range a single grade the box is its cheapest point, which
            # failed, although lo passed.)
            j = int(np.argmax(hi - lo))
            left_hi, right_lo = hi.copy(), lo.copy()
            left_hi[j] = right_lo[j] = int(lo[j] + hi[j]) // 2
            right_lo[j] += 1
            return [(value, lo, left_hi, _NODE_ROUNDS, False, None),
                    (value, right_lo, hi, _NODE_ROUNDS, True, None)], found
        # Reduced-cost fixing: forcing a grade that the LP leaves at 0 raises the LP bound
        # by at least its forcing cost (its reduced cost plus that of the grade it displaces
        # from 1, _forcing_costs); grades that would reach the incumbent leave the range
        # (from its ends, so that it stays a range). A raised lo is checked again by
        # reduce_box in the children.
        # The reduced costs belong to the LP's own optimum, not to the inherited bound.
        room = best_cost - lp_value + _LP_TOLERANCE * max(1.0, abs(best_cost))
        forced = _forcing_costs(x, reduced, offsets)
        lo_moved = False
        for j in range(J):
            a, b = int(lo[j]), int(hi[j])
            col = offsets[j]
            while a < b and x[col + a] < 1e-9 and forced[col + a] > room:
                a += 1
            while b > a and x[col + b] < 1e-9 and forced[col + b] > room:
                b -= 1
            lo_moved |= a != lo[j]
            lo[j], hi[j] = a, b
        segs = [x[offsets[j]:offsets[j + 1]] for j in range(J)]
        rounded = np.array([int(np.argmax(s)) for s in segs], dtype=np.int64)
        spread = _spread(segs, costs)
        fractional = np.flatnonzero(np.array([s.max() < 1.0 - 1e-6 for s in segs]))
        if not len(fractional):
            if not passes(rounded[None, :])[0]:
                # Integral but failing, by less than any row can separate: remove its
                # up-cone combinatorially, as the lattice search does (every passing point
                # of the box is tighter somewhere than a minimal failing point below it).
                step = np.array([costs[k][lo[k]] - costs[k][rounded[k]] for k in range(J)])
                y = _minimal_failing(problem, rounded, lo, np.argsort(step, kind="stable"))
                first = True
                for k in np.flatnonzero(y > lo):
                    child_hi = hi.copy()
                    child_hi[k] = y[k] - 1
                    children.append((value, lo.copy(), child_hi, _NODE_ROUNDS, lo_moved or not first, None))
                    lo[k] = y[k]
                    first = False
                return children, found
            consider(rounded)
            if float(problem.cost(rounded)) <= lp_value + 2.0 * _LP_TOLERANCE * max(1.0, abs(lp_value)):
                return children, found  # integral LP optimum that passes: the box's optimum
            # Integral only to within 1e-6 and dearer than the bound: branch on the
            # component whose weight is least concentrated.
            fractional = np.array([int(np.argmin([sg.max() for sg in segs]))])
        if repair:
            consider(_repair(problem, np.clip(rounded, lo, hi)))
        # Strong branching over the widest-spread candidates: the split whose children's
        # LP bounds (rows as they stand) rise most, by the product of the two rises; the
        # children keep those bounds, and one that reaches the incumbent is not pushed.
        best_score, choice = -1.0, None
        for j in fractional[np.argsort(-spread[fractional], kind="stable")[:_STRONG]]:
            j = int(j)
            mean = float(segs[j] @ np.arange(len(segs[j])))
            split = min(max(int(math.floor(mean)), int(lo[j])), int(hi[j]) - 1)
            left_hi, right_lo = hi.copy(), lo.copy()
            left_hi[j], right_lo[j] = split, split + 1
            (left, left_start), (right, right_start) = lp.probe(lo, left_hi), lp.probe(right_lo, hi)
            score = max(min(left, 1e300) - lp_value, 1e-12) * max(min(right, 1e300) - lp_value, 1e-12)
            if close(left) and close(right):
                # This split settles the box, whatever the others score: nothing is pushed.
                choice = (left_hi, right_lo, left, right, left_start, right_start)
                break
            if score > best_score:
                best_score, choice = score, (left_hi, right_lo, left, right, left_start, right_start)
        left_hi, right_lo, left, right, left_start, right_start = choice
        # The children start from the probes' optima: their first separation needs no solve.
        if not close(left):
            children.append((max(value, left), lo.copy(), left_hi, _NODE_ROUNDS, lo_moved, left_start))
        if not close(right):
            children.append((max(value, right), right_lo, hi.copy(), _NODE_ROUNDS, True, right_start))
        return children, found

    def stats(self) -> tuple[int, dict[str, int], int]:
        """LP solves, cuts added by kind, and exact evaluations so far."""
        return self.lp.solves, dict(self.lp.added), self.evaluations


def tangent_search(
    problem: AllocationProblem,
    *,
    time_limit: float = 60.0,
    progress: Progress | None = None,
    workers: int = 1,
) -> AllocationResult:
    """Least-cost assignment with ``min`` group value ``≥ target`` by LP branch and bound.

    The caller has checked that the tightest grades meet the target.

    Parameters
    ----------
    problem
        The allocation problem.
    time_limit
        Wall-clock limit (s).
    progress
        Called about twice a second with ``elapsed_s``, ``lower_bound``, ``upper_bound``,
        ``nodes``, ``open``, ``evaluations``, ``master_solves`` (LP solves) and ``cuts``.
    workers
        Processes that expand boxes: with ``k > 1``, ``k − 1`` helper processes (forked
        after the root box, each with its own LP holding the root's cuts) expand one of
        the ``k`` best open boxes each while this process expands the first. The rounds
        are synchronous, so the result does not depend on timing (except at the limit).

    Returns
    -------
    AllocationResult
        ``optimal=True`` when proven; otherwise ``status="time_limit"`` with the incumbent,
        the certified ``lower_bound`` and the ``gap``.
    """
    from allocator.allocation.workers import BoxPool, can_fork

    if workers > 1 and not can_fork():
        raise SolverError("tangent search: workers > 1 needs processes started by fork, which this platform "
                          "does not offer; allowed: workers = 1")
    start = time.perf_counter()
    target = problem.target
    n_grades = np.array(problem.n_grades, dtype=np.int64)

    cheapest = problem.cheapest()
    best = _repair(problem, cheapest)
    best_cost = float(problem.cost(best))
    lp = _CutLP(problem, best)
    first_incumbent = best.copy()
    expander = _Expander(problem, lp)

    def close(bound: float) -> bool:
        return bound >= _bar(best_cost)

    heap: list[tuple[float, int, np.ndarray, np.ndarray, int, bool, Solution | None]] = []
    tie = itertools.count()
    # Every assignment costs at least the sum of the components' cheapest grades.
    floor = float(sum(problem.cost_floors().tolist()))
    heap.append((floor, next(tie), problem.tightest(), n_grades - 1, _ROOT_ROUNDS, True, None))
    deadline = start + time_limit
    nodes = 0
    next_repair, interval, repairing = 1, _REPAIR_EVERY, False
    status = "optimal"
    last_report = start
    pool: BoxPool | None = None
    helper_stats: list[tuple[int, dict[str, int], int]] = []

    def totals() -> tuple[int, dict[str, int], int]:
        parts = [expander.stats()] + (pool.stats() if pool is not None else helper_stats)
        added: dict[str, int] = {}
        for _, cuts, _ in parts:
            for kind, count in cuts.items():
                added[kind] = added.get(kind, 0) + count
        return sum(p[0] for p in parts), added, sum(p[2] for p in parts)

    try:
        while heap:
            if time.perf_counter() - start >= time_limit:
                status = "time_limit"
                break
            batch: list[tuple[Box, bool]] = []
            while heap and len(batch) < (1 if pool is None else pool.size + 1):
                bound, _, lo, hi, rounds, moved, start_ = heapq.heappop(heap)
                if close(bound):
                    heap.clear()  # best bound first: every other box is closed too
                    break
                nodes += 1
                repair = nodes >= next_repair
                if repair:
                    next_repair = nodes + interval
                    repairing = True
                batch.append(((bound, lo, hi, rounds, moved, start_), repair))
            if not batch:
                break
            if pool is not None:
                pool.submit(batch[1:], best_cost, deadline)
            results = [expander.expand(batch[0][0], best_cost, batch[0][1], deadline)]
            if pool is not None:
                results += pool.collect()
            before = best_cost
            for _, found in results:
                for point in found:
                    cost = float(problem.cost(point))
                    if cost < best_cost:
                        best, best_cost = point.copy(), cost
            if repairing:
                interval = _REPAIR_EVERY if best_cost < before else min(2 * interval, _REPAIR_MAX)
                repairing = False
            for children, _ in results:
                for child in children:
                    if not close(child[0]):
                        heapq.heappush(heap, (child[0], next(tie)) + child[1:])
            if workers > 1 and pool is None and heap and time.perf_counter() < deadline:
                pool = BoxPool(problem, lp, first_incumbent, workers - 1)
            now = time.perf_counter()
            if progress is not None and heap and now - last_report >= _REPORT_EVERY:
                last_report = now
                solves, added, evaluations = totals()
                progress({"elapsed_s": now - start, "lower_bound": min(best_cost, heap[0][0]),
                          "upper_bound": best_cost, "nodes": nodes, "open": len(heap),
                          "evaluations": evaluations, "master_solves": solves, "cuts": added})
    finally:
        if pool is not None:
            helper_stats = pool.close()
            pool = None

    if status == "time_limit" and not heap:
        status = "optimal"
    lower = best_cost if status == "optimal" else min(best_cost, heap[0][0])
    optimal = status == "optimal"
    probs = problem.probabilities(best)
    gap = 0.0 if optimal else (best_cost - lower) / max(abs(best_cost), 1e-12)
    solves, added, _ = totals()
    return AllocationResult(
        grades=problem.grades_of(best),
        cost=best_cost,
        probability=float(problem.combine(probs).min()),
        probabilities=dict(zip(problem.constraint_names, map(float, probs))),
        optimal=optimal,
        iterations=solves,
        cuts=added,
        solve_time_s=time.perf_counter() - start,
        solver="tangent-bb",
        status=status,
        target=target,
        radius=problem.radius,
        lower_bound=float(lower),
        gap=float(gap),
        nodes=int(nodes),
    )
