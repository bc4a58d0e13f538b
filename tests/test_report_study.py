"""``allocator report``: the whole study of any model, one folder that stays whole."""

from __future__ import annotations

import copy
import json
import re
import tomllib
from pathlib import Path
from typing import Any

import pytest

from allocator.cli import main
from allocator.report import study as study_mod

ALL6 = ["ex", "ey", "ez", "ax", "ay", "az"]
# A 3-variable machine written here: X, Y slides carry the tool over a rotary table C.
ROTARY_TABLE: dict[str, Any] = {
    "machine": {"name": "xy-over-rotary test machine", "base": "bed"},
    "variables": {
        "x": {"kind": "length", "range": [0, 300]},
        "y": {"kind": "length", "range": [-100, 100]},
        "c": {"kind": "angle", "range": [0, 360]},
    },
    "bodies": {
        "table": {"parent": "bed", "joint": "revolute", "axis": [0, 0, 1], "variable": "c",
                  "errors": {"pos": ["ex", "ey", "ax", "ay"], "mot": ALL6}},
        "xs": {"parent": "bed", "joint": "prismatic", "axis": [1, 0, 0], "variable": "x",
               "translation": [-150, 0, 300], "errors": {"mot": ALL6}},
        "ys": {"parent": "xs", "joint": "prismatic", "axis": [0, 1, 0], "variable": "y",
               "errors": {"pos": ["az"], "mot": ALL6}},
    },
    "stations": [{"name": "mill", "part": "table", "tool": "ys", "tool_point": [0, 0, -250]}],
    "components": {
        "table bearing": {"grades": [3, 7], "cost": {"model": "reciprocal", "a": 100.0, "b": 800.0}, "governs": [
            {"parameters": ["bed-table.*.e*"], "table": "gbt1184_B4", "size": 200.0},
            {"parameters": ["bed-table.*.a*"], "table": "gbt1184_B3", "size": 200.0, "span": 300.0}]},
        "x guide": {"grades": [3, 7], "cost": {"model": "reciprocal", "a": 80.0, "b": 500.0}, "governs": [
            {"parameters": ["bed-xs.mot.e*"], "table": "gbt1184_B1", "size": 300.0},
            {"parameters": ["bed-xs.mot.a*"], "table": "gbt1184_B3", "size": 300.0, "span": 250.0}]},
        "y guide": {"grades": [3, 7], "cost": {"model": "reciprocal", "a": 80.0, "b": 500.0}, "governs": [
            {"parameters": ["xs-ys.*.e*"], "table": "gbt1184_B1", "size": 200.0},
            {"parameters": ["xs-ys.*.a*"], "table": "gbt1184_B3", "size": 200.0, "span": 250.0}]},
    },
    "schemes": {"loose": {"table bearing": 6, "x guide": 6, "y guide": 6},
                "tight": {"table bearing": 4, "x guide": 4, "y guide": 4}},
    "budget": {"scheme": "loose", "fraction": 1.0},
}


def _write(tmp_path: Path, data: dict[str, Any], name: str) -> Path:
    lines: list[str] = []

    def value(v: Any) -> str:
        if isinstance(v, str):
            return json.dumps(v)
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return "{ " + ", ".join(f"{json.dumps(k)} = {value(x)}" for k, x in v.items()) + " }"

    for key in ("machine", "variables", "bodies", "components", "schemes", "budget"):
        for k, v in data[key].items():
            if isinstance(v, dict) and key in ("variables", "bodies", "components", "schemes"):
                lines.append(f"[{key}.{json.dumps(k)}]")
                lines += [f"{json.dumps(kk)} = {value(vv)}" for kk, vv in v.items()]
            else:
                if f"[{key}]" not in lines:
                    lines.append(f"[{key}]")
                lines.append(f"{json.dumps(k)} = {value(v)}")
    for st in data["stations"]:
        lines.append("[[stations]]")
        lines += [f"{json.dumps(kk)} = {value(vv)}" for kk, vv in st.items()]
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    assert tomllib.loads(path.read_text()) == data  # the writer is faithful
    return path


def _numbers_agree(report: str, results: dict[str, Any]) -> None:
    """The Markdown report states the numbers results.json holds."""
    for name, row in results["schemes"].items():
        assert f"| {name} |" in report
        assert f"{row['exact']:.4f}" in report
    alloc = results["allocation"]
    if "design" in alloc:
        d = alloc["design"]
        assert f"cost **{d['cost']:.1f}**" in report
        assert f"exact P {d['probability']:.4f}" in report
    mp = results["workspace"]["max_pose"]
    assert f"e_v = {mp['value']:.4f} mm" in report


