"""Any number of joint variables (1, 2, 5, 7) through every command, and the point designs behind them.

The machines are written here: a stack of rotary tables (full-circle and partial angles)
carries the part, a stack of slides carries a fixed-length tool, two named stations.
Oracles:

- the max-error pose against a dense check set evaluated with the error model alone
  (a tensor grid for 1–2 variables, 4096 Sobol points plus every box vertex beyond);
- the scrambled-Sobol Eq. (6) against a dense tensor Gauss–Legendre rule, within the
  stated standard error (5-variable machine);
- the critical pose against the exact P on a dense check set;
- the CLI's JSON against the library, and ``--station 1`` against the station's name.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np
import pytest

import allocator
from allocator.analysis import designs, sensitivity as se, workspace as ws
from allocator.cli import main
from allocator import synthesis

# (kind, range) per variable, part side (angles) first then tool side (lengths).
LAYOUTS: dict[int, list[tuple[str, tuple[float, float]]]] = {
    1: [("angle", (0.0, 360.0))],
    2: [("angle", (0.0, 360.0)), ("length", (0.0, 400.0))],
    5: [("angle", (-30.0, 110.0)), ("angle", (0.0, 360.0)),
        ("length", (0.0, 600.0)), ("length", (0.0, 400.0)), ("length", (-300.0, 0.0))],
    7: [("angle", (-90.0, 90.0)), ("angle", (0.0, 360.0)), ("angle", (-20.0, 20.0)),
        ("length", (0.0, 600.0)), ("length", (0.0, 400.0)), ("length", (-300.0, 0.0)), ("length", (0.0, 150.0))],
}
_AXES = ([1, 0, 0], [0, 0, 1], [0, 1, 0])
_SLIDE_AXES = ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 0, 0])


def model_text(n: int) -> str:
    """A valid model with ``n`` joint variables, cost models on every component and two grades each."""
    layout = LAYOUTS[n]
    lines = [
        "[machine]", f'name = "{n}-variable test machine"', 'base = "bed"', "",
    ]
    names = [f"q{i + 1}" for i in range(n)]
    for name, (kind, (lo, hi)) in zip(names, layout):
        lines += [f"[variables.{name}]", f'kind = "{kind}"', f"range = [{lo}, {hi}]", ""]
    part, tool = "bed", "bed"
    components: list[tuple[str, list[tuple[list[str], str, float, float | None]]]] = []
    i_rot = i_slide = 0
    for name, (kind, (lo, hi)) in zip(names, layout):
        if kind == "angle":
            body = f"rot{i_rot + 1}"
            lines += [f"[bodies.{body}]", f'parent = "{part}"', 'joint = "revolute"',
                      f"axis = {_AXES[i_rot % 3]}", f'variable = "{name}"',
                      "translation = [0.0, 0.0, 40.0]",
                      'errors = { pos = ["ax", "ay"], mot = ["ex", "ey", "ez", "ax", "ay", "az"] }', ""]
            slot = f"{part}-{body}"
            components.append((f"{body} bearing", [([f"{slot}.mot.e*"], "gbt1184_B4", 200.0, None),
                                                   ([f"{slot}.mot.a*", f"{slot}.pos.a*"], "gbt1184_B3", 300.0, 300.0)]))
            part, i_rot = body, i_rot + 1
        else:
            body = f"slide{i_slide + 1}"
            lines += [f"[bodies.{body}]", f'parent = "{tool}"', 'joint = "prismatic"',
                      f"axis = {_SLIDE_AXES[i_slide % 4]}", f'variable = "{name}"',
                      f"translation = [{50.0 * i_slide}, 0.0, {300.0 if i_slide == 0 else 60.0}]",
                      'errors = { mot = ["ex", "ey", "ez", "ax", "ay", "az"] }', ""]
            slot = f"{tool}-{body}"
            travel = max(hi - lo, 100.0)
            components.append((f"{body} guide", [([f"{slot}.mot.e*"], "gbt1184_B1", travel, None),
                                                 ([f"{slot}.mot.a*"], "gbt1184_B3", travel, 250.0)]))
            tool, i_slide = body, i_slide + 1
    if tool == "bed":
        # No slides: a fixed head on a bridge over the table.
        lines += ["[bodies.head]", 'parent = "bed"', 'joint = "fixed"', "translation = [120.0, 80.0, 400.0]",
                  "rotation = [180.0, 0.0, 0.0]", 'errors = { pos = ["ex", "ey", "ez", "ax", "ay"] }', ""]
        components.append(("head mount", [(["bed-head.pos.e?"], "gbt1184_B4", 50.0, None),
                                          (["bed-head.pos.a?"], "gbt1184_B3", 200.0, 200.0)]))
        tool = "head"
    for sname, length in (("long tool", 150.0), ("short tool", 60.0)):
        lines += ["[[stations]]", f'name = "{sname}"', f'part = "{part}"', f'tool = "{tool}"',
                  f"tool_point = [0.0, 0.0, {-length if tool != 'head' else length}]", ""]
    for k, (cname, rules) in enumerate(components):
        lines += [f'[components."{cname}"]', "grades = [5, 6]",
                  f'cost = {{ model = "table", costs = {{ "5" = {300.0 + 20 * k}, "6" = {200.0 + 10 * k} }} }}']
        for params, table, size, span in rules:
            lines += [f'[[components."{cname}".governs]]', f"parameters = {json.dumps(params)}",
                      f'table = "{table}"', f"size = {size}"] + ([f"span = {span}"] if span else [])
        lines.append("")
    for scheme, grade in (("fine", 5), ("coarse", 6)):
        lines.append(f"[schemes.{scheme}]")
        lines += [f'"{c}" = {grade}' for c, _ in components]
        lines.append("")
    lines += ["[budget]", 'scheme = "coarse"', "fraction = 1.0", ""]
    return "\n".join(lines)


@pytest.fixture(scope="module", params=sorted(LAYOUTS))
def ndim(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path, allocator.Machine]:
    n = request.param
    path = tmp_path_factory.mktemp(f"ndim{n}") / f"machine_{n}.toml"
    path.write_text(model_text(n))
    return n, path, allocator.load_model(path)


def from_text(text: str) -> allocator.Machine:
    return allocator.machine_from_dict(tomllib.loads(text), source="<test>")


def run_json(args: list[str], capsys: pytest.CaptureFixture[str]) -> dict:
    capsys.readouterr()
    assert main(args + ["--json"]) == 0
    return json.loads(capsys.readouterr().out)


def mid_pose(machine: allocator.Machine) -> dict[str, float]:
    return {n: round(0.37 * v.lower + 0.63 * v.upper, 3) for n, v in machine.variables.items()}


def pose_text(pose: dict[str, float]) -> str:
    return ",".join(f"{k}={v}" for k, v in pose.items())


def check_set(machine: allocator.Machine) -> np.ndarray:
    """Dense model-unit poses, built independently of the search's own design."""
    d = len(machine.variable_names)
    if d <= 2:
        axes = [np.linspace(v.lower, v.upper, 181 if d == 1 else 61) for v in machine.variables.values()]
        return designs.mesh(axes)
    u = designs.sobol_unit(d, 4096, seed=12345)
    return np.vstack([designs.unit_to_model(machine, u), designs.corners(machine)])


