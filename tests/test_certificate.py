"""The workspace certificate (:func:`allocator.certify`) against independent oracles.

- interval enclosures of the Jacobian against the Jacobian at random points of the box;
- every box bound below the exact P at random poses inside the box (the Loewner bound,
  tested on samples, as the issue asks), on every built-in model and a machine written here;
- the certified bound ≤ the minimum of a dense check set ≤ bound + gap, on random grade
  assignments;
- a machine with a planted narrow dip between the points of the default search design:
  the critical-pose search misses it, the certificate finds it, and ``allocate(certify=True)``
  grows the constraint poses until the certificate holds;
- the CLI against the library, and one line plus exit code 2 for bad input.
"""

from __future__ import annotations

import json
import tomllib

import numpy as np
import pytest

import allocator
from allocator.errors import AllocatorError
from allocator.allocation import design
from allocator.analysis import designs
from allocator.cli import main
from allocator.model.correlations import correlation_factor, machine_correlation
from allocator.model.tolerances import variances
from allocator.prob import ball_probability
from allocator.synthesis import certificate as cert_mod
from allocator.synthesis import exact

from .conftest import random_poses


DIP_GRID = 8
"""Points per turn of the search design in the dip tests: one every 45°."""


def dip_model_text(links: int = 16, link: float = 20.0, offset: float = 22.5) -> str:
    """One rotary variable driving ``links`` coupled revolute links (a planar chain).

    Every joint turns by ``c − offset``, so the links line up only at ``c = offset``: the
    tool point's distance from the axis is a Dirichlet kernel with a main lobe of
    ±360/links degrees, and the base plate's tilt error ``az`` has its lever arm there
    ``links`` times longer than elsewhere — a narrow dip of P between the 45° points of a
    ``DIP_GRID`` design, whose points all sit on zeros of the kernel.
    """
    lines = ['[machine]', 'name = "planted dip"', 'base = "bed"', '',
             '[variables.c]', 'kind = "angle"', 'range = [0.0, 360.0]', '',
             '[bodies.plate]', 'parent = "bed"', 'joint = "fixed"', 'errors = { pos = ["ex", "ey", "az"] }', '']
    parent = "plate"
    for i in range(1, links + 1):
        lines += [f'[bodies.link{i}]', f'parent = "{parent}"', 'joint = "revolute"', 'axis = [0, 0, 1]',
                  'variable = "c"', f'translation = [{0.0 if i == 1 else link}, 0.0, 0.0]',
                  f'rotation = [0.0, 0.0, {-offset}]', '']
        parent = f"link{i}"
    lines += ['[[stations]]', 'name = "tip"', 'part = "bed"', f'tool = "{parent}"', f'tool_point = [{link}, 0.0, 0.0]', '',
              '[components."plate"]', 'grades = [4, 7]', 'cost = { model = "reciprocal", a = 100.0, b = 1000.0 }',
              '[[components."plate".governs]]', 'parameters = ["bed-plate.pos.e?"]', 'table = "gbt1184_B1"',
              'size = 100.0',
              '[[components."plate".governs]]', 'parameters = ["bed-plate.pos.az"]', 'table = "gbt1184_B3"',
              'size = 100.0', 'span = 100.0', '',
              '[schemes.fine]', '"plate" = 5', '', '[budget]', 'scheme = "fine"', 'fraction = 1.0', '']
    return "\n".join(lines)


