"""Per-component error shapes (``distribution`` in a model file): draws, Monte Carlo, report.

Oracles: scipy.stats distributions (truncnorm, uniform) for the convention and the draws,
sample moments, the tolerance bands of the standards tables, and independent numpy
draws pushed through the exact batch error model for the Monte Carlo fractions.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
from scipy import stats

from allocator import synthesis
from allocator.errors import ModelError
from allocator.kinematics.errormodel import error_model
from allocator.model import Machine, load_model, machine_from_dict
from allocator.model.distributions import SHAPES, TRUNCATION_C, from_standard_normal
from allocator.model.tolerances import sigmas
from allocator.report.sections import distribution_comparison
from allocator.synthesis import montecarlo

from .conftest import parsed_model
from .test_correlations import XY, XY_POSE
from .test_synthesis import standard_bands

SHOE_POSE = {"z": 350.0, "x": -150.0, "c": 30.0}
SHAPED = {"x guide rail": "uniform", "z guide rail": "truncated_normal", "reducer housing": "uniform"}


def shaped(data: dict, shapes: dict[str, str], source: str = "shaped.toml") -> Machine:
    data = copy.deepcopy(data)
    for comp, shape in shapes.items():
        data["components"][comp]["distribution"] = shape
    return machine_from_dict(data, source=source)


def test_truncation_convention_gives_sigma_exactly() -> None:
    # A unit normal cut at ±c has sd τ(c); the cut at ±3σ with sd σ needs c = 3 τ(c).
    c = TRUNCATION_C
    assert abs(stats.truncnorm(-c, c).std() * 3.0 / c - 1.0) < 1e-12
    assert 2.9 < c < 3.0


def test_shapes_from_standard_normals_have_sigma_and_support() -> None:
    z = np.random.default_rng(4).standard_normal((400_000, 3))
    sigma = np.array([0.5, 2.0, 3.0])
    x = from_standard_normal(z, sigma, ("normal", "uniform", "truncated_normal"))
    n = len(x)
    np.testing.assert_allclose(x.std(axis=0), sigma, rtol=6 / math.sqrt(2 * n) * 2)
    np.testing.assert_allclose(x.mean(axis=0), 0.0, atol=6 * sigma.max() / math.sqrt(n))
    assert np.abs(x[:, 1]).max() <= math.sqrt(3) * 2.0 and np.abs(x[:, 2]).max() <= 3 * 3.0
    # Whole distributions, against scipy's: Kolmogorov-Smirnov at a strict level.
    assert stats.kstest(x[:, 1], stats.uniform(-math.sqrt(3) * 2, 2 * math.sqrt(3) * 2).cdf).pvalue > 1e-3
    c = TRUNCATION_C
    assert stats.kstest(x[:, 2], stats.truncnorm(-c, c, scale=9.0 / c).cdf).pvalue > 1e-3
    assert stats.kstest(x[:, 0], stats.norm(scale=0.5).cdf).pvalue > 1e-3


def test_distribution_key_loads_and_defaults_to_normal(shoe_last_dict: dict, shoe_last: Machine) -> None:
    m = shaped(shoe_last_dict, SHAPED)
    assert {c.name: c.distribution for c in m.components.values()} == {
        "cutter support": "normal", "worm gear": "normal", **SHAPED}
    assert all(c.distribution == "normal" for c in shoe_last.components.values())


def test_bad_distribution_is_one_line(shoe_last_dict: dict) -> None:
    with pytest.raises(ModelError) as info:
        shaped(shoe_last_dict, {"worm gear": "cauchy"}, source="bad_shape.toml")
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith('bad_shape.toml: components.worm gear.distribution: found \'cauchy\'')
    for s in SHAPES:
        assert repr(s) in msg


def test_exact_probability_does_not_depend_on_the_shape(shoe_last_dict: dict, shoe_last: Machine) -> None:
    m = shaped(shoe_last_dict, SHAPED)
    a = synthesis.probability(m, "primary", station="1", pose=SHOE_POSE)
    assert a == synthesis.probability(shoe_last, "primary", station="1", pose=SHOE_POSE)


def test_drawn_errors_have_the_grade_sigma_and_the_shape(shoe_last_dict: dict, shoe_last: Machine) -> None:
    m = shaped(shoe_last_dict, SHAPED)
    n = 200_000
    deltas, _ = montecarlo.sample_errors(m, "primary", station="1", pose=SHOE_POSE, samples=n, seed=8)
    plain, _ = montecarlo.sample_errors(shoe_last, "primary", station="1", pose=SHOE_POSE, samples=n, seed=8)
    bands = standard_bands(shoe_last, dict(parsed_model("shoe_last")["schemes"]["primary"]))
    owner = m.governing_component
    for p, d in deltas.items():
        sigma = bands[p] / 6.0
        shape = m.components[owner[p]].distribution
        assert abs(d.std() / sigma - 1.0) < 5 / math.sqrt(n), (p, shape)
        if shape == "uniform":
            assert np.abs(d).max() <= math.sqrt(3) * sigma * (1 + 1e-12)
            assert np.abs(d).max() > 0.99 * math.sqrt(3) * sigma
        elif shape == "truncated_normal":
            assert np.abs(d).max() <= bands[p] / 2.0 * (1 + 1e-12)
        else:
            # Normal components keep the kernel's own stream: the same draws as without shapes.
            np.testing.assert_array_equal(d, plain[p])


def numpy_fraction(machine: Machine, grades, station: str, pose, radius: float, n: int, seed: int) -> float:
    """Independent draws from scipy's distributions, through the exact batch model."""
    model = error_model(machine, station)
    sd = sigmas(machine, grades)
    rng = np.random.default_rng(seed)
    c = TRUNCATION_C
    cols = []
    for p in model.parameters:
        shape = machine.components[machine.governing_component[p]].distribution
        s = sd[p]
        if shape == "normal":
            cols.append(rng.normal(0.0, s, n))
        elif shape == "uniform":
            cols.append(rng.uniform(-math.sqrt(3) * s, math.sqrt(3) * s, n))
        else:
            cols.append(stats.truncnorm(-c, c, scale=3 * s / c).rvs(n, random_state=rng))
    delta = np.stack(cols, axis=1)
    e = model.errors(np.tile(machine.pose_vector(pose), (n, 1)), delta)
    return float(np.mean(np.einsum("ij,ij->i", e, e) <= radius ** 2))