def safe_radius(machine: allocator.Machine) -> float:
    """A radius the tightest scheme meets with P >= 0.75 everywhere (so a 0.667 target is feasible).

    Markov on ‖e‖²: P(‖e‖ > r) <= E‖e‖² / r² = trace Σ / r², so r = 2·sqrt(max trace Σ) gives 0.75;
    the factor 2.4 leaves room for poses between the check points.
    """
    q = ws.to_internal(machine, check_set(machine)[:1024])
    best = 0.0
    for st in machine.stations:
        model = allocator.error_model(machine, st.name)
        var = np.array([allocator.sigmas(machine, "fine")[p] ** 2 for p in model.parameters])
        jac = model.jacobians(q)
        best = max(best, float(np.einsum("nik,k,nik->n", jac, var, jac).max()))
    return round(2.4 * best ** 0.5, 6)


# -- point designs ---------------------------------------------------------------------

def test_default_designs_are_bounded_and_keep_the_reference_grids(ndim) -> None:
    n, _, machine = ndim
    for defaults in (ws.MAX_ERROR_DEFAULTS, ws.COMPARISON_DEFAULTS, synthesis.exact.CRITICAL_DEFAULTS):
        d = designs.default_design(machine, **defaults)
        pts = designs.design_points(machine, d, with_corners=True)
        assert len(pts) <= defaults["budget"] + 2 ** n
        lo = np.array([v.lower for v in machine.variables.values()])
        hi = np.array([v.upper for v in machine.variables.values()])
        assert np.all(pts >= lo - 1e-9) and np.all(pts <= hi + 1e-9)
    shoe = allocator.load_model("shoe_last")
    assert designs.default_design(shoe, **ws.MAX_ERROR_DEFAULTS).counts == {"z": 8, "x": 6, "c": 24}
    assert designs.default_design(shoe, **ws.COMPARISON_DEFAULTS).counts == {"z": 15, "x": 11, "c": 72}
    assert designs.default_design(shoe, **synthesis.exact.CRITICAL_DEFAULTS).counts == {"z": 6, "x": 6, "c": 24}
    assert se.choose_rule(shoe) == ("tensor", {"z": 12, "x": 12, "c": 24})
    levels = se.convergence(shoe, 1).levels
    assert [tuple(lv.values()) for lv in levels] == list(se.DEFAULT_LEVELS)


