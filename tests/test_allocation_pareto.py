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


def test_budget_below_every_assignment_is_infeasible() -> None:
    problem = random_problem(9, monotone_costs=True)
    cost, _ = _enumerate(problem)
    with pytest.raises(InfeasibleError, match=f"least cost {cost.min():.6g}"):
        best_probability_within_budget(problem, cost.min() - 1.0)
