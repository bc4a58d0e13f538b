"""Tangent cuts: the gradient of P, the concavity of log P in the log-variances, valid rows.

Oracles: central finite differences for the gradient; the concavity inequalities checked
on random machines (shared parameters, near-singular covariances, low and high
probabilities); every passing assignment of enumerated problems against every cut; and
the LP branch and bound against brute force (the 200-instance oracle in
test_allocation_search.py runs it too).
"""

from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest

from allocator.allocation import design
from allocator.allocation.bruteforce import brute_force
from allocator.allocation.exact import solve
from allocator.allocation.problem import AllocationProblem
from allocator.allocation.synthetic import random_problem
from allocator.allocation.tangent import TangentCuts
from allocator.model import load_model
from allocator.prob import ball_probability, ball_probability_gradient


def _spd(rng: np.random.Generator, m: int, spread: float) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((m, 3, 3)))
    lam = np.exp(rng.uniform(-spread, 0.0, size=(m, 3)))
    return np.einsum("mij,mj,mkj->mik", q, lam, q)


def test_gradient_matches_central_differences() -> None:
    rng = np.random.default_rng(3)
    for spread in (0.1, 3.0, 9.0):  # near-isotropic, moderate, near-singular
        cov = _spd(rng, 20, spread)
        radius = float(rng.uniform(0.3, 2.0))
        p, grad = ball_probability_gradient(cov, radius)
        assert np.max(np.abs(p - ball_probability(cov, radius))) < 1e-13
        assert np.allclose(grad, np.swapaxes(grad, 1, 2))
        # Negative semi-definite (Anderson: P falls in the Loewner order).
        assert np.linalg.eigvalsh(grad).max() <= 1e-12
        h = 1e-3 * float(np.linalg.eigvalsh(cov).min())  # keeps cov ± e positive definite
        for _ in range(3):
            e = rng.standard_normal((3, 3))
            e = (e + e.T) / 2 * h
            fd = (ball_probability(cov + e, radius) - ball_probability(cov - e, radius)) / 2.0
            want = np.einsum("mij,ij->m", grad, e)
            assert np.max(np.abs(fd - want) / (1e-12 + np.abs(want))) < 1e-4


def test_gradient_with_repeated_and_zero_eigenvalues() -> None:
    # Isotropic and rank-one covariances: the spectral formula still holds.
    radius = 1.0
    for cov in (0.4 * np.eye(3), np.diag([0.5, 0.0, 0.0]), np.diag([0.3, 0.3, 1e-9])):
        _, grad = ball_probability_gradient(cov[None], radius)
        h = 1e-6
        for i, j in ((0, 0), (1, 1), (2, 2), (0, 1)):
            e = np.zeros((3, 3))
            e[i, j] = e[j, i] = h
            if np.linalg.eigvalsh(cov - e).min() >= 0:
                fd = (ball_probability(cov + e, radius) - ball_probability(cov - e, radius)) / 2
                assert fd == pytest.approx(float(np.sum(grad[0] * e)), abs=1e-12)
            else:  # on the cone's edge: one-sided, first order
                fd = ball_probability(cov + e, radius) - ball_probability(cov, radius)
                assert fd == pytest.approx(float(np.sum(grad[0] * e)), abs=1e-9)


def _log_p(jac: np.ndarray, u: np.ndarray, radius: float) -> float:
    cov = np.einsum("rk,k,sk->rs", jac, np.exp(u), jac)
    return float(np.log(ball_probability(cov, radius)))