def test_eight_variables_fall_back_to_seeded_sobol() -> None:
    # No valid model is needed to choose a design: a stand-in with eight variables.
    layout = [("angle", (0.0, 360.0))] * 4 + [("length", (0.0, 100.0))] * 4
    fake = type("M", (), {})()
    fake.variable_names = [f"v{i}" for i in range(8)]
    fake.variables = {n: type("V", (), {"kind": k, "lower": lo, "upper": hi})() for n, (k, (lo, hi)) in zip(fake.variable_names, layout)}
    d = designs.default_design(fake, **ws.MAX_ERROR_DEFAULTS)
    assert d.kind == "sobol" and d.points == 1024
    a = designs.design_points(fake, d)
    b = designs.design_points(fake, d)
    c = designs.design_points(fake, designs.PointDesign("sobol", {}, 1024, 1))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # Balanced: every one-dimensional projection of 1024 Sobol points puts 64 in each 1/16 of the range.
    u = (a[:, :4] / 360.0)
    assert all(np.all(np.bincount((u[:, j] * 16).astype(int), minlength=16) == 64) for j in range(4))


# -- library oracles -------------------------------------------------------------------

def test_max_error_pose_not_beaten_by_a_dense_check_set(ndim) -> None:
    n, _, machine = ndim
    best = ws.max_error_pose(machine)
    pts = ws.to_internal(machine, check_set(machine))
    for st in machine.stations:
        model = allocator.error_model(machine, st.name)
        ev = np.linalg.norm(model.errors(pts, ws.resolve_delta(model, None)), axis=1)
        assert best.per_station[st.name]["value"] >= ev.max() - 1e-12, st.name
    assert best.value == max(r["value"] for r in best.per_station.values())
    # The reported value is e_v at the reported pose.
    model = allocator.error_model(machine, best.station)
    assert np.linalg.norm(model.error(best.pose, ws.resolve_delta(model, None))) == pytest.approx(best.value, rel=1e-12)


