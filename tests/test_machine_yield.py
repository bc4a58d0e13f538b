"""Whole-machine yield: the Gaussian-correlation bound Π P_i, the Monte Carlo yield, and the
least-cost design for a yield target.

Oracles:

- Π P_i (exact first-order, per station) ≤ the Monte Carlo yield's 99.9 % Wilson upper
  limit, on random grades and poses (one pose for all stations, and a pose per station);
- stations that share no parameter: the yield is the product, up to Monte Carlo noise;
- the yield-target allocation against brute force over every grade assignment of a
  small machine (the bound of each assignment from the same critical-pose search);
- the report section and the CLI against the library; bad input: one line, exit 2.
"""

from __future__ import annotations

import itertools
import json
import tomllib

import numpy as np
import pytest

import allocator
from allocator.allocation import design
from allocator.cli import main
from allocator.errors import AllocatorError
from allocator.report import sections
from allocator.synthesis import montecarlo

from .conftest import random_poses
from .test_certificate import two_axis_text


def independent_text() -> str:
    """Two tools on two separate slides over one error-free table: no shared parameter."""
    slides = []
    for name, axis, x0 in (("left", [1, 0, 0], -200.0), ("right", [0, 1, 0], 200.0)):
        slides.append(f"""
[bodies.{name}]
parent = "bed"
joint = "prismatic"
axis = {axis}
variable = "s"
translation = [{x0}, 0.0, 300.0]
errors = {{ mot = ["ex", "ey", "ez", "ax", "ay", "az"] }}
[[stations]]
name = "{name} tool"
part = "bed"
tool = "{name}"
tool_point = [0.0, 0.0, -150.0]
[components."{name} guide"]
grades = [4, 7]
cost = {{ model = "reciprocal", a = 200.0, b = 4000.0 }}
[[components."{name} guide".governs]]
parameters = ["bed-{name}.mot.e*"]
table = "gbt1184_B1"
size = 300.0
[[components."{name} guide".governs]]
parameters = ["bed-{name}.mot.a*"]
table = "gbt1184_B3"
size = 300.0
span = 200.0
""")
    return """
[machine]
name = "two independent heads"
base = "bed"
[variables.s]
kind = "length"
range = [0.0, 300.0]
""" + "".join(slides) + """
[schemes.fine]
"left guide" = 5
"right guide" = 6
[budget]
scheme = "fine"
fraction = 1.0
"""


def from_text(text: str) -> allocator.Machine:
    return allocator.machine_from_dict(tomllib.loads(text), source="<test>")


@pytest.fixture(scope="module")
def small() -> allocator.Machine:
    return from_text(two_axis_text())


def product_bound(machine, grades, poses: dict[str, dict], radius: float) -> float:
    return float(np.prod([allocator.probability(machine, grades, station=s, pose=p, radius=radius)
                          for s, p in poses.items()]))


def test_bound_below_monte_carlo_yield_on_random_cases(shoe_last, small) -> None:
    rng = np.random.default_rng(21)
    cases = [(shoe_last, 0)] + [(small, k) for k in range(1, 5)]
    for machine, case in cases:
        grades = {c: int(rng.choice(comp.grade_values)) for c, comp in machine.components.items()}
        radius = float(rng.uniform(0.04, 0.07)) if machine is shoe_last else float(rng.uniform(0.008, 0.03))
        q = random_poses(machine, rng, len(machine.stations))
        if case % 2 == 0:
            one = machine.pose_mapping(q[0])
            poses = {s.name: one for s in machine.stations}
            mc = montecarlo.machine_yield(machine, grades, pose=one, radius=radius, samples=40_000, seed=case)
        else:
            poses = {s.name: machine.pose_mapping(q[i]) for i, s in enumerate(machine.stations)}
            mc = montecarlo.machine_yield(machine, grades, poses=poses, radius=radius, samples=40_000, seed=case)
        bound = product_bound(machine, grades, poses, radius)
        assert bound <= mc["ci999"][1]
        assert mc["ci999"][0] <= mc["ci"][0] <= mc["p"] <= mc["ci"][1] <= mc["ci999"][1]
        # The joint event is inside every single one: the yield is below the smallest P.
        assert mc["p"] <= min(mc["per_station"].values())
        again = montecarlo.machine_yield(machine, grades, poses=poses, radius=radius, samples=40_000, seed=case)
        assert again["p"] == mc["p"]


def test_independent_stations_yield_is_the_product() -> None:
    machine = from_text(independent_text())
    radius = 0.01
    for grades in ({"left guide": 5, "right guide": 6}, {"left guide": 7, "right guide": 4}):
        got = design.yield_bound(machine, grades, radius=radius)
        poses = {s: v["pose"] for s, v in got["per_station"].items()}
        mc = montecarlo.machine_yield(machine, grades, poses=poses, radius=radius, samples=200_000, seed=4)
        assert 0.05 < got["bound"] < 0.95
        assert mc["ci999"][0] <= got["bound"] <= mc["ci999"][1]
        # And the product of the same draws' per-station fractions agrees with the joint fraction.
        assert np.prod(list(mc["per_station"].values())) == pytest.approx(mc["p"], abs=4e-3)


