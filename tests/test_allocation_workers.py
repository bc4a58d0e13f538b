"""The tangent branch and bound with helper processes.

Oracles: brute force on enumerable instances (infeasible targets included, through
``solve``), the one-process search on larger ones, and a known optimum for time-limited
runs. The rounds are synchronous, so two runs with the same workers give the same boxes.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from allocator.allocation import branching
from allocator.allocation.bruteforce import brute_force
from allocator.allocation.exact import solve
from allocator.allocation.synthetic import random_problem
from allocator.allocation.workers import can_fork
from allocator.errors import InfeasibleError, SolverError

pytestmark = pytest.mark.skipif(not can_fork(), reason="helper processes are forked")


def _cell(seed: int, components: int, constraints: int):
    return random_problem(seed, n_parameters=(2 * components, 3 * components), n_components=components,
                          n_grades=(6, 8), n_constraints=constraints, monotone_costs=True, infeasible_fraction=0.0)


def test_proven_results_with_helpers_equal_brute_force() -> None:
    branched = compared = infeasible = 0
    for seed in range(40):
        problem = random_problem(9700 + seed, n_parameters=(8, 14), n_components=(5, 7), n_grades=(3, 5),
                                 n_constraints=(1, 4), monotone_costs=bool(seed % 3))
        want = brute_force(problem)
        try:
            got = solve(problem, method="tangent", workers=3)
        except InfeasibleError:
            assert want is None
            infeasible += 1
            continue
        assert want is not None and got.optimal
        assert got.cost == pytest.approx(want.cost, rel=1e-12), f"seed {seed}"
        assert problem.min_probability(problem.indices_of(got.grades)) >= problem.target
        compared += 1
        branched += got.nodes >= 4  # enough boxes that the helpers took some
    assert compared >= 25 and branched >= 10 and infeasible >= 1


@pytest.mark.parametrize("seed", [3, 4, 13])
def test_helpers_give_the_one_process_optimum_and_the_same_run_twice(seed: int) -> None:
    problem = _cell(seed, 20, 6)
    alone = solve(problem, method="tangent")
    first = solve(problem, method="tangent", workers=2)
    second = solve(problem, method="tangent", workers=2)
    assert alone.optimal and first.optimal
    assert first.cost == pytest.approx(alone.cost, rel=1e-12)
    assert (first.grades, first.cost, first.nodes, first.iterations, first.cuts) == \
        (second.grades, second.cost, second.nodes, second.iterations, second.cuts)
    assert first.iterations > 0 and sum(first.cuts.values()) > 0


def test_time_limited_run_with_helpers_brackets_the_optimum() -> None:
    problem = _cell(14, 20, 6)
    optimum = solve(problem, method="tangent").cost  # proven in one process (~250 boxes)
    got = solve(problem, method="tangent", workers=2, time_limit=0.3)
    assert not got.optimal and got.status == "time_limit"
    assert got.lower_bound <= optimum * (1 + 1e-9) and optimum <= got.cost * (1 + 1e-9)
    assert got.gap == pytest.approx((got.cost - got.lower_bound) / got.cost)


def test_a_failing_helper_is_reported_in_one_line(monkeypatch) -> None:
    parent = os.getpid()
    expand = branching._Expander.expand

    def failing(self, *args, **kwargs):
        if os.getpid() != parent:
            raise FloatingPointError("injected")
        return expand(self, *args, **kwargs)

    monkeypatch.setattr(branching._Expander, "expand", failing)
    with pytest.raises(SolverError, match=r"helper process 1 failed: FloatingPointError: injected"):
        solve(_cell(3, 20, 6), method="tangent", workers=2)


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "2"])
def test_workers_must_be_a_whole_number_of_processes(workers) -> None:
    with pytest.raises(SolverError, match=r"workers = .*; allowed: a whole number of processes >= 1"):
        solve(_cell(3, 5, 2), method="tangent", workers=workers)