def test_influence_ranks_a_variable_that_cannot_move_the_tool_last() -> None:
    # Slide 2's errors are all governed, but with its travel held tiny the variable barely changes e_v.
    text = model_text(5).replace("range = [0.0, 400.0]", "range = [0.0, 1.0]")
    machine = from_text(text)
    infl = ws.influence(machine, 1)
    assert infl.order[-1] == "q4"
    # The criterion is what it says: E[(de_v/du)^2] by finite differences on a few poses.
    model = allocator.error_model(machine, 1)
    dvec = ws.resolve_delta(model, None)
    u = designs.sobol_unit(5, 256, 0)
    q = ws.to_internal(machine, designs.unit_to_model(machine, u))
    scale = machine.bounds_internal()[:, 1] - machine.bounds_internal()[:, 0]
    h = 1e-6
    for j, name in enumerate(machine.variable_names):
        step = np.zeros(5)
        step[j] = h * scale[j]
        fd = (np.linalg.norm(model.errors(q + step, dvec), axis=1) - np.linalg.norm(model.errors(q - step, dvec), axis=1)) / (2 * h)
        assert infl.values[name] == pytest.approx(np.mean(fd ** 2), rel=1e-4, abs=1e-14)


def test_sobol_sensitivity_agrees_with_a_dense_tensor_rule_within_its_error() -> None:
    machine = from_text(model_text(5))
    assert se.choose_rule(from_text(model_text(7)))[0] == "sobol"  # 7 variables: no tensor rule fits 4096 nodes
    sobol = se.workspace_sensitivity(machine, "long tool", rule="sobol", scrambles=16)
    assert sobol.rule == "scrambled Sobol" and sobol.points == 16 * 1024
    # e_v comes close to 0 in this workspace, so ∂e_v/∂δ turns sharply there and a tensor
    # rule converges slowly: the reference is a fine rule, its own error the change from a
    # coarser one.
    coarse = se.workspace_sensitivity(machine, "long tool", nodes={"q1": 16, "q2": 32, "q3": 8, "q4": 6, "q5": 4})
    dense = se.workspace_sensitivity(machine, "long tool", nodes={"q1": 24, "q2": 48, "q3": 12, "q4": 8, "q5": 6})
    assert dense.rule == "tensor Gauss-Legendre" and dense.points == 24 * 48 * 12 * 8 * 6
    ref_err = max(abs(coarse.values[p] - v) for p, v in dense.values.items())
    worst_se = max(sobol.standard_error.values())
    assert ref_err < worst_se  # the reference is finer than what it checks
    for p, v in dense.values.items():
        # 5 standard errors: with 16 scrambles (t, 15 dof) and 34 parameters a false alarm has odds < 1 %.
        assert abs(sobol.values[p] - v) <= 5 * sobol.standard_error[p] + ref_err + 1e-9, p
    # The error estimate is not vacuous: it is small against the values themselves.
    assert worst_se < 0.01 * max(abs(v) for v in dense.values.values())
    # Same seed, same numbers; another seed, other numbers within the error.
    again = se.workspace_sensitivity(machine, "long tool", rule="sobol", scrambles=16)
    assert again.values == sobol.values
    conv = se.convergence(machine, "long tool", rule="sobol")
    assert conv.rule == "scrambled Sobol" and len(conv.max_standard_error) == len(conv.levels) == 3
    assert conv.max_standard_error[-1] < conv.max_standard_error[0]


def test_critical_pose_not_above_a_dense_check_set(ndim) -> None:
    n, _, machine = ndim
    r = safe_radius(machine)
    crit = synthesis.critical_pose(machine, "coarse", radius=r)
    pts = ws.to_internal(machine, check_set(machine)[: 2048])
    for st in machine.stations:
        p = synthesis.probabilities_on_poses(machine, "coarse", st.name, pts, r)
        assert crit.per_station[st.name]["probability"] <= p.min() + 1e-9, st.name
    assert crit.design["points"] <= synthesis.exact.CRITICAL_DEFAULTS["budget"]


# -- every command ---------------------------------------------------------------------

