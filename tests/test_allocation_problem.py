"""AllocationProblem: validation, block assembly and Anderson monotonicity."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from allocator.allocation.problem import AllocationProblem
from allocator.allocation.synthetic import random_problem
from allocator.errors import ModelError
from allocator.prob import ball_probability


def _small(**over) -> AllocationProblem:
    rng = np.random.default_rng(7)
    fields = dict(
        parameters=("a", "b", "c", "d"),
        components=("x", "y"),
        grades=((3, 4, 5), (6, 7)),
        variances=(
            np.array([[1.0, 0, 0, 0], [2.0, 0, 0, 0], [4.0, 0, 0, 0]]) * 1e-6,
            np.array([[0, 1.0, 1.0, 0], [0, 3.0, 2.0, 0]]) * 1e-6,
        ),
        costs=(np.array([5.0, 3.0, 1.0]), np.array([4.0, 2.0])),
        fixed_variance=np.array([0, 0, 0, 1e-6]),
        jacobians=rng.normal(size=(2, 3, 4)),
        constraint_names=("s1", "s2"),
        radius=0.005,
        target=0.5,
    )
    fields.update(over)
    return AllocationProblem(**fields)


def test_covariance_from_blocks_equals_direct_assembly() -> None:
    for seed in range(20):
        p = random_problem(seed)
        rng = np.random.default_rng(seed)
        idx = np.array([rng.integers(g) for g in p.n_grades])
        v = p.fixed_variance + sum(p.variances[j][k] for j, k in enumerate(idx))
        direct = np.stack([J @ np.diag(v) @ J.T for J in p.jacobians])
        np.testing.assert_allclose(p.covariances(idx), direct, rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(p.probabilities(idx), ball_probability(direct, p.radius), atol=1e-12)


def test_batched_evaluation_equals_one_by_one() -> None:
    p = random_problem(3, n_components=3, n_grades=4)
    rng = np.random.default_rng(0)
    batch = np.stack([[rng.integers(g) for g in p.n_grades] for _ in range(25)])
    one = np.stack([p.probabilities(row) for row in batch])
    np.testing.assert_allclose(p.probabilities(batch), one, atol=1e-14)
    np.testing.assert_allclose(p.cost(batch), [p.cost(row) for row in batch], rtol=1e-15)


def test_tightening_any_component_never_lowers_probability() -> None:
    # Anderson's inequality + variances non-decreasing in grade: the property the
    # exact search relies on.
    for seed in range(30):
        p = random_problem(seed)
        rng = np.random.default_rng(100 + seed)
        for _ in range(10):
            idx = np.array([rng.integers(g) for g in p.n_grades])
            j = int(rng.integers(p.n_components))
            if idx[j] == 0:
                continue
            tighter = idx.copy()
            tighter[j] -= 1
            assert np.all(p.probabilities(tighter) >= p.probabilities(idx) - 1e-12)


def test_variance_shares_sum_to_one_and_match_traces() -> None:
    p = _small()
    idx = np.array([1, 0])
    shares = p.variance_shares(idx, 0)
    assert sum(shares.values()) == pytest.approx(1.0, abs=1e-14)
    J = p.jacobians[0]
    total = np.trace(p.covariances(idx)[0])
    assert shares["x"] == pytest.approx(np.trace(J @ np.diag(p.variances[0][1]) @ J.T) / total, rel=1e-12)


def test_grade_index_round_trip() -> None:
    p = _small()
    assert p.grades_of(p.indices_of({"x": 5, "y": 6})) == {"x": 5, "y": 6}
    with pytest.raises(ModelError, match=r"grades\[x\]: found 9; allowed: one of \[3, 4, 5\]"):
        p.indices_of({"x": 9, "y": 6})
    with pytest.raises(ModelError, match="no grade for"):
        p.indices_of({"x": 3})


def test_cost_floors_are_the_least_cost_of_every_assignment_and_the_zero_of_excess() -> None:
    # Oracle: every assignment enumerated; costs that are not monotone, a credit included.
    for seed in range(20):
        p = random_problem(seed, n_components=(2, 4), n_grades=(2, 4))
        p = dataclasses.replace(p, costs=tuple(c - 3.0 * (j == 0) for j, c in enumerate(p.costs)))
        every = np.stack(np.meshgrid(*[np.arange(k) for k in p.n_grades], indexing="ij"), -1).reshape(-1, p.n_components)
        costs = np.asarray(p.cost(every))
        floors = p.cost_floors()
        assert float(sum(floors)) == pytest.approx(costs.min(), rel=1e-12, abs=1e-12), f"seed {seed}"
        assert float(p.cost(p.cheapest())) == pytest.approx(costs.min(), rel=1e-12, abs=1e-12)
        np.testing.assert_allclose(p.excess(every), costs - float(sum(floors)), rtol=0, atol=1e-9)
        assert float(np.min(p.excess(every))) == 0.0


def test_with_target_keeps_everything_else() -> None:
    p = _small()
    q = p.with_target(0.9)
    assert q.target == 0.9 and q.radius == p.radius
    np.testing.assert_array_equal(q.probabilities(np.array([0, 1])), p.probabilities(np.array([0, 1])))


@pytest.mark.parametrize(
    "over, key",
    [
        ({"target": 1.0}, "target"),
        ({"target": 0.0}, "target"),
        ({"radius": -1.0}, "radius"),
        ({"grades": ((3, 4, 4), (6, 7))}, "grades[x]"),
        ({"grades": ((3, 4, 5.5), (6, 7))}, "grades[x]"),
        ({"costs": (np.array([5.0, 3.0]), np.array([4.0, 2.0]))}, "costs[x]"),
        # Sums, and the costs above a component's cheapest grade, would overflow.
        ({"costs": (np.array([1e308, -1e308, 0.0]), np.array([4.0, 2.0]))}, "costs"),
        ({"jacobians": np.zeros((2, 3, 5))}, "jacobians"),
        ({"fixed_variance": np.array([0, 0, 0, -1.0])}, "fixed_variance"),
        ({"components": ("x", "x")}, "components"),
        ({"constraint_names": ("s1",)}, "jacobians"),
    ],
)
def test_validation_rejects_bad_fields(over: dict, key: str) -> None:
    with pytest.raises(ModelError) as info:
        _small(**over)
    assert info.value.key == key
    assert "\n" not in str(info.value)


def test_variances_decreasing_in_grade_are_rejected_naming_the_parameter() -> None:
    bad = np.array([[0, 1.0, 1.0, 0], [0, 3.0, 0.5, 0]]) * 1e-6
    with pytest.raises(ModelError, match="variance of c falls from grade 6 to 7"):
        _small(variances=(_small().variances[0], bad))


def test_problem_is_frozen() -> None:
    p = _small()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.target = 0.7  # type: ignore[misc]


def test_probabilities_are_the_checked_ball_probabilities_bit_for_bit() -> None:
    for seed in range(30):
        problem = random_problem(seed, n_components=(2, 8), n_constraints=(1, 6))
        points = np.random.default_rng(seed).integers(0, np.array(problem.n_grades), size=(50, problem.n_components))
        cov = problem.covariances(points).reshape(-1, 3, 3)
        want = np.asarray(ball_probability(cov, problem.radius)).reshape(50, -1)
        assert np.array_equal(problem.probabilities(points), want)
        assert np.array_equal(problem.probabilities(points[0]), want[0])


@pytest.mark.parametrize("grouped", [False, True])
def test_meets_target_is_the_comparison_of_the_exact_values(grouped: bool, monkeypatch) -> None:
    # With the screens built from the first call, every answer must still be that of
    # min_probability >= target, on points on both sides of the target.
    from allocator.allocation import problem as problem_module

    monkeypatch.setattr(problem_module, "_SCREEN_AFTER", 0)
    settled = 0
    for seed in range(16):
        problem = random_problem(seed, n_components=(3, 12), n_constraints=(3, 12))
        if grouped:
            problem = dataclasses.replace(problem, groups=tuple(i // 3 for i in range(problem.n_constraints)))
        points = np.random.default_rng(seed).integers(0, np.array(problem.n_grades), size=(600, problem.n_components))
        want = problem.min_probability(points) >= problem.target
        got = problem.meets_target(points)
        assert np.array_equal(got, want)
        assert problem.meets_target(points[0]) == bool(want[0])
        assert "table" in problem._screens  # the screened path ran
        settled += int(want.any() and (~want).any())
    assert settled >= 8  # both answers occur in most problems
