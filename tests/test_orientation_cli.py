"""Orientation through the command line and the analysis: analyze, Fig. 3(b), --angle-limit.

Oracles: the unit conversions written out here; the error model's exact orientation
error and central differences of it; the first-order tilt covariance built here from the
orientation Jacobian and integrated by quadrature; the rigid-rotation structure of a
rotary table (ε_x and ε_y maxima a quarter turn apart); brute force for the allocation.
"""

from __future__ import annotations

import copy
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from allocator.analysis.orientation import default_variable, orientation_sweep
from allocator.cli import main
from allocator.cli.common import parse_angle
from allocator.errors import AllocatorError
from allocator.kinematics import transforms as tf
from allocator.kinematics.errormodel import error_model
from allocator.model import load_model, machine_from_dict
from allocator.model.tolerances import budget_vector, variances
from allocator.synthesis import orientation as so

from .test_cli import budget_vector_by_hand
from .test_orientation import TWO_ROTARY
from .test_orientation_synthesis import SWIVEL, _quadrature

PNG = b"\x89PNG\r\n\x1a\n"
POSE = {"z": 350.0, "x": -150.0, "c": 198.0}


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


def run_json(capsys, *argv: str) -> dict:
    rc, out, err = run(capsys, *argv, "--json")
    assert rc == 0, err
    return json.loads(out)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"


def write_model(data: dict, path: Path) -> Path:
    """A model dict as a TOML file of one-line inline tables (valid TOML, read by the loader)."""
    path.write_text("".join(f"{k} = {_toml_value(v)}\n" for k, v in data.items()), encoding="utf-8")
    return path


@pytest.fixture(scope="module")
def swivel_file(tmp_path_factory) -> Path:
    return write_model(copy.deepcopy(SWIVEL), tmp_path_factory.mktemp("models") / "swivel.toml")


# -- --angle-limit parsing --------------------------------------------------------------

@pytest.mark.parametrize("text, rad", [
    ("20urad", 20e-6), ("0.02mrad", 2e-5), ("5arcsec", 5 / 3600 * math.pi / 180), ("0.001deg", 0.001 * math.pi / 180),
    ("1e-5rad", 1e-5), ("2arcmin", 2 / 60 * math.pi / 180), ("7µrad", 7e-6),
])
def test_angle_units(text, rad):
    assert parse_angle(text) == pytest.approx(rad, rel=1e-15)


@pytest.mark.parametrize("command", ["simulate", "allocate", "pareto"])
@pytest.mark.parametrize("text", ["20", "-3urad", "0deg", "urad", "5 furlongs", "1e999rad", "1e-300rad", "1e-7urad"])
def test_bare_or_bad_angle_is_one_line_and_exit_2(capsys, command, text):
    rc, out, err = run(capsys, command, "shoe_last", f"--angle-limit={text}")
    assert rc == 2 and out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--angle-limit" in lines[0] and repr(text) in lines[0] and "urad" in lines[0]


def test_the_smallest_angle_limit_is_a_picoradian(capsys):
    assert parse_angle("1e-12rad") == 1e-12 and parse_angle("1e-6urad") == pytest.approx(1e-12, rel=1e-15)
    # Far below the floor the tilt probability's eigen-solver failed with a traceback.
    rc, out, err = run(capsys, "allocate", "vmc_3axis", "--angle-limit", "1e-300rad", "--samples", "0")
    assert rc == 2 and err.strip().splitlines() == [
        "allocator: error: --angle-limit: found '1e-300rad'; allowed: an angle from 1e-12 rad up to pi rad with its "
        "unit, e.g. 20urad, 0.02mrad, 5arcsec, 0.001deg or 1e-5rad (units: rad, mrad, urad, µrad, deg, arcmin, arcsec)"
    ]


# -- analyze ----------------------------------------------------------------------------

