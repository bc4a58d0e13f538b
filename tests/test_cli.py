"""Tests of the ``allocator`` command line (allocator.cli).

Commands run in-process through ``allocator.cli.main`` (output captured), except where
the process boundary is the point: ``python -m allocator --help`` and the ``--json``
output of ``allocate``, whose stdout must be JSON and nothing else even when a solver
library writes to file descriptor 1. Results are checked against oracles, not against
themselves: the model file parsed by tomllib, tolerance bands from the standards tables,
the exact error model, the independent probability of test_synthesis.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import allocator.report.io
from allocator.cli import main
from allocator.model import Machine, builtin_models
from allocator.kinematics.errormodel import error_model

from .conftest import parsed_model, random_poses
from .test_design import hand_cost
from .test_synthesis import independent_probability, scheme_grades, standard_bands, standard_variances

ROOT = Path(__file__).resolve().parents[1]
POSE_TEXT = "z=350,x=-150,c=198"
POSE = {"z": 350.0, "x": -150.0, "c": 198.0}
PNG = b"\x89PNG\r\n\x1a\n"


def run(capsys: pytest.CaptureFixture, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def run_json(capsys: pytest.CaptureFixture, *argv: str) -> dict:
    rc, out, err = run(capsys, *argv, "--json")
    assert rc == 0, err
    return json.loads(out)


def subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def budget_vector_by_hand(machine: Machine) -> dict[str, float]:
    """sign · fraction · t/2 from the TOML's [budget] and the standards tables."""
    raw = parsed_model("shoe_last")["budget"]
    bands = standard_bands(machine, scheme_grades(raw["scheme"]))
    signs = {}
    for pattern, sign in raw.get("signs", {}).items():
        for p in machine.match(pattern):
            signs[p] = sign
    return {p: signs.get(p, 1) * raw["fraction"] * t / 2.0 for p, t in bands.items()}


def current_umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


# -- help and check ----------------------------------------------------------------------