@pytest.mark.parametrize("n", [2, 4, 9])
def test_log_probability_is_concave_in_the_log_variances(n: int) -> None:
    # The theorem of allocator.allocation.tangent: midpoint concavity and the tangent
    # inequality, at low and high probabilities, on Jacobians that mix directions.
    rng = np.random.default_rng(n)
    checked = 0
    for _ in range(300):
        jac = rng.standard_normal((3, n)) * rng.uniform(0.2, 3.0, size=n)
        u, v = rng.uniform(-6.0, 1.0, size=(2, n))
        radius = float(rng.uniform(0.3, 3.0))
        fu, fv, fm = (_log_p(jac, w, radius) for w in (u, v, (u + v) / 2))
        if min(fu, fv) < -30:
            continue  # P below 1e-13: its absolute error is no longer small in log P
        checked += 1
        assert fm >= (fu + fv) / 2 - 1e-9
        # Tangent plane at u (gradient of log P in u by the spectral formula).
        cov = np.einsum("rk,k,sk->rs", jac, np.exp(u), jac)
        p, grad = ball_probability_gradient(cov[None], radius)
        g = np.exp(u) * np.einsum("rk,rs,sk->k", jac, grad[0], jac) / p[0]
        assert fv <= fu + g @ (v - u) + 1e-9
    assert checked >= 200


def test_variance_space_is_not_convex_but_log_space_is() -> None:
    # Why the cuts live in log-variances: two rank-one covariances on the boundary
    # (arithmetic midpoint fails) while the geometric midpoint passes.
    target = 0.667
    from allocator.prob import necessary_variance_bound

    a = necessary_variance_bound(target, 1.0)  # P(a Z² ≤ 1) = target
    jac = np.eye(3)[:, :2]
    mid_arith = ball_probability(np.diag([a / 2, a / 2, 0.0]), 1.0)
    assert mid_arith < target - 0.05
    # In log space the two points are (log a, −∞) and (−∞, log a); any finite stand-in
    # (log a, log ε) and (log ε, log a) has a passing midpoint.
    for eps in (1e-3, 1e-6):
        u, v = np.log([a, eps * a]), np.log([eps * a, a])
        assert _log_p(jac, (u + v) / 2, 1.0) >= np.log(target)


def _with_zero_grade(problem: AllocationProblem) -> AllocationProblem:
    # A tightest grade of variance zero for the first component (e.g. a perfect part).
    var = [v.copy() for v in problem.variances]
    var[0][0] = 0.0
    return dataclasses.replace(problem, variances=tuple(var))


def _with_shared_parameter(problem: AllocationProblem) -> AllocationProblem:
    # Component 1 also adds variance to component 0's first parameter.
    k = int(np.flatnonzero(problem.variances[0][-1] > 0)[0])
    var = [v.copy() for v in problem.variances]
    # Its own grade scale (non-decreasing), times the base variance of that parameter.
    var[1][:, k] += 0.5 * var[0][0, k] * np.linspace(1.0, 3.0, len(var[1]))
    return dataclasses.replace(problem, variances=tuple(var))