def two_axis_text() -> str:
    """A small machine written here: a rotary table under a slide-carried tool, two stations."""
    return """
[machine]
name = "rotary table and slide"
base = "bed"
[variables.x]
kind = "length"
range = [0.0, 300.0]
[variables.c]
kind = "angle"
range = [0.0, 360.0]
[bodies.table]
parent = "bed"
joint = "revolute"
axis = [0, 0, 1]
variable = "c"
translation = [0.0, 0.0, 50.0]
errors = { pos = ["ax", "ay"], mot = ["ex", "ey", "ez", "ax", "ay", "az"] }
[bodies.slide]
parent = "bed"
joint = "prismatic"
axis = [1, 0, 0]
variable = "x"
translation = [-150.0, 0.0, 300.0]
errors = { mot = ["ex", "ey", "ez", "ax", "ay", "az"] }
[[stations]]
name = "long"
part = "table"
tool = "slide"
tool_point = [0.0, 0.0, -200.0]
[[stations]]
name = "short"
part = "table"
tool = "slide"
tool_point = [0.0, 0.0, -120.0]
[components."table bearing"]
grades = [4, 7]
cost = { model = "reciprocal", a = 300.0, b = 3000.0 }
[[components."table bearing".governs]]
parameters = ["bed-table.mot.e*"]
table = "gbt1184_B4"
size = 200.0
[[components."table bearing".governs]]
parameters = ["bed-table.mot.a*", "bed-table.pos.a*"]
table = "gbt1184_B3"
size = 200.0
span = 200.0
[components."slide guide"]
grades = [4, 7]
cost = { model = "reciprocal", a = 200.0, b = 4000.0 }
[[components."slide guide".governs]]
parameters = ["bed-slide.mot.e*"]
table = "gbt1184_B1"
size = 300.0
[[components."slide guide".governs]]
parameters = ["bed-slide.mot.a*"]
table = "gbt1184_B3"
size = 300.0
span = 200.0
[schemes.fine]
"table bearing" = 5
"slide guide" = 5
[budget]
scheme = "fine"
fraction = 1.0
"""


def from_text(text: str) -> allocator.Machine:
    return allocator.machine_from_dict(tomllib.loads(text), source="<test>")


@pytest.fixture(scope="module")
def machines(shoe_last, vmc) -> dict[str, allocator.Machine]:
    return {"shoe_last": shoe_last, "vmc_3axis": vmc, "five_axis": allocator.load_model("five_axis"),
            "two_axis": from_text(two_axis_text())}


def with_correlation(name: str, machine: allocator.Machine, rho: float = 0.8) -> allocator.Machine:
    """The machine with every parameter of its largest component correlated pairwise by ``rho``."""
    from allocator.model import builtin_models

    data = tomllib.loads(builtin_models()[name].read_text(encoding="utf-8") if name in builtin_models()
                         else two_axis_text())
    comp = max(machine.components, key=lambda c: len(machine.components[c].parameters))
    data["correlations"] = [{"components": [comp], "coefficient": rho}]
    return allocator.machine_from_dict(data, source="<test>")


@pytest.fixture(scope="module")
def correlated(machines) -> dict[str, allocator.Machine]:
    return {name: with_correlation(name, m) for name, m in machines.items()}


def random_grades(machine: allocator.Machine, rng: np.random.Generator) -> dict[str, int]:
    return {c: int(rng.choice(comp.grade_values)) for c, comp in machine.components.items()}


def random_boxes(machine: allocator.Machine, rng: np.random.Generator, n: int, scale: float):
    b = machine.bounds_internal()
    width = (b[:, 1] - b[:, 0]) * scale * rng.uniform(0.05, 1.0, (n, len(b)))
    lo = rng.uniform(b[:, 0], b[:, 1] - width)
    return lo, lo + width


def radius_for(machine: allocator.Machine, grades, p: float = 0.7) -> float:
    """A radius putting the critical P near ``p`` (so the bounds work away from 0 and 1)."""
    poses = exact._grid(machine)[0]
    best = None
    for r in np.geomspace(1e-3, 1.0, 31):
        worst = min(exact.probabilities_on_poses(machine, grades, st.name, poses, r).min() for st in machine.stations)
        if best is None or abs(worst - p) < abs(best[1] - p):
            best = (float(r), worst)
    return best[0]


