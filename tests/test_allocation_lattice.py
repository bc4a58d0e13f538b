"""The lattice branch and bound: its bounds, its certificates and auto's choice."""

from __future__ import annotations

import numpy as np
import pytest

from allocator.allocation import design, exact, lattice
from allocator.allocation.bruteforce import brute_force, enumerate_assignments
from allocator.allocation.exact import solve
from allocator.allocation.problem import AllocationProblem
from allocator.allocation.search import available
from allocator.allocation.synthetic import random_problem
from allocator.model import load_model


def _every(problem: AllocationProblem) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    points = np.concatenate(list(enumerate_assignments(problem)))
    return points, problem.cost(points), problem.min_probability(points) >= problem.target


@pytest.mark.skipif(not available(), reason="highspy is not installed")
def test_box_lp_bound_is_below_every_passing_point_of_the_box() -> None:
    rng = np.random.default_rng(11)
    checked = 0
    for seed in range(16):
        problem = random_problem(500 + seed, n_components=(3, 5), n_grades=(3, 5), n_constraints=(1, 3),
                                 monotone_costs=bool(seed % 2), infeasible_fraction=0.0)
        points, costs, ok = _every(problem)
        lp = lattice._BoxLP(problem, problem.tightest())
        assert lp.ok
        tables = lattice._Tables(problem, [] if lp.bound(problem.tightest(), problem.loosest()) is None
                                 else lp.tables())
        for _ in range(8):
            a = np.array([rng.integers(0, g) for g in problem.n_grades])
            b = np.array([rng.integers(0, g) for g in problem.n_grades])
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            inside = np.all((points >= lo) & (points <= hi), axis=1) & ok
            bound = lp.bound(lo, hi)
            lagrangian = float(tables.bounds(lo, hi)[0].max())
            if not inside.any():
                continue  # an empty box may get any bound (None included)
            checked += 1
            best = float(costs[inside].min())
            assert bound is not None and bound <= best + 1e-9, f"seed {seed}: LP bound above a passing point"
            assert lagrangian <= best + 1e-9, f"seed {seed}: Lagrangian bound above a passing point"
    assert checked >= 40


def test_minimal_failing_points_are_minimal_and_failing() -> None:
    rng = np.random.default_rng(3)
    found = 0
    for seed in range(30):
        problem = random_problem(900 + seed, n_components=(3, 6), n_grades=(3, 6), infeasible_fraction=0.0)
        for _ in range(4):
            x = np.array([rng.integers(0, g) for g in problem.n_grades])
            if problem.min_probability(x) >= problem.target:
                continue
            lo = np.minimum(x, rng.integers(0, 2, size=problem.n_components))
            y = lattice._minimal_failing(problem, x, lo, rng.permutation(problem.n_components))
            assert np.all((lo <= y) & (y <= x)) and problem.min_probability(y) < problem.target
            # Minimal inside the box: every one-step tightening passes.
            for j in np.flatnonzero(y > lo):
                z = y.copy()
                z[j] -= 1
                assert problem.min_probability(z) >= problem.target
            found += 1
    assert found >= 40


def _written_problem() -> AllocationProblem:
    # A machine-like problem written here: 6 components, a few parameters each, two
    # stations that see them through different lever arms.
    rng = np.random.default_rng(4)
    n, comps = 12, 6
    jac = rng.normal(size=(2, 3, n)) * np.r_[np.ones(6), np.full(6, 200.0)][None, None, :]
    base = 1e-6 * np.r_[np.ones(6), np.full(6, 1e-4)]
    grades, variances, costs = [], [], []
    for j in range(comps):
        mask = np.zeros(n)
        mask[[j, 6 + j]] = 1.0
        factor = 1.6 ** (2 * np.arange(6))
        variances.append(factor[:, None] * (base * mask)[None, :])
        grades.append(tuple(range(3, 9)))
        costs.append(100.0 / (1.0 + np.arange(6)) + j)
    return AllocationProblem(parameters=tuple(f"e{k}" for k in range(n)), components=tuple(f"part{j}" for j in range(comps)),
                             grades=tuple(grades), variances=tuple(variances), costs=tuple(costs),
                             fixed_variance=np.zeros(n), jacobians=jac, constraint_names=("st1", "st2"),
                             radius=0.01, target=0.6)


@pytest.mark.parametrize("name", ["shoe_last", "vmc_3axis", "written"])
def test_lattice_matches_brute_force_on_machines(name: str) -> None:
    if name == "written":
        problem = _written_problem()
    else:
        machine = load_model(name)
        res = design.allocate(machine, target=0.6, radius=0.05, mc_samples=0, with_relaxation=False)
        problem = design.build_problem(machine, res.constraints, target=0.6, radius=0.05)
    got = solve(problem, method="lattice")
    ref = brute_force(problem)
    assert got.optimal and got.solver == "lattice-bb"
    assert got.cost == pytest.approx(ref.cost, rel=1e-12)
    assert problem.min_probability(problem.indices_of(got.grades)) >= problem.target


