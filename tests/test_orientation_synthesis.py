"""Tool-axis synthesis: exact first-order P(deviation ≤ θ), joint Monte Carlo, correlation bound.

Oracles: a one-dimensional quadrature of the rank-2 quadratic form (independent of the
Laplace-inversion method of allocator.prob); a large first-order Monte Carlo of ‖T δ‖; the
nonlinear Monte Carlo; the Gaussian correlation inequality P(A ∩ B) ≥ P(A)·P(B) checked
against the Monte Carlo joint probability's 99.9 % interval on random cases.
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
from scipy import integrate, stats

from allocator.errors import AllocatorError
from allocator.kinematics.errormodel import error_model
from allocator.model import machine_from_dict
from allocator.model.tolerances import variances
from allocator.prob import wilson_interval
from allocator.synthesis import orientation as so
from allocator.synthesis.exact import covariance

from .conftest import parsed_model, random_poses
from .test_orientation import TWO_ROTARY

ALL6 = ["ex", "ey", "ez", "ax", "ay", "az"]
# A swivel-head machine written here: X and a B head (about y) on the tool side, a rotary
# table C on the part side, three components with cost models.
SWIVEL: dict[str, Any] = {
    "machine": {"name": "swivel-head test machine", "base": "bed"},
    "variables": {
        "x": {"kind": "length", "range": [-300, 300]},
        "b": {"kind": "angle", "range": [-60, 60]},
        "c": {"kind": "angle", "range": [0, 360]},
    },
    "bodies": {
        "table": {"parent": "bed", "joint": "revolute", "axis": [0, 0, 1], "variable": "c",
                  "translation": [0, 0, 100], "errors": {"pos": ["ex", "ey", "ax", "ay"], "mot": ALL6}},
        "slide": {"parent": "bed", "joint": "prismatic", "axis": [1, 0, 0], "variable": "x",
                  "translation": [0, 0, 600], "errors": {"mot": ALL6}},
        "head": {"parent": "slide", "joint": "revolute", "axis": [0, 1, 0], "variable": "b",
                 "translation": [0, 0, -100], "errors": {"pos": ["ex", "ez", "ax", "az"], "mot": ALL6}},
    },
    "stations": [{"name": "cut", "part": "table", "tool": "head", "tool_point": [0, 0, -250]}],
    "components": {
        "table bearing": {"grades": [3, 8], "cost": {"model": "reciprocal", "a": 500.0, "b": 5000.0}, "governs": [
            {"parameters": ["bed-table.*.e*"], "table": "iso286", "size": 300.0},
            {"parameters": ["bed-table.*.a*"], "table": "gbt1184_B3", "size": 300.0, "span": 300.0}]},
        "x guide": {"grades": [3, 8], "cost": {"model": "reciprocal", "a": 400.0, "b": 4000.0}, "governs": [
            {"parameters": ["bed-slide.*.e*"], "table": "gbt1184_B1", "size": 600.0},
            {"parameters": ["bed-slide.*.a*"], "table": "gbt1184_B3", "size": 600.0, "span": 400.0}]},
        "head bearing": {"grades": [3, 8], "cost": {"model": "reciprocal", "a": 700.0, "b": 7000.0}, "governs": [
            {"parameters": ["slide-head.*.e*"], "table": "iso286", "size": 200.0},
            {"parameters": ["slide-head.*.a*"], "table": "gbt1184_B3", "size": 200.0, "span": 200.0}]},
    },
    "schemes": {"nominal": {"table bearing": 5, "x guide": 5, "head bearing": 5},
                "fine": {"table bearing": 4, "x guide": 4, "head bearing": 4}},
    "budget": {"scheme": "nominal", "fraction": 1.0},
}


@pytest.fixture(scope="module")
def swivel():
    return machine_from_dict(copy.deepcopy(SWIVEL), source="swivel.toml")


@pytest.fixture(scope="module")
def two_rotary():
    return machine_from_dict(copy.deepcopy(TWO_ROTARY), source="two_rotary.toml")


@pytest.fixture(scope="module")
def machines(shoe_last, vmc, two_rotary, swivel):
    return {"shoe_last": shoe_last, "vmc_3axis": vmc, "two_rotary": two_rotary, "swivel": swivel}


def _random_grades(machine, rng) -> dict[str, int]:
    return {c: int(rng.integers(comp.grades[0], comp.grades[1] + 1)) for c, comp in machine.components.items()}


def _pose(machine, rng) -> dict[str, float]:
    return machine.pose_mapping(random_poses(machine, rng, 1)[0])


def _quadrature(cov: np.ndarray, theta: float) -> float:
    """P(‖t‖ ≤ θ) for t ~ N(0, cov) of rank ≤ 2 by a 1-D integral over the first principal axis."""
    lam = np.sort(np.clip(np.linalg.eigvalsh(cov), 0, None))[::-1]
    l1, l2 = lam[0], lam[1]
    assert lam[2] <= 1e-12 * l1  # rank 2: the third direction is the tool axis itself
    if l2 <= 1e-14 * l1:
        return float(stats.chi2.cdf(theta ** 2 / l1, 1))
    zmax = theta / np.sqrt(l1)
    f = lambda z: stats.norm.pdf(z) * stats.chi2.cdf((theta ** 2 - l1 * z * z) / l2, 1)
    return float(2 * integrate.quad(f, 0, zmax, epsabs=1e-13, epsrel=1e-11, limit=200)[0])


def _theta_for(cov: np.ndarray, rng) -> float:
    return float(np.sqrt(np.trace(cov)) * rng.uniform(0.4, 2.0))


def test_tilt_covariance_is_rank_two_and_p_tilt_matches_quadrature(machines):
    rng = np.random.default_rng(10)
    for name, machine in machines.items():
        for _ in range(3):
            grades, pose = _random_grades(machine, rng), _pose(machine, rng)
            st = int(rng.integers(1, len(machine.stations) + 1))
            cov = so.tilt_covariance(machine, grades, station=st, pose=pose)
            a = error_model(machine, st).nominal_tool_axis(pose)
            np.testing.assert_allclose(cov @ a, 0.0, atol=1e-12 * np.trace(cov))
            theta = _theta_for(cov, rng)
            got = so.tilt_probability(machine, grades, station=st, pose=pose, angle_limit=theta)
            assert got == pytest.approx(_quadrature(cov, theta), abs=1e-9), name


def test_p_tilt_matches_first_order_and_nonlinear_monte_carlo(machines):
    rng = np.random.default_rng(11)
    n = 200_000
    for name, machine in machines.items():
        grades, pose = _random_grades(machine, rng), _pose(machine, rng)
        model = error_model(machine, 1)
        var = variances(machine, grades)
        sigma = np.sqrt([var[p] for p in model.parameters])
        cov = so.tilt_covariance(machine, grades, station=1, pose=pose)
        theta = float(np.sqrt(np.trace(cov)))  # P around 0.6: the binomial error is largest there
        exact = so.tilt_probability(machine, grades, station=1, pose=pose, angle_limit=theta)
        d = rng.standard_normal((n, len(sigma))) * sigma
        first = np.mean(np.linalg.norm(d @ model.tilt_jacobian(pose).T, axis=1) <= theta)
        se = np.sqrt(exact * (1 - exact) / n)
        assert abs(first - exact) < 4.5 * se, name
        mc = so.joint_monte_carlo(machine, grades, station=1, pose=pose, radius=1e3, angle_limit=theta,
                                  samples=n, seed=3)
        # radius 1e3 mm: the position event is sure, so the joint fraction is the tilt fraction
        assert mc.p == mc.p_tilt and mc.p_position == 1.0
        assert abs(mc.p_tilt - exact) < 4.5 * se + 2e-3, name  # + the nonlinear chain's share


def test_p_tilt_is_monotone_in_grades(machines):
    rng = np.random.default_rng(12)
    for name, machine in machines.items():
        pose = _pose(machine, rng)
        base = {c: comp.grades[0] for c, comp in machine.components.items()}
        cov = so.tilt_covariance(machine, base, station=1, pose=pose)
        theta = 2 * float(np.sqrt(np.trace(cov)))
        for c, comp in machine.components.items():
            grades = dict(base)
            values = []
            for g in range(comp.grades[0], comp.grades[1] + 1):
                grades[c] = g
                values.append(so.tilt_probability(machine, grades, station=1, pose=pose, angle_limit=theta))
            assert all(b <= a + 1e-12 for a, b in zip(values, values[1:])), (name, c, values)
        tight = so.tilt_probability(machine, base, station=1, pose=pose, angle_limit=theta)
        loose = so.tilt_probability(machine, {c: comp.grades[1] for c, comp in machine.components.items()},
                                    station=1, pose=pose, angle_limit=theta)
        assert loose < tight, name


def test_correlation_bound_never_above_the_monte_carlo_interval(machines):
    """P_pos·P_tilt ≤ upper end of the 99.9 % Wilson interval of the nonlinear joint MC."""
    rng = np.random.default_rng(13)
    names = list(machines)
    worst = np.inf
    for k in range(16):
        machine = machines[names[k % len(names)]]
        grades, pose = _random_grades(machine, rng), _pose(machine, rng)
        st = int(rng.integers(1, len(machine.stations) + 1))
        cov_p = covariance(machine, grades, station=st, pose=pose)
        radius = float(np.sqrt(np.trace(cov_p)) * rng.uniform(0.5, 2.0))
        theta = _theta_for(so.tilt_covariance(machine, grades, station=st, pose=pose), rng)
        bound = so.joint_bound(machine, grades, station=st, pose=pose, radius=radius, angle_limit=theta)
        assert bound["p_joint_bound"] == pytest.approx(bound["p_position"] * bound["p_tilt"], rel=1e-15)
        mc = so.joint_monte_carlo(machine, grades, station=st, pose=pose, radius=radius, angle_limit=theta,
                                  samples=40_000, seed=k, confidence=0.999)
        assert mc.ci[0] <= mc.p <= mc.ci[1]
        assert bound["p_joint_bound"] <= mc.ci[1], (names[k % len(names)], grades, pose, radius, theta)
        # the marginals of the same draws agree with the exact first-order values
        assert mc.p_position == pytest.approx(bound["p_position"], abs=0.02)
        assert mc.p_tilt == pytest.approx(bound["p_tilt"], abs=0.02)
        worst = min(worst, mc.ci[1] - bound["p_joint_bound"])
    assert worst >= 0


def test_joint_monte_carlo_is_seeded_and_its_interval_is_wilson(swivel):
    pose = {"x": 120.0, "b": 30.0, "c": 45.0}
    kw = dict(station="cut", pose=pose, radius=0.03, angle_limit=40e-6, samples=30_000)
    a = so.joint_monte_carlo(swivel, "nominal", seed=5, **kw)
    b = so.joint_monte_carlo(swivel, "nominal", seed=5, **kw)
    c = so.joint_monte_carlo(swivel, "nominal", seed=6, **kw)
    assert a.to_dict() | {"elapsed_s": 0} == b.to_dict() | {"elapsed_s": 0}
    assert a.hits != c.hits
    assert a.ci == pytest.approx(tuple(wilson_interval(a.hits, a.samples, confidence=0.95)))
    assert a.p <= min(a.p_position, a.p_tilt)


def test_joint_critical_pose_is_the_grid_minimum_or_better(swivel, two_rotary):
    for machine in (swivel, two_rotary):
        theta = 60e-6
        crit = so.joint_critical_pose(machine, "nominal", radius=0.05, angle_limit=theta)
        assert crit.joint_bound == pytest.approx(crit.probability * crit.p_tilt, rel=1e-12)
        again = so.joint_bound(machine, "nominal", station=crit.station, pose=crit.pose, radius=0.05, angle_limit=theta)
        assert again["p_joint_bound"] == pytest.approx(crit.joint_bound, rel=1e-9)
        rng = np.random.default_rng(14)
        for _ in range(25):  # no random pose beats it by more than the refinement tolerance
            pose = _pose(machine, rng)
            val = so.joint_bound(machine, "nominal", station=crit.station, pose=pose, radius=0.05, angle_limit=theta)
            assert val["p_joint_bound"] >= crit.joint_bound - 1e-6


@pytest.mark.parametrize("bad", [0.0, -1e-6, float("nan"), float("inf"), "20urad", True, 1e-300, 9.9e-13])
def test_bad_angle_limit_is_one_line(swivel, bad):
    with pytest.raises(AllocatorError) as err:
        so.tilt_probability(swivel, "nominal", station=1, pose={"x": 0, "b": 0, "c": 0}, angle_limit=bad)
    assert "\n" not in str(err.value) and "angle_limit" in str(err.value) and "at least 1e-12" in str(err.value)


def test_an_angle_limit_below_the_floor_is_refused_by_allocate(swivel):
    import allocator

    with pytest.raises(AllocatorError, match=r"^angle_limit: found 1e-300; allowed: a finite angle in rad, at least 1e-12$"):
        allocator.allocate(swivel, target=0.6, radius=0.05, angle_limit=1e-300, mc_samples=0)

