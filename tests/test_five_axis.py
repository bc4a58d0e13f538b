"""The built-in 5-axis A/C trunnion machine (models/five_axis.toml) against oracles.

- The error model against an independent numpy 4×4 homogeneous-transform chain built from
  the TOML file parsed by tomllib alone (motions by the matrix exponential, not by
  Rodrigues' formula; the Jacobian by the exact derivative of each small-error factor).
- The Jacobian against central finite differences of the exact error.
- The 41 parameters against the ISO 230-1 / ISO 230-7 names the file states, and those
  names against the notation's own rule (E + direction + axis for motion errors, E + angle
  + 0 + axis for squareness, direction + O + axis for the location of a rotary axis).
- The exact probability against 10⁶-sample Monte Carlo on the nonlinear chain.
- The least-cost allocation at an explicit pose against brute-force enumeration.
"""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from scipy.linalg import expm

import allocator
from allocator.allocation import brute_force
from allocator.allocation.design import build_problem, component_cost
from allocator.cli import main
from allocator.model import Machine, builtin_models, load_model
from allocator.model.tolerances import component_bands
from allocator.synthesis import montecarlo
from .conftest import parsed_model, random_poses

COMPONENTS = ("ex", "ey", "ez", "ax", "ay", "az")
_DIRECTION = {"ex": "X", "ey": "Y", "ez": "Z", "ax": "A", "ay": "B", "az": "C"}
# A pose where the tool is on the part, the cradle tilted and the table turned.
POSE = {"x": 150.0, "y": -100.0, "z": -380.0, "a": -60.0, "c": 135.0}


@pytest.fixture(scope="module")
def machine() -> Machine:
    return load_model("five_axis")


@pytest.fixture(scope="module")
def raw() -> dict:
    return parsed_model("five_axis")


# -- an independent chain from the parsed file -----------------------------------------

def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]], float)


def _trans(v) -> np.ndarray:
    out = np.eye(4)
    out[:3, 3] = v
    return out


def _rot(r: np.ndarray) -> np.ndarray:
    out = np.eye(4)
    out[:3, :3] = r
    return out


def _basic(axis: int, angle: float) -> np.ndarray:
    w = np.zeros(3)
    w[axis] = angle
    return _rot(expm(_skew(w)))


def _small(d: dict[str, float]) -> np.ndarray:
    """E(δ) = Trans(ex, ey, ez) · Rx(ax) · Ry(ay) · Rz(az), exact."""
    return (_trans([d.get("ex", 0.0), d.get("ey", 0.0), d.get("ez", 0.0)])
            @ _basic(0, d.get("ax", 0.0)) @ _basic(1, d.get("ay", 0.0)) @ _basic(2, d.get("az", 0.0)))


_GENERATORS = {
    c: g for c, g in zip(COMPONENTS, [
        _trans([1, 0, 0]) - np.eye(4), _trans([0, 1, 0]) - np.eye(4), _trans([0, 0, 1]) - np.eye(4),
        *[np.pad(_skew(np.eye(3)[i]), ((0, 1), (0, 1))) for i in range(3)],
    ])
}
"""dE/dδ_c at δ = 0 for each of the six small errors."""