def test_analyze_at_a_pose_reports_the_orientation(capsys, shoe_last):
    data = run_json(capsys, "analyze", "shoe_last", "--station", "1", "--pose", "z=350,x=-150,c=198")
    model = error_model(shoe_last, 1)
    delta = budget_vector_by_hand(shoe_last)
    eps = model.orientation_error(POSE, delta)
    np.testing.assert_allclose(data["orientation_error"], eps, rtol=1e-12, atol=1e-18)
    assert data["tool_axis_deviation"] == pytest.approx(model.tool_axis_deviation(POSE, delta), rel=1e-12)
    assert list(data["orientation_jacobian"]) == list(model.parameters)
    h = 1e-7
    for i, name in enumerate(model.parameters):
        e = np.zeros(len(model.parameters))
        e[i] = h
        fd = (model.orientation_error(POSE, e) - model.orientation_error(POSE, -e)) / (2 * h)
        np.testing.assert_allclose(data["orientation_jacobian"][name], fd, atol=1e-8)
    # the human output in µrad
    rc, out, _ = run(capsys, "analyze", "shoe_last", "--station", "1", "--pose", "z=350,x=-150,c=198")
    got = re.search(r"orientation error = \(([-+\d.]+), ([-+\d.]+), ([-+\d.]+)\) urad.*deviation = ([\d.]+) urad", out)
    assert got is not None, out
    np.testing.assert_allclose([float(g) for g in got.groups()[:3]], eps * 1e6, atol=1e-3)
    assert float(got.group(4)) == pytest.approx(data["tool_axis_deviation"] * 1e6, abs=1e-3)