def test_lattice_optimum_on_five_axis_cannot_be_loosened_cheaper() -> None:
    # 13 components, too many to enumerate: the proven optimum must at least be a
    # passing point from which no single cheaper loosening still passes.
    machine = load_model("five_axis")
    res = design.allocate(machine, target=0.6, radius=0.05, mc_samples=0, with_relaxation=False)
    problem = design.build_problem(machine, res.constraints, target=0.6, radius=0.05)
    got = solve(problem, method="lattice")
    assert got.optimal and got.lower_bound == pytest.approx(got.cost)
    x = problem.indices_of(got.grades)
    assert problem.min_probability(x) >= problem.target
    for j, n_j in enumerate(problem.n_grades):
        for g in range(x[j] + 1, n_j):
            y = x.copy()
            y[j] = g
            if problem.cost(y) < got.cost - 1e-9:
                assert problem.min_probability(y) < problem.target, f"{problem.components[j]} grade {g}"


def test_time_limited_lattice_run_reports_progress_and_a_valid_certificate() -> None:
    from allocator.allocation.synthetic import random_problem as rp

    problem = rp(0, n_parameters=(40, 60), n_components=20, n_grades=(6, 8), n_constraints=6,
                 monotone_costs=True, infeasible_fraction=0.0)
    states: list[dict] = []
    res = solve(problem, method="lattice", time_limit=1.2, progress=states.append)
    assert not res.optimal and res.status == "time_limit"
    assert 0.0 < res.gap < 1.0 and res.lower_bound < res.cost
    assert problem.min_probability(problem.indices_of(res.grades)) >= problem.target
    assert states and all(s["lower_bound"] <= s["upper_bound"] + 1e-9 for s in states)
    assert {"elapsed_s", "nodes", "evaluations", "master_solves", "cuts"} <= set(states[-1])
    # The bound never falls: it is the smallest bound of the open boxes, which only rise.
    bounds = [s["lower_bound"] for s in states]
    assert all(b2 >= b1 - 1e-9 for b1, b2 in zip(bounds, bounds[1:]))


@pytest.mark.skipif(not available(), reason="highspy is not installed")
def test_the_lattice_search_reports_its_lp_solves(monkeypatch: pytest.MonkeyPatch) -> None:
    # Counted at the HiGHS call itself, not from the search's own counter.
    runs = []
    original = lattice._BoxLP.bound

    def counted(self, lo, hi):
        model = self.h
        run = model.run
        model.run = lambda: (runs.append(1), run())[1]
        try:
            return original(self, lo, hi)
        finally:
            model.run = run

    monkeypatch.setattr(lattice._BoxLP, "bound", counted)
    for seed in (2, 5, 11):
        problem = random_problem(seed, n_parameters=(20, 30), n_components=10, n_grades=(6, 8),
                                 n_constraints=6, monotone_costs=True, infeasible_fraction=0.0)
        states: list[dict] = []
        runs.clear()
        res = solve(problem, method="lattice", progress=states.append)
        assert res.optimal and res.iterations == len(runs) > 0, f"seed {seed}"
        assert res.to_dict()["search"]["master_solves"] == res.iterations
        assert all(s["master_solves"] <= res.iterations for s in states)


def test_auto_takes_the_lattice_only_where_components_act_on_most_constraints() -> None:
    dense = random_problem(2, n_parameters=(12, 16), n_components=6, n_grades=(5, 6), n_constraints=3,
                           monotone_costs=True, infeasible_fraction=0.0)
    assert exact._prefer_lattice(dense, None)
    assert not exact._prefer_lattice(dense, object())  # a cut pool keeps the master
    # Each component acting on one constraint of four: the master's rows bound it better.
    jac = np.zeros_like(np.concatenate([dense.jacobians] * 2)[:4])
    split = np.array_split(np.arange(dense.n_parameters), 4)
    for i, cols in enumerate(split):
        jac[i][:, cols] = 1.0 + np.arange(len(cols))
    owner = np.full(dense.n_parameters, 0)
    for i, cols in enumerate(split):
        owner[cols] = i
    sparse = AllocationProblem(
        parameters=dense.parameters, components=("a", "b", "c", "d"),
        grades=((1, 2),) * 4, variances=tuple(np.outer([1.0, 2.0], (owner == i) * 1e-6) for i in range(4)),
        costs=(np.array([2.0, 1.0]),) * 4, fixed_variance=np.zeros(dense.n_parameters), jacobians=jac,
        constraint_names=("s0", "s1", "s2", "s3"), radius=0.01, target=0.5)
    assert not exact._prefer_lattice(sparse, None)