def test_report_on_a_machine_with_costs(tmp_path: Path, capsys) -> None:
    model = _write(tmp_path, ROTARY_TABLE, "rotary.toml")
    out = tmp_path / "study"
    assert main(["report", str(model), "--out", str(out), "--samples", "20000", "--target", "0.9",
                 "--radius", "0.03"]) == 0
    results = json.loads((out / "results.json").read_text())
    report = (out / "report.md").read_text()
    assert results["target"] == 0.9 and results["radius"] == 0.03
    d = results["allocation"]["design"]
    assert d["optimal"] and d["probability"] >= 0.9
    # the optimum is no dearer than any named scheme that meets the target
    for name, c in d["comparisons"].items():
        if c["probability"] >= 0.9:
            assert d["cost"] <= c["cost"] + 1e-9, name
    assert any(p["feasible"] for p in results["allocation"]["pareto"])
    for rel in results["figures"].values():
        assert (out / rel).is_file(), rel
        assert f"({rel})" in report
    _numbers_agree(report, results)
    assert not list(out.glob(".staging-*"))
    # The error-shape comparison: one Gaussian exact P (the library's, at that scheme's
    # critical pose) against Monte Carlo for each shape, every row in the report.
    shapes = results["distributions"]
    from allocator import load_model, synthesis

    exact = synthesis.probability(load_model(model), shapes["scheme"], station=shapes["station"],
                                  pose=shapes["pose"], radius=0.03)
    assert set(shapes["rows"]) == {"normal", "uniform", "truncated_normal", "model file"}
    for label, row in shapes["rows"].items():
        assert row["exact"] == pytest.approx(exact, abs=1e-12)
        assert row["ci"][0] <= row["monte_carlo"] <= row["ci"][1]
        assert f"| {label} | {exact:.4f} | {row['monte_carlo']:.4f} " in report
    assert "What the Gaussian assumption costs" in report
    # Rare failures: the radius of each row gives the exact first-order tail its level,
    # and importance sampling's interval holds its estimate (independent normal errors here).
    rare = shapes["rare_failures"]
    # (1 − P near 1 is exact to ~1e-14 absolute, hence the relative tolerance at 1e-9.)
    assert [r["p_fail_first_order"] for r in rare["rows"]] == pytest.approx([1e-3, 1e-6, 1e-9], rel=1e-4)
    for r in rare["rows"]:
        assert r["ci_fail"][0] <= r["p_fail"] <= r["ci_fail"][1] and r["ess"] > 100
        assert 0.5 < r["p_fail"] / r["p_fail_first_order"] < 2.0
        assert f"| {r['radius']:.4f} | {r['p_fail_first_order']:.3e} | {r['p_fail']:.3e} " in report


def test_report_without_cost_models_says_why_in_one_line(tmp_path: Path) -> None:
    data = copy.deepcopy(ROTARY_TABLE)
    for comp in data["components"].values():
        del comp["cost"]
    model = _write(tmp_path, data, "nocost.toml")
    out = tmp_path / "study"
    assert main(["report", str(model), "--out", str(out), "--samples", "0"]) == 0
    results = json.loads((out / "results.json").read_text())
    report = (out / "report.md").read_text()
    reason = results["allocation"]["skipped"]
    assert "no cost model" in reason and "table bearing" in reason
    line = next(ln for ln in report.splitlines() if ln.startswith("Not computed:"))
    assert reason in line
    assert results["schemes"]["tight"]["exact"] >= results["schemes"]["loose"]["exact"]
    _numbers_agree(report, results)


def test_a_failed_run_leaves_the_earlier_report_whole(tmp_path: Path, monkeypatch, capsys) -> None:
    model = _write(tmp_path, ROTARY_TABLE, "rotary.toml")
    out = tmp_path / "study"
    assert main(["report", str(model), "--out", str(out), "--samples", "0"]) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}

    def broken(*args, **kwargs):
        raise study_mod.AllocatorError("sensitivity: found a planted failure; allowed: none")

    monkeypatch.setattr(study_mod, "sensitivity_analysis", broken)
    assert main(["report", str(model), "--out", str(out), "--samples", "0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "planted failure" in err[0]
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert after == before
    assert not list(out.glob(".staging-*"))


@pytest.mark.parametrize("argv, needle", [
    (["report", "vmc_3axis", "--target", "1.5"], "target: found 1.5"),
    (["report", "vmc_3axis", "--radius", "-1"], "radius: found -1"),
    (["reproduce", "--model", "vmc_3axis"], "allocator report MODEL"),
])
def test_bad_requests_are_one_line_and_write_nothing(tmp_path: Path, capsys, argv, needle) -> None:
    out = tmp_path / "never"
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
    assert not out.exists() or not any(out.iterdir())


def test_report_numbers_are_the_library_numbers(tmp_path: Path) -> None:
    """Scheme rows equal synthesis.critical_pose called directly."""
    from allocator import load_model, synthesis

    model = _write(tmp_path, ROTARY_TABLE, "rotary.toml")
    results = study_mod.study(model, tmp_path / "s", mc_samples=0, log=lambda m: None)
    machine = load_model(model)
    for name in machine.schemes:
        crit = synthesis.critical_pose(machine, name, radius=0.05)
        assert results["schemes"][name]["exact"] == pytest.approx(crit.probability, abs=1e-12)
    assert re.search(r"Run time \d", (tmp_path / "s" / "report.md").read_text())
