"""Cost–probability front and best probability within a budget, against enumeration."""

from __future__ import annotations

import dataclasses
import itertools
import json

import numpy as np
import pytest

from allocator.allocation.pareto import best_probability_within_budget, pareto_front
from allocator.allocation.problem import AllocationProblem
from allocator.allocation.synthetic import random_problem
from allocator.errors import InfeasibleError
from allocator.prob import ball_probability


def _enumerate(problem: AllocationProblem) -> tuple[np.ndarray, np.ndarray]:
    """Cost and smallest probability of every assignment, computed directly."""
    costs, pmins = [], []
    for idx in itertools.product(*[range(g) for g in problem.n_grades]):
        v = problem.fixed_variance + sum(problem.variances[j][k] for j, k in enumerate(idx))
        cov = np.stack([J @ np.diag(v) @ J.T for J in problem.jacobians])
        costs.append(sum(problem.costs[j][k] for j, k in enumerate(idx)))
        pmins.append(ball_probability(cov, problem.radius).min())
    return np.array(costs), np.array(pmins)


def test_pareto_front_equals_enumeration() -> None:
    for seed in range(4):
        problem = random_problem(seed, n_components=3, n_grades=4, monotone_costs=True)
        cost, pmin = _enumerate(problem)
        targets = np.linspace(0.02, 0.9999, 12)
        front = pareto_front(problem, targets)
        assert [pt.target for pt in front] == sorted(targets)
        for pt in front:
            ok = pmin >= pt.target
            if not ok.any():
                assert not pt.feasible and pt.result is None
                assert pt.best_probability == pytest.approx(pmin.max(), abs=1e-12)
                continue
            assert pt.feasible
            assert pt.cost == pytest.approx(cost[ok].min(), abs=1e-9)
            assert pt.result.probability >= pt.target
        costs = [pt.cost for pt in front if pt.feasible]
        assert all(b >= a - 1e-12 for a, b in zip(costs, costs[1:]))  # a staircase
        json.dumps([pt.to_dict() for pt in front])


@pytest.mark.parametrize("unit", [1.0, 1e-12])
def test_best_probability_within_budget_equals_enumeration(unit: float) -> None:
    # The answer must not depend on the unit of the costs, however small.
    for seed in range(3):
        base = random_problem(50 + seed, n_components=3, n_grades=4, monotone_costs=True)
        problem = dataclasses.replace(base, costs=tuple(c * unit for c in base.costs))
        cost, pmin = _enumerate(problem)
        for q in (0.15, 0.6, 0.95):
            budget = float(np.quantile(cost, q))
            best = best_probability_within_budget(problem, budget)
            assert best.certified
            assert best.result.cost <= budget * (1 + 1e-12)
            assert best.probability == pytest.approx(pmin[cost <= budget].max(), abs=1e-12)
            assert json.loads(json.dumps(best.to_dict()))["budget"] == budget


def test_a_fixed_cost_per_component_neither_stretches_nor_narrows_the_budget() -> None:
    # 1e12 on each component: a fit within 1e-12 of the total (3 cost units) had let an
    # assignment 0.74 over the budget through. The premiums are exact (integers and halves).
    checked = 0
    for seed in range(330, 345):
        base = random_problem(seed, n_components=3, n_grades=(2, 4), n_constraints=1)
        base = dataclasses.replace(base, costs=tuple(np.round(2.0 * c) / 2.0 for c in base.costs))
        fixed = dataclasses.replace(base, costs=tuple(c + 1e12 * (j + 1) for j, c in enumerate(base.costs)))
        cost, pmin = _enumerate(base)
        for q in (0.2, 0.5, 0.8):
            budget = float(np.quantile(cost, q))
            best = best_probability_within_budget(fixed, budget + 6e12)
            assert best.result.cost <= budget + 6e12, f"seed {seed}"
            assert best.probability == pytest.approx(pmin[cost <= budget].max(), abs=1e-12), f"seed {seed}"
            checked += 1
    assert checked >= 30


def test_budget_search_where_the_loosest_probability_is_below_1e_300() -> None:
    # Three axes at variance 1e200 when loose: P(loosest) ≈ 2.7e-301, below the 1e-300 the
    # first solve's target used to be raised to, which made the cheapest assignment
    # "over budget" and the search report that no assignment fits.
    problem = AllocationProblem(
        parameters=("p0", "p1", "p2"), components=("a", "b", "c"), grades=((1, 2),) * 3,
        variances=tuple(np.outer([1.0, 1e200], np.eye(3)[k]) for k in range(3)),
        costs=(np.array([2.0, 1.0]), np.array([3.0, 1.0]), np.array([5.0, 1.0])), fixed_variance=np.zeros(3),
        jacobians=np.eye(3)[None], constraint_names=("s0",), radius=1.0, target=0.5)
    loosest = float(problem.min_probability(problem.loosest()))
    assert 0.0 < loosest < 1e-300
    best = best_probability_within_budget(problem, 3.0)
    assert best.certified and best.result.cost == 3.0
    assert best.probability == pytest.approx(loosest, rel=1e-12)
    full = best_probability_within_budget(problem, 10.0)
    assert full.probability == pytest.approx(float(problem.min_probability(problem.tightest())), rel=1e-12)
    # Loose variances of 1e220: P(loosest) underflows to 0, and the cheapest grades meet a
    # target of 0 (the problem's own is ignored).
    gone = dataclasses.replace(problem, variances=tuple(np.outer([1.0, 1e220], np.eye(3)[k]) for k in range(3)))
    assert float(gone.min_probability(gone.loosest())) == 0.0
    cheap = best_probability_within_budget(gone, 3.0)
    assert cheap.result.cost == 3.0 and cheap.probability == 0.0 and cheap.result.target == 0.0


def test_a_budget_fits_to_the_rounding_of_the_costs_summed_not_of_the_dearest_grade() -> None:
    # A grade priced 1e6 that no optimum uses must not widen the fit to 1e-6: the cheapest
    # assignment at P ≥ 0.5 costs 1.4 − 5e-7, and 1.4 is over a budget of 1.3999996.
    problem = AllocationProblem(
        parameters=("p0", "p1", "p2"), components=("a", "b", "c"), grades=((1, 2),) * 3,
        variances=(np.array([[0.01, 0, 0], [0.0101, 0, 0]]), np.array([[0, 0.01, 0], [0, 0.0102, 0]]),
                   np.array([[0, 0, 0.01], [0, 0, 100.0]])),
        costs=(np.array([1e6, 0.0]), np.array([1.0, 1.0 - 5e-7]), np.array([0.4, 0.0])),
        fixed_variance=np.zeros(3), jacobians=np.eye(3)[None], constraint_names=("s0",), radius=0.5, target=0.5)
    cost, pmin = _enumerate(problem)
    for budget in (1.3999996, 1.4, 1.3999994):
        fits = cost <= budget
        if not fits.any():
            with pytest.raises(InfeasibleError):
                best_probability_within_budget(problem, budget)
            continue
        best = best_probability_within_budget(problem, budget)
        assert best.result.cost <= budget, budget
        assert best.probability == pytest.approx(pmin[fits].max(), abs=1e-12)


def test_budget_below_every_assignment_is_infeasible() -> None:
    problem = random_problem(9, monotone_costs=True)
    cost, _ = _enumerate(problem)
    with pytest.raises(InfeasibleError, match=f"least cost {cost.min():.6g}"):
        best_probability_within_budget(problem, cost.min() - 1.0)
