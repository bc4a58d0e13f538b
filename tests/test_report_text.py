"""The reproduce report agrees with itself and with results.json, and reads as prose.

One reduced ``reproduce`` run (few Monte Carlo samples) feeds the report checks; the helpers
that turn results into sentences are tested on their own against independent oracles.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
from pathlib import Path

import numpy as np
import pytest

import allocator
from allocator.allocation import design
from allocator.cli import main
from allocator.kinematics.errormodel import error_model
from allocator.report import reproduce as rp
from allocator.report import sections

from .test_startup import SLIDE_TOML


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> tuple[dict, str]:
    out = tmp_path_factory.mktemp("reproduce")
    results = rp.reproduce(out, mc_samples=20_000, log=lambda m: None)
    return results, (out / "report.md").read_text(encoding="utf-8")


def _prose(report: str) -> str:
    """The report without its fenced code blocks."""
    return re.sub(r"```.*?```", "", report, flags=re.S)


def test_no_python_container_text_in_the_report(run) -> None:
    _, report = run
    prose = _prose(report)
    assert "{" not in prose and "}" not in prose
    assert not re.search(r"\[\s*'|'\s*:", prose)  # no list or dict reprs
    assert "see notes" not in prose


def test_report_tables_keep_their_columns(run) -> None:
    """A '|' inside a cell would split it: every row of a table has its header's cell count."""
    _, report = run
    rows = [ln for ln in _prose(report).splitlines() if ln.startswith("|")]
    tables: list[list[str]] = []
    prev = None
    for ln in _prose(report).splitlines():
        if ln.startswith("|"):
            if prev is None or not prev.startswith("|"):
                tables.append([])
            tables[-1].append(ln)
        prev = ln
    assert rows and tables
    for table in tables:
        widths = {ln.count("|") for ln in table}
        assert len(widths) == 1, table[0]


def test_max_error_angle_and_critical_poses_are_one_story(run) -> None:
    results, report = run
    mp = results["workspace"]["max_pose"]
    c = f"c = {mp['pose']['c']:.4g}"
    assert f"Max-error pose: station {mp['station']}, " in report and c in report
    crit = results["critical_pose"]
    assert "statistically critical pose" in report and "is not the max-error pose" in report
    assert f"c = {crit['pose']['c']:.4g}" in report
    opt = results["allocation"]["paper_setting"]["critical"]
    assert f"the optimum of §5: station {opt['station']}" in report
    # The sweep and the map mark the refined maximum, not their own grid maximum.
    sweep = results["workspace"]["sweeps"]["c"]
    assert max(sweep["e_v_mm"] if "e_v_mm" in sweep else sweep["ev"]) <= mp["value"] + 1e-12


def test_every_grade_cost_is_listed_and_adds_up_to_the_scheme_costs(run, shoe_last) -> None:
    results, report = run
    table = {}
    lines = report.splitlines()
    head = next(i for i, ln in enumerate(lines) if ln.startswith("| component | grade"))
    grades = [int(h.split()[1]) for h in lines[head].strip("|").split("|")[1:]]
    for ln in lines[head + 2:]:
        if not ln.startswith("|"):
            break
        cells = [x.strip() for x in ln.strip("|").split("|")]
        table[cells[0]] = {g: float(v) for g, v in zip(grades, cells[1:]) if v != "—"}
    assert set(table) == set(shoe_last.components)
    for name, comp in shoe_last.components.items():
        assert set(table[name]) == set(comp.grade_values)
    for name, row in results["table1"].items():
        listed = sum(table[c][g] for c, g in row["grades"].items())
        assert listed == pytest.approx(row["cost"], abs=0.05 * len(row["grades"]))


def test_seeds_stated_are_the_seeds_used(run) -> None:
    results, report = run
    proc = [r["procedure"]["seed"] for r in results["table1"].values()]
    mc = [r["monte_carlo"]["seed"] for r in results["table1"].values()]
    assert f"seeds {min(proc)}–{max(proc)}" in report and f"seeds {min(mc)}–{max(mc)}" in report
    assert results["allocation"]["paper_setting"]["monte_carlo"]["seed"] == results["seeds"]["optimum_monte_carlo"]
    assert results["allocation"]["robust_machine_yield"]["seed"] == results["seeds"]["machine_yield"]


def test_robust_tie_and_yield_are_explained(run) -> None:
    results, report = run
    alloc = results["allocation"]
    tie = alloc["robust_all_stations"]["grades"] == alloc["paper_setting"]["grades"]
    assert ("It ties the plain optimum" in report) == tie
    y = alloc["robust_machine_yield"]
    assert f"Whole-machine yield: {y['p']:.4f}" in report
    independent = float(np.prod(list(y["per_station"].values())))
    assert f"{independent:.4f} that independent stations would give" in report
    assert json.loads(json.dumps(results["seeds"])) == results["seeds"]


def test_cuts_text_is_prose() -> None:
    assert rp._cuts_text({"hull": 1, "no_good": 9}) == "10 cuts (1 hull, 9 no-good)"
    assert rp._cuts_text({"initial": 13, "hull": 0}) == "13 cuts (13 initial)"


