"""Tests of machine-level allocation (allocator.design).

Oracles: the exact probability recomputed independently (Jacobian, σ = t/6 from the
standards tables, integration over directions; see test_synthesis), one-grade loosening
of every component (local optimality), brute-force enumeration (allocator.allocation.
brute_force) on the same constraint set, a dense pose grid, and the reciprocal cost
a + b/t evaluated by hand from the TOML cost entries and the standards tables.
"""

from __future__ import annotations

import itertools
import re

import numpy as np
import pytest

from allocator.allocation import design
from allocator.model import standards
from allocator import synthesis
from allocator.allocation import all_optima, brute_force
from allocator.errors import AllocatorError, InfeasibleError
from allocator.model import Machine, machine_from_dict
from allocator.kinematics.errormodel import error_model

from .conftest import parsed_model
from .test_synthesis import (
    SCHEMES,
    dense_grid,
    independent_probability,
    scheme_grades,
    standard_variances,
    grid_minimum,
)

TARGET = 0.667
RADIUS = 0.05


@pytest.fixture(scope="module")
def result(shoe_last: Machine) -> design.Design:
    return design.allocate(shoe_last, target=TARGET, radius=RADIUS, mc_samples=100_000, seed=1)


def min_probability(machine: Machine, grades: dict[str, int], constraints) -> float:
    return min(independent_probability(machine, grades, st, pose, RADIUS) for st, pose in constraints)


def hand_cost(component: str, grade: int) -> float:
    """a + b / t with a, b from the TOML and t (µm) of the component's first rule."""
    spec = parsed_model("shoe_last")["components"][component]
    cost = spec["cost"]
    assert cost["model"] == "reciprocal"  # what the reference model states
    rule = spec["governs"][0]
    t_um = standards.tolerance_um(rule["table"], rule["size"], grade, module_mm=rule.get("module"))
    return cost["a"] + cost["b"] / t_um


# -- the allocation ----------------------------------------------------------------------

def test_result_meets_target_at_its_own_critical_pose(shoe_last: Machine, result: design.Design) -> None:
    stations = sorted({s for s, _ in result.constraints})
    assert result.optimal
    assert result.probability >= TARGET
    # The reported probability is the exact one at the reported pose.
    assert result.probability == pytest.approx(
        independent_probability(shoe_last, result.grades, result.critical.station, result.critical.pose), abs=1e-9)
    # Its own critical pose, searched afresh, and a dense grid over the same stations.
    crit = synthesis.critical_pose(shoe_last, result.grades, stations=stations)
    assert crit.probability >= TARGET
    poses = dense_grid(shoe_last, (15, 16, 73))
    assert min(grid_minimum(shoe_last, result.grades, s, poses, RADIUS)[0] for s in stations) >= TARGET
    # Every constraint holds.
    assert min_probability(shoe_last, result.grades, result.constraints) >= TARGET


def test_result_is_locally_optimal(shoe_last: Machine, result: design.Design) -> None:
    # Loosening any one component by one grade makes it cheaper and breaks the target.
    loosened = 0
    for comp, g in result.grades.items():
        lo, hi = shoe_last.components[comp].grades
        if g == hi:
            continue
        looser = dict(result.grades, **{comp: g + 1})
        assert design.scheme_cost(shoe_last, looser) < result.cost
        assert min_probability(shoe_last, looser, result.constraints) < TARGET, comp
        loosened += 1
    assert loosened >= 1


def test_result_equals_brute_force_in_a_window(shoe_last: Machine, result: design.Design) -> None:
    window = {}
    for comp, g in result.grades.items():
        lo, hi = shoe_last.components[comp].grades
        window[comp] = list(range(max(lo, g - 2), min(hi, g + 2) + 1))
    problem = design.build_problem(shoe_last, result.constraints, target=TARGET, radius=RADIUS, grades=window)
    assert problem.n_assignments == np.prod([len(v) for v in window.values()])
    best = brute_force(problem)
    assert best is not None
    assert best.cost == pytest.approx(result.cost, rel=1e-12)
    assert result.grades in all_optima(problem)


def test_result_equals_brute_force_over_every_grade(shoe_last: Machine, result: design.Design) -> None:
    # 8 x 10 x 10 x 8 x 8 = 51 200 assignments: small enough to enumerate whole.
    problem = design.build_problem(shoe_last, result.constraints, target=TARGET, radius=RADIUS)
    best = brute_force(problem)
    assert best is not None and best.cost == pytest.approx(result.cost, rel=1e-12)
    assert result.grades in all_optima(problem)


