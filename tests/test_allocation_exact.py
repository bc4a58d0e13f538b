"""Exact allocation (MILP master + probability cuts) against brute-force enumeration."""

from __future__ import annotations

import json

import numpy as np
import pytest

from allocator.allocation import exact
from allocator.allocation.bruteforce import all_optima, brute_force
from allocator.allocation.exact import solve
from allocator.allocation.problem import AllocationProblem
from allocator.allocation.solvers import Status, highs
from allocator.allocation.synthetic import random_problem
from allocator.errors import InfeasibleError, SolverError
from allocator.prob import necessary_variance_bound

N_RANDOM = 120


def _instances(n: int, seed0: int = 0) -> list[AllocationProblem]:
    # Half with strictly monotone costs (the target binds, so the cut loop works),
    # half with arbitrary costs (optima anywhere); a quarter asked for unreachable targets.
    return [
        random_problem(seed0 + s, monotone_costs=bool(s % 2), infeasible_fraction=0.25)
        for s in range(n)
    ]


def _solve_or_none(problem: AllocationProblem, **kw):
    try:
        return solve(problem, **kw)
    except InfeasibleError:
        return None


def test_exact_equals_brute_force_on_random_instances() -> None:
    n_infeasible = n_cut = 0
    # The cvxpy reference route (the persistent route: tests/test_allocation_search.py).
    for k, problem in enumerate(_instances(N_RANDOM)):
        oracle = brute_force(problem)
        result = _solve_or_none(problem, method="cvxpy")
        assert (oracle is None) == (result is None), f"instance {k}: feasibility disagrees"
        if oracle is None:
            n_infeasible += 1
            continue
        assert result.cost == pytest.approx(oracle.cost, abs=1e-9), f"instance {k}"
        assert result.optimal
        # The returned grades are one of the optima and really meet the target.
        assert result.grades in all_optima(problem), f"instance {k}"
        p = problem.probabilities(problem.indices_of(result.grades))
        assert p.min() >= problem.target
        assert result.probability == pytest.approx(p.min(), abs=1e-12)
        n_cut += result.cuts.get("no_good", 0) > 0
    # The sample must exercise both the infeasible path and the no-good cut loop.
    assert n_infeasible >= 5
    assert n_cut >= 20


def test_unstrengthened_cuts_reach_the_same_optimum() -> None:
    for k, problem in enumerate(_instances(30, seed0=500)):
        oracle = brute_force(problem)
        result = _solve_or_none(problem, strengthen=False, method="cvxpy")
        assert (oracle is None) == (result is None)
        if oracle is not None:
            assert result.cost == pytest.approx(oracle.cost, abs=1e-9), f"instance {k}"


def test_chosen_grades_are_locally_optimal() -> None:
    # Tighter grades cost strictly more: no single-component loosening may still meet
    # the target, and no single-component change may be feasible and cheaper.
    checked = 0
    for seed in range(40):
        problem = random_problem(1000 + seed, monotone_costs=True, infeasible_fraction=0.0)
        result = solve(problem)
        idx = problem.indices_of(result.grades)
        assert problem.min_probability(idx) >= problem.target
        for j, g_count in enumerate(problem.n_grades):
            for k in range(g_count):
                if k == idx[j]:
                    continue
                other = idx.copy()
                other[j] = k
                feasible = problem.min_probability(other) >= problem.target
                if k > idx[j]:
                    assert not feasible, f"seed {seed}: loosening component {j} still meets the target"
                if feasible:
                    assert problem.cost(other) >= result.cost - 1e-12
                checked += 1
    assert checked > 100


def test_unreachable_target_names_the_best_probability() -> None:
    base = random_problem(11, infeasible_fraction=0.0)
    best = base.probabilities(base.tightest())
    worst = int(np.argmin(best))
    problem = base.with_target(min(0.9999, best.min() + 0.5 * (1 - best.min())))
    with pytest.raises(InfeasibleError) as info:
        solve(problem)
    text = str(info.value)
    assert f"P = {best.min():.6g}" in text
    assert f"'{problem.constraint_names[worst]}'" in text
    assert "\n" not in text
    # The components named as binding are the ones with the largest variance shares.
    shares = problem.variance_shares(problem.tightest(), worst)
    top = max(shares, key=shares.get)
    assert top in text
    assert info.value.best_probability == pytest.approx(best.min(), abs=1e-15)
    assert brute_force(problem) is None


KNOWN = exact.KNOWN_OPTIMUM


def test_scipy_gives_the_same_answer_as_highs() -> None:
    searched = 0
    for problem in _instances(12, seed0=2000):
        try:
            a = solve(problem, solver="HIGHS")
        except InfeasibleError:
            continue
        b = solve(problem, solver="SCIPY")
        # Where the cheapest grades pass no solver runs.
        searched += b.solver != KNOWN
        assert b.solver in ("SCIPY", KNOWN)
        assert b.cost == pytest.approx(a.cost, abs=1e-9)
        assert problem.min_probability(problem.indices_of(b.grades)) >= problem.target
    assert searched >= 5


def test_fallback_to_scipy_when_highs_fails(monkeypatch: pytest.MonkeyPatch) -> None:
    problem = random_problem(3, monotone_costs=True, infeasible_fraction=0.0)
    reference = brute_force(problem)
    monkeypatch.setattr(highs, "solve", lambda prob, time_limit: Status.ERROR)
    result = solve(problem, method="cvxpy")
    assert result.solver == "SCIPY"
    assert result.cost == pytest.approx(reference.cost, abs=1e-9)


