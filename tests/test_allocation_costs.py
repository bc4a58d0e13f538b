"""Cost–tolerance models: closed forms, special cases, validation and the dict factory."""

from __future__ import annotations

import math

import pytest

from allocator.allocation.costs import (
    CostTable,
    Exponential,
    Reciprocal,
    ReciprocalPower,
    Spotts,
    cost_model_from_dict,
)
from allocator.errors import ModelError

TOLERANCES = [0.5, 1.0, 2.5, 7.0, 40.0, 250.0]


@pytest.mark.parametrize("t", TOLERANCES)
def test_reciprocal_power_closed_form(t: float) -> None:
    a, b, k = 3.0, 12.0, 1.7
    assert ReciprocalPower(a, b, k).cost(6, t) == pytest.approx(a + b / t**k, rel=1e-14)


@pytest.mark.parametrize("t", TOLERANCES)
def test_reciprocal_and_spotts_are_reciprocal_power_with_k_1_and_2(t: float) -> None:
    a, b = 2.0, 9.0
    assert Reciprocal(a, b).cost(4, t) == pytest.approx(ReciprocalPower(a, b, 1.0).cost(4, t), rel=1e-15)
    assert Spotts(a, b).cost(4, t) == pytest.approx(ReciprocalPower(a, b, 2.0).cost(4, t), rel=1e-15)
    assert Reciprocal(a, b).cost(4, t) == pytest.approx(a + b / t, rel=1e-15)
    assert Spotts(a, b).cost(4, t) == pytest.approx(a + b / (t * t), rel=1e-15)


@pytest.mark.parametrize("t", TOLERANCES)
def test_exponential_closed_form(t: float) -> None:
    assert Exponential(50.0, 0.03).cost(7, t) == pytest.approx(50.0 * math.exp(-0.03 * t), rel=1e-14)


def test_continuous_models_cost_less_for_looser_tolerances() -> None:
    models = [ReciprocalPower(1.0, 5.0, 0.5), Reciprocal(0.0, 1.0), Spotts(1.0, 1.0), Exponential(10.0, 0.1)]
    for model in models:
        costs = [model.cost(0, t) for t in TOLERANCES]
        assert all(b < a for a, b in zip(costs, costs[1:])), model


def test_table_returns_its_entries_and_rejects_unknown_grades() -> None:
    table = CostTable({7: 10.0, 5: 30.0, 6: 18.5})
    assert [table.cost(g) for g in (5, 6, 7)] == [30.0, 18.5, 10.0]
    with pytest.raises(ModelError, match=r"grade: found 9; allowed: one of the tabled grades \[5, 6, 7\]"):
        table.cost(9)


@pytest.mark.parametrize(
    "build, key",
    [
        (lambda: ReciprocalPower(1.0, 0.0, 1.0), "b"),
        (lambda: ReciprocalPower(1.0, 2.0, -1.0), "k"),
        (lambda: ReciprocalPower(-1.0, 2.0, 1.0), "a"),
        (lambda: ReciprocalPower(1.0, math.inf, 1.0), "b"),
        (lambda: Reciprocal(1.0, -2.0), "b"),
        (lambda: Spotts(math.nan, 2.0), "a"),
        (lambda: Exponential(0.0, 1.0), "a"),
        (lambda: Exponential(1.0, -0.5), "b"),
        (lambda: ReciprocalPower(True, 1.0, 1.0), "a"),
        (lambda: CostTable({}), "costs"),
        (lambda: CostTable({4: -1.0}), "costs[4]"),
        (lambda: CostTable({4.5: 1.0}), "costs"),
    ],
)
def test_bad_parameters_raise_one_line_model_errors(build, key: str) -> None:
    with pytest.raises(ModelError) as info:
        build()
    assert info.value.key == key
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("build, key", [
    (lambda: Reciprocal(1e15 + 600.0, 2.0), "a"),
    (lambda: ReciprocalPower(1.0, 2e15, 1.0), "b"),
    (lambda: CostTable({4: 3e15}), "costs[4]"),
    (lambda: Reciprocal(1.0, 2.0).cost(5, 2e15), "tolerance_um"),
])
def test_a_cost_beyond_the_largest_accepted_says_the_largest(build, key: str) -> None:
    # The message had said "a finite number >= 0" of 1e15 + 600, which is one.
    with pytest.raises(ModelError) as info:
        build()
    assert info.value.key == key and "at most 1e+15" in str(info.value)


@pytest.mark.parametrize("t", [0.0, -1.0, math.nan, None])
def test_bad_tolerance_raises(t) -> None:
    with pytest.raises(ModelError, match="tolerance_um"):
        Spotts(1.0, 1.0).cost(5, t)


def test_factory_builds_each_model_and_matches_direct_construction() -> None:
    where = "models/m.toml: components.x_guide.cost"
    cases = [
        ({"model": "reciprocal_power", "a": 1.0, "b": 4.0, "k": 1.5}, ReciprocalPower(1.0, 4.0, 1.5)),
        ({"model": "reciprocal", "a": 1.0, "b": 4.0}, Reciprocal(1.0, 4.0)),
        ({"model": "spotts", "a": 1.0, "b": 4.0}, Spotts(1.0, 4.0)),
        ({"model": "exponential", "a": 8.0, "b": 0.2}, Exponential(8.0, 0.2)),
    ]
    for d, direct in cases:
        model = cost_model_from_dict(d, where=where)
        assert type(model) is type(direct)
        for t in TOLERANCES:
            assert model.cost(3, t) == direct.cost(3, t)
        # to_dict is the inverse of the factory
        assert cost_model_from_dict(model.to_dict(), where=where).cost(3, 2.0) == direct.cost(3, 2.0)


def test_factory_table_accepts_string_grade_keys_from_toml() -> None:
    model = cost_model_from_dict({"model": "table", "costs": {"4": 120.0, "5": 80.0}}, where="f.toml: c")
    assert model.cost(4) == 120.0 and model.cost(5) == 80.0


@pytest.mark.parametrize(
    "d, key",
    [
        ({"model": "quadratic", "a": 1.0}, "model"),
        ({"a": 1.0, "b": 2.0}, "model"),
        ({"model": ["reciprocal"], "a": 1.0, "b": 2.0}, "model"),
        ({"model": {"x": 1}, "a": 1.0, "b": 2.0}, "model"),
        ({"model": "spotts", "a": 1.0}, "b"),
        ({"model": "spotts", "a": 1.0, "b": 2.0, "k": 2.0}, "k"),
        ({"model": "exponential", "a": 1.0, "b": -2.0}, "b"),
        ({"model": "table", "costs": {"x": 1.0}}, "costs"),
        ({"model": "table", "costs": [1.0, 2.0]}, "costs"),
    ],
)
def test_factory_errors_name_where_and_key(d: dict, key: str) -> None:
    where = "models/m.toml: components.z_guide.cost"
    with pytest.raises(ModelError) as info:
        cost_model_from_dict(d, where=where)
    assert str(info.value).startswith(where)
    assert info.value.key == key
