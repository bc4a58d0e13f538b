"""Convex relaxation: a valid lower bound, designs that meet the target, LP comparison."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.optimize import linprog

from allocator.allocation.bruteforce import brute_force
from allocator.allocation.problem import AllocationProblem
from allocator.allocation.relaxation import relax
from allocator.allocation.synthetic import random_problem
from allocator.prob import ball_probability, necessary_variance_bound


def _axis_lp_bound(problem: AllocationProblem) -> float:
    """LP relaxation with only the coordinate-axis necessary cuts (a weaker bound).

    Σ ⪯ c·I implies e_kᵀΣe_k ≤ c, so the LMI relaxation can only be tighter.
    """
    c_nec = necessary_variance_bound(problem.target, problem.radius)
    blocks = problem.flat_blocks
    n_vars = blocks.shape[1]
    rows, rhs = [], []
    for i in range(problem.n_constraints):
        for k in range(3):
            rows.append(blocks[i, :, k, k])
            rhs.append(c_nec - problem.fixed_blocks[i, k, k])
    eq = np.zeros((problem.n_components, n_vars))
    for j in range(problem.n_components):
        eq[j, problem.offsets[j]:problem.offsets[j + 1]] = 1.0
    res = linprog(problem.flat_costs, A_ub=np.array(rows), b_ub=np.array(rhs), A_eq=eq,
                  b_eq=np.ones(problem.n_components), bounds=(0, 1), method="highs")
    return float(res.fun) if res.status == 0 else np.inf


def test_lower_bound_never_exceeds_the_discrete_optimum() -> None:
    tight = 0
    for seed in range(40):
        problem = random_problem(seed, monotone_costs=True, infeasible_fraction=0.2)
        oracle = brute_force(problem)
        rel = relax(problem, refine=False)
        if oracle is None:
            # Infeasible necessary LMI must mean an infeasible discrete problem, never the reverse.
            continue
        assert rel.lower_bound <= oracle.cost + 1e-9, f"seed {seed}"
        assert np.isfinite(rel.lower_bound)
        # The LMI is at least as strong as the axis-cut LP.
        assert rel.lower_bound >= _axis_lp_bound(problem) - 1e-6 * max(1.0, abs(oracle.cost))
        tight += rel.lower_bound > _axis_lp_bound(problem) + 1e-6
    assert tight >= 5  # the LMI does more than the LP on a fair share of instances


def test_a_fixed_cost_per_component_moves_the_bound_by_that_cost() -> None:
    # A constant per component moves every cost on the simplex by the same amount. Measured
    # as totals, the solver's tolerances had taken a fifth off the bound at 1e8 per
    # component and left -14 450 for 3.96 at 1e12.
    import dataclasses

    checked = 0
    for seed in range(12):
        problem = random_problem(300 + seed, monotone_costs=True, infeasible_fraction=0.0)
        plain = relax(problem, refine=False)
        oracle = brute_force(problem)
        for offset in (1e8, 1e12):
            fixed = dataclasses.replace(problem, costs=tuple(c + offset * (j + 1) for j, c in enumerate(problem.costs)))
            rel = relax(fixed, refine=False)
            added = offset * problem.n_components * (problem.n_components + 1) / 2
            # Within the rounding of the costs (~1e-4 each at 1e12) and of their sums, which
            # the certified bound takes off.
            within = 1e-3 + 2.0 * float(fixed.summation_error(added))
            assert rel.lower_bound - added == pytest.approx(plain.lower_bound, abs=within), f"seed {seed}, {offset:g}"
            assert rel.necessary_cost - added == pytest.approx(plain.necessary_cost, abs=within), f"seed {seed}"
            assert rel.lower_bound <= float(fixed.cost(fixed.indices_of(oracle.grades))), f"seed {seed}"
            assert rel.lower_bound >= _axis_lp_bound(fixed) - 1e-6 * added, f"seed {seed}"
            checked += 1
    assert checked == 24


def test_a_grade_priced_out_of_reach_leaves_at_least_the_cheapest_grades() -> None:
    # That grade sets the solver's scale, and its tolerances had left a dual bound of
    # -13 640 where the components' cheapest grades sum to 13.05.
    import dataclasses
    import math

    for seed in range(12):
        problem = random_problem(500 + seed, monotone_costs=True, infeasible_fraction=0.0)
        costs = [c.copy() for c in problem.costs]
        costs[0][0] = 1e12
        priced = dataclasses.replace(problem, costs=tuple(costs))
        oracle = brute_force(priced)
        rel = relax(priced, refine=False)
        floors = math.fsum(float(c.min()) for c in priced.costs)
        assert floors - float(priced.summation_error(floors)) <= rel.lower_bound <= oracle.cost, f"seed {seed}"


def test_infinite_lower_bound_only_for_unreachable_targets() -> None:
    for seed in range(40):
        problem = random_problem(seed, monotone_costs=True, infeasible_fraction=0.5)
        rel = relax(problem, refine=False)
        if not np.isfinite(rel.lower_bound):
            assert brute_force(problem) is None, f"seed {seed}"


def test_certified_bound_is_close_to_the_primal_relaxation_optimum() -> None:
    for seed in range(15):
        problem = random_problem(200 + seed, monotone_costs=True, infeasible_fraction=0.0)
        rel = relax(problem, refine=False)
        assert rel.lower_bound <= rel.necessary_cost + 1e-12
        assert rel.lower_bound == pytest.approx(rel.necessary_cost, rel=1e-5, abs=1e-6)


def test_continuous_designs_meet_the_target_and_beat_the_discrete_cost() -> None:
    for seed in range(12):
        problem = random_problem(400 + seed, n_components=3, n_grades=4, monotone_costs=True,
                                 infeasible_fraction=0.0)
        oracle = brute_force(problem)
        rel = relax(problem, discrete=oracle)
        # Independent probability check of the reported variances.
        for design in (rel.sufficient_design, rel.continuous_design):
            if design is None:
                continue
            var = np.array([design.variances[name] for name in problem.parameters])
            cov = np.einsum("irk,k,isk->irs", problem.jacobians, var, problem.jacobians)
            p = ball_probability(cov, problem.radius)
            assert p.min() >= problem.target - 1e-12
            assert design.probability == pytest.approx(p.min(), abs=1e-12)
            for ws in design.weights.values():
                assert sum(ws.values()) == pytest.approx(1.0, abs=1e-9)
                assert min(ws.values()) >= 0.0
        assert rel.continuous_cost is not None
        assert rel.lower_bound <= rel.continuous_cost + 1e-9
        if rel.sufficient_cost is not None:
            assert rel.continuous_cost <= rel.sufficient_cost + 1e-9
        assert rel.cost_lost_to_discrete == pytest.approx(oracle.cost - rel.continuous_cost, abs=1e-12)
        assert rel.cost_lost_to_discrete >= -1e-9
        assert rel.gap_to_lower_bound >= -1e-9
        back = json.loads(json.dumps(rel.to_dict()))
        assert back["discrete_cost"] == pytest.approx(oracle.cost)