def test_help_in_a_subprocess() -> None:
    proc = subprocess.run([sys.executable, "-m", "allocator", "--help"], capture_output=True, text=True,
                          env=subprocess_env(), cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for command in ("check", "analyze", "sensitivity", "simulate", "allocate", "pareto", "reproduce"):
        assert command in proc.stdout
    assert "Traceback" not in proc.stderr


def test_no_command_prints_help_and_fails(capsys: pytest.CaptureFixture) -> None:
    rc, out, _ = run(capsys)
    assert rc == 2 and "usage: allocator" in out


@pytest.mark.parametrize("model", ["shoe_last", "vmc_3axis"])
def test_check_builtin_models(capsys: pytest.CaptureFixture, model: str) -> None:
    rc, out, err = run(capsys, "check", model)
    assert rc == 0, err
    assert out.strip().splitlines()[-1] == "ok"
    data = run_json(capsys, "check", model)
    raw = parsed_model(model)
    assert list(data["stations"]) == [s["name"] for s in raw["stations"]]
    assert {k: v["grades"] for k, v in data["components"].items()} == {k: v["grades"] for k, v in raw["components"].items()}
    assert data["schemes"] == raw["schemes"]
    assert set(data["variables"]) == set(raw["variables"])


def test_check_a_model_by_path(capsys: pytest.CaptureFixture) -> None:
    rc, out, _ = run(capsys, "check", str(builtin_models()["shoe_last"]))
    assert rc == 0 and out.strip().endswith("ok")


# -- analyze and sensitivity -------------------------------------------------------------

def test_analyze_at_a_pose(capsys: pytest.CaptureFixture, shoe_last: Machine) -> None:
    data = run_json(capsys, "analyze", "shoe_last", "--station", "1", "--pose", POSE_TEXT)
    assert data["station"] == "1"
    assert data["pose"] == POSE
    err = np.array([data["error"][c] for c in "xyz"])
    assert data["volumetric_error"] == pytest.approx(np.linalg.norm(err), rel=1e-12)
    model = error_model(shoe_last, 1)
    # The error is the exact chain at the budget vector built by hand from the TOML.
    want = model.error(POSE, budget_vector_by_hand(shoe_last))
    np.testing.assert_allclose(err, want, rtol=1e-12, atol=1e-15)
    assert list(data["jacobian"]) == list(model.parameters) and len(data["jacobian"]) == 24
    jac = model.jacobian(POSE)
    for k, name in enumerate(model.parameters):
        np.testing.assert_allclose(data["jacobian"][name], jac[:, k], rtol=1e-12, atol=1e-12)


def test_analyze_workspace_writes_figures_and_replaces_json_whole(capsys: pytest.CaptureFixture,
                                                                  shoe_last: Machine, tmp_path: Path) -> None:
    out = tmp_path / "analysis"
    out.mkdir()
    stale = out / "analyze.json"
    stale.write_text("{" + " " * 2_000_000 + "\n", encoding="utf-8")  # longer than the new file
    rc, text, err = run(capsys, "analyze", "shoe_last", "--station", "1", "--out", str(out), "--json")
    assert rc == 0, err
    data = json.loads(text)
    assert json.loads(stale.read_text(encoding="utf-8")) == data
    mp = data["max_pose"]
    assert mp["station"] == "1" and set(mp["pose"]) == {"z", "x", "c"}
    model = error_model(shoe_last, 1)
    delta = budget_vector_by_hand(shoe_last)
    assert mp["value"] == pytest.approx(np.linalg.norm(model.error(mp["pose"], delta)), rel=1e-9)
    # Nothing on a random sample of poses exceeds the reported maximum.
    poses = random_poses(shoe_last, np.random.default_rng(0), 400)
    e = model.errors(poses, model.delta_vector(delta))
    assert np.linalg.norm(e, axis=1).max() <= mp["value"] * (1 + 1e-9)
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) >= 3
    for p in pngs:
        assert p.read_bytes()[:8] == PNG, p
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_written_files_have_ordinary_permissions(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    # Reports are for people: a new file gets the user's umask like any other, not 0600.
    rc, _, err = run(capsys, "analyze", "shoe_last", "--pose", POSE_TEXT, "--out", str(tmp_path))
    assert rc == 0, err
    assert stat.S_IMODE((tmp_path / "analyze_pose.json").stat().st_mode) == 0o666 & ~current_umask()


def test_analyze_all_stations_names_max_pose(capsys: pytest.CaptureFixture, shoe_last: Machine) -> None:
    data = run_json(capsys, "analyze", "shoe_last")
    mp = data["max_pose"]
    assert {"station", "pose", "value"} <= set(mp)
    delta = budget_vector_by_hand(shoe_last)
    rng = np.random.default_rng(1)
    for st in shoe_last.stations:
        model = error_model(shoe_last, st)
        e = model.errors(random_poses(shoe_last, rng, 150), model.delta_vector(delta))
        assert np.linalg.norm(e, axis=1).max() <= mp["value"] * (1 + 1e-9), st.name


def test_sensitivity_variance_shares(capsys: pytest.CaptureFixture, shoe_last: Machine) -> None:
    data = run_json(capsys, "sensitivity", "shoe_last", "--station", "2", "--pose", POSE_TEXT,
                    "--grade", "cutter support=5")
    assert data["station"] == "2" and data["pose"] == POSE
    vc = data["variance_contributions"]
    grades = dict(scheme_grades("primary"), **{"cutter support": 5})
    assert vc["scheme"] == grades
    model = error_model(shoe_last, 2)
    jac = model.jacobian(POSE)
    var = standard_variances(shoe_last, grades)
    share = {p: var[p] * float(jac[:, k] @ jac[:, k]) for k, p in enumerate(model.parameters)}
    total = sum(share.values())
    assert vc["mean_square_error_mm2"] == pytest.approx(total, rel=1e-10)
    for p, v in share.items():
        assert vc["by_parameter_percent"][p] == pytest.approx(100 * v / total, rel=1e-9, abs=1e-12), p
    assert sum(vc["by_component_percent"].values()) == pytest.approx(100.0, rel=1e-12)


def test_sensitivity_default_runs(capsys: pytest.CaptureFixture) -> None:
    data = run_json(capsys, "sensitivity", "shoe_last")
    assert {"workspace", "local", "variance_contributions", "convergence"} <= set(data)
    assert data["variance_contributions"]["scheme"] == scheme_grades("primary")


# -- simulate ----------------------------------------------------------------------------

SIM = ("simulate", "shoe_last", "--scheme", "way2", "--method", "mc", "--samples", "20000", "--seed", "3")


def test_simulate_mc_json(capsys: pytest.CaptureFixture, shoe_last: Machine) -> None:
    data = run_json(capsys, *SIM)
    assert {"grades", "sigma", "pose", "exact", "p", "ci", "samples", "seed", "station"} <= set(data)
    grades = scheme_grades("way2")
    assert data["grades"] == grades and data["samples"] == 20000 and data["seed"] == 3
    bands = standard_bands(shoe_last, grades)
    assert set(data["sigma"]) == set(bands)
    for p, t in bands.items():
        assert data["sigma"][p] == pytest.approx(t / 6.0, rel=1e-12), p
    assert data["exact"] == pytest.approx(
        independent_probability(shoe_last, grades, data["station"], data["pose"]), abs=1e-9)
    lo, hi = data["ci"]
    assert lo <= data["p"] <= hi
    assert abs(data["p"] - data["exact"]) <= 3.29 * math.sqrt(data["exact"] * (1 - data["exact"]) / 20000)
    # Same seed, same numbers; another seed, other numbers.
    assert run_json(capsys, *SIM)["p"] == data["p"]
    other = run_json(capsys, *SIM[:-1], "4")
    assert other["p"] != data["p"] and other["seed"] == 4


def test_simulate_paper_method(capsys: pytest.CaptureFixture) -> None:
    data = run_json(capsys, "simulate", "shoe_last", "--scheme", "way1", "--method", "paper", "--seed", "5")
    runs = data["paper"]["runs"]
    assert len(runs) == 9
    assert data["p"] == pytest.approx(np.mean(runs), abs=1e-15)
    assert data["samples"] == 827 * 9
    assert all(abs(r * 827 - round(r * 827)) < 1e-9 for r in runs)


def test_simulate_grade_override(capsys: pytest.CaptureFixture, shoe_last: Machine) -> None:
    base = run_json(capsys, "simulate", "shoe_last", "--station", "1", "--pose", POSE_TEXT)
    data = run_json(capsys, "simulate", "shoe_last", "--grade", "x guide rail=3", "--station", "1", "--pose", POSE_TEXT)
    want = dict(scheme_grades("primary"), **{"x guide rail": 3})
    assert base["grades"] == scheme_grades("primary")
    assert data["grades"] == want
    bands = standard_bands(shoe_last, want)
    for p in shoe_last.match("a1-a2.*"):
        assert data["sigma"][p] == pytest.approx(bands[p] / 6.0, rel=1e-12)
        assert data["sigma"][p] < base["sigma"][p]
    assert data["exact"] == pytest.approx(independent_probability(shoe_last, want, "1", POSE), abs=1e-9)
    assert data["exact"] > base["exact"]


# -- allocate ----------------------------------------------------------------------------

def test_allocate_json_is_the_only_stdout() -> None:
    # A solver library printing a banner on file descriptor 1 would break the JSON: only a
    # separate process shows what a user's pipe receives.
    proc = subprocess.run(
        [sys.executable, "-m", "allocator", "allocate", "shoe_last", "--target", "0.667", "--samples", "20000", "--json"],
        capture_output=True, text=True, env=subprocess_env(), cwd=ROOT, timeout=300,
    )
    assert proc.returncode == 0, proc.stderr
    data = json.loads(proc.stdout)
    assert data["optimal"] is True and data["probability"] >= 0.667


def test_unreachable_target_is_one_stderr_line_in_a_real_process() -> None:
    # The solver is set up before it fails: nothing it prints may join the error line.
    proc = subprocess.run(
        [sys.executable, "-m", "allocator", "allocate", "shoe_last", "--target", "0.99", "--radius", "0.005",
         "--samples", "0"],
        capture_output=True, text=True, env=subprocess_env(), cwd=ROOT, timeout=300,
    )
    assert proc.returncode == 2 and proc.stdout == ""
    lines = proc.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith("allocator: error:") and "unreachable" in lines[0], proc.stderr


def test_allocate_in_process(capsys: pytest.CaptureFixture, shoe_last: Machine) -> None:
    rc, out, err = run(capsys, "allocate", "shoe_last", "--target", "0.667", "--samples", "20000", "--json")
    assert rc == 0, err
    data = json.loads(out)  # sys-level capture: fd-level banners are the subprocess test's job
    grades = data["grades"]
    assert set(grades) == set(parsed_model("shoe_last")["components"])
    assert data["optimal"] is True and data["probability"] >= 0.667
    crit = data["critical"]
    assert independent_probability(shoe_last, grades, crit["station"], crit["pose"]) >= 0.667
    assert data["cost"] == pytest.approx(sum(hand_cost(c, g) for c, g in grades.items()), rel=1e-12)
    # Cheaper than every named scheme that meets the target at the same stations.
    for name, c in data["comparisons"].items():
        if c["probability"] >= 0.667:
            assert data["cost"] <= c["cost"] + 1e-9, name
    assert data["monte_carlo"]["samples"] == 20000


def test_allocate_method_option_runs_that_search_and_finds_the_same_least_cost(capsys: pytest.CaptureFixture) -> None:
    from allocator.allocation.exact import METHODS
    from allocator.cli.allocation_cmd import SEARCH_METHODS

    assert SEARCH_METHODS == METHODS  # the parser's copy of solve's methods
    argv = ("allocate", "vmc_3axis", "--target", "0.667", "--samples", "0", "--json")
    rc, out, err = run(capsys, *argv)
    assert rc == 0, err
    default = json.loads(out)
    for method, solver in (("tangent", "tangent-bb"), ("lattice", "lattice-bb"), ("highspy", "HIGHS-persistent")):
        rc, out, err = run(capsys, *argv, "--method", method)
        assert rc == 0, err
        data = json.loads(out)
        assert data["allocation"]["solver"].startswith(solver), (method, data["allocation"]["solver"])
        assert data["optimal"] is True and data["cost"] == pytest.approx(default["cost"], rel=1e-12)
    # The text report counts in words: one pose, one pose round (not "1 poses").
    rc, out, err = run(capsys, *argv[:-1])
    assert rc == 0, err
    counted = next(line for line in out.splitlines() if line.strip().startswith("optimal:"))
    assert re.search(r", 1 pose, .* over 1 pose round, ", counted), counted
    rc, out, err = run(capsys, *argv, "--method", "fastest")
    assert rc == 2 and out == ""
    assert "--method" in err and "'fastest'" in err and "tangent" in err


def test_allocate_refuses_an_unknown_method_before_searching(shoe_last: Machine) -> None:
    from allocator.allocation import design
    from allocator.errors import AllocatorError

    with pytest.raises(AllocatorError, match=r"method = 'fastest'; allowed: auto, .*tangent"):
        design.allocate(shoe_last, method="fastest", mc_samples=0)


# -- bad input ---------------------------------------------------------------------------

@pytest.fixture
def broken_models(tmp_path: Path) -> dict[str, Path]:
    syntax = tmp_path / "syntax.toml"
    syntax.write_text('[machine\nname = "x"\n', encoding="utf-8")
    unknown = tmp_path / "unknown_key.toml"
    text = builtin_models()["shoe_last"].read_text(encoding="utf-8")
    unknown.write_text(text.replace("[machine]\n", "[machine]\nspindle_speed = 1200\n", 1), encoding="utf-8")
    return {"syntax": syntax, "unknown": unknown, "missing": tmp_path / "no_such_model.toml"}


BAD = [
    # (argv, words the one-line message must contain)
    (["check", "{syntax}"], ["{syntax}", "TOML"]),
    (["check", "{unknown}"], ["{unknown}", "spindle_speed"]),
    (["check", "{missing}"], ["{missing}"]),
    (["simulate", "shoe_last", "--scheme", "nope"], ["nope", "primary"]),
    (["simulate", "shoe_last", "--pose", "z=abc"], ["--pose", "z=abc"]),
    (["analyze", "shoe_last", "--pose", "z=1,x=2,q=3"], ["q", "allowed"]),
    (["simulate", "shoe_last", "--grade", "x guide rail"], ["--grade", "x guide rail"]),
    (["simulate", "shoe_last", "--grade", "x guide rail=0"], ["x guide rail", "0", "1..10"]),
    (["simulate", "shoe_last", "--grade", "spindle=3"], ["spindle", "components"]),
    (["simulate", "shoe_last", "--samples", "0", "--method", "mc"], ["--samples"]),
    (["simulate", "shoe_last", "--station", "9"], ["station", "9"]),
    (["allocate", "shoe_last", "--target", "1.5"], ["--target", "1.5"]),
    (["allocate", "shoe_last", "--target", "0.99", "--radius", "0.005", "--samples", "0"], ["unreachable", "P = 0.3"]),
]


@pytest.mark.parametrize("argv,words", BAD, ids=[" ".join(a[:3]) for a, _ in BAD])
def test_bad_input_is_one_line_and_exit_2(capsys: pytest.CaptureFixture, broken_models: dict[str, Path],
                                          argv: list[str], words: list[str]) -> None:
    argv = [a.format(**broken_models) for a in argv]
    rc, out, err = run(capsys, *argv)
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("allocator: error:")
    assert "Traceback" not in err
    for w in words:
        assert w.format(**broken_models) in lines[0], (w, lines[0])


def test_unreachable_target_names_the_best_probability(capsys: pytest.CaptureFixture, shoe_last: Machine) -> None:
    rc, _, err = run(capsys, "allocate", "shoe_last", "--target", "0.99", "--radius", "0.005", "--samples", "0")
    assert rc == 2
    found = re.search(r"P = ([0-9.]+) at constraint 'station (\S+) @ ([^']+)'", err)
    assert found, err
    pose = {k: float(v) for k, v in (kv.split("=") for kv in found.group(3).split(","))}
    tightest = {c: comp.grades[0] for c, comp in shoe_last.components.items()}
    assert float(found.group(1)) == pytest.approx(
        independent_probability(shoe_last, tightest, found.group(2), pose, 0.005), abs=2e-6)


def test_unwritable_out_is_one_line_and_exit_2(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder", encoding="utf-8")
    rc, _, err = run(capsys, "analyze", "shoe_last", "--pose", POSE_TEXT, "--out", str(blocker / "sub"))
    assert rc == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("allocator: error:") and str(blocker) in lines[0], err


# -- atomic outputs ----------------------------------------------------------------------

def test_failed_write_leaves_old_file_and_no_temporaries(capsys: pytest.CaptureFixture, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "o"
    out.mkdir()
    old = out / "analyze.json"
    old.write_text('{"old": true}\n', encoding="utf-8")
    real_replace = os.replace

    def failing_replace(src, dst, *args, **kwargs):
        if Path(dst).name == "analyze.json":
            # Fail at the rename, with the new content already in the temporary.
            raise OSError(28, "No space left on device", str(dst))
        return real_replace(src, dst, *args, **kwargs)

    monkeypatch.setattr(allocator.report.io.os, "replace", failing_replace)
    try:
        rc = main(["analyze", "shoe_last", "--station", "1", "--out", str(out)])
    except OSError:
        rc = None
    capsys.readouterr()
    assert rc != 0
    assert old.read_text(encoding="utf-8") == '{"old": true}\n'
    leftovers = [p.name for p in out.iterdir() if p.name.startswith(".") or p.suffix == ".tmp"]
    assert leftovers == []


def test_failed_write_inside_the_writer_leaves_no_temporaries(tmp_path: Path) -> None:
    target = tmp_path / "results.json"
    target.write_text("old\n", encoding="utf-8")

    def half_then_fail(tmp: Path) -> None:
        tmp.write_text("half of the ne", encoding="utf-8")
        raise RuntimeError("disk went away")

    with pytest.raises(RuntimeError):
        allocator.io.atomic_write(target, half_then_fail)
    assert target.read_text(encoding="utf-8") == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["results.json"]


# -- reproduce ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def reproduced(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp("reproduce")
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["reproduce", "--out", str(out), "--samples", "20000"])
    assert rc == 0
    return out, buf.getvalue()


def test_reproduce_writes_report_results_and_figures(reproduced: tuple[Path, str]) -> None:
    out, log = reproduced
    report = (out / "report.md").read_text(encoding="utf-8")
    results = json.loads((out / "results.json").read_text(encoding="utf-8"))
    figures = re.findall(r"\]\(([^)\s]+\.png)\)", report)
    assert len(figures) >= 8
    for rel in figures:
        path = out / rel
        assert path.is_file() and path.read_bytes()[:8] == PNG, rel
    for rel in results["figures"].values():
        assert (out / rel).is_file(), rel
    assert "report.md" in log


def test_reproduce_table1(reproduced: tuple[Path, str], shoe_last: Machine) -> None:
    out, _ = reproduced
    results = json.loads((out / "results.json").read_text(encoding="utf-8"))
    table = results["table1"]
    assert set(table) == {"primary", "way1", "way2", "way2_with_way1"}
    # The paper's published means (its §4.2 and Table 1).
    assert table["primary"]["paper"] == 0.63
    assert table["way1"]["paper"] == 0.6592
    assert table["way2"]["paper"] == 0.7021
    crit = results["critical_pose"]
    for name, row in table.items():
        assert len(row["procedure"]["runs"]) == 9, name
        assert row["procedure"]["p"] == pytest.approx(np.mean(row["procedure"]["runs"]), abs=1e-15)
        exact = independent_probability(shoe_last, scheme_grades(name), crit["station"], crit["pose"])
        assert row["exact"] == pytest.approx(exact, abs=1e-9), name
        mc = row["monte_carlo"]
        assert mc["samples"] == 20000
        assert abs(mc["p"] - exact) <= 3.29 * math.sqrt(exact * (1 - exact) / 20000), name
    # The primary scheme is the calibration point: P = 0.63 at its critical pose.
    assert table["primary"]["exact"] == pytest.approx(0.63, abs=5e-4)


def test_reproduce_report_states_the_sample_count_used(reproduced: tuple[Path, str]) -> None:
    out, _ = reproduced
    report = (out / "report.md").read_text(encoding="utf-8")
    # Run with --samples 20000: the report must not claim a 10^6-sample Monte Carlo.
    assert "10⁶" not in report