@pytest.mark.parametrize("with_corr", [False, True], ids=["independent", "correlated"])
@pytest.mark.parametrize("name", ["shoe_last", "vmc_3axis", "five_axis", "two_axis"])
def test_interval_enclosure_and_box_bound_hold_at_random_poses(machines, correlated, name: str,
                                                                with_corr: bool) -> None:
    machine = (correlated if with_corr else machines)[name]
    rng = np.random.default_rng(11)
    for station in machine.stations[:2]:
        model = allocator.error_model(machine, station.name)
        grades = random_grades(machine, rng)
        radius = radius_for(machine, grades)
        v = variances(machine, grades)
        var = np.array([v[p] for p in model.parameters])
        corr = machine_correlation(machine, model.parameters)
        factor = correlation_factor(machine, model.parameters)
        assert (corr is not None) == with_corr
        sigma = np.sqrt(var)
        for scale in (1.0, 0.1):
            lo, hi = random_boxes(machine, rng, 24, scale)
            sb = cert_mod._station_bounds(model)
            j_lo, j_hi = sb.f_jac(lo, hi)
            res = cert_mod.box_lower_bounds(model, var, lo, hi, radius, factor)
            inside = lo[:, None, :] + rng.uniform(0, 1, (len(lo), 40, lo.shape[1])) * (hi - lo)[:, None, :]
            jac = model.jacobians(inside.reshape(-1, lo.shape[1])).reshape(len(lo), 40, 3, -1)
            flat = np.swapaxes(jac, -1, -2).reshape(len(lo), 40, -1)       # CasADi's column-major order
            assert np.all(flat >= j_lo[:, None, :]) and np.all(flat <= j_hi[:, None, :])
            # The covariance written out here: J D C D Jᵀ, or J D Jᵀ without correlations.
            scaled = jac * sigma
            cov = scaled @ (np.eye(var.size) if corr is None else corr) @ np.swapaxes(scaled, -1, -2)
            p_in = np.asarray(ball_probability(cov.reshape(-1, 3, 3), radius)).reshape(len(lo), 40)
            assert np.all(res["lower"][:, None] <= p_in + 1e-12)
            assert np.all(res["lower"] <= res["p_centre"] + 1e-15)
        # The bound tightens as the box shrinks onto a point (so the search can converge).
        q = random_poses(machine, rng, 1)[0]
        span = machine.bounds_internal()[:, 1] - machine.bounds_internal()[:, 0]
        losses = []
        for eps in (1e-2, 1e-3, 1e-4):
            r = cert_mod.box_lower_bounds(model, var, (q - eps * span)[None], (q + eps * span)[None], radius, factor)
            losses.append(float(r["p_centre"][0] - r["lower"][0]))
        assert losses[2] <= losses[0] and losses[2] < 2e-3


def test_interval_product_of_infinite_or_subnormal_bounds() -> None:
    mat = np.array([[1.0, 0.0], [2.0, 0.0], [0.0, 3.0]])
    lo = np.array([[-np.inf, 1.0, 1.0]])
    hi = np.array([[np.inf, 2.0, 2.0]])
    p_lo, p_hi = cert_mod._times(lo, hi, mat)
    # The infinite entry reaches the first column only; the second stays [3, 6].
    assert p_lo[0, 0] == -np.inf and p_hi[0, 0] == np.inf
    assert 3.0 - 1e-12 < p_lo[0, 1] <= 3.0 <= 6.0 <= p_hi[0, 1] < 6.0 + 1e-12
    # Underflowing products: the exact sum (in rationals) lies inside.
    from fractions import Fraction

    x = np.array([[5.4e-160, 7.6e-160, -4.2e-160]])
    m = np.array([[7e-164], [-1e-163], [7.8e-163]])
    q_lo, q_hi = cert_mod._times(x, x, m)
    exact_sum = sum(Fraction(a) * Fraction(b) for a, b in zip(x[0], m[:, 0]))
    assert Fraction(q_lo[0, 0]) <= exact_sum <= Fraction(q_hi[0, 0])