class NumpyChain:
    """The station's tool point in the part frame, from the parsed TOML and numpy only."""

    def __init__(self, raw: dict, station: int = 0) -> None:
        self.bodies = raw["bodies"]
        self.base = raw["machine"]["base"]
        st = raw["stations"][station]
        self.part, self.tool = st["part"], st["tool"]
        self.tool_point = np.array([*st.get("tool_point", [0, 0, 0]), 1.0])
        self.kinds = {k: v["kind"] for k, v in raw["variables"].items()}

    def path(self, body: str) -> list[str]:
        out = []
        while body != self.base:
            out.append(body)
            body = self.bodies[body]["parent"]
        return out[::-1]  # base first

    def joint(self, body: str, pose: dict, delta: dict, deriv: str | None = None) -> np.ndarray:
        """T of one joint; with ``deriv`` the derivative by that parameter at δ = 0."""
        b = self.bodies[body]
        label = f"{b['parent']}-{body}"
        rx, ry, rz = np.radians(b.get("rotation", [0, 0, 0]))
        t_nom = _trans(b.get("translation", [0, 0, 0])) @ _basic(2, rz) @ _basic(1, ry) @ _basic(0, rx)
        if b["joint"] == "fixed":
            motion = np.eye(4)
        else:
            axis = np.asarray(b["axis"], float)
            axis /= np.linalg.norm(axis)
            q = pose[b["variable"]]
            if b["joint"] == "prismatic":
                motion = _trans(axis * q)
            else:  # right-hand rule about the axis, by the matrix exponential
                motion = _rot(expm(_skew(axis * np.radians(q))))
        factors = [t_nom]
        for slot in ("pos", "mot"):
            names = b.get("errors", {}).get(slot, [])
            if deriv is not None and deriv.startswith(f"{label}.{slot}."):
                factors.append(_GENERATORS[deriv.rsplit(".", 1)[1]])
            else:
                factors.append(_small({c: delta.get(f"{label}.{slot}.{c}", 0.0) for c in names}))
            if slot == "pos":
                factors.append(motion)
        out = np.eye(4)
        for f in factors:
            out = out @ f
        return out

    def transform(self, body: str, pose: dict, delta: dict, deriv: str | None = None) -> np.ndarray:
        """T_base_body (or its derivative by one parameter at δ = 0)."""
        mats = [self.joint(b, pose, delta) for b in self.path(body)]
        if deriv is None:
            out = np.eye(4)
            for m in mats:
                out = out @ m
            return out
        total = np.zeros((4, 4))
        for i, b in enumerate(self.path(body)):
            if deriv.startswith(f"{self.bodies[b]['parent']}-{b}."):
                term = np.eye(4)
                for j, m in enumerate(mats):
                    term = term @ (self.joint(b, pose, delta, deriv) if j == i else m)
                total += term
        return total

    def point(self, pose: dict, delta: dict) -> np.ndarray:
        t_part = self.transform(self.part, pose, delta)
        t_tool = self.transform(self.tool, pose, delta)
        return (np.linalg.solve(t_part, t_tool @ self.tool_point))[:3]

    def error(self, pose: dict, delta: dict) -> np.ndarray:
        return self.point(pose, delta) - self.point(pose, {})

    def jacobian_column(self, pose: dict, name: str) -> np.ndarray:
        """d p_b / d δ at δ = 0: d(Tp⁻¹ Tt) = −Tp⁻¹ dTp Tp⁻¹ Tt + Tp⁻¹ dTt."""
        tp, tt = self.transform(self.part, pose, {}), self.transform(self.tool, pose, {})
        dtp, dtt = self.transform(self.part, pose, {}, name), self.transform(self.tool, pose, {}, name)
        inv = np.linalg.inv(tp)
        d = -inv @ dtp @ inv @ tt + inv @ dtt
        return (d @ self.tool_point)[:3]


def _pose_dict(machine: Machine, vec: np.ndarray) -> dict[str, float]:
    return machine.pose_mapping(vec)


# -- the file ---------------------------------------------------------------------------