def test_result_is_cheaper_than_every_named_scheme_that_meets_target(shoe_last: Machine, result: design.Design) -> None:
    stations = sorted({s for s, _ in result.constraints})
    for name in SCHEMES:
        crit = synthesis.critical_pose(shoe_last, name, stations=stations)
        if crit.probability >= TARGET:
            assert result.cost <= design.scheme_cost(shoe_last, scheme_grades(name)) + 1e-9, name


def test_result_monte_carlo_and_relaxation(shoe_last: Machine, result: design.Design) -> None:
    mc = result.monte_carlo
    assert mc is not None and mc.samples == 100_000 and mc.seed == 1
    assert mc.station == result.critical.station and mc.pose == result.critical.pose
    half = 3.29 * np.sqrt(result.probability * (1 - result.probability) / mc.samples)
    assert abs(mc.p - result.probability) <= half
    rel = result.relaxation
    assert rel is not None and rel["lower_bound"] <= result.cost + 1e-6
    d = result.to_dict()
    assert d["grades"] == result.grades and d["optimal"] is True and d["cost"] == result.cost


def test_allocate_at_user_poses(shoe_last: Machine) -> None:
    poses = [{"z": 350.0, "x": -150.0, "c": 198.0}, {"z": 0.0, "x": 0.0, "c": 90.0}]
    res = design.allocate(shoe_last, target=0.8, stations=[2], poses=poses, mc_samples=0, with_relaxation=False)
    assert res.constraints == [("2", p) for p in poses]
    assert min_probability(shoe_last, res.grades, res.constraints) >= 0.8
    problem = design.build_problem(shoe_last, res.constraints, target=0.8, radius=RADIUS)
    best = brute_force(problem)
    assert best is not None and best.cost == pytest.approx(res.cost, rel=1e-12)
    # With a user's pose list the reported P is the worst of those poses.
    assert res.probability == pytest.approx(min_probability(shoe_last, res.grades, res.constraints), abs=1e-9)


def test_robust_allocation_meets_target_on_every_station(shoe_last: Machine) -> None:
    res = design.allocate(shoe_last, target=TARGET, robust=True, mc_samples=0, with_relaxation=False)
    assert {s for s, _ in res.constraints} == {s.name for s in shoe_last.stations}
    crit = synthesis.critical_pose(shoe_last, res.grades)
    assert crit.probability >= TARGET
    problem = design.build_problem(shoe_last, res.constraints, target=TARGET, radius=RADIUS)
    best = brute_force(problem)
    assert best is not None and best.cost == pytest.approx(res.cost, rel=1e-12)


def test_unreachable_target_names_best_probability(shoe_last: Machine) -> None:
    with pytest.raises(InfeasibleError) as info:
        design.allocate(shoe_last, target=0.99, radius=0.005, mc_samples=0, with_relaxation=False)
    msg = str(info.value)
    assert "\n" not in msg
    found = re.search(r"P = ([0-9.]+) at constraint 'station (\S+) @ ([^']+)'", msg)
    assert found, msg
    pose = {k: float(v) for k, v in (kv.split("=") for kv in found.group(3).split(","))}
    tightest = {c: comp.grades[0] for c, comp in shoe_last.components.items()}
    best = independent_probability(shoe_last, tightest, found.group(2), pose, 0.005)
    assert float(found.group(1)) == pytest.approx(best, abs=2e-6)
    assert best < 0.99


# -- the problem -------------------------------------------------------------------------