def test_fallback_when_highs_is_not_installed(monkeypatch: pytest.MonkeyPatch) -> None:
    problem = random_problem(4, monotone_costs=True, infeasible_fraction=0.0)
    monkeypatch.setattr(highs, "available", lambda: False)
    result = solve(problem, method="cvxpy")
    assert result.solver == "SCIPY"
    assert result.cost == pytest.approx(brute_force(problem).cost, abs=1e-9)


def test_every_solver_failing_is_a_solver_error_naming_them(monkeypatch: pytest.MonkeyPatch) -> None:
    from allocator.allocation.solvers import scipy_milp

    problem = random_problem(5, infeasible_fraction=0.0)
    monkeypatch.setattr(highs, "solve", lambda prob, time_limit: Status.ERROR)
    monkeypatch.setattr(scipy_milp, "solve", lambda prob, time_limit: Status.ERROR)
    with pytest.raises(SolverError, match=r"HIGHS: error at master solve 1; SCIPY: error at master solve 1"):
        solve(problem, method="cvxpy")


def test_time_limit_is_a_solver_error(monkeypatch: pytest.MonkeyPatch) -> None:
    problem = random_problem(6, infeasible_fraction=0.0)
    monkeypatch.setattr(highs, "solve", lambda prob, time_limit: Status.TIME_LIMIT)
    # The cvxpy reference route stops with an error at its time limit (the persistent
    # route returns its incumbent instead: tests/test_allocation_search.py).
    with pytest.raises(SolverError, match="time limit of 60 s"):
        solve(problem, method="cvxpy")
    with pytest.raises(SolverError, match="time_limit"):
        solve(problem, time_limit=-1.0)
    with pytest.raises(SolverError, match="time_limit"):
        solve(problem, time_limit=-1.0, method="cvxpy")


def test_cuts_never_remove_a_feasible_assignment() -> None:
    # Every necessary cut and every no-good the solver generates must keep every
    # feasible assignment (checked against the full enumeration).
    for seed in range(15):
        problem = random_problem(3000 + seed, monotone_costs=True, infeasible_fraction=0.0)
        pool = exact.CutPool()
        exact._solve(problem, solver="HIGHS", time_limit=60.0, strengthen=True, pool=pool)
        grids = np.stack(np.meshgrid(*[np.arange(g) for g in problem.n_grades], indexing="ij"), -1)
        every = grids.reshape(-1, problem.n_components)
        feasible = every[problem.min_probability(every) >= problem.target]
        for point, p_fail in pool.no_goods:
            assert p_fail < problem.target
            # a no-good excludes exactly the points at least as loose as `point`
            assert not np.any(np.all(feasible >= point, axis=1))
        c_nec = necessary_variance_bound(problem.target, problem.radius)
        cov = problem.covariances(feasible)
        for i, dirs in pool.directions.items():
            u = np.array(dirs)
            q = np.einsum("dr,brs,ds->bd", u, cov[:, i], u)
            assert np.all(q <= c_nec * (1 + 1e-9))


def test_result_to_dict_is_json_and_keyed_by_names() -> None:
    problem = random_problem(8, infeasible_fraction=0.0)
    result = solve(problem)
    back = json.loads(json.dumps(result.to_dict()))
    assert set(back["grades"]) == set(problem.components)
    assert set(back["probabilities"]) == set(problem.constraint_names)
    assert back["cost"] == pytest.approx(brute_force(problem).cost, abs=1e-9)
    assert back["probability"] == pytest.approx(min(back["probabilities"].values()), abs=0)


def test_grouped_constraints_product_equals_brute_force() -> None:
    """Joined constraints (product of probabilities) through the exact search and enumeration."""
    import dataclasses

    checked = 0
    for seed in range(40):
        base = random_problem(1000 + seed, n_constraints=(2, 4), monotone_costs=bool(seed % 2))
        m = base.n_constraints
        grouped = dataclasses.replace(base, groups=tuple(i // 2 for i in range(m)))
        # The product of two probabilities is below each factor: same or costlier optimum.
        ref = brute_force(grouped)
        got = _solve_or_none(grouped)
        if ref is None:
            assert got is None
            continue
        checked += 1
        assert got is not None and got.cost == pytest.approx(ref.cost, rel=1e-9, abs=1e-9)
        idx = grouped.indices_of(got.grades)
        p = grouped.probabilities(idx)
        joint = [p[i] * (p[i + 1] if i + 1 < m else 1.0) for i in range(0, m, 2)]
        assert min(joint) >= grouped.target - 1e-12
        assert got.probability == pytest.approx(min(joint), abs=1e-12)
        plain = brute_force(base)
        assert plain is not None and plain.cost <= ref.cost + 1e-9
    assert checked >= 20


def test_a_target_met_to_the_last_bit_is_met_alike_by_every_route() -> None:
    # The target is an assignment's own probability, as the problem computes it: whether
    # it passes hangs on the last bit, and every route of solve (enumeration included)
    # must assemble the covariances as the problem does, and so agree.
    # (Seeds 516 and 526 had the enumeration alone differ from the searches.)
    for seed in range(510, 530):
        base = random_problem(seed, monotone_costs=seed % 2 == 0, n_components=(2, 5), n_grades=(2, 5),
                              n_constraints=(1, 3), infeasible_fraction=0)
        rng = np.random.default_rng(seed)
        point = np.array([rng.integers(k) for k in base.n_grades])
        problem = base.with_target(float(base.min_probability(point)))
        costs = {method: solve(problem, method=method).cost for method in ("auto", "highspy", "lattice", "tangent")}
        reference = brute_force(problem, blocks=True)
        assert reference is not None and reference.cost <= float(problem.cost(point)) + 1e-12
        for method, cost in costs.items():
            assert cost == pytest.approx(reference.cost, rel=1e-12), f"seed {seed}, {method}"