def test_a_box_whose_enclosure_is_unbounded_gets_the_bound_zero(machines, monkeypatch) -> None:
    machine = machines["vmc_3axis"]
    model = allocator.error_model(machine, 1)
    var = np.array([variances(machine, "standard")[p] for p in model.parameters])
    lo, hi = random_boxes(machine, np.random.default_rng(2), 4, 0.1)
    plain = cert_mod.box_lower_bounds(model, var, lo, hi, 0.05)
    sb = cert_mod._station_bounds(model)
    real = sb.f_d2jac

    def unbounded_first(a, b):
        y_lo, y_hi = real(a, b)
        y_lo, y_hi = y_lo.copy(), y_hi.copy()
        y_lo[0, 0], y_hi[0, 0] = -np.inf, np.inf   # as a division by an interval holding 0 gives
        return y_lo, y_hi

    monkeypatch.setattr(sb, "f_d2jac", unbounded_first)
    for factor in (None, correlation_factor(with_correlation("vmc_3axis", machine), model.parameters)):
        res = cert_mod.box_lower_bounds(model, var, lo, hi, 0.05, factor)
        assert res["lower"][0] == 0.0 and np.all(np.isfinite(res["lower"]))
        if factor is None:
            assert np.array_equal(res["lower"][1:], plain["lower"][1:])


def test_interval_product_encloses_every_product() -> None:
    rng = np.random.default_rng(3)
    mat = rng.standard_normal((7, 5)) * rng.uniform(1e-3, 1e3, (7, 1))
    lo = rng.standard_normal((50, 3, 7))
    hi = lo + rng.uniform(0.0, 1.0, lo.shape) * rng.choice([0.0, 1e-12, 1.0], lo.shape)
    p_lo, p_hi = cert_mod._times(lo, hi, mat)
    for corner in (lo, hi, 0.5 * (lo + hi), lo + rng.uniform(0, 1, lo.shape) * (hi - lo)):
        exact_rows = np.einsum("nik,kj->nij", corner.astype(np.longdouble), mat.astype(np.longdouble))
        assert np.all(p_lo <= exact_rows) and np.all(exact_rows <= p_hi)
    # Degenerate intervals stay tight: the width is rounding only.
    q_lo, q_hi = cert_mod._times(lo, lo, mat)
    assert np.all(q_hi - q_lo <= 1e-12 * (np.abs(lo) @ np.abs(mat)) + 1e-300)


def check_poses(machine: allocator.Machine) -> np.ndarray:
    """A dense check set, internal units, built without the certificate's code."""
    d = len(machine.variable_names)
    if d <= 3:
        n = {1: 2001, 2: 161, 3: 41}[d]
        axes = [np.linspace(v.lower, v.upper, n if v.kind == "length" or d == 1 else 2 * n) for v in machine.variables.values()]
        pts = designs.mesh(axes)
    else:
        pts = np.vstack([designs.unit_to_model(machine, designs.sobol_unit(d, 8192, seed=7)), designs.corners(machine)])
    from allocator.analysis.workspace import to_internal
    return to_internal(machine, pts)


@pytest.mark.parametrize("name,gap,budget", [("shoe_last", 2e-3, 60_000), ("vmc_3axis", 1e-3, 20_000),
                                             ("two_axis", 1e-3, 60_000), ("five_axis", 1e-3, 1_500)])