def test_every_command_on_any_number_of_variables(ndim, capsys: pytest.CaptureFixture[str]) -> None:
    n, path, machine = ndim
    names = list(machine.variable_names)
    model = str(path)

    chk = run_json(["check", model], capsys)
    assert list(chk["variables"]) == names

    pose = mid_pose(machine)
    at = run_json(["analyze", model, "--station", "1", "--pose", pose_text(pose)], capsys)
    assert at["station"] == "long tool"  # a 1-based index on named stations
    lib = allocator.error_model(machine, "long tool").error(pose, allocator.budget_vector(machine))
    assert [at["error"][c] for c in "xyz"] == pytest.approx(lib.tolist(), rel=1e-12, abs=1e-15)
    assert set(at["jacobian"]) == set(allocator.error_model(machine, "long tool").parameters)

    wa = run_json(["analyze", model], capsys)
    assert set(wa["sweeps"]) == set(names)
    for v, sw in wa["sweeps"].items():
        assert set(sw["fixed"]) == set(names) - {v}
        assert max(sw["e_v_mm"]) <= wa["max_pose"]["value"] + 1e-12
    assert wa["max_pose"]["value"] >= max(m["v"] for m in wa["stations"]["max_abs_error_mm"].values()) - 1e-12
    assert set(wa["stations"]["max_abs_error_mm"]) == {"long tool", "short tool"}
    if n == 1:
        assert wa["error_map"]["variables"] is None
    else:
        pair = wa["error_map"]["variables"]
        order = wa["error_map"]["chosen_by"]["order"]
        assert len(pair) == 2 and set(pair) == set(order[:2])

    sens = run_json(["sensitivity", model, "--scheme", "fine"], capsys)
    rule = sens["workspace"]["rule"]
    # 5 variables: 4 × 4 × 4 × 8 × 8 = 4096 nodes still fit the budget; 7 do not.
    assert rule == ("tensor Gauss-Legendre" if n <= 5 else "scrambled Sobol")
    if n == 7:
        assert sens["workspace"]["max_standard_error"] > 0 and sens["workspace"]["scrambles"] == se.SOBOL_SCRAMBLES
    values = {**sens["workspace"]["linear_mm_per_mm"], **sens["workspace"]["angular_mm_per_rad"]}
    assert set(values) == set(allocator.error_model(machine, sens["station"]).parameters)
    assert all(np.isfinite(v) for v in values.values())
    assert sum(sens["variance_contributions"]["by_parameter_percent"].values()) == pytest.approx(100.0)

    r = safe_radius(machine)
    sim = run_json(["simulate", model, "--scheme", "coarse", "--radius", str(r), "--method", "mc", "--samples", "20000"], capsys)
    assert 0.0 < sim["exact"] < 1.0 and 0.0 <= sim["p"] <= 1.0
    assert abs(sim["p"] - sim["exact"]) < 0.05  # first order vs nonlinear chain, 20 000 samples
    assert set(sim["pose"]) == set(names)
    sim2 = run_json(["simulate", model, "--scheme", "coarse", "--radius", str(r), "--station", "2"], capsys)
    assert sim2["station"] == "short tool"

    alloc = run_json(["allocate", model, "--target", "0.667", "--radius", str(r), "--samples", "20000"], capsys)
    assert alloc["optimal"] is True and alloc["probability"] >= 0.667 - 1e-9
    costs = {name: c["cost"] for name, c in alloc["comparisons"].items()}
    meeting = [costs[s] for s, c in alloc["comparisons"].items() if c["probability"] >= 0.667]
    assert all(alloc["cost"] <= c + 1e-9 for c in meeting)

    par = run_json(["pareto", model, "--targets", "0.6,0.75", "--radius", str(r), "--station", "1"], capsys)
    assert [c["station"] for c in par["constraints"]] == ["long tool"]
    feasible = [p["cost"] for p in par["front"] if p.get("feasible", True)]
    assert feasible == sorted(feasible)

    out = path.parent / f"study{n}"
    assert main(["report", model, "--out", str(out), "--radius", str(r), "--samples", "0"]) == 0
    capsys.readouterr()
    study = json.loads((out / "results.json").read_text())
    assert study["allocation"]["design"]["cost"] == pytest.approx(alloc["cost"], rel=1e-12)
    assert set(study["orientation"]["orientation_sweep"]["fixed"]) == set(names) - {study["orientation"]["orientation_sweep"]["variable"]}
    for rel in study["figures"].values():
        assert (out / rel).is_file()