def test_build_problem_tables_match_standards(shoe_last: Machine) -> None:
    constraints = [("1", {"z": 350.0, "x": -150.0, "c": 198.0}), ("5", {"z": 100.0, "x": -30.0, "c": 10.0})]
    problem = design.build_problem(shoe_last, constraints, target=0.7, radius=0.04)
    used = set(error_model(shoe_last, 1).parameters) | set(error_model(shoe_last, 5).parameters)
    assert set(problem.parameters) == used and len(problem.parameters) == len(used)
    assert problem.components == tuple(shoe_last.components)
    assert problem.radius == 0.04 and problem.target == 0.7
    col = {p: i for i, p in enumerate(problem.parameters)}
    for j, comp in enumerate(problem.components):
        lo, hi = shoe_last.components[comp].grades
        assert problem.grades[j] == tuple(range(lo, hi + 1))
        for gi, g in enumerate(problem.grades[j]):
            var = standard_variances(shoe_last, dict(scheme_grades("primary"), **{comp: g}))
            governed = [p for p in used if shoe_last.governing_component[p] == comp]
            for p in problem.parameters:
                want = var[p] if p in governed else 0.0
                assert problem.variances[j][gi, col[p]] == pytest.approx(want, rel=1e-12, abs=0.0), (comp, g, p)
            assert problem.costs[j][gi] == pytest.approx(hand_cost(comp, g), rel=1e-12)
    for i, (st, pose) in enumerate(constraints):
        model = error_model(shoe_last, st)
        jac = model.jacobian(pose)
        for k, p in enumerate(model.parameters):
            np.testing.assert_array_equal(problem.jacobians[i][:, col[p]], jac[:, k])
        others = [col[p] for p in problem.parameters if p not in model.parameters]
        assert np.all(problem.jacobians[i][:, others] == 0.0)


def test_build_problem_rejects_bad_input(shoe_last: Machine) -> None:
    pose = {"z": 0.0, "x": 0.0, "c": 0.0}
    with pytest.raises(AllocatorError, match="constraints"):
        design.build_problem(shoe_last, [], target=0.7, radius=0.05)
    with pytest.raises(AllocatorError, match="unknown component"):
        design.build_problem(shoe_last, [("1", pose)], target=0.7, radius=0.05, grades={"spindle": [3]})
    with pytest.raises(AllocatorError, match="worm gear"):
        design.build_problem(shoe_last, [("1", pose)], target=0.7, radius=0.05, grades={"worm gear": [2, 3]})


# -- costs -------------------------------------------------------------------------------

@pytest.mark.parametrize("scheme", SCHEMES)
def test_scheme_cost_is_reciprocal_by_hand(shoe_last: Machine, scheme: str) -> None:
    grades = scheme_grades(scheme)
    want = sum(hand_cost(c, g) for c, g in grades.items())
    assert design.scheme_cost(shoe_last, grades) == pytest.approx(want, rel=1e-12)


def test_component_cost_over_every_grade(shoe_last: Machine) -> None:
    for comp, spec in parsed_model("shoe_last")["components"].items():
        lo, hi = spec["grades"]
        costs = [design.component_cost(shoe_last.components[comp], g) for g in range(lo, hi + 1)]
        assert costs == pytest.approx([hand_cost(comp, g) for g in range(lo, hi + 1)], rel=1e-12)
        # Looser grade, larger tolerance, lower cost.
        assert all(a >= b for a, b in itertools.pairwise(costs))


def test_component_without_cost_model_is_an_error(shoe_last_dict: dict) -> None:
    del shoe_last_dict["components"]["worm gear"]["cost"]
    machine = machine_from_dict(shoe_last_dict, source="my_machine.toml")
    with pytest.raises(AllocatorError, match=r"^my_machine.toml: components.worm gear.cost: found nothing \(no cost model\)"):
        design.scheme_cost(machine, scheme_grades("primary"))
    # The report's table of grade costs names the file too.
    from allocator.report.sections import grade_cost_table

    with pytest.raises(AllocatorError, match=r"^my_machine.toml: components.worm gear.cost: found nothing"):
        grade_cost_table(machine)


def test_a_fixed_cost_per_component_does_not_prove_a_correlated_design(monkeypatch: pytest.MonkeyPatch) -> None:
    # The correlated route proves its design when the lambda_min bound meets the cost. A
    # tolerance relative to the total (1e-9 of 5e12) had closed a gap of 282 once 1e12 was
    # added to every component's cost.
    import copy

    from allocator.allocation import correlated

    monkeypatch.setattr(correlated, "ENUMERATION_LIMIT", 0)
    base = parsed_model("shoe_last")
    base["correlations"] = [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": 0.8}]
    gaps = []
    for fixed in (0.0, 1e12):
        data = copy.deepcopy(base)
        for c in data["components"].values():
            c["cost"]["a"] = c["cost"]["a"] + fixed
        result = design.allocate(machine_from_dict(data, source="x.toml"), mc_samples=0,
                                 with_relaxation=False).allocation
        assert not result.optimal and "not proven" in result.status, fixed
        gaps.append(result.cost - result.lower_bound)
    assert gaps[0] > 100 and gaps[1] == pytest.approx(gaps[0], abs=0.01)