def test_certified_bound_against_dense_check_set(machines, name: str, gap: float, budget: int) -> None:
    machine = machines[name]
    rng = np.random.default_rng(5)
    grades = random_grades(machine, rng)
    radius = radius_for(machine, grades)
    stations = [machine.stations[0].name] if name == "shoe_last" else None  # stations 1 and 6 mirror each other
    c = allocator.certify(machine, grades, radius=radius, target=0.0, stations=stations, gap=gap, max_boxes=budget)
    poses = check_poses(machine)
    chosen = stations or [s.name for s in machine.stations]
    grid_min = min(exact.probabilities_on_poses(machine, grades, s, poses, radius).min() for s in chosen)
    assert c.lower_bound <= grid_min + 1e-12
    assert c.worst_probability == pytest.approx(
        exact.probability(machine, grades, station=c.worst_station, pose=c.worst_pose, radius=radius), abs=1e-12)
    assert c.gap == pytest.approx(c.worst_probability - c.lower_bound)
    if name == "five_axis":
        # Five variables: the budget stops the search first; the bound is still below every check pose.
        assert c.certified and c.gap > gap and c.boxes >= budget
    else:
        assert c.status == "certified" and c.gap <= gap
        assert grid_min <= c.lower_bound + gap
    for row in c.per_station.values():
        assert row["lower_bound"] >= c.lower_bound and row["worst_probability"] >= c.worst_probability


def test_five_axis_certifies_a_target_below_its_minimum(machines) -> None:
    machine = machines["five_axis"]
    crit = allocator.critical_pose(machine, "standard")
    c = allocator.certify(machine, "standard", target=crit.probability - 0.2, stop_at_target=True)
    assert c.certified and crit.probability - 0.2 <= c.lower_bound <= crit.probability + 1e-12


@pytest.fixture(scope="module")
def dip() -> allocator.Machine:
    return from_text(dip_model_text())


def test_planted_narrow_dip_is_caught(dip: allocator.Machine) -> None:
    radius, target = 0.005, 0.667
    crit = allocator.critical_pose(dip, "fine", radius=radius, grid=DIP_GRID)
    assert crit.probability >= target  # the design points and their local descent miss the dip
    dense = np.linspace(0.0, 2 * np.pi, 20001)[:, None]
    p_dense = exact.probabilities_on_poses(dip, "fine", "tip", dense, radius)
    assert p_dense.min() < target  # ... which is there, at 22.5 degrees
    c = allocator.certify(dip, "fine", radius=radius, target=target)
    assert c.status == "refuted" and not c.certified
    assert c.worst_probability < target
    assert abs(c.worst_pose["c"] - 22.5) < 360.0 / 16
    assert c.worst_probability <= p_dense.min() + 1e-6
    # A looser radius lifts the dip above the target: now the whole circle is certified.
    ok = allocator.certify(dip, "fine", radius=0.01, target=target, gap=1e-3)
    dense_min = exact.probabilities_on_poses(dip, "fine", "tip", dense, 0.01).min()
    assert ok.certified and ok.lower_bound <= dense_min <= ok.lower_bound + 1e-3


def test_allocate_certify_grows_the_poses_until_certified(dip: allocator.Machine) -> None:
    radius, target = 0.02, 0.9
    common = dict(target=target, radius=radius, mc_samples=0, with_relaxation=False, grid=DIP_GRID)
    plain = design.allocate(dip, **common)
    assert plain.certificate is None
    assert allocator.certify(dip, plain.grades, radius=radius, target=target).status == "refuted"
    sure = design.allocate(dip, certify=True, **common)
    assert sure.certificate is not None and sure.certificate.certified
    assert sure.certificate.grades == sure.grades
    assert any(abs(p["c"] - 22.5) < 360.0 / 16 for _, p in sure.constraints)
    assert sure.cost > plain.cost
    # Brute force over the grades: the cheapest whose dense minimum meets the target.
    dense = np.linspace(0.0, 2 * np.pi, 20001)[:, None]
    feasible = [g for g in dip.components["plate"].grade_values
                if exact.probabilities_on_poses(dip, {"plate": g}, "tip", dense, radius).min() >= target]
    assert sure.grades == {"plate": max(feasible)}
    assert sure.to_dict()["certificate"]["certified"] is True
    with pytest.raises(allocator.AllocatorError, match="certify"):
        design.allocate(dip, certify=True, poses=[{"c": 0.0}], **common)