@pytest.mark.parametrize("variant", ["plain", "zero grade", "shared parameter", "groups"])
def test_every_cut_holds_at_every_passing_assignment(variant: str) -> None:
    rows_checked = 0
    tight_cuts = 0
    for seed in range(40):
        problem = random_problem(9100 + seed, n_components=(2, 4), n_grades=(2, 5), n_constraints=(1, 3),
                                 monotone_costs=bool(seed % 2))
        if variant == "zero grade":
            problem = _with_zero_grade(problem)
        elif variant == "shared parameter" and problem.n_components >= 2:
            problem = _with_shared_parameter(problem)
        elif variant == "groups":
            problem = dataclasses.replace(problem, groups=tuple(i // 2 for i in range(problem.n_constraints)))
        cuts = TangentCuts(problem)
        points = np.array(list(itertools.product(*[range(g) for g in problem.n_grades])))
        passing = points[problem.min_probability(points) >= problem.target]
        onehots = np.array([cuts.onehot(g) for g in passing]).reshape(len(passing), cuts.n_columns)
        rng = np.random.default_rng(seed)
        tangent_points = [rng.random(cuts.n_columns) for _ in range(6)]
        tangent_points += [cuts.onehot(g) for g in points[rng.choice(len(points), size=min(6, len(points)))]]
        for x in tangent_points:
            for a, b in cuts.cuts(x, violated_only=False):
                assert np.all(np.isfinite(a)) and np.isfinite(b)
                if len(onehots):
                    assert (onehots @ a).max() <= b, f"seed {seed}: a passing assignment is cut off"
                rows_checked += 1
                # At an assignment the cut's left side is 0 (its own log-variances).
                if x.max() == 1.0 and x.sum() == problem.n_components and not cuts.zero.any():
                    assert abs(x @ a) < 1e-9
                    tight_cuts += 1
    assert rows_checked >= 300
    if variant == "plain":
        assert tight_cuts >= 100


def test_cut_at_a_failing_assignment_removes_it() -> None:
    removed = 0
    for seed in range(30):
        problem = random_problem(9300 + seed, n_components=(2, 5), n_grades=(3, 6), n_constraints=(1, 3),
                                 infeasible_fraction=0.0)
        cuts = TangentCuts(problem)
        loose = problem.loosest()
        if problem.min_probability(loose) >= problem.target:
            continue
        x = cuts.onehot(loose)
        found = cuts.cuts(x)
        assert found, f"seed {seed}: a failing assignment gives a violated cut"
        assert any(x @ a > b for a, b in found)
        removed += 1
    assert removed >= 15


def test_log_values_are_exact_at_assignments_and_batch_like_single_calls() -> None:
    problem = random_problem(17, n_components=4, n_grades=(3, 5), n_constraints=3)
    cuts = TangentCuts(problem)
    rng = np.random.default_rng(0)
    points = np.array([[rng.integers(g) for g in problem.n_grades] for _ in range(8)])
    xs = np.array([cuts.onehot(g) for g in points])
    batch = cuts.log_values(xs)
    want = np.log(problem.combine(problem.probabilities(points)))
    assert np.allclose(batch, want, atol=1e-12)
    assert np.allclose(batch[3], cuts.log_values(xs[3]), atol=1e-15)


@pytest.mark.parametrize("grouped", [False, True])
def test_group_subsets_give_the_rows_and_values_of_the_full_evaluation(grouped: bool, monkeypatch) -> None:
    # The line search evaluates only the groups failing at the LP point; what it gets must be
    # the full evaluation's entries for those groups, cut rows included. Its screened
    # answers (screens built at once, every batch screened) must be those of the values.
    from allocator.allocation import problem as problem_module

    monkeypatch.setattr(problem_module, "_SCREEN_AFTER", 0)
    monkeypatch.setattr(problem_module, "_SCREEN_ROWS", 1)
    compared = both = 0
    for seed in range(12):
        problem = random_problem(9500 + seed, n_components=(3, 6), n_grades=(3, 6), n_constraints=(3, 6))
        if grouped:
            problem = dataclasses.replace(problem, groups=tuple(i // 2 for i in range(problem.n_constraints)))
        cuts = TangentCuts(problem)
        rng = np.random.default_rng(seed)
        xs = rng.random((300, cuts.n_columns))
        subset = np.sort(rng.choice(cuts.n_groups, size=max(1, cuts.n_groups // 2), replace=False))
        full = cuts.log_values(xs)
        assert np.allclose(cuts.log_values(xs, subset), full[:, subset], rtol=0, atol=1e-12)
        for groups, values in ((None, full), (subset, cuts.log_values(xs, subset))):
            want = (values - cuts.log_target).min(axis=1) >= 0
            assert np.array_equal(cuts.meets(xs, groups), want)
            both += int(want.any() and (~want).any())
        for x in xs[:5]:
            everyone = cuts.cuts(x, violated_only=False)
            some = cuts.cuts(x, violated_only=False, groups=subset)
            assert len(some) == len(subset)
            for (a, b), g in zip(some, subset):
                a_full, b_full = everyone[g]
                assert np.allclose(a, a_full, rtol=1e-12, atol=1e-12) and b == pytest.approx(b_full, abs=1e-12)
                compared += 1
    assert compared >= 60 and both >= 6


def test_unchecked_probability_paths_equal_the_checked_ones() -> None:
    from allocator.prob.gchisq import unchecked_ball_probability, unchecked_ball_probability_gradient

    rng = np.random.default_rng(11)
    cov = np.concatenate([_spd(rng, 40, 12.0), np.zeros((1, 3, 3)), np.diag([1.0, 0.0, 0.0])[None]])
    for radius in (0.3, 1.0, 4.0):
        assert np.array_equal(unchecked_ball_probability(cov, radius), ball_probability(cov, radius))
        p_fast, g_fast = unchecked_ball_probability_gradient(cov, radius)
        p_ref, g_ref = ball_probability_gradient(cov, radius)
        assert np.array_equal(p_fast, p_ref) and np.array_equal(g_fast, g_ref)


@pytest.mark.parametrize("name", ["shoe_last", "vmc_3axis", "five_axis", "written"])
def test_tangent_search_on_machines(name: str) -> None:
    if name == "written":
        rng = np.random.default_rng(2)
        n, comps = 9, 4
        jac = rng.standard_normal((2, 3, n)) * np.array([1.0] * 5 + [200.0] * 4)
        owner = np.arange(n) % comps
        grades, variances, costs = [], [], []
        for j in range(comps):
            grades.append(tuple(range(3, 9)))
            scale = 1.6 ** (2 * np.arange(6))
            variances.append(scale[:, None] * np.where(owner == j, 1e-6 / np.abs(jac).mean(axis=(0, 1)) ** 2, 0.0))
            costs.append(100.0 / (1.0 + np.arange(6)) + j)
        problem = AllocationProblem(parameters=tuple(f"e{k}" for k in range(n)),
                                    components=tuple(f"part{j}" for j in range(comps)), grades=tuple(grades),
                                    variances=tuple(variances), costs=tuple(costs), fixed_variance=np.zeros(n),
                                    jacobians=jac, constraint_names=("st1", "st2"), radius=0.01, target=0.6)
    else:
        machine = load_model(name)
        res = design.allocate(machine, target=0.6, radius=0.05, mc_samples=0, with_relaxation=False)
        problem = design.build_problem(machine, res.constraints, target=0.6, radius=0.05)
    got = solve(problem, method="tangent")
    assert got.optimal and got.solver == "tangent-bb" and got.gap == 0.0
    assert problem.min_probability(problem.indices_of(got.grades)) >= problem.target
    if problem.n_assignments <= 2_000_000:
        assert got.cost == pytest.approx(brute_force(problem).cost, rel=1e-12)
    else:
        assert got.cost == pytest.approx(solve(problem, method="lattice").cost, rel=1e-12)


def test_time_limited_tangent_run_reports_a_valid_certificate() -> None:
    problem = random_problem(0, n_parameters=(40, 60), n_components=20, n_grades=(6, 8), n_constraints=6,
                             monotone_costs=True, infeasible_fraction=0.0)
    states: list[dict] = []
    res = solve(problem, method="tangent", time_limit=1.0, progress=states.append)
    assert not res.optimal and res.status == "time_limit"
    assert 0.0 < res.gap < 1.0 and res.lower_bound < res.cost
    assert problem.min_probability(problem.indices_of(res.grades)) >= problem.target
    assert states and all(s["lower_bound"] <= s["upper_bound"] + 1e-9 for s in states)
    # The lattice search, given more time, never proves a cost below the tangent bound.
    longer = solve(problem, method="lattice", time_limit=3.0)
    assert res.lower_bound <= longer.cost + 1e-9


def test_points_failing_by_less_than_a_row_can_separate_are_still_excluded() -> None:
    # Targets a hair above an assignment's own probability: the LP's integral optimum
    # fails by ~5e-8 in log P, inside the LP's feasibility tolerance, so no row can cut it
    # off; the search must split its up-cone off instead and still prove the optimum.
    proven = 0
    for seed in range(20):
        base = random_problem(seed, n_components=(3, 6), n_grades=(3, 5), n_constraints=(1, 4),
                              infeasible_fraction=0.0, monotone_costs=True)
        first = brute_force(base)
        if first is None:
            continue
        value = float(base.min_probability(base.indices_of(first.grades)))
        problem = base.with_target(min(value * (1.0 + 5e-8), 1.0 - 1e-12))
        ref = brute_force(problem)
        got = solve(problem, method="tangent", time_limit=30.0)
        if ref is None:
            continue
        assert got.optimal, f"seed {seed}: not proven ({got.status}, gap {got.gap:.2e})"
        assert got.cost == pytest.approx(ref.cost, abs=1e-9), f"seed {seed}"
        proven += 1
    assert proven >= 10


def test_a_limit_shorter_than_the_root_still_returns_a_finite_certified_bound() -> None:
    problem = random_problem(0, n_parameters=(80, 120), n_components=40, n_grades=(6, 8), n_constraints=24,
                             monotone_costs=True, infeasible_fraction=0.0)
    res = solve(problem, method="tangent", time_limit=0.05)
    assert res.status == "time_limit" and not res.optimal
    floor = sum(float(np.min(c)) for c in problem.costs)
    assert floor - 1e-9 <= res.lower_bound <= res.cost and np.isfinite(res.gap)


def _rank_two(problem: AllocationProblem) -> AllocationProblem:
    # Component 0's parameters no longer scale alike with its grade (e.g. a straightness and
    # a parallelism table): its log-variances span two directions.
    var = [v.copy() for v in problem.variances]
    own = np.flatnonzero(var[0][-1] > 0)
    var[0][:, own[0]] *= np.linspace(1.0, 4.0, len(var[0])) ** 2
    return dataclasses.replace(problem, variances=tuple(var))


@pytest.mark.parametrize("variant", ["plain", "zero grade", "shared parameter", "rank two"])
def test_rows_over_aux_columns_give_the_bounds_of_the_one_hot_rows(variant: str, monkeypatch) -> None:
    from allocator.allocation import branching

    compared = 0
    for seed in range(12):
        problem = random_problem(9400 + seed, n_parameters=(8, 16), n_components=(3, 6), n_grades=(3, 7),
                                 n_constraints=(1, 4), monotone_costs=True, infeasible_fraction=0.0)
        problem = {"zero grade": _with_zero_grade, "shared parameter": _with_shared_parameter,
                   "rank two": _rank_two}.get(variant, lambda p: p)(problem)
        rng = np.random.default_rng(seed)
        lo0, hi0 = problem.tightest(), np.array(problem.n_grades) - 1
        boxes = [(lo0, hi0)]
        for _ in range(6):
            lo = np.minimum(lo0 + rng.integers(0, 2, problem.n_components), hi0)
            boxes.append((lo, np.maximum(hi0 - rng.integers(0, 3, problem.n_components), lo)))
        values = {}
        for sparse in (True, False):
            monkeypatch.setattr(branching, "_SPARSE", sparse)
            lp = branching._CutLP(problem, problem.tightest())
            if sparse and variant == "plain":
                assert lp.compressed["hull"].all()  # a component's variances scale by grade
            root = lp.bound(lo0, hi0, 8)
            # The same rows in both forms: the separation adds cuts at the LP points found.
            values[sparse] = [root[0]] + [lp.probe(lo, hi)[0] for lo, hi in boxes]
        got, want = np.array(values[True]), np.array(values[False])
        finite = np.isfinite(want)
        assert np.array_equal(finite, np.isfinite(got)) and np.array_equal(np.isinf(got), np.isinf(want))
        assert np.allclose(got[finite], want[finite], rtol=1e-6, atol=1e-9), f"seed {seed}"
        compared += int(finite.sum())
    assert compared >= 40


def test_forcing_costs_bound_the_lp_of_every_forced_grade() -> None:
    from allocator.allocation import branching

    checked = held = 0
    for seed in range(10):
        problem = random_problem(9500 + seed, n_parameters=(8, 16), n_components=(3, 6), n_grades=(3, 7),
                                 n_constraints=(1, 4), monotone_costs=True, infeasible_fraction=0.0)
        lp = branching._CutLP(problem, problem.tightest())
        lo, hi = problem.tightest(), np.array(problem.n_grades) - 1
        value, x, reduced = lp.bound(lo, hi, 8)
        forced = branching._forcing_costs(x, reduced, problem.offsets)
        for j in range(problem.n_components):
            for g in range(lo[j], hi[j] + 1):
                col = problem.offsets[j] + g
                if x[col] > 1e-9:
                    continue
                flo, fhi = lo.copy(), hi.copy()
                flo[j] = fhi[j] = g
                got = lp.probe(flo, fhi)[0]
                assert got >= value + forced[col] - 1e-6 * max(1.0, abs(value)), f"seed {seed}, {j}, {g}"
                checked += 1
                held += bool(forced[col] > reduced[col] + 1e-9)
    assert checked >= 50
    assert held >= 5  # grades held at 1 add to the others' forcing costs



def test_a_box_started_from_its_probe_bounds_its_points_and_skips_one_solve() -> None:
    """``bound(start=...)`` against every passing point of random boxes, and the solves it saves."""
    from allocator.allocation import branching

    checked = outside = 0
    for seed in range(10):
        problem = random_problem(9600 + seed, n_parameters=(8, 14), n_components=(3, 5), n_grades=(3, 6),
                                 n_constraints=(1, 3), monotone_costs=True, infeasible_fraction=0.0)
        lp = branching._CutLP(problem, problem.tightest())
        lo0, hi0 = problem.tightest(), np.array(problem.n_grades) - 1
        lp.bound(lo0, hi0, 2)
        rng = np.random.default_rng(seed)
        for _ in range(6):
            lo = np.minimum(lo0 + rng.integers(0, 2, problem.n_components), hi0)
            hi = np.maximum(hi0 - rng.integers(0, 3, problem.n_components), lo)
            value, start = lp.probe(lo, hi)
            if start is None:
                continue
            solves = lp.solves
            again = lp.bound(lo, hi, 0, start=start)
            assert lp.solves == solves and again[0] == value  # no solve: the probe's optimum itself
            assert np.array_equal(again[1], start[1]) and np.array_equal(again[2], start[2])
            deeper = lp.bound(lo, hi, 3, start=start)
            assert deeper[0] >= value - 1e-9 * max(1.0, abs(value))  # rows are only added here
            points = np.array(list(itertools.product(*[range(a, b + 1) for a, b in zip(lo, hi)])))
            ok = problem.meets_target(points)
            if ok.any():
                assert deeper[0] <= float(problem.cost(points[ok]).min()) + 1e-9, f"seed {seed}"
            checked += 1
            # A start whose weight lies on a grade the box no longer holds is not used by expand.
            j = int(np.argmax(hi - lo))
            shrunk = lo.copy()
            support = np.flatnonzero(start[1][problem.offsets[j]:problem.offsets[j + 1]] > 1e-9)
            if support.min() < hi[j]:
                shrunk[j] = support.min() + 1
                assert not lp.within(start[1], shrunk, hi)
                outside += 1
            assert lp.within(start[1], lo, hi)
    assert checked >= 30 and outside >= 5


def test_boundary_cuts_from_a_box_corner_cut_off_the_lp_point_and_keep_every_passing_point() -> None:
    """Rows from the segment between a passing box corner and a failing LP point, against enumeration."""
    from allocator.allocation import branching

    cut_off = 0
    for seed in range(10):
        problem = random_problem(9700 + seed, n_parameters=(6, 12), n_components=(3, 5), n_grades=(3, 6),
                                 n_constraints=(1, 3), monotone_costs=True, infeasible_fraction=0.0)
        lp = branching._CutLP(problem, problem.tightest(), tangent_rows=False)
        tc = lp.tangent
        points = np.array(list(itertools.product(*[range(n) for n in problem.n_grades])))
        passing = points[problem.meets_target(points)]
        onehots = np.stack([tc.onehot(p) for p in passing])
        rng = np.random.default_rng(seed)
        for _ in range(6):
            lo = np.minimum(problem.tightest() + rng.integers(0, 2, problem.n_components),
                            np.array(problem.n_grades) - 1)
            if not problem.meets_target(lo):
                continue
            value, start = lp.probe(lo, np.array(problem.n_grades) - 1)
            if start is None:
                continue
            x = start[1]
            corner = tc.onehot(lo)
            phi = float((tc.log_values(corner) - tc.log_target).min())
            rows = lp._boundary_cuts(x, corner, phi)
            # The same threshold as the separation's: rows come back exactly below it.
            failing = (tc.log_values(x) - tc.log_target).min() < -branching._VIOLATION
            assert bool(rows) == failing, f"seed {seed}: rows {len(rows)}, LP point failing {failing}"
            if failing:
                # The segment's boundary point, by bisection: the rows touch the feasible set there.
                t0, t1 = 0.0, 1.0
                for _ in range(60):
                    mid = 0.5 * (t0 + t1)
                    ok = (tc.log_values((1 - mid) * corner + mid * x) - tc.log_target).min() >= 0
                    t0, t1 = (mid, t1) if ok else (t0, mid)
                edge = (1 - t1) * corner + t1 * x
            for a, b in rows:
                assert (onehots @ a <= b + 1e-9).all(), f"seed {seed}: a row cuts off a passing point"
                if a @ x > b:
                    cut_off += 1
                    assert a @ edge >= b - 0.05 * (a @ x - b), f"seed {seed}: a row far from the boundary"
    assert cut_off >= 20


def test_enumerated_boxes_give_the_cheapest_passing_point_below_the_bar() -> None:
    """``_cheapest_passing`` against a plain loop over every point of random boxes."""
    from allocator.allocation import branching

    found = empty = 0
    for seed in range(12):
        problem = random_problem(9800 + seed, n_parameters=(6, 12), n_components=(3, 5), n_grades=(3, 6),
                                 n_constraints=(1, 3), monotone_costs=bool(seed % 2), infeasible_fraction=0.0)
        expander = branching._Expander(problem, branching._CutLP(problem, problem.tightest()))
        rng = np.random.default_rng(seed)
        top = np.array(problem.n_grades) - 1
        for _ in range(8):
            a, b = rng.integers(0, top + 1), rng.integers(0, top + 1)
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            points = np.array(list(itertools.product(*[range(x, y + 1) for x, y in zip(lo, hi)])))
            cost = problem.cost(points)
            passing = problem.min_probability(points) >= problem.target
            below = float(np.quantile(cost, rng.uniform(0.2, 1.0))) + 1e-9
            want = cost[passing & (cost < below)]
            got, finished = expander._cheapest_passing(lo, hi, below)
            assert finished
            if not len(want):
                assert got is None, f"seed {seed}"
                empty += 1
                continue
            assert got is not None and np.all((lo <= got) & (got <= hi))
            assert problem.min_probability(got) >= problem.target
            assert float(problem.cost(got)) == pytest.approx(float(want.min()), abs=1e-12), f"seed {seed}"
            found += 1
    assert found >= 20 and empty >= 10


@pytest.mark.parametrize("enumerate_up_to", [0, 40, 10**9])
def test_tangent_search_with_any_enumeration_threshold_equals_brute_force(enumerate_up_to: int, monkeypatch) -> None:
    from allocator.allocation import branching

    monkeypatch.setattr(branching, "_ENUMERATE", enumerate_up_to)
    compared = 0
    for seed in range(12):
        problem = random_problem(9900 + seed, n_parameters=(8, 14), n_components=(5, 7), n_grades=(3, 5),
                                 n_constraints=(1, 4), monotone_costs=True, infeasible_fraction=0.0)
        want = brute_force(problem)
        got = solve(problem, method="tangent")
        assert got.optimal and got.cost == pytest.approx(want.cost, rel=1e-12), f"seed {seed}"
        compared += 1
    assert compared == 12


def test_enumeration_of_a_box_over_more_components_than_an_array_has_dimensions() -> None:
    """A box of 70 components, 4 of them with a choice: the points come from those 4 alone."""
    from allocator.allocation import branching

    problem = random_problem(9990, n_parameters=(70, 80), n_components=70, n_grades=(3, 4), n_constraints=2,
                             monotone_costs=True, infeasible_fraction=0.0)
    expander = branching._Expander(problem, branching._CutLP(problem, problem.tightest()))
    lo = problem.tightest()
    hi = lo.copy()
    wide = np.array([3, 17, 40, 66])
    hi[wide] = np.array(problem.n_grades)[wide] - 1
    points = np.array(list(itertools.product(*[range(a, b + 1) for a, b in zip(lo, hi)])))
    passing = problem.min_probability(points) >= problem.target
    cost = problem.cost(points)
    got, _ = expander._cheapest_passing(lo, hi, np.inf)
    assert passing.any() and got is not None
    assert float(problem.cost(got)) == pytest.approx(float(cost[passing].min()), abs=1e-12)


def test_an_enumeration_stopped_at_the_deadline_leaves_its_box_open() -> None:
    from allocator.allocation import branching

    problem = random_problem(9991, n_parameters=(10, 12), n_components=5, n_grades=(4, 5), n_constraints=2,
                             monotone_costs=True, infeasible_fraction=0.0)
    expander = branching._Expander(problem, branching._CutLP(problem, problem.tightest()))
    lo, hi = problem.tightest(), np.array(problem.n_grades) - 1
    assert not problem.meets_target(hi)  # the box's cheapest point fails, so there is more to check
    assert expander._cheapest_passing(lo, hi, np.inf, deadline=0.0) == (None, False)
    point, finished = expander._cheapest_passing(lo, hi, np.inf)
    assert finished and point is not None
    children, found = expander.expand((1.5, lo, hi, 2, False, None), np.inf, False, deadline=0.0)
    assert not found and len(children) == 1 and children[0][0] == 1.5
    assert np.array_equal(children[0][1], lo) and np.array_equal(children[0][2], hi)


def test_separation_stops_once_the_bound_closes_the_box() -> None:
    """A bound that reaches ``bar`` adds no rows; below it, the rounds separate as asked."""
    import math

    from allocator.allocation import branching

    stopped = separated = 0
    for seed in range(6):
        problem = random_problem(9900 + seed, n_parameters=(8, 14), n_components=(4, 6), n_grades=(4, 6),
                                 n_constraints=(1, 3), monotone_costs=True, infeasible_fraction=0.0)
        lo, hi = problem.tightest(), np.array(problem.n_grades) - 1
        shut = branching._CutLP(problem, problem.tightest(), tangent_rows=False)
        rows, solves = shut.rows, shut.solves
        value = shut.bound(lo, hi, 5, bar=-math.inf)[0]
        assert shut.solves == solves + 1 and shut.rows == rows
        stopped += 1
        open_ = branching._CutLP(problem, problem.tightest(), tangent_rows=False)
        deeper = open_.bound(lo, hi, 5, bar=math.inf)[0]
        assert deeper >= value - 1e-9 * max(1.0, abs(value))
        separated += open_.rows > rows
    assert stopped == 6 and separated >= 3