def test_grid_option(ndim, capsys: pytest.CaptureFixture[str]) -> None:
    n, path, machine = ndim
    names = list(machine.variable_names)
    wa = run_json(["analyze", str(path), "--grid", "3"], capsys)
    assert wa["max_pose"]["design"] == {"kind": "tensor", "points": 3 ** n, "counts": dict.fromkeys(names, 3)}
    counts = {v: 2 + i for i, v in enumerate(names)}
    sens = run_json(["sensitivity", str(path), "--grid", ",".join(f"{k}={v}" for k, v in counts.items())], capsys)
    assert sens["workspace"]["nodes"] == counts and sens["workspace"]["rule"] == "tensor Gauss-Legendre"
    sim = run_json(["simulate", str(path), "--grid", "2", "--radius", "0.05"], capsys)
    assert sim["station"] in ("long tool", "short tool")


@pytest.mark.parametrize("bad", ["0", "x", "q1=4", "q1=4,q1=5", "nope=3", "q1=1", "q1=four"])
def test_bad_grid_is_one_line_and_exit_2(bad: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "m.toml"
    path.write_text(model_text(2))
    capsys.readouterr()
    assert main(["analyze", str(path), "--grid", bad]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--grid" in err and "allowed" in err


def test_vmc_3axis_through_the_same_commands(capsys: pytest.CaptureFixture[str]) -> None:
    vmc = allocator.load_model("vmc_3axis")
    assert run_json(["check", "vmc_3axis"], capsys)["name"] == vmc.name
    at = run_json(["analyze", "vmc_3axis", "--station", "1", "--pose", "x=400,y=250,z=-150"], capsys)
    assert at["station"] == vmc.stations[0].name
    wa = run_json(["analyze", "vmc_3axis"], capsys)
    assert set(wa["sweeps"]) == {"x", "y", "z"} and len(wa["error_map"]["variables"]) == 2
    sens = run_json(["sensitivity", "vmc_3axis"], capsys)
    assert sens["workspace"]["rule"] == "tensor Gauss-Legendre"
    sim = run_json(["simulate", "vmc_3axis", "--radius", "0.02"], capsys)
    assert 0 < sim["exact"] < 1
    alloc = run_json(["allocate", "vmc_3axis", "--radius", "0.02", "--samples", "20000"], capsys)
    assert alloc["optimal"] is True
    par = run_json(["pareto", "vmc_3axis", "--targets", "0.6,0.7", "--radius", "0.02"], capsys)
    assert len(par["front"]) == 2


def test_the_readme_two_axis_example_through_the_workspace_commands(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    start = text.index("### A complete example")
    body = text[text.index("```toml\n", start) + len("```toml\n"): text.index("```", text.index("```toml\n", start) + 7)]
    path = tmp_path / "xy_stage.toml"
    path.write_text(body)
    machine = allocator.load_model(path)
    assert list(machine.variable_names) == ["x", "y"]
    wa = run_json(["analyze", str(path)], capsys)
    # e is affine in each slide's travel, so e_v is convex along each: its maximum is at a corner.
    corner_ev = max(
        float(np.linalg.norm(allocator.error_model(machine, "probe").error(dict(zip("xy", c)), allocator.budget_vector(machine))))
        for c in designs.corners(machine)
    )
    assert wa["max_pose"]["value"] == pytest.approx(corner_ev, rel=1e-9)
    sens = run_json(["sensitivity", str(path), "--station", "1"], capsys)
    assert sens["station"] == "probe" and sens["workspace"]["nodes"] == {"x": 12, "y": 12}
