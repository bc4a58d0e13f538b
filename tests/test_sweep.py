"""``allocator sweep``: least cost over targets × radii × cost assumptions.

Oracles: brute-force enumeration of every grade assignment on each grid point's final
constraint set (the sweep's cost must be the least); the in-process sweep for the
cluster's; the unscaled cost models times the factor for a cost assumption.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

import allocator
from allocator.allocation import design
from allocator.allocation.bruteforce import brute_force
from allocator.cli import main
from allocator.distributed import sweep
from allocator.errors import AllocatorError
from tests.test_ndim import model_text

TARGETS = [0.6, 0.85]
RADII = [0.04, 0.05]


@pytest.fixture(scope="module")
def vmc() -> allocator.Machine:
    return allocator.load_model("vmc_3axis")


@pytest.fixture(scope="module")
def local(vmc) -> sweep.SweepResult:
    variant = sweep.parse_cost_scale("z axis=3", vmc)
    return sweep.sweep(vmc, TARGETS, RADII, cost_scales=[variant], progress=False)


def _without_times(rows):
    return [{k: v for k, v in row.items() if k != "solve_time_s"} for row in rows]


def test_grid_order_and_every_cost_is_the_brute_force_least(vmc, local) -> None:
    assert [(r["cost_scale"], r["radius"], r["target"]) for r in local.rows] == [
        (v, r, t) for v in ("baseline", "z axis=3") for r in RADII for t in TARGETS]
    variants = {"baseline": sweep.BASELINE, "z axis=3": sweep.parse_cost_scale("z axis=3", vmc)}
    for row in local.rows:
        assert row["feasible"]
        machine = sweep.scaled_machine(vmc, variants[row["cost_scale"]])
        constraints = [(c["station"], c["pose"]) for c in row["constraints"]]
        problem = design.build_problem(machine, constraints, target=row["target"], radius=row["radius"])
        best = brute_force(problem)
        assert row["cost"] == pytest.approx(best.cost, rel=1e-12)
        assert design.scheme_cost(machine, row["grades"]) == pytest.approx(row["cost"], rel=1e-12)
        assert row["probability"] >= row["target"] - 1e-12
    # Tripling one component's cost changes the answer somewhere (else the test proves nothing).
    base = {(r["radius"], r["target"]): r["cost"] for r in local.rows if r["cost_scale"] == "baseline"}
    scaled = {(r["radius"], r["target"]): r["cost"] for r in local.rows if r["cost_scale"] != "baseline"}
    assert all(scaled[k] > base[k] for k in base)


def test_cost_assumptions_scale_the_named_components_only(vmc) -> None:
    variant = sweep.parse_cost_scale("z axis=3; x axis=0.5", vmc)
    assert variant.label == "z axis=3;x axis=0.5"
    machine = sweep.scaled_machine(vmc, variant)
    for name, comp in vmc.components.items():
        factor = dict(variant.factors).get(name, 1.0)
        for g in comp.grade_values:
            assert design.component_cost(machine.components[name], g) == pytest.approx(
                factor * design.component_cost(comp, g), rel=1e-15)
    assert sweep.scaled_machine(vmc, sweep.BASELINE) is vmc
    for bad, what in [("spindle=2", "unknown component"), ("z axis=-1", "factor within"), ("z axis=nan", "factor within"),
                      ("z axis=2;z axis=3", "found 'z axis' twice in 'z axis=2;z axis=3'"),
                      ("z axis", "COMPONENT=FACTOR"), ("", "COMPONENT=FACTOR")]:
        with pytest.raises(AllocatorError, match=what):
            sweep.parse_cost_scale(bad, vmc)


def test_sweep_on_the_cluster_equals_the_in_process_sweep(vmc, local, dask_client) -> None:
    variant = sweep.parse_cost_scale("z axis=3", vmc)
    remote = sweep.sweep(vmc, TARGETS, RADII, cost_scales=[variant], client=dask_client, progress=False)
    assert _without_times(remote.rows) == _without_times(local.rows)
    assert remote.schemes == local.schemes
    assert remote.info["workers"] == 2 and remote.info["tasks"] == 8


def test_a_machine_written_here_through_the_cli(tmp_path: Path, capsys) -> None:
    path = tmp_path / "two_axis.toml"
    path.write_text(model_text(2))
    machine = allocator.load_model(path)
    comp = next(iter(machine.components))
    out = tmp_path / "sweep"
    code = main(["sweep", str(path), "--targets", "0.3,0.9", "--radii", "0.05,0.08",
                 "--cost-scale", f"{comp}=4", "--out", str(out), "--json"])
    captured = capsys.readouterr()
    assert code == 0, captured.err
    data = json.loads(captured.out)
    assert len(data["rows"]) == 8 and data["info"]["scheduler"] == "in-process"
    assert sum(r["feasible"] for r in data["rows"]) >= 4
    assert {p.name for p in out.iterdir()} == {"sweep.csv", "sweep.json", "sweep.png"}
    with open(out / "sweep.csv", newline="") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == 8
    assert json.loads((out / "sweep.json").read_text())["rows"] == data["rows"]
    for row, line in zip(data["rows"], table):
        assert line["cost_scale"] == row["cost_scale"] and float(line["target"]) == row["target"]
        assert (line["cost"] == "") == (row["cost"] is None)
        if row["feasible"]:
            assert float(line["cost"]) == pytest.approx(row["cost"], rel=1e-12)
            problem = design.build_problem(
                sweep.scaled_machine(machine, sweep.parse_cost_scale(row["cost_scale"], machine))
                if row["cost_scale"] != "baseline" else machine,
                [(c["station"], c["pose"]) for c in row["constraints"]], target=row["target"], radius=row["radius"])
            assert row["cost"] == pytest.approx(brute_force(problem).cost, rel=1e-12)
    for scheme in data["schemes"].values():
        assert set(scheme["cost"]) == {"baseline", f"{comp}=4"} and set(scheme["probability"]) == {"0.05", "0.08"}


@pytest.mark.parametrize("args, what", [
    (["--cost-scale", "nothing=2"], "--cost-scale: unknown component"),
    (["--radii", "0.05,abc"], "--radii"),
    (["--radii", "-0.05"], "--radii"),
    (["--radii", "1e300"], "--radii: found 1e+300; allowed: a comma-separated list of lengths in mm, each >= 1e-150 and <= 1000000"),
    (["--radii", "nan"], "--radii: found nan"),
    (["--radii", ","], "--radii: found ','"),
    (["--cost-scale", "x axis=1e308"], "--cost-scale: x axis = '1e308'; allowed: COMPONENT=FACTOR pairs separated by ';' "
                                       "with a factor within [1e-06, 1e+06]"),
    (["--targets", "0.5:1.2:3"], "--targets"),
    (["--schemes", "nosuch"], "--schemes: unknown scheme"),
    (["--scheduler", "nowhere"], "--scheduler"),
])
def test_bad_options_are_one_line_and_exit_2(args, what, capsys) -> None:
    code = main(["sweep", "vmc_3axis", "--targets", "0.6", *args])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and what in err