def test_builtin_and_listed(machine: Machine, capsys: pytest.CaptureFixture) -> None:
    assert "five_axis" in builtin_models()
    assert machine.variable_names == ("x", "y", "z", "a", "c")
    assert main(["check", "five_axis", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert list(data["stations"]) == ["spindle"]
    assert set(data["schemes"]) >= {"standard", "precision"}
    assert len(data["components"]) >= 10


def _stated_iso_names(raw: dict) -> dict[str, str]:
    """parameter name -> ISO name, from each body's description ``slot.comp = NAME``."""
    out: dict[str, str] = {}
    for body, b in raw["bodies"].items():
        for slot, comp, iso in re.findall(r"\b(pos|mot)\.(e[xyz]|a[xyz]) = (\w+)", b.get("description", "")):
            name = f"{b['parent']}-{body}.{slot}.{comp}"
            assert name not in out, f"{name} described twice"
            out[name] = iso
    return out


def _expected_iso(raw: dict, parameter: str) -> str:
    """The ISO 230-1 / 230-7 name a parameter must carry, from the notation's rule."""
    label, slot, comp = parameter.split(".")
    body = raw["bodies"][label.split("-")[1]]
    axis = body["variable"].upper()
    if slot == "mot":
        return f"E{_DIRECTION[comp]}{axis}"  # e.g. EYX: straightness of X in Y; EAA: positioning of A
    if body["joint"] == "revolute":
        return f"{_DIRECTION[comp]}O{axis}"  # ISO 230-7 location: XOC, BOA, ...
    return f"E{_DIRECTION[comp]}0{axis}"     # squareness: EC0Y, EB0Z, EA0Z


def test_the_41_parameters_and_their_iso_names(machine: Machine, raw: dict) -> None:
    model = allocator.error_model(machine, "spindle")
    assert len(model.parameters) == 41 == len(set(model.parameters))
    stated = _stated_iso_names(raw)
    assert set(stated) == set(model.parameters)
    assert len(set(stated.values())) == 41  # one-to-one
    for p, iso in stated.items():
        assert iso == _expected_iso(raw, p), p
    # ISO 230-1: 6 motion errors per linear axis and 3 squareness errors;
    # ISO 230-7: 6 motion and 4 location errors per rotary axis.
    motion = [iso for iso in stated.values() if re.fullmatch(r"E[XYZABC][XYZAC]", iso)]
    square = [iso for iso in stated.values() if re.fullmatch(r"E[ABC]0[XYZ]", iso)]
    location = [iso for iso in stated.values() if re.fullmatch(r"[XYZABC]O[AC]", iso)]
    assert (len(motion), len(square), len(location)) == (30, 3, 8)
    assert sorted(square) == ["EA0Z", "EB0Z", "EC0Y"]
    assert sorted(location) == sorted(["YOA", "ZOA", "BOA", "COA", "XOC", "YOC", "AOC", "BOC"])
    # Location errors sit in the pos slot of the rotary joint, motion errors in mot.
    for p, iso in stated.items():
        assert (".pos." in p) == (iso in square or iso in location), p


def test_every_component_governs_and_every_parameter_is_governed(machine: Machine) -> None:
    owner = machine.governing_component
    params = allocator.error_model(machine, "spindle").parameters
    assert set(owner) == set(params)
    for name, comp in machine.components.items():
        assert comp.parameters, name
        assert 4 <= len(comp.grade_values) <= 6, name
        assert comp.cost is not None, name
        assert all(owner[p] == name for p in comp.parameters)


def test_every_scheme_resolves_and_tighter_grades_cost_more(machine: Machine) -> None:
    params = set(allocator.error_model(machine, "spindle").parameters)
    for scheme in machine.schemes:
        sig = allocator.sigmas(machine, scheme)
        assert set(sig) == params and all(s > 0 for s in sig.values())
    for name, comp in machine.components.items():
        costs = [component_cost(comp, g) for g in comp.grade_values]
        assert all(a > b for a, b in zip(costs, costs[1:])), (name, costs)
        # and tighter grades give narrower bands (what makes the costs worth paying)
        bands = [component_bands(comp, g) for g in comp.grade_values]
        for tight, loose in zip(bands, bands[1:]):
            assert all(tight[p] < loose[p] for p in tight), name
    assert allocator.allocation.design.scheme_cost(machine, machine.schemes["precision"]) > \
        allocator.allocation.design.scheme_cost(machine, machine.schemes["standard"])


# -- the error model against the independent chain ----------------------------------------

def test_error_and_jacobian_equal_an_independent_numpy_chain(machine: Machine, raw: dict) -> None:
    model = allocator.error_model(machine, "spindle")
    chain = NumpyChain(raw)
    rng = np.random.default_rng(8)
    for vec in random_poses(machine, rng, 6):
        pose = _pose_dict(machine, vec)
        delta = {p: rng.normal(0.0, 0.02 if p[-2] == "e" else 1e-4) for p in model.parameters}
        np.testing.assert_allclose(model.nominal_point(pose), chain.point(pose, {}), atol=1e-10)
        np.testing.assert_allclose(model.error(pose, delta), chain.error(pose, delta), atol=1e-10)
        jac = model.jacobian(pose)
        ref = np.stack([chain.jacobian_column(pose, p) for p in model.parameters], axis=1)
        np.testing.assert_allclose(jac, ref, atol=1e-10)


def test_jacobian_equals_central_differences(machine: Machine) -> None:
    model = allocator.error_model(machine, "spindle")
    rng = np.random.default_rng(9)
    n = len(model.parameters)
    h = 1e-6
    for vec in random_poses(machine, rng, 4):
        fd = np.empty((3, n))
        for k in range(n):
            step = np.zeros(n)
            step[k] = h
            fd[:, k] = (model.error(vec, step) - model.error(vec, -step)) / (2 * h)
        np.testing.assert_allclose(model.jacobian(vec), fd, atol=1e-7)


def test_tool_axis_is_the_spindle_z(machine: Machine, raw: dict) -> None:
    """The tool point lies on the spindle body's z axis, a tool length below the gauge line."""
    st = raw["stations"][0]
    assert st["tool"] == "spindle" and "tool_axis" not in st
    x, y, z = st["tool_point"]
    assert x == 0 and y == 0 and z < 0
    # at x = y = 0 the spindle axis passes through the A/C pivot: the tool point over the table centre
    p = allocator.error_model(machine, "spindle").nominal_point({"x": 0, "y": 0, "z": 0, "a": 0, "c": 0})
    assert abs(p[0]) < 1e-9 and abs(p[1]) < 1e-9 and p[2] > 0


# -- synthesis and allocation -------------------------------------------------------------

def test_exact_probability_equals_a_million_sample_monte_carlo(machine: Machine) -> None:
    exact = allocator.probability(machine, "standard", station="spindle", pose=POSE, radius=0.03)
    assert 0.2 < exact < 0.95  # a pose where the question is open
    est = montecarlo.simulate(machine, "standard", station="spindle", pose=POSE, radius=0.03,
                              samples=10**6, seed=3)
    lo, hi = est.ci
    assert lo <= exact <= hi, (exact, est.p, est.ci)
    assert hi - lo < 0.003


# Two candidate grades per component (the standard grade and one tighter): 2^13 = 8192
# assignments, small enough for brute force.
def _small_lattice(machine: Machine) -> dict[str, list[int]]:
    return {c: [g - 1, g] for c, g in machine.schemes["standard"].items()}


def test_allocation_at_an_explicit_pose_equals_brute_force(machine: Machine) -> None:
    target, radius = 0.9, 0.025
    grades = _small_lattice(machine)
    design = allocator.allocate(machine, poses=[POSE], target=target, radius=radius, grades=grades,
                                mc_samples=0, with_relaxation=False)
    assert design.optimal and design.probability >= target
    problem = build_problem(machine, [("spindle", POSE)], target=target, radius=radius, grades=grades)
    oracle = brute_force(problem)
    assert oracle is not None
    assert design.cost == pytest.approx(oracle.cost, rel=1e-12)
    # non-trivial: some components take the tighter grade, some stay at the standard one
    tightened = [c for c, g in design.grades.items() if g < machine.schemes["standard"][c]]
    assert 0 < len(tightened) < len(machine.components)
    # the standard scheme fails here and the precision scheme meets the target
    assert allocator.probability(machine, "standard", station="spindle", pose=POSE, radius=radius) < target
    assert allocator.probability(machine, "precision", station="spindle", pose=POSE, radius=radius) >= target


def test_allocate_vmc_3axis_from_the_cli(capsys: pytest.CaptureFixture) -> None:
    rc = main(["allocate", "vmc_3axis", "--target", "0.667", "--radius", "0.05", "--samples", "20000", "--json"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    data = json.loads(out)
    vmc = load_model("vmc_3axis")
    assert set(data["grades"]) == set(vmc.components)
    assert data["optimal"] is True and data["probability"] >= 0.667
    # the reported cost is the cost of the reported grades under the file's cost models
    assert data["cost"] == pytest.approx(sum(component_cost(vmc.components[c], g) for c, g in data["grades"].items()))
    # and it is the least: brute force over the same critical pose agrees
    crit = data["critical"]
    problem = build_problem(vmc, [(crit["station"], crit["pose"])], target=0.667, radius=0.05)
    oracle = brute_force(problem)
    assert oracle is not None and data["cost"] <= oracle.cost * (1 + 1e-12)


def test_the_readme_describes_the_file_as_it_is(raw: dict) -> None:
    """The README's five_axis table (bodies, parents, joints, offsets, pos slots) matches the file."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    section = text.split("### A 5-axis machine (`five_axis`)", 1)[1].split("\n## ", 1)[0]
    rows = [r for r in section.splitlines() if re.match(r"\| `\w+` \| `\w+` \|", r)]
    assert {re.match(r"\| `(\w+)`", r).group(1) for r in rows} == set(raw["bodies"])
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        body = raw["bodies"][cells[0].strip("`")]
        assert cells[1].strip("`") == body["parent"], row
        assert cells[2].split()[0] == body["joint"], row
        offset = [float(v) for v in re.findall(r"-?\d+(?:\.\d+)?", cells[3])]
        assert offset == [float(v) for v in body.get("translation", [0, 0, 0])], row
        pos = re.search(r"pos = \[([^\]]*)\]", cells[4])
        stated = re.findall(r'"(\w+)"', pos.group(1)) if pos else []
        assert stated == body.get("errors", {}).get("pos", []), row
    for name in builtin_models():  # every built-in model is named in the model-format section
        assert f"`{name}`" in text.split("## Model file format", 1)[1].split("### The sections", 1)[0]


def test_allocation_on_the_whole_lattice_meets_the_target_and_is_locally_least(machine: Machine) -> None:
    """The file's own grade ranges (4^13 assignments): too many to enumerate, so two checks
    that need no solver: P meets the target, and no single component can be loosened by
    one grade without missing it (else that cheaper assignment would beat the optimum)."""
    target, radius = 0.9, 0.025
    design = allocator.allocate(machine, poses=[POSE], target=target, radius=radius,
                                mc_samples=0, with_relaxation=False)
    assert design.optimal
    p = allocator.probability(machine, design.grades, station="spindle", pose=POSE, radius=radius)
    assert p >= target and p == pytest.approx(design.probability, abs=1e-12)
    for name, g in design.grades.items():
        if g < machine.components[name].grades[1]:
            looser = {**design.grades, name: g + 1}
            assert allocator.probability(machine, looser, station="spindle", pose=POSE, radius=radius) < target, name
    assert allocator.probability(machine, "standard", station="spindle", pose=POSE, radius=radius) < target
    assert design.cost < allocator.allocation.design.scheme_cost(machine, machine.schemes["precision"])