CASES = [("shoe_last", SHAPED, "primary", "1", SHOE_POSE),
         ("xy", {"x rail": "uniform", "y rail": "truncated_normal"}, "nominal", "spot", XY_POSE),
         ("vmc_3axis", None, None, None, None),
         ("five_axis", None, None, None, None)]


@pytest.mark.parametrize("name,shapes,grades,station,pose", CASES, ids=[c[0] for c in CASES])
def test_shaped_monte_carlo_agrees_with_independent_draws(name, shapes, grades, station, pose) -> None:
    data = copy.deepcopy(XY) if name == "xy" else parsed_model(name)
    if shapes is None:
        # Every other component uniform, the rest truncated.
        shapes = {c: ("uniform" if i % 2 else "truncated_normal") for i, c in enumerate(data["components"])}
        grades = next(iter(data["schemes"]))
    m = shaped(data, shapes, source=f"{name}_shaped.toml")
    if station is None:
        crit = synthesis.critical_pose(m, grades)
        station, pose = crit.station, crit.pose
    # A radius near the middle of the distribution, where the shape shows most.
    radius = float(np.sqrt(np.trace(synthesis.covariance(m, grades, station=station, pose=pose))))
    n = 200_000
    est = montecarlo.simulate(m, grades, station=station, pose=pose, radius=radius, samples=n, seed=21)
    ref = numpy_fraction(m, grades, station, pose, radius, n, seed=22)
    half = 3.29 * math.sqrt(2 * est.p * (1 - est.p) / n)  # two independent estimates, 99.9 %
    assert abs(est.p - ref) < half, (est.p, ref, half)
    assert montecarlo.simulate(m, grades, station=station, pose=pose, radius=radius, samples=n, seed=21).hits == est.hits
    if name == "shoe_last":
        # The test can fail: forcing every component normal moves P outside the interval.
        normal = montecarlo.simulate(m, grades, station=station, pose=pose, radius=radius, samples=n, seed=21,
                                     distribution="normal")
        assert abs(normal.p - ref) > half, (normal.p, ref, half)