@pytest.mark.parametrize("model", ["shoe_last", "vmc_3axis", "swivel"])
def test_analyze_workspace_adds_fig3b(capsys, tmp_path, swivel_file, model):
    arg = str(swivel_file) if model == "swivel" else model
    data = run_json(capsys, "analyze", arg, "--out", str(tmp_path))
    machine = load_model(arg)
    sw = data["orientation_sweep"]
    assert sw["variable"] == default_variable(machine)
    assert sw["station"] == data["max_pose"]["station"]
    assert sw["fixed"] == {k: v for k, v in data["max_pose"]["pose"].items() if k != sw["variable"]}
    png = tmp_path / f"fig3b_orientation_vs_{sw['variable']}.png"
    assert png.read_bytes()[:8] == PNG
    # spot-check the sweep against single exact evaluations
    m = error_model(machine, sw["station"])
    for i in (0, len(sw["values"]) // 3, len(sw["values"]) - 1):
        pose = dict(sw["fixed"], **{sw["variable"]: sw["values"][i]})
        eps = m.orientation_error(pose, budget_vector(machine))
        np.testing.assert_allclose([sw["eps_x_rad"][i], sw["eps_y_rad"][i], sw["eps_z_rad"][i]], eps, atol=1e-15)


def test_default_variable_is_the_last_angle_else_the_first(shoe_last, vmc):
    assert default_variable(shoe_last) == "c"
    assert default_variable(vmc) == "x"
    rotary = machine_from_dict(copy.deepcopy(TWO_ROTARY), source="two_rotary.toml")
    assert default_variable(rotary) == "c"


def test_rotary_table_puts_the_x_and_y_maxima_a_quarter_turn_apart(shoe_last):
    """Tool-side angular errors seen from a part turning about z: ε_xy(c) = Rz(−c)·w + const.

    The maxima of ε_x and ε_y are then 90° apart whatever w is; the paper's Fig. 3(b) gives
    126° and 144°, which no set of constant errors can produce on this topology.
    """
    sw = orientation_sweep(shoe_last, 1, "c", np.arange(0.0, 360.0, 0.5), fixed={"z": 350.0, "x": -150.0})
    mx = sw.maxima()
    gap = (mx["x"]["at_max"] - mx["y"]["at_max"]) % 360.0
    assert gap == pytest.approx(90.0, abs=0.5)
    # and the whole curves: ε rotated back by c is constant
    back = np.stack([tf.rot_axis([0, 0, 1], np.radians(c)) @ e for c, e in zip(sw.values, sw.eps)])
    assert np.ptp(back, axis=0).max() < 1e-3 * np.abs(back).max()


def test_orientation_sweep_on_a_four_variable_machine():
    rotary = machine_from_dict(copy.deepcopy(TWO_ROTARY), source="two_rotary.toml")
    fixed = {"x": 50.0, "z": -40.0, "a": -30.0}
    sw = orientation_sweep(rotary, "mill", None, np.linspace(0, 360, 37), fixed=fixed)
    model = error_model(rotary, "mill")
    dvec = budget_vector(rotary)
    for c, eps, dev in zip(sw.values, sw.eps, sw.deviation):
        pose = dict(fixed, c=c)
        np.testing.assert_allclose(eps, model.orientation_error(pose, dvec), atol=1e-15)
        assert dev == pytest.approx(model.tool_axis_deviation(pose, dvec), abs=1e-15)
    with pytest.raises(AllocatorError):
        orientation_sweep(rotary, "mill", "w", fixed=fixed)


# -- simulate -----------------------------------------------------------------------------

def _p_tilt_by_hand(machine, grades, station, pose, theta) -> float:
    model = error_model(machine, station)
    a = model.rotation(pose) @ model.tool_axis
    proj = np.eye(3) - np.outer(a, a)
    jeps = model.orientation_jacobian(pose)
    var = variances(machine, grades)
    cov = (proj @ jeps * np.array([var[p] for p in model.parameters])) @ (proj @ jeps).T
    return _quadrature(cov, theta)


def test_simulate_with_an_angle_limit(capsys, shoe_last, swivel_file):
    data = run_json(capsys, "simulate", "shoe_last", "--station", "1", "--pose", "z=350,x=-150,c=198",
                    "--method", "mc", "--samples", "100000", "--angle-limit", "0.2mrad")
    assert data["angle_limit"] == pytest.approx(2e-4, rel=1e-15)
    want = _p_tilt_by_hand(shoe_last, data["grades"], 1, POSE, 2e-4)
    assert data["p_tilt"] == pytest.approx(want, abs=1e-9)
    assert data["p_joint_bound"] == pytest.approx(data["p_tilt"] * data["exact"], rel=1e-12)
    lo, hi = data["p_joint_mc_ci"]
    assert lo <= data["p_joint_mc"] <= hi
    assert data["joint_mc"]["station"] == data["station"] and data["joint_mc"]["pose"] == data["pose"]
    assert data["joint_mc"]["samples"] == 100_000
    assert data["p_joint_mc"] <= data["p"] + 0.01  # the joint event is inside the position event
    # a machine written here, exact only: no Monte Carlo keys
    sw = run_json(capsys, "simulate", str(swivel_file), "--angle-limit", "10arcsec")
    assert {"angle_limit", "p_tilt", "p_joint_bound"} <= set(sw) and "p_joint_mc" not in sw
    machine = load_model(str(swivel_file))
    theta = 10 / 3600 * math.pi / 180
    assert sw["p_tilt"] == pytest.approx(_p_tilt_by_hand(machine, sw["grades"], sw["station"], sw["pose"], theta),
                                         abs=1e-9)


def test_simulate_without_an_angle_limit_is_unchanged(capsys):
    data = run_json(capsys, "simulate", "shoe_last", "--station", "1", "--pose", "z=350,x=-150,c=198")
    assert set(data) == {"model", "grades", "radius", "distribution", "station", "pose", "exact", "sigma"}
    rc, out, _ = run(capsys, "simulate", "shoe_last", "--station", "1", "--pose", "z=350,x=-150,c=198")
    assert rc == 0 and "tool-axis" not in out and len(out.strip().splitlines()) == 3


# -- allocate / pareto --------------------------------------------------------------------

def test_allocate_and_pareto_with_an_angle_limit(capsys, swivel_file):
    machine = load_model(str(swivel_file))
    free = run_json(capsys, "allocate", str(swivel_file), "--target", "0.7", "--samples", "0")
    lim = run_json(capsys, "allocate", str(swivel_file), "--target", "0.7", "--samples", "20000",
                   "--angle-limit", "60urad")
    assert "angle_limit" not in free
    assert lim["angle_limit"] == pytest.approx(6e-5, rel=1e-15)
    assert lim["cost"] > free["cost"]
    assert lim["joint_bound"] >= 0.7
    crit = lim["critical"]
    again = so.joint_bound(machine, lim["grades"], station=crit["station"], pose=crit["pose"], radius=0.05,
                           angle_limit=6e-5)
    assert again["p_joint_bound"] == pytest.approx(lim["joint_bound"], rel=1e-9)
    assert lim["joint_monte_carlo"]["samples"] == 20_000
    for scheme in lim["comparisons"].values():
        assert scheme["joint_bound"] == pytest.approx(scheme["probability"] * scheme["p_tilt"], rel=1e-12)
    front = run_json(capsys, "pareto", str(swivel_file), "--targets", "0.5,0.7", "--angle-limit", "60urad")
    assert front["angle_limit"] == pytest.approx(6e-5, rel=1e-15)
    costs = [pt["cost"] for pt in front["front"] if pt["feasible"]]
    assert costs == sorted(costs) and len(costs) == 2
    for pt in front["front"]:
        grades = pt["result"]["grades"]
        values = [so.joint_bound(machine, grades, station=c["station"], pose=c["pose"], radius=0.05,
                                 angle_limit=6e-5)["p_joint_bound"] for c in front["constraints"]]
        assert min(values) >= pt["target"] - 1e-12
