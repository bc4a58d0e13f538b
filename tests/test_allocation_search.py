"""The persistent-HiGHS exact search against brute force, the cvxpy route and its own certificates."""

from __future__ import annotations

import dataclasses
import itertools
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from allocator.allocation import branching, hull, lattice, search
from allocator.allocation.bruteforce import all_optima, brute_force, enumerate_assignments
from allocator.allocation.exact import CutPool, solve
from allocator.allocation.problem import AllocationProblem
from allocator.allocation.synthetic import random_problem
from allocator.allocation.tangent import TangentCuts
from allocator.errors import InfeasibleError, SolverError
from allocator.prob import ball_probability, necessary_variance_bound, sufficient_variance_bound

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(not search.available(), reason="highspy is not installed")


def _sized(seed: int) -> AllocationProblem:
    """Instances from a few to 10⁶ assignments; a fifth ask for an unreachable target."""
    kind = seed % 10
    if kind < 6:  # small: 2–4 components, ≤ 625 assignments
        return random_problem(seed, monotone_costs=bool(seed % 2), infeasible_fraction=0.2)
    if kind < 9:  # medium: 4–6 components, 3–6 grades (≤ 4.7·10⁴)
        return random_problem(seed, n_parameters=(6, 12), n_components=(4, 6), n_grades=(3, 6),
                              n_constraints=(1, 3), monotone_costs=bool(seed % 2), infeasible_fraction=0.2)
    # large: once 6 components × 10 grades = 10⁶ assignments, else 5 components × 4–7 grades
    if seed == 9:
        return random_problem(seed, n_parameters=(8, 12), n_components=6, n_grades=10, n_constraints=1,
                              monotone_costs=True, infeasible_fraction=0.0)
    return random_problem(seed, n_parameters=(8, 12), n_components=5, n_grades=(4, 7), n_constraints=(1, 2),
                          monotone_costs=bool(seed % 4 == 1), infeasible_fraction=0.2)


def _solve(problem: AllocationProblem, method: str, **kw):
    """``solve``; ``"tangent-lp"`` is the tangent search with the enumeration of small boxes off."""
    if method != "tangent-lp":
        return solve(problem, method=method, **kw)
    kept = branching._ENUMERATE
    branching._ENUMERATE = 0
    try:
        return solve(problem, method="tangent", **kw)
    finally:
        branching._ENUMERATE = kept


def _solve_or_none(problem: AllocationProblem, **kw):
    try:
        return _solve(problem, **kw)
    except InfeasibleError:
        return None


# "solutions" also cuts the failing points HiGHS passes on its way to each optimum;
# "lattice" is the branch and bound on the grade lattice, "tangent" the LP branch and bound
# on tangent and hull cuts (no master, no cut pool). "tangent" settles boxes of few points
# by enumeration, the whole of most instances here; "tangent-lp" has that off, so that its
# LP, cuts and branching meet every instance.
POOL_METHODS = ("highspy", "solutions")
METHODS = POOL_METHODS + ("lattice", "tangent", "tangent-lp")


def test_proven_optima_equal_brute_force_on_200_instances() -> None:
    # One enumeration per instance, every method checked against it.
    n_infeasible = 0
    n_cut = dict.fromkeys(METHODS, 0)
    largest = 0
    for seed in range(200):
        problem = _sized(seed)
        oracle = brute_force(problem)
        largest = max(largest, problem.n_assignments)
        n_infeasible += oracle is None
        optima = all_optima(problem) if oracle is not None and problem.n_assignments <= 50_000 else None
        for method in METHODS:
            result = _solve_or_none(problem, method=method)
            assert (oracle is None) == (result is None), f"{method} seed {seed}: feasibility disagrees"
            if oracle is None:
                continue
            assert result.optimal and result.status == "optimal" and result.gap == 0.0
            assert result.cost == pytest.approx(oracle.cost, abs=1e-9), f"{method} seed {seed}"
            assert result.lower_bound == pytest.approx(result.cost, abs=1e-9)
            idx = problem.indices_of(result.grades)
            assert problem.min_probability(idx) >= problem.target
            if optima is not None:
                assert result.grades in optima, f"{method} seed {seed}"
            # The search did more than check its first point: cuts, or boxes branched.
            if method in ("lattice", "tangent"):
                n_cut[method] += result.nodes > 0
            elif method == "tangent-lp":
                n_cut[method] += result.nodes > 1
            else:
                n_cut[method] += result.cuts.get("no_good", 0) > 0
    assert largest >= 10**6
    assert n_infeasible >= 15
    assert min(n_cut.values()) >= 40, n_cut