def test_allocate_certify_on_a_correlated_machine_meets_the_dense_oracle() -> None:
    data = tomllib.loads(dip_model_text())
    data["correlations"] = [{"parameters": ["bed-plate.pos.ex", "bed-plate.pos.az"], "coefficient": 0.7}]
    machine = allocator.machine_from_dict(data, source="<test>")
    radius, target = 0.02, 0.9
    sure = design.allocate(machine, certify=True, target=target, radius=radius, mc_samples=0,
                           with_relaxation=False, grid=DIP_GRID)
    assert sure.certificate is not None and sure.certificate.certified
    dense = np.linspace(0.0, 2 * np.pi, 20001)[:, None]
    feasible = [g for g in machine.components["plate"].grade_values
                if exact.probabilities_on_poses(machine, {"plate": g}, "tip", dense, radius).min() >= target]
    assert sure.grades == {"plate": max(feasible)}


def test_cli_certify_matches_library_and_rejects_bad_input(capsys, vmc) -> None:
    assert main(["certify", "vmc_3axis", "--scheme", "standard", "--target", "0.5", "--gap", "1e-3", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    lib = allocator.certify(vmc, "standard", target=0.5, gap=1e-3)
    assert data["certified"] is True and data["lower_bound"] == pytest.approx(lib.lower_bound)
    assert set(data) >= {"certified", "lower_bound", "worst_pose", "worst_probability", "boxes", "gap"}
    assert main(["certify", "vmc_3axis", "--target", "0.5"]) == 0
    assert "certified" in capsys.readouterr().out
    for bad in (["--gap", "0"], ["--target", "2"], ["--max-boxes", "0"], ["--grade", "x axis=99"]):
        assert main(["certify", "vmc_3axis", *bad]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("allocator: error:")


@pytest.mark.parametrize("name,gap,budget", [("vmc_3axis", 1e-3, 20_000), ("two_axis", 1e-3, 60_000),
                                             ("five_axis", 1e-3, 1_500)])
def test_correlated_certificate_against_dense_check_set(machines, correlated, name: str, gap: float,
                                                        budget: int) -> None:
    machine, plain = correlated[name], machines[name]
    rng = np.random.default_rng(5)
    grades = random_grades(machine, rng)
    radius = radius_for(machine, grades)
    c = allocator.certify(machine, grades, radius=radius, target=0.0, gap=gap, max_boxes=budget)
    poses = check_poses(machine)
    stations = [s.name for s in machine.stations]
    grid_min = min(exact.probabilities_on_poses(machine, grades, s, poses, radius).min() for s in stations)
    plain_min = min(exact.probabilities_on_poses(plain, grades, s, poses, radius).min() for s in stations)
    assert c.lower_bound <= grid_min + 1e-12
    assert c.worst_probability == pytest.approx(
        exact.probability(machine, grades, station=c.worst_station, pose=c.worst_pose, radius=radius), abs=1e-12)
    assert c.correlated and c.to_dict()["correlated"] is True
    if name == "five_axis":
        assert c.certified and c.boxes >= budget
    else:
        assert c.status == "certified" and c.gap <= gap and grid_min <= c.lower_bound + gap
        # The correlation moves the minimum by more than the gap: a certificate of the
        # independent model would fail the checks above.
        assert abs(plain_min - grid_min) > 5 * gap, (plain_min, grid_min)


def test_correlated_certificate_refutes_where_the_correlated_minimum_is_below(correlated) -> None:
    machine = correlated["vmc_3axis"]
    radius = radius_for(machine, "standard")
    crit = allocator.critical_pose(machine, "standard", radius=radius)
    c = allocator.certify(machine, "standard", radius=radius, target=crit.probability + 0.01)
    assert c.status == "refuted" and c.worst_probability <= crit.probability + 1e-12
    ok = allocator.certify(machine, "standard", radius=radius, target=crit.probability - 0.05, stop_at_target=True)
    assert ok.certified and crit.probability - 0.05 <= ok.lower_bound <= crit.probability + 1e-12
