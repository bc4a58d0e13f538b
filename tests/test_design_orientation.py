"""Least-cost allocation with a limit on the tool-axis deviation.

Oracles: brute-force enumeration of the grouped problem; the unlimited optimum (never
cheaper, and equal for a huge θ); the exact tilt probability of synthesis.orientation.
"""

from __future__ import annotations

import copy

import numpy as np
import pytest

from allocator.allocation import brute_force, design
from allocator.model import machine_from_dict
from allocator.synthesis import orientation as so

from .conftest import parsed_model
from .test_orientation import TWO_ROTARY
from .test_orientation_synthesis import SWIVEL


def _with_costs(data: dict, grades: tuple[int, int] | None = None) -> dict:
    """A model dict whose components all get a reciprocal cost model (and optionally fewer grades)."""
    data = copy.deepcopy(data)
    for k, comp in enumerate(data["components"].values()):
        comp.setdefault("cost", {"model": "reciprocal", "a": 300.0 + 100 * k, "b": 3000.0 + 1000 * k})
        if grades is not None:
            comp["grades"] = list(grades)
    return data


@pytest.fixture(scope="module")
def machines(shoe_last):
    vmc = machine_from_dict(_with_costs(parsed_model("vmc_3axis"), (3, 8)), source="vmc_costs.toml")
    swivel = machine_from_dict(copy.deepcopy(SWIVEL), source="swivel.toml")
    rotary = machine_from_dict(_with_costs(TWO_ROTARY), source="two_rotary.toml")
    return {"shoe_last": shoe_last, "vmc_3axis": vmc, "swivel": swivel, "two_rotary": rotary}


# (target, radius mm, θ rad) per machine: a θ that binds at the unlimited optimum.
CASES = {
    "shoe_last": (0.667, 0.05, 200e-6),
    "vmc_3axis": (0.8, 0.03, 30e-6),
    "swivel": (0.7, 0.05, 60e-6),
    "two_rotary": (0.7, 0.08, 150e-6),
}


def _run(machine, target, radius, theta, **kw):
    return design.allocate(machine, target=target, radius=radius, angle_limit=theta, mc_samples=kw.pop("mc", 0),
                           with_relaxation=False, **kw)


@pytest.mark.parametrize("name", list(CASES))
def test_angle_limited_optimum_equals_brute_force_and_meets_the_joint_target(machines, name):
    machine = machines[name]
    target, radius, theta = CASES[name]
    free = _run(machine, target, radius, None)
    limited = _run(machine, target, radius, theta, mc=20_000)
    problem = design.build_problem(machine, limited.constraints, target=target, radius=radius, angle_limit=theta)
    assert problem.groups == tuple(range(len(limited.constraints))) * 2
    bf = brute_force(problem)
    assert bf is not None
    assert limited.cost == pytest.approx(bf.cost, rel=1e-12)
    # never cheaper than without the limit; the limit binds in these cases
    assert limited.cost >= free.cost - 1e-9
    assert limited.cost > free.cost, name
    # the joint bound at the chosen grades' own critical pose meets the target
    assert limited.joint_bound >= target - 1e-12
    recomputed = so.joint_bound(machine, limited.grades, station=limited.critical.station, pose=limited.critical.pose,
                                radius=radius, angle_limit=theta)
    assert recomputed["p_joint_bound"] == pytest.approx(limited.joint_bound, rel=1e-9)
    assert recomputed["p_tilt"] == pytest.approx(limited.p_tilt, rel=1e-9)
    assert limited.probability == pytest.approx(recomputed["p_position"], rel=1e-9)
    mc = limited.joint_monte_carlo
    assert mc is not None and mc.samples == 20_000 and mc.station == limited.critical.station
    data = limited.to_dict()
    assert data["angle_limit"] == theta and data["joint_bound"] == limited.joint_bound
    assert data["joint_monte_carlo"]["p"] == mc.p
    assert "angle_limit" not in free.to_dict()
    # the cheaper unlimited optimum fails the joint bound somewhere (that is why it costs more)
    worst = so.joint_critical_pose(machine, free.grades, radius=radius, angle_limit=theta)
    assert worst.joint_bound < target


@pytest.mark.parametrize("name", ["shoe_last", "swivel", "vmc_3axis"])
def test_a_huge_angle_limit_gives_the_unlimited_optimum(machines, name):
    machine = machines[name]
    target, radius, _ = CASES[name]
    free = _run(machine, target, radius, None)
    loose = _run(machine, target, radius, 1.0)
    assert loose.grades == free.grades
    assert loose.cost == pytest.approx(free.cost)
    assert loose.p_tilt == pytest.approx(1.0, abs=1e-12)


def test_grouped_problem_values_are_the_joint_bounds(machines):
    machine = machines["swivel"]
    rng = np.random.default_rng(20)
    constraints = [("cut", machine.pose_mapping(rng.uniform(*machine.bounds_internal().T))) for _ in range(3)]
    theta, radius = 50e-6, 0.04
    problem = design.build_problem(machine, constraints, target=0.6, radius=radius, angle_limit=theta)
    for _ in range(5):
        grades = {c: int(rng.integers(3, 9)) for c in machine.components}
        values = problem.combine(problem.probabilities(problem.indices_of(grades)))
        for (st, pose), v in zip(constraints, values):
            want = so.joint_bound(machine, grades, station=st, pose=pose, radius=radius, angle_limit=theta)
            assert v == pytest.approx(want["p_joint_bound"], rel=1e-9, abs=1e-14)


def test_user_poses_with_an_angle_limit(machines):
    machine = machines["swivel"]
    poses = [{"x": 300.0, "b": 60.0, "c": 0.0}, {"x": -300.0, "b": -60.0, "c": 90.0}]
    res = _run(machine, 0.7, 0.05, 60e-6, poses=poses)
    problem = design.build_problem(machine, res.constraints, target=0.7, radius=0.05, angle_limit=60e-6)
    assert res.cost == pytest.approx(brute_force(problem).cost)
    values = [so.joint_bound(machine, res.grades, station="cut", pose=p, radius=0.05, angle_limit=60e-6)["p_joint_bound"]
              for p in poses]
    assert res.joint_bound == pytest.approx(min(values), rel=1e-9)
    # The critical pose is one where the bound is least (these two poses tie by symmetry).
    assert values[poses.index(res.critical.pose)] == pytest.approx(min(values), rel=1e-9)