@pytest.mark.parametrize("method", METHODS)
def test_grouped_instances_equal_brute_force(method: str) -> None:
    checked = 0
    for seed in range(30):
        base = random_problem(4000 + seed, n_constraints=(2, 4), monotone_costs=bool(seed % 2))
        grouped = dataclasses.replace(base, groups=tuple(i // 2 for i in range(base.n_constraints)))
        ref = brute_force(grouped)
        got = _solve_or_none(grouped, method=method)
        assert (ref is None) == (got is None)
        if ref is not None:
            checked += 1
            assert got.cost == pytest.approx(ref.cost, abs=1e-9)
            assert grouped.min_probability(grouped.indices_of(got.grades)) >= grouped.target
    assert checked >= 15


def _costs_times(problem: AllocationProblem, factor: float) -> AllocationProblem:
    return dataclasses.replace(problem, costs=tuple(c * factor for c in problem.costs))


def _small_with_optima(seeds: int, most: int):
    """``(seed, problem, all optima, least cost)`` of the feasible ``_sized`` instances of at most ``most`` assignments."""
    for seed in range(seeds):
        problem = _sized(seed)
        optima = all_optima(problem) if problem.n_assignments <= most else []
        if optima:
            yield seed, problem, optima, float(problem.cost(problem.indices_of(optima[0])))


@pytest.mark.parametrize("method", METHODS + ("auto", "cvxpy"))
def test_optima_do_not_depend_on_the_costs_unit(method: str) -> None:
    # Scaling every cost by one positive factor keeps the optimum. Costs far below 1
    # (a total of 1e-9) once met absolute tolerances made for costs near 1: the masters
    # claimed optima up to 3.3 times the least cost. HiGHS takes a cost of 1e20 for infinite.
    checked = 0
    for seed, problem, optima, least in _small_with_optima(40, 50_000):
        for factor in (1e-14, 1e-10, 1e-6, 1e6, 1e22):
            scaled = _costs_times(problem, factor)
            assert brute_force(scaled).grades in optima, f"brute force, seed {seed} × {factor:g}"
            res = _solve(scaled, method=method)
            assert res.optimal and res.gap == 0.0, f"seed {seed} × {factor:g}"
            assert res.grades in optima, f"seed {seed} × {factor:g}"
            assert res.cost == pytest.approx(least * factor, rel=1e-9)
            assert res.lower_bound == pytest.approx(res.cost, rel=1e-9)
            checked += 1
    assert checked >= 100


def _with_priced_grade(problem: AllocationProblem, price: float, unit: float = 1.0) -> AllocationProblem:
    """``problem`` with its costs times ``unit`` and one more component that governs nothing:
    its tight grade costs ``price`` and is never needed, its loose grade costs 0."""
    return dataclasses.replace(
        problem, components=problem.components + ("priced",), grades=problem.grades + ((1, 2),),
        variances=problem.variances + (np.zeros((2, problem.n_parameters)),),
        costs=tuple(c * unit for c in problem.costs) + (np.array([price, 0.0]),))


@pytest.mark.parametrize("method", METHODS + ("auto", "cvxpy"))
def test_a_grade_priced_out_of_reach_does_not_set_the_costs_scale(method: str) -> None:
    # A grade that no optimum can use, priced high (a way of marking it unavailable), may
    # not decide the scale the solvers see: scaled down by it the costs that matter met
    # the tolerances near zero; scaled by nothing, 1e20 is HiGHS's infinity. Nor may it
    # hide costs of 1e-10 from being scaled up.
    checked = 0
    for seed, problem, optima, least in _small_with_optima(20, 20_000):
        for price, unit in ((1e12, 1.0), (1e19, 1.0), (1e25, 1.0), (1.0, 1e-10)):
            res = _solve(_with_priced_grade(problem, price, unit), method=method)
            grades = dict(res.grades)
            assert grades.pop("priced") == 2 and grades in optima, f"seed {seed}, price {price:g}, unit {unit:g}"
            assert res.optimal and res.cost == pytest.approx(least * unit, rel=1e-9)
            checked += 1
    assert checked >= 40


def _with_offsets(problem: AllocationProblem, offset: float) -> AllocationProblem:
    """``problem`` with ``offset`` times (1, 2, 3, …) added to every grade of its components."""
    return dataclasses.replace(problem, costs=tuple(c + offset * (j + 1) for j, c in enumerate(problem.costs)))


@pytest.mark.parametrize("method", METHODS + ("auto", "cvxpy"))
def test_a_large_cost_per_component_does_not_hide_the_premiums(method: str) -> None:
    # A fixed cost per component (the part itself) changes no optimum. The closing margins
    # are relative to the total: with 1e8 on every component and premiums of ~1–10 a box
    # closed 0.49 short of the least cost; with 1e12 the margins, and brute force's ties,
    # outgrow the premiums.
    checked = 0
    for seed, problem, optima, least in _small_with_optima(30, 20_000):
        for offset in (1e8, 1e12):
            shifted = _with_offsets(problem, offset)
            assert brute_force(shifted).grades in optima, f"brute force, seed {seed}, offset {offset:g}"
            res = _solve(shifted, method=method)
            assert res.optimal and res.grades in optima, f"seed {seed}, offset {offset:g}"
            assert res.cost == float(shifted.cost(shifted.indices_of(res.grades)))
            assert res.lower_bound == res.cost and res.gap == 0.0
            checked += 1
    assert checked >= 30


def _with_credit(problem: AllocationProblem, credit: float) -> AllocationProblem:
    """Component 0 gets one more, looser grade that never passes (variance ×1e8), costing ``credit``."""
    grades, var, costs = list(problem.grades), list(problem.variances), list(problem.costs)
    grades[0] = grades[0] + (grades[0][-1] + 1,)
    var[0] = np.vstack([var[0], var[0][-1:] * 1e8 + 1e-6 * (var[0][-1:] > 0)])
    costs[0] = np.append(costs[0], credit)
    return dataclasses.replace(problem, grades=tuple(grades), variances=tuple(var), costs=tuple(costs))


@pytest.mark.parametrize("method", ("auto", "highspy", "lattice", "tangent"))
def test_fixed_costs_credits_and_priced_grades_together_keep_the_optimum(method: str) -> None:
    # A fixed cost beside a grade priced out of reach (whose spread hid the fixed cost);
    # premiums of 1e-10 beside 1e12 on one component (below the rounding of the totals); a
    # credit of -1e12 or -1e20 on a grade that never passes (which makes every passing
    # assignment's cost above the cheapest grades large, or swallows premiums of 1e-10).
    # Each keeps the optimum of its premiums (costs less each component's cheapest, exact
    # in floats), brute force's too.
    checked = 0
    # (The credit's grade never passes: the optima are the problem's own.)
    for seed, problem, plain, _ in _small_with_optima(30, 20_000):
        variants = [_with_offsets(_with_priced_grade(problem, 1e15), 1e12),
                    dataclasses.replace(problem, costs=tuple(
                        c * 1e-10 + (1e12 if j == 0 else 0.0) for j, c in enumerate(problem.costs)))]
        credited = [_with_credit(problem, -1e12), _with_credit(problem, -1e20),
                    _with_credit(_costs_times(problem, 1e-10), -1e12)]
        if not credited[0].meets_target(credited[0].loosest()):
            variants += credited
        for k, variant in enumerate(variants):
            optima = plain if k >= 2 else all_optima(
                dataclasses.replace(variant, costs=tuple(c - c.min() for c in variant.costs)))
            for res in (brute_force(variant), _solve(variant, method=method)):
                assert res.optimal and res.grades in optima, f"seed {seed}, variant {k}, {res.solver}"
            checked += 1
    assert checked >= 100


def _cancelling(problem: AllocationProblem, fixed: float, unit: float = 1.0) -> AllocationProblem:
    """Costs times ``unit`` plus ``+fixed`` and ``-fixed`` on alternate components (an odd one out gets 0)."""
    signs = [(-1.0) ** j for j in range(problem.n_components)]
    if len(signs) % 2:
        signs[-1] = 0.0
    return dataclasses.replace(problem, costs=tuple(c * unit + s * fixed for c, s in zip(problem.costs, signs)))


@pytest.mark.parametrize("method", ("auto", "highspy", "lattice", "tangent", "cvxpy"))
def test_fixed_costs_that_cancel_or_sit_below_the_totals_keep_the_optimum(method: str) -> None:
    # Fixed costs of +1e15 and -1e15 cancel in the cheapest total but not in the solvers'
    # coefficients (HiGHS returned 20.0 for 14.5); 1e4 per component beside premiums of
    # 1e-5 and a grade priced 1e3 hid below 2^20 and inside the spread (the tangent search
    # claimed optima 3.75e-5 dear). Each keeps the optimum of its premiums.
    checked = 0
    for seed, problem, _, _ in _small_with_optima(60, 20_000):
        half = dataclasses.replace(problem, costs=tuple(np.round(2.0 * c) / 2.0 for c in problem.costs))
        variants = [_cancelling(half, 1e15), _cancelling(problem, 1e12, 1e-3),
                    _with_offsets(_with_priced_grade(problem, 1e3, 1e-5), 1e4)]
        for k, variant in enumerate(variants):
            optima = all_optima(dataclasses.replace(variant, costs=tuple(c - c.min() for c in variant.costs)))
            res = _solve(variant, method=method)
            assert res.optimal and res.grades in optima, f"seed {seed}, variant {k}, {res.solver}"
            assert res.lower_bound <= res.cost
            checked += 1
    assert checked >= 100


@pytest.mark.parametrize("method", POOL_METHODS)
def test_a_proven_optimum_reports_its_cost_as_the_lower_bound(method: str) -> None:
    # Closed within the margin, the master's bound had read 13.49999999999993 beside a cost
    # of 13.5 and a gap of 0 (half-integer costs, many ties).
    checked = 0
    for seed in range(100, 115):
        problem = _sized(seed)
        problem = dataclasses.replace(problem, costs=tuple(np.round(2.0 * c) / 2.0 for c in problem.costs))
        res = _solve_or_none(problem, method=method)
        if res is not None:
            assert res.optimal and res.lower_bound == res.cost and res.gap == 0.0, f"seed {seed}"
            checked += 1
    assert checked >= 10


def test_usable_floors_are_the_least_costs_passing_assignments_use() -> None:
    checked = 0
    for seed, problem, _, _ in _small_with_optima(30, 20_000):
        problem = _with_credit(problem, -1e12)
        idx = np.concatenate(list(enumerate_assignments(problem)))
        passing = idx[problem.meets_target(idx)]
        least = [float(problem.costs[j][passing[:, j]].min()) for j in range(problem.n_components)]
        assert problem.usable_floors().tolist() == least, f"seed {seed}"
        checked += 1
    assert checked >= 15


def test_time_limited_bounds_stay_below_the_optimum_under_a_fixed_cost(monkeypatch: pytest.MonkeyPatch) -> None:
    # The bound of costs measured from the cheapest grades, mapped back by adding the
    # fixed costs, may not round above the optimum's own cost.
    monkeypatch.setattr(branching, "_REPORT_EVERY", 0.0)
    monkeypatch.setattr(lattice, "_REPORT_EVERY", 0.0)
    checked = 0
    for seed, problem, optima, least in _small_with_optima(60, 20_000):
        shifted = _with_offsets(problem, 1e12)
        optimum = float(shifted.cost(shifted.indices_of(optima[0])))
        for method in ("highspy", "lattice", "tangent"):
            seen: list[dict] = []
            res = _solve(shifted, method=method, time_limit=0.001, progress=seen.append)
            assert res.lower_bound <= optimum <= res.cost, f"seed {seed}, {method}"
            assert all(s["lower_bound"] <= optimum for s in seen if "lower_bound" in s), f"seed {seed}, {method}"
            assert all(s["upper_bound"] >= optimum for s in seen if "upper_bound" in s), f"seed {seed}, {method}"
            checked += 1
    assert checked >= 60


def test_brute_force_ties_follow_the_costs_compared() -> None:
    # Costs 0.4 apart are no tie however dear a grade that is never chosen.
    base = AllocationProblem(
        parameters=("p0", "p1"), components=("c1", "c2"), grades=((1, 2), (1, 2)),
        variances=(np.array([[0.01, 0.0], [0.02, 0.0]]), np.array([[0.0, 0.01], [0.0, 1.0]])),
        costs=(np.array([1.0, 0.6]), np.array([0.4, 0.0])), fixed_variance=np.zeros(2),
        jacobians=np.array([[[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]]), constraint_names=("s0",), radius=0.5,
        target=0.5)
    assert base.meets_target(np.array([1, 0])) and not base.meets_target(np.array([1, 1]))
    for price in (1.0, 1e12, 1e15):
        problem = _with_priced_grade(base, price)
        assert brute_force(problem).cost == pytest.approx(1.0, abs=1e-12), price
        assert all_optima(problem) == [{"c1": 2, "c2": 1, "priced": 2}]


def _one_axis(tight: float, loose: float, target: float) -> AllocationProblem:
    return AllocationProblem(
        parameters=("p0",), components=("c0",), grades=((1, 2),), variances=(np.array([[tight], [loose]]),),
        costs=(np.array([2.0, 1.0]),), fixed_variance=np.zeros(1), jacobians=np.array([[[1.0], [0.0], [0.0]]]),
        constraint_names=("s0",), radius=1.0, target=target)


def _three_axes(loose: float, target: float) -> AllocationProblem:
    # Each loose axis multiplies P by about 1/√loose: the target decides how many may be loose.
    return AllocationProblem(
        parameters=("p0", "p1", "p2"), components=("a", "b", "c"), grades=((1, 2),) * 3,
        variances=tuple(np.outer([1.0, loose], np.eye(3)[k]) for k in range(3)),
        costs=(np.array([2.0, 1.0]), np.array([3.0, 1.0]), np.array([5.0, 1.0])), fixed_variance=np.zeros(3),
        jacobians=np.eye(3)[None], constraint_names=("s0",), radius=1.0, target=target)


@pytest.mark.filterwarnings("error::RuntimeWarning")
@pytest.mark.parametrize("method", METHODS + ("auto", "cvxpy"))
def test_targets_at_the_ends_of_the_range_agree_with_brute_force(method: str) -> None:
    cases = [
        # A hair from 1, where P is known to a few ulps: the looser grade passes by 1.3e-15
        # (the cvxpy route's cut at the exact target removed it); here the tighter grade
        # passes by 2.2e-15 (the cvxpy route's master came out infeasible).
        _one_axis(0.10**2, 0.15**2, 1 - 2.6165e-11),
        _one_axis(0.13**2, 1.0, 1 - 1.2e-14),
        # Tiny targets: the loosest grades fail, so the searches run (their bounds overflowed
        # or divided by zero below 1e-78 and 1e-162) ...
        _three_axes(1e80, 1e-100), _three_axes(1e150, 1e-200), _three_axes(1e170, 1e-250), _three_axes(1e40, 1e-40),
        # ... or pass, and every assignment does.
        _three_axes(1e80, 1e-130),
    ]
    for k, problem in enumerate(cases):
        oracle = brute_force(problem)
        res = _solve(problem, method=method)
        assert res.optimal and res.grades == oracle.grades and res.cost == oracle.cost, f"case {k}"
        assert problem.meets_target(problem.indices_of(res.grades))


def test_when_the_loosest_grades_pass_the_cheapest_grades_are_returned_without_a_search() -> None:
    for seed in range(20):
        base = random_problem(600 + seed, n_components=(3, 5), n_grades=(3, 5), infeasible_fraction=0.0)
        problem = base.with_target(0.5 * float(base.min_probability(base.loosest())))
        for method in METHODS:
            res = _solve(problem, method=method)
            assert res.grades in all_optima(problem), f"{method} seed {seed}"
            assert res.optimal and res.iterations == 0 and res.nodes == 0
            assert res.cost == pytest.approx(sum(float(c.min()) for c in problem.costs), abs=1e-12)


@pytest.mark.parametrize("method", ("tangent", "lattice", "highspy"))
def test_tiny_costs_time_limited_bracket_and_progress_in_the_problems_unit(
        method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    # Every box reports, so that short searches report too.
    monkeypatch.setattr(branching, "_REPORT_EVERY", 0.0)
    monkeypatch.setattr(lattice, "_REPORT_EVERY", 0.0)
    seen: list[dict] = []
    for seed in (2, 3):
        problem = _costs_times(_hard(seed), 1e-10)
        oracle = brute_force(problem)
        res = _solve(problem, method=method, time_limit=0.001, progress=seen.append)
        assert problem.min_probability(problem.indices_of(res.grades)) >= problem.target
        assert res.cost == pytest.approx(float(problem.cost(problem.indices_of(res.grades))), rel=1e-12)
        assert res.lower_bound <= oracle.cost * (1 + 1e-9) <= res.cost * (1 + 2e-9), f"seed {seed}"
        full = _solve(problem, method=method, progress=seen.append)
        assert full.optimal and full.cost == pytest.approx(oracle.cost, rel=1e-9)
    # Bounds reported along the way are in the problem's unit: costs near 1e-9, not near 1.
    bounds = [s[k] for s in seen for k in ("lower_bound", "upper_bound") if math.isfinite(s.get(k, math.nan))]
    assert bounds and max(abs(b) for b in bounds) < 1e-6


def _hard(seed: int) -> AllocationProblem:
    # Low targets need the most master solves (the feasible set is far from convex there).
    return random_problem(seed, n_parameters=(12, 16), n_components=6, n_grades=(5, 6), n_constraints=3,
                          monotone_costs=True, infeasible_fraction=0.0, target=0.3)


@pytest.mark.parametrize("method", METHODS)
def test_time_limited_runs_bracket_the_optimum(method: str) -> None:
    stopped = 0
    # Two limits: at 1 ms every method stops whatever the machine's speed; at 20 ms some finish.
    oracles = {seed: brute_force(_hard(seed)) for seed in (2, 3, 4, 5, 7)}
    for seed, limit in itertools.product(oracles, (0.02, 0.001)):
        problem = _hard(seed)
        oracle = oracles[seed]
        res = _solve(problem, method=method, time_limit=limit)
        # The incumbent is always a passing assignment; the bound is below the optimum.
        assert problem.min_probability(problem.indices_of(res.grades)) >= problem.target
        assert res.lower_bound <= oracle.cost + 1e-9 <= res.cost + 2e-9, f"seed {seed}"
        if res.optimal:
            assert res.cost == pytest.approx(oracle.cost, abs=1e-9)
        else:
            stopped += 1
            assert res.status == "time_limit"
            assert res.gap == pytest.approx((res.cost - res.lower_bound) / abs(res.cost))
            assert res.gap >= 0.0
    assert stopped >= 1, "the limit must actually stop some searches"


@pytest.mark.parametrize("method", ("highspy", "lattice", "tangent", "tangent-lp"))
def test_new_search_and_cvxpy_route_agree(method: str) -> None:
    both = 0
    for seed in range(40):
        problem = random_problem(7000 + seed, n_parameters=(5, 12), n_components=(3, 6), n_grades=(3, 7),
                                 n_constraints=(1, 4), monotone_costs=bool(seed % 2), infeasible_fraction=0.15)
        new = _solve_or_none(problem, method=method, time_limit=20.0)
        try:
            old = _solve_or_none(problem, method="cvxpy", time_limit=20.0)
        except SolverError:
            continue  # the reference route did not finish; nothing to compare
        assert (new is None) == (old is None), f"seed {seed}"
        if new is not None:
            both += 1
            assert new.optimal
            assert new.cost == pytest.approx(old.cost, rel=1e-9, abs=1e-9), f"seed {seed}"
    assert both >= 25


def _boundary_scales(d: np.ndarray, target: float, radius: float, steps: int) -> np.ndarray:
    """Per eigenvalue direction ``d`` (rows), the largest passing scale, by bisection."""
    lo = np.zeros(len(d))
    hi = np.full(len(d), necessary_variance_bound(target, radius)) / d[:, 0] * 1.001
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        cov = np.zeros((len(d), 3, 3))
        cov[:, [0, 1, 2], [0, 1, 2]] = mid[:, None] * d
        ok = ball_probability(cov, radius) >= target
        lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
    return lo


def test_hull_bounds_hold_for_random_covariances_and_are_tight() -> None:
    rng = np.random.default_rng(5)
    for target in (0.05, 0.3, 0.667, 0.9, 0.99):
        weights, h = hull.weight_bounds(target, 2.0)
        # Eigenvalue vectors on the boundary: scale random directions until P = target.
        d = rng.dirichlet([0.3, 0.3, 0.3], size=400)
        d = -np.sort(-d, axis=1)
        lam = _boundary_scales(d, target, 2.0, 60)[:, None] * d
        # Random rotations do not matter (P depends on the eigenvalues only): every
        # passing covariance is below every bound.
        assert np.all(lam @ weights.T <= h[None, :] * (1 + 1e-12))
        # Tight: the one-direction weight within 3 % of its closed form.
        k = int(np.argmin(np.abs(weights - [1.0, 0.0, 0.0]).sum(axis=1)))
        c_nec = necessary_variance_bound(target, 2.0)
        assert c_nec <= h[k] <= 1.03 * c_nec
        # The trace bound sits between the isotropic and the rank-one boundary points.
        kt = int(np.argmin(np.abs(weights - 1.0).sum(axis=1)))
        assert h[kt] >= max(c_nec, 3 * sufficient_variance_bound(target, 2.0))


def test_shipped_hull_bounds_are_the_computed_ones_and_hold_between_grid_targets() -> None:
    shipped = hull._shipped()
    assert sorted(shipped) == list(range(10, 1000))
    rng = np.random.default_rng(8)
    # Some rows recomputed (the table's own routine, a few ulps of freedom for the platform).
    for k in (10, 11, 333, 667, 999, *rng.integers(10, 1000, size=3)):
        assert np.allclose(shipped[int(k)], hull._table(k / 1000), rtol=1e-6, atol=0), k
    # Every row, used for any target in its step, holds at boundary points of that target.
    targets = np.concatenate([[0.0105, 0.6675, 0.9995], rng.uniform(0.01, 1.0, size=20)])
    d = -np.sort(-rng.dirichlet([0.3, 0.3, 0.3], size=150), axis=1)
    for target in targets:
        weights, h = hull.grid_weight_bounds(float(target), 1.0)
        assert hull.grid_target(float(target)) <= target < hull.grid_target(float(target)) + hull.GRID + 1e-12
        lam = _boundary_scales(d, float(target), 1.0, 50)[:, None] * d
        assert np.all(lam @ weights.T <= h[None, :] * (1 + 1e-12)), target
    # Below the grid the bound is computed at the target itself.
    assert np.array_equal(hull.grid_weight_bounds(0.004, 2.0)[1], hull.weight_bounds(0.004, 2.0)[1])


@pytest.mark.parametrize("method", POOL_METHODS)
def test_search_cuts_never_remove_a_feasible_assignment(method: str) -> None:
    planes = 0
    for seed in range(12):
        problem = random_problem(3000 + seed, monotone_costs=True, infeasible_fraction=0.0)
        pool = search.SearchPool()
        solve(problem, method=method, pool=pool)
        grids = np.stack(np.meshgrid(*[np.arange(g) for g in problem.n_grades], indexing="ij"), -1)
        every = grids.reshape(-1, problem.n_components)
        feasible = every[problem.min_probability(every) >= problem.target]
        for point, value, _ in pool.no_goods:
            assert value < problem.target
            assert not np.any(np.all(feasible >= point, axis=1))
        rows = search._HullRows(problem)
        for i, name in enumerate(problem.constraint_names):
            for w, basis in pool.hull.get(name, []):
                row = rows.row(i, w, basis)
                flat = feasible + problem.offsets[None, :-1]
                assert np.all(row[flat].sum(axis=1) <= 1.0 + 1e-9)
        # A tangent plane holds at every target: finished at the solve's target and at
        # a lower one, its row keeps every assignment that passes there.
        planes += len(pool.tangents)
        for t in (problem.target, 0.5 * problem.target):
            at = problem.with_target(t)
            ok = every[at.min_probability(every) >= t] + problem.offsets[None, :-1]
            tc = TangentCuts(at)
            for plane in pool.planes_for([frozenset(problem.constraint_names)]):
                a, b = tc.finish(plane)
                assert np.all(a[ok].sum(axis=1) <= b)
    assert planes > 0


@pytest.mark.parametrize("method", ["highspy", "cvxpy"])
def test_a_pool_refuses_another_radius(method: str) -> None:
    """Its cuts hold at one radius: at a larger one they would cut off passing assignments."""
    problem = random_problem(5, n_components=4, n_grades=(3, 5), monotone_costs=True, infeasible_fraction=0.0)
    pool = search.SearchPool() if method == "highspy" else CutPool()
    solve(problem, method=method, pool=pool)
    wider = dataclasses.replace(problem, radius=1.15 * problem.radius)
    with pytest.raises(SolverError, match="radius"):
        solve(wider, method=method, pool=pool)
    # The same radius at another target is what a pool is for.
    again = problem.with_target(0.9 * problem.target)
    assert solve(again, method=method, pool=pool).cost == pytest.approx(brute_force(again).cost, abs=1e-9)


def test_pooled_tangent_planes_follow_the_groups() -> None:
    """A plane of a joint group is not reused where its constraints are apart; the rest hold."""
    base = random_problem(34, n_parameters=(8, 10), n_components=4, n_grades=(3, 5), n_constraints=3,
                          monotone_costs=True, infeasible_fraction=0.0)
    joint = dataclasses.replace(base, groups=(0, 0, 1))
    joint = joint.with_target(0.6 * float(joint.min_probability(joint.tightest())))
    pool = search.SearchPool()
    got = solve(joint, method="highspy", pool=pool)
    assert got.cost == pytest.approx(brute_force(joint).cost, abs=1e-9)
    names = base.constraint_names
    kinds = {held for _, held in pool.tangents}
    assert frozenset(names[:2]) in kinds
    apart = [frozenset([n]) for n in names]
    kept = pool.planes_for(apart)
    assert len(kept) == sum(held <= frozenset(names[2:]) for _, held in pool.tangents) < len(pool.tangents)
    # Where every constraint is one group, every plane holds, at this target and the base's.
    grids = np.stack(np.meshgrid(*[np.arange(g) for g in base.n_grades], indexing="ij"), -1)
    every = grids.reshape(-1, base.n_components)
    one = dataclasses.replace(base, groups=(0, 0, 0)).with_target(0.5 * joint.target)
    for problem in (one, base.with_target(joint.target)):
        groups = [frozenset(names)] if problem is one else apart
        planes = pool.planes_for(groups)
        assert planes
        ok = every[problem.min_probability(every) >= problem.target] + problem.offsets[None, :-1]
        tc = TangentCuts(problem)
        for plane in planes:
            a, b = tc.finish(plane)
            assert np.all(a[ok].sum(axis=1) <= b)
    # Solved again with the held planes, the least costs stay brute force's.
    for problem in (one, base.with_target(joint.target)):
        assert solve(problem, method="highspy", pool=pool).cost == pytest.approx(brute_force(problem).cost,
                                                                                 abs=1e-9)


def test_pool_carries_over_targets_and_added_constraints() -> None:
    base = random_problem(21, n_parameters=(8, 10), n_components=5, n_grades=(4, 6), n_constraints=3,
                          monotone_costs=True, infeasible_fraction=0.0)
    pool = search.SearchPool()
    p_max = float(base.min_probability(base.tightest()))
    for t in np.linspace(0.2 * p_max, 0.95 * p_max, 5):
        problem = base.with_target(float(t))
        got = solve(problem, method="highspy", pool=pool)
        assert got.cost == pytest.approx(brute_force(problem).cost, abs=1e-9)
    assert pool.no_goods
    # A problem with one more constraint reuses the no-goods of the smaller one.
    sub = dataclasses.replace(base, jacobians=base.jacobians[:2], constraint_names=base.constraint_names[:2])
    pool = search.SearchPool()
    solve(sub, method="highspy", pool=pool)
    held = len(pool.no_goods)
    res = solve(base, method="highspy", pool=pool)
    assert res.cuts["no_good"] >= min(held, 1)
    assert res.cost == pytest.approx(brute_force(base).cost, abs=1e-9)


def test_progress_is_called_and_result_json_has_the_certificate() -> None:
    states = []
    problem = random_problem(30, n_components=4, n_grades=(4, 6), monotone_costs=True, infeasible_fraction=0.0)
    res = solve(problem, method="highspy", progress=states.append)
    assert states and states[-1]["master_solves"] == res.iterations
    assert all(s["lower_bound"] <= s["upper_bound"] + 1e-9 for s in states)
    back = json.loads(json.dumps(res.to_dict()))
    assert back["lower_bound"] == pytest.approx(back["cost"]) and back["gap"] == 0.0 and back["optimal"]
    assert back["search"]["master_solves"] == res.iterations


def test_cli_allocate_json_reports_bound_gap_and_search(capsys: pytest.CaptureFixture) -> None:
    from allocator.cli import main

    assert main(["allocate", "shoe_last", "--target", "0.6", "--samples", "0", "--json"]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert data["optimal"] is True
    assert data["lower_bound"] == pytest.approx(data["cost"])
    assert data["gap"] == 0.0
    assert set(data["search"]) == {"master_solves", "nodes", "cuts"}


@pytest.mark.parametrize("method", ("tangent", "highspy", "lattice"))
def test_a_fresh_process_prints_nothing_and_needs_no_cvxpy(method: str) -> None:
    # The first Highs object of a process prints a banner on file descriptor 1, which only
    # a separate process shows; the highspy searches must not pay for importing cvxpy.
    script = (
        "import json, sys\n"
        "from allocator.allocation.exact import solve\n"
        "from allocator.allocation.synthetic import random_problem\n"
        "p = random_problem(3, n_components=6, n_grades=(4, 6), n_constraints=3, monotone_costs=True,\n"
        "                   infeasible_fraction=0.0)\n"
        f"r = solve(p, method={method!r})\n"
        "print(json.dumps({'optimal': r.optimal, 'cvxpy': 'cvxpy' in sys.modules}))\n"
    )
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout) == {"optimal": True, "cvxpy": False}


def test_unknown_method_is_one_clear_error() -> None:
    with pytest.raises(SolverError, match="method = 'simplex'; allowed: 'auto', 'highspy', 'solutions', 'lattice', 'tangent', 'cvxpy'"):
        solve(random_problem(1, infeasible_fraction=0.0), method="simplex")




def test_solutions_mode_sees_the_integer_points_highs_stores() -> None:
    # The solutions route rests on kCallbackMipSolution reporting the points HiGHS stores:
    # each must be an assignment meeting every row of the master, the optimum among them.
    problem = _hard(2)
    master = search._Master(problem)
    seen: list[np.ndarray] = []
    master.watch(seen.append)
    no_goods = [np.full(problem.n_components, 1), np.array([2, 0, 3, 1, 0, 2])[:problem.n_components]]
    for point in no_goods:
        master.add_no_good(np.minimum(point, np.array(problem.n_grades) - 1))
    state, cand, bound = master.solve(10.0)
    assert state == "optimal" and seen
    assert any(np.array_equal(point, cand) for point in seen)
    assert bound == pytest.approx(problem.cost(cand))
    for point in seen:
        assert all(0 <= k < n for k, n in zip(point, problem.n_grades))
        for ng in no_goods:
            ng = np.minimum(ng, np.array(problem.n_grades) - 1)
            assert np.any(point < ng), "a reported point violates a no-good row"