GRID = {"x": 4, "c": 12}


def test_yield_target_allocation_equals_brute_force(small: allocator.Machine) -> None:
    radius = 0.02
    names = list(small.components)
    table = {}
    for combo in itertools.product(*(small.components[c].grade_values for c in names)):
        g = dict(zip(names, combo))
        table[combo] = (design.yield_bound(small, g, radius=radius, grid=GRID)["bound"], design.scheme_cost(small, g))
    bounds = sorted(b for b, _ in table.values())
    assert bounds[0] < 0.5 < bounds[-1]
    for target in (float(np.quantile(bounds, 0.4)), float(np.quantile(bounds, 0.75))):
        res = design.allocate(small, yield_target=target, radius=radius, grid=GRID, mc_samples=20_000,
                              with_relaxation=False)
        best = min(c for b, c in table.values() if b >= target)
        assert res.cost == pytest.approx(best)
        y = res.machine_yield
        assert y["bound"] >= target and res.optimal
        assert y["bound"] == pytest.approx(table[tuple(res.grades[c] for c in names)][0])
        assert y["bound"] <= y["monte_carlo"]["ci999"][1]
        # The per-station optimum: every station P >= target, by brute force too.
        ps = y["per_station_optimum"]
        per_station_best = min(design.scheme_cost(small, dict(zip(names, k))) for k in table
                               if min(v["probability"] for v in design.yield_bound(
                                   small, dict(zip(names, k)), radius=radius, grid=GRID)["per_station"].values()) >= target)
        assert ps["cost"] == pytest.approx(per_station_best)
        assert y["extra_cost"] == pytest.approx(res.cost - ps["cost"]) and y["extra_cost"] >= -1e-9
        assert set(res.to_dict()["machine_yield"]) >= {"bound", "per_station", "monte_carlo", "per_station_optimum"}


def test_report_section_and_cli(small: allocator.Machine, tmp_path, capsys) -> None:
    sec = sections.machine_yield_section(small, "fine", radius=0.02, samples=20_000, seed=1, grid=GRID)
    lib = design.yield_bound(small, "fine", radius=0.02, grid=GRID)
    assert sec.data["bound"] == pytest.approx(lib["bound"])
    assert "buyer of the machine" in sec.text and "buyer of its parts" in sec.text
    for s, v in lib["per_station"].items():
        assert f"{v['probability']:.4f}" in sec.text and s in sec.text
    path = tmp_path / "small.toml"
    path.write_text(two_axis_text())
    assert main(["allocate", str(path), "--yield-target", "0.5", "--radius", "0.02", "--grid", "x=4,c=12",
                 "--samples", "5000", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    res = design.allocate(small, yield_target=0.5, radius=0.02, grid=GRID, mc_samples=5000, with_relaxation=False)
    assert data["grades"] == res.grades and data["machine_yield"]["bound"] == pytest.approx(res.machine_yield["bound"])
    for bad in (["--yield-target", "1.5"], ["--yield-target", "0.5", "--certify"],
                ["--yield-target", "0.5", "--pose", "x=0,c=0"]):
        assert main(["allocate", str(path), *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("allocator: error:")
    with pytest.raises(AllocatorError, match="exactly one"):
        montecarlo.machine_yield(small, "fine", samples=10)


def test_machine_yield_draws_the_model_s_correlations(tmp_path) -> None:
    # One station: the per-station fraction of the shared draw must follow the correlated
    # exact P (first order ≈ nonlinear here), and not the independent one.
    from allocator import synthesis
    from allocator.model import builtin_models

    text = builtin_models()["vmc_3axis"].read_text(encoding="utf-8")
    path = tmp_path / "vmc_corr.toml"
    path.write_text(text + '\n[[correlations]]\ncomponents = ["x axis", "y axis", "z axis"]\ncoefficient = 0.9\n',
                    encoding="utf-8")
    corr, plain = allocator.load_model(path), allocator.load_model("vmc_3axis")
    pose = {"x": 300.0, "y": 250.0, "z": -300.0}
    radius = 0.018
    p_corr = synthesis.probability(corr, "standard", station=1, pose=pose, radius=radius)
    p_plain = synthesis.probability(plain, "standard", station=1, pose=pose, radius=radius)
    got = montecarlo.machine_yield(corr, "standard", pose=pose, radius=radius, samples=200_000, seed=3)
    lo, hi = got["ci999"]
    assert abs(p_corr - p_plain) > 3 * (hi - lo), (p_corr, p_plain)
    assert lo - 2e-3 <= p_corr <= hi + 2e-3 and not lo - 2e-3 <= p_plain <= hi + 2e-3