def test_joint_monte_carlo_draws_the_model_shapes(shoe_last_dict: dict) -> None:
    from allocator.synthesis import orientation

    m = shaped(shoe_last_dict, SHAPED)
    radius = float(np.sqrt(np.trace(synthesis.covariance(m, "primary", station="1", pose=SHOE_POSE))))
    n = 200_000
    kw = dict(station="1", pose=SHOE_POSE, radius=radius, angle_limit=150e-6, samples=n, seed=21)
    est = orientation.joint_monte_carlo(m, "primary", **kw)
    ref = numpy_fraction(m, "primary", "1", SHOE_POSE, radius, n, seed=22)
    half = 3.29 * math.sqrt(2 * est.p_position * (1 - est.p_position) / n)
    assert abs(est.p_position - ref) < half, (est.p_position, ref, half)
    # The test can fail: with every component forced normal the marginal moves outside.
    normal = orientation.joint_monte_carlo(m, "primary", **kw, distribution="normal")
    assert abs(normal.p_position - ref) > half, (normal.p_position, ref, half)
    assert orientation.joint_monte_carlo(m, "primary", **kw).hits == est.hits


def test_report_section_compares_exact_and_monte_carlo_per_shape() -> None:
    m = shaped(copy.deepcopy(XY), {"x rail": "uniform"}, source="xy.toml")
    radius = float(np.sqrt(np.trace(synthesis.covariance(m, "nominal", station="spot", pose=XY_POSE))))
    sec = distribution_comparison(m, "nominal", station="spot", pose=XY_POSE, radius=radius, samples=100_000, seed=2)
    rows = sec.data["rows"]
    assert list(rows) == [*SHAPES, "model file"]
    exact = synthesis.probability(m, "nominal", station="spot", pose=XY_POSE, radius=radius)
    for label, row in rows.items():
        assert row["exact"] == exact
        shape = None if label == "model file" else label
        est = montecarlo.simulate(m, "nominal", station="spot", pose=XY_POSE, radius=radius, samples=100_000,
                                  seed=2, shape=shape)
        assert row["monte_carlo"] == est.p and row["difference"] == est.p - exact
        assert f"| {label} | {exact:.4f} |" in sec.text
    lo, hi = rows["normal"]["ci"]
    assert lo - 0.005 <= exact <= hi + 0.005  # first order and normal: agree up to the chain's nonlinearity
    # Uniform errors with the same σ put less mass near the centre than the Gaussian at r = RMS.
    assert rows["uniform"]["monte_carlo"] != rows["normal"]["monte_carlo"]


def test_check_command_lists_shapes_and_correlations(tmp_path, capsys) -> None:
    import json

    from allocator.cli import main
    from allocator.model import builtin_models

    text = builtin_models()["shoe_last"].read_text(encoding="utf-8")
    text = text.replace('[components."worm gear"]\n', '[components."worm gear"]\ndistribution = "truncated_normal"\n', 1)
    path = tmp_path / "shaped.toml"
    path.write_text(text + '\n[[correlations]]\ncomponents = ["worm gear"]\ncoefficient = 0.25\n', encoding="utf-8")
    assert main(["check", str(path), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["components"]["worm gear"]["distribution"] == "truncated_normal"
    assert "distribution" not in data["components"]["x guide rail"]
    assert data["correlations"][0]["coefficient"] == 0.25
    assert sorted(data["correlations"][0]["parameters"]) == sorted(f"o-b{i}.mot.az" for i in range(1, 7))
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "worm gear: grades 3..10, 6 parameters, truncated_normal" in out and "rho = 0.25" in out