@pytest.mark.parametrize(("label", "param", "kind", "expected"), [
    ("t1a2y", "a2-t1.pos.ey", "linear", True),
    ("a2a1y", "a1-a2.pos.ey", "linear", True),
    ("b1oy", "o-b1.mot.ey", "linear", True),
    ("b1oy", "o-b1.mot.ay", "linear", False),   # angular parameter, linear label
    ("a1oy", "o-a1.pos.ay", "angular", True),
    ("a1oy", "o-a1.pos.az", "angular", False),  # wrong axis
    ("a2a1z", "a2-t1.pos.az", "angular", False),  # wrong joint
])
def test_paper_sensitivity_labels_map_to_model_parameters(label, param, kind, expected) -> None:
    assert rp._matches(label, param, kind) is expected


def test_ranking_finding_counts_and_ranks() -> None:
    values = {"a2-t1.pos.ey": 0.9, "a1-a2.pos.ey": -0.8, "o-a1.pos.ey": 0.7, "o-b1.mot.ey": 0.1}
    claim, model, verdict = rp._ranking_finding("claim", ["t1a2y", "a2a1y", "b1oy"], values, "linear")
    assert model == "a2-t1.pos.ey, a1-a2.pos.ey, o-a1.pos.ey"
    assert verdict == "partly: 2 of 3 among the model's top 3; b1oy is rank 4"
    assert rp._ranking_finding("c", ["t1a2y"], values, "linear")[2] == "reproduced"


def test_scheme_label_names_the_scheme_or_its_differences(shoe_last) -> None:
    assert sections.scheme_label(shoe_last, "way1") == "way1"
    for name, grades in shoe_last.schemes.items():
        assert sections.scheme_label(shoe_last, dict(grades)) == name
    g = dict(shoe_last.schemes["way2"], **{"worm gear": 5})
    assert sections.scheme_label(shoe_last, g) == "way2 with worm gear=5"


def _cli(argv: list[str]) -> str:
    with contextlib.redirect_stdout(io.StringIO()) as out:
        assert main(argv) == 0
    return out.getvalue()


@pytest.mark.parametrize("model, scheme", [("vmc_3axis", "precision"), ("shoe_last", "way2")])
def test_cli_sensitivity_names_the_scheme_given(model: str, scheme: str) -> None:
    machine = allocator.load_model(model)
    pose = ",".join(f"{v}={machine.variables[v].upper:g}" for v in machine.variable_names)
    text = _cli(["sensitivity", model, "--scheme", scheme, "--pose", pose, "--grid", "2"])
    assert f"(scheme {scheme})" in text and "custom" not in text


@pytest.mark.parametrize("name", ["shoe_last", "vmc_3axis", "five_axis", "slide"])
def test_analyze_pose_lists_the_largest_jacobian_entries(name: str, tmp_path: Path) -> None:
    if name == "slide":
        path = tmp_path / "slide.toml"
        path.write_text(SLIDE_TOML, encoding="utf-8")
        name = str(path)
    machine = allocator.load_model(name)
    pose = {v: 0.3 * machine.variables[v].lower + 0.7 * machine.variables[v].upper for v in machine.variable_names}
    text = _cli(["analyze", name, "--pose", ",".join(f"{k}={v:.6g}" for k, v in pose.items())])
    pose = {k: float(f"{v:.6g}") for k, v in pose.items()}
    # Oracle: central differences of the exact error in each parameter, at zero error.
    model = error_model(machine, 1)
    h = 1e-6
    fd = {}
    for p in model.parameters:
        col = (model.error(pose, {p: h}) - model.error(pose, {p: -h})) / (2 * h)
        fd[p] = col
    from allocator.kinematics.transforms import is_angular

    for kind, unit in (("linear", "mm/mm"), ("angular", "mm/rad")):
        names = [p for p in fd if is_angular(p) == (kind == "angular")]
        if not names:
            continue
        line = next(ln for ln in text.splitlines() if f"largest Jacobian entries, {kind}" in ln)
        assert f"({unit})" in line
        first = re.search(r"de_([xyz])/d\[([^\]]+)\] ([-+0-9.e]+)", line)
        axis, param, value = first.group(1), first.group(2), float(first.group(3))
        biggest = max(abs(fd[p]["xyz".index(a)]) for p in names for a in "xyz")
        assert abs(value) == pytest.approx(biggest, rel=1e-3, abs=1e-9)
        assert fd[param]["xyz".index(axis)] == pytest.approx(value, rel=1e-3, abs=1e-9)


def test_study_report_lists_grade_costs(vmc, tmp_path: Path) -> None:
    from allocator.report.study import study

    study("vmc_3axis", tmp_path / "s", mc_samples=0, log=lambda m: None)
    report = (tmp_path / "s" / "report.md").read_text(encoding="utf-8")
    for comp in vmc.components.values():
        row = next(ln for ln in report.splitlines() if ln.startswith(f"| {comp.name} | ") and "grade" not in ln
                   and ln.count("|") == len({g for c in vmc.components.values() for g in c.grade_values}) + 2)
        cells = [x.strip() for x in row.strip("|").split("|")[1:]]
        assert [float(x) for x in cells if x != "—"] == pytest.approx(
            [design.component_cost(comp, g) for g in comp.grade_values], abs=0.05)
