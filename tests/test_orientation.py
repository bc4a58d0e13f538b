"""Orientation error of the tool frame: exact value, first-order map, tool-axis deviation.

Oracles: central finite differences of the exact orientation error; an independent numpy
chain of 4×4 homogeneous matrices read from the TOML data alone, with scipy's rotation
vectors; the closed form of a serial 3-axis machine (the orientation error is the signed
sum of the axes' angular errors); the geometry of a tilt (a rotation about the tool axis
does not tilt it).
"""

from __future__ import annotations

import copy
from typing import Any

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from allocator.errors import ModelError
from allocator.kinematics import transforms as tf
from allocator.kinematics.errormodel import error_model
from allocator.model import machine_from_dict

from .conftest import parsed_model, random_poses
from .test_errormodel import _oracle_transform, _random_delta

# A machine with rotary axes on both sides, rotated nominal offsets and a tilted tool axis:
# part side A (about x) then C (about z); tool side X, Z; every slot with all six errors.
ALL6 = ["ex", "ey", "ez", "ax", "ay", "az"]
TWO_ROTARY: dict[str, Any] = {
    "machine": {"name": "two-rotary test machine", "base": "bed"},
    "variables": {
        "x": {"kind": "length", "range": [-200, 200]},
        "z": {"kind": "length", "range": [-150, 0]},
        "a": {"kind": "angle", "range": [-110, 30]},
        "c": {"kind": "angle", "range": [0, 360]},
    },
    "bodies": {
        "cradle": {"parent": "bed", "joint": "revolute", "axis": [1, 0, 0], "variable": "a",
                   "translation": [0, 0, 150], "errors": {"pos": ["ey", "ez", "ay", "az"], "mot": ALL6}},
        "table": {"parent": "cradle", "joint": "revolute", "axis": [0, 0, 1], "variable": "c",
                  "translation": [0, 0, -60], "rotation": [0, 0, 15],
                  "errors": {"pos": ["ex", "ey", "ax", "ay"], "mot": ALL6}},
        "xslide": {"parent": "bed", "joint": "prismatic", "axis": [1, 0, 0], "variable": "x",
                   "translation": [0, 0, 500], "errors": {"mot": ALL6}},
        "head": {"parent": "xslide", "joint": "prismatic", "axis": [0, 0.2, 1], "variable": "z",
                 "rotation": [5, -3, 0], "errors": {"pos": ["ax", "ay"], "mot": ALL6}},
    },
    "stations": [{"name": "mill", "part": "table", "tool": "head", "tool_point": [0, 0, -120],
                  "tool_axis": [0.1, 0, 2]}],
    "components": {"all": {"grades": [3, 7], "governs": [
        {"parameters": ["*.e*"], "table": "iso286", "size": 100.0},
        {"parameters": ["*.a*"], "table": "gbt1184_B3", "size": 200.0, "span": 200.0}]}},
    "schemes": {"nominal": {"all": 5}},
    "budget": {"scheme": "nominal", "fraction": 1.0},
}


@pytest.fixture(scope="module")
def two_rotary():
    return machine_from_dict(copy.deepcopy(TWO_ROTARY), source="two_rotary.toml")


def _cases(shoe_last, vmc, two_rotary):
    return [
        (shoe_last, parsed_model("shoe_last"), 0),
        (shoe_last, parsed_model("shoe_last"), 4),
        (vmc, parsed_model("vmc_3axis"), 0),
        (two_rotary, copy.deepcopy(TWO_ROTARY), 0),
    ]


def test_rotation_vector_of_known_rotations():
    rng = np.random.default_rng(0)
    for angle in [0.0, 1e-15, 1e-9, 3e-6, 1e-3, 0.5, 2.0, 3.1]:
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        got = tf.rotation_vector(tf.rot_axis(axis, angle))
        np.testing.assert_allclose(got, axis * angle, rtol=1e-12, atol=1e-15)
    mats = Rotation.from_rotvec(rng.normal(size=(20, 3)) * 1e-4).as_matrix()
    np.testing.assert_allclose(tf.rotation_vector(mats), Rotation.from_matrix(mats).as_rotvec(), atol=1e-16)


def test_orientation_jacobian_matches_central_differences(shoe_last, vmc, two_rotary):
    rng = np.random.default_rng(1)
    for machine, _, k in _cases(shoe_last, vmc, two_rotary):
        model = error_model(machine, k + 1)
        n = len(model.parameters)
        for q in random_poses(machine, rng, 3):
            jac = model.orientation_jacobian(q)
            h = 1e-7
            fd = np.stack([(model.orientation_error(q, h * e) - model.orientation_error(q, -h * e)) / (2 * h)
                           for e in np.eye(n)], axis=1)
            np.testing.assert_allclose(jac, fd, rtol=0, atol=1e-8)


def test_orientation_error_matches_independent_numpy_chain(shoe_last, vmc, two_rotary):
    rng = np.random.default_rng(2)
    for machine, data, k in _cases(shoe_last, vmc, two_rotary):
        station = data["stations"][k]
        model = error_model(machine, k + 1)
        for linear, angular in [(0.02, 1e-4), (1.0, 0.05)]:
            for _ in range(3):
                pose = {name: rng.uniform(*v["range"]) for name, v in data["variables"].items()}
                delta = dict(zip(model.parameters, _random_delta(rng, model.parameters, linear, angular)))
                r_act = _oracle_transform(data, station, pose, delta)[:3, :3]
                r_nom = _oracle_transform(data, station, pose, {})[:3, :3]
                want = Rotation.from_matrix(r_act @ r_nom.T).as_rotvec()
                np.testing.assert_allclose(model.orientation_error(pose, delta), want, rtol=1e-9, atol=1e-13)
                np.testing.assert_allclose(model.rotation(pose), r_nom, atol=1e-13)
                axis = np.array(station.get("tool_axis", [0, 0, 1]), float)
                axis /= np.linalg.norm(axis)
                a_act, a_nom = r_act @ axis, r_nom @ axis
                want_dev = np.arctan2(np.linalg.norm(np.cross(a_act, a_nom)), a_act @ a_nom)
                assert model.tool_axis_deviation(pose, delta) == pytest.approx(want_dev, rel=1e-9, abs=1e-14)


def test_serial_three_axis_orientation_is_the_signed_sum_of_angular_errors(vmc):
    """vmc_3axis: X, Y, Z in series on the tool side, no nominal rotations, part = base.

    To first order every angular error of a tool-side slot adds to ε unrotated (ISO 230-1:
    the tool's orientation error is EAX + EAY + EAZ + squareness about x, and so on), and
    linear errors do not rotate the tool.
    """
    model = error_model(vmc, "spindle")
    rng = np.random.default_rng(3)
    unit = {"ax": np.array([1.0, 0, 0]), "ay": np.array([0, 1.0, 0]), "az": np.array([0, 0, 1.0])}
    for q in random_poses(vmc, rng, 4):
        jac = model.orientation_jacobian(q)
        for i, name in enumerate(model.parameters):
            comp = name.rsplit(".", 1)[1]
            want = unit.get(comp, np.zeros(3))
            np.testing.assert_allclose(jac[:, i], want, atol=1e-14, err_msg=name)


def test_tilt_is_the_orientation_error_across_the_tool_axis(shoe_last, two_rotary):
    rng = np.random.default_rng(4)
    for machine in (shoe_last, two_rotary):
        model = error_model(machine, 1)
        for q in random_poses(machine, rng, 3):
            a = model.nominal_tool_axis(q)
            assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-14)
            tilt = model.tilt_jacobian(q)
            np.testing.assert_allclose(a @ tilt, 0.0, atol=1e-14)  # no component along the axis
            jeps = model.orientation_jacobian(q)
            proj = np.eye(3) - np.outer(a, a)
            np.testing.assert_allclose(np.linalg.norm(tilt, axis=0), np.linalg.norm(proj @ jeps, axis=0), atol=1e-14)
            d = _random_delta(rng, model.parameters, 1e-4, 1e-6)
            # exact deviation against the first-order ‖P⊥ J_ε δ‖: second-order agreement
            assert model.tool_axis_deviation(q, d) == pytest.approx(np.linalg.norm(tilt @ d), rel=1e-3)


def test_rotation_about_the_tool_axis_does_not_tilt_it(two_rotary):
    model = error_model(two_rotary, 1)
    q = random_poses(two_rotary, np.random.default_rng(5), 1)[0]
    # The head's motion error ECZ-like (az of the last slot) turns about the head's z;
    # with a tool axis along the head's z it would not tilt. Use a machine whose tool axis is z.
    data = copy.deepcopy(TWO_ROTARY)
    data["stations"][0]["tool_axis"] = [0, 0, 1]
    data["bodies"]["head"]["rotation"] = [0, 0, 0]
    data["bodies"]["head"]["axis"] = [0, 0, 1]
    straight = error_model(machine_from_dict(data, source="straight.toml"), 1)
    i = straight.parameters.index("xslide-head.mot.az")
    d = np.zeros(len(straight.parameters))
    d[i] = 1e-4
    assert np.linalg.norm(straight.orientation_error(q, d)) == pytest.approx(1e-4, rel=1e-9)
    assert straight.tool_axis_deviation(q, d) < 1e-15
    assert np.abs(straight.tilt_jacobian(q)[:, i]).max() < 1e-15
    assert model.tool_axis.tolist() == pytest.approx((np.array([0.1, 0, 2]) / np.linalg.norm([0.1, 0, 2])).tolist())


def test_batches_equal_single_evaluations(shoe_last, two_rotary):
    rng = np.random.default_rng(6)
    for machine in (shoe_last, two_rotary):
        model = error_model(machine, 1)
        poses = random_poses(machine, rng, 5)
        d = _random_delta(rng, model.parameters, 0.01, 1e-4)
        ds = np.stack([_random_delta(rng, model.parameters, 0.01, 1e-4) for _ in poses])
        np.testing.assert_allclose(model.orientation_errors(poses, d),
                                   np.stack([model.orientation_error(q, d) for q in poses]), atol=1e-15)
        np.testing.assert_allclose(model.orientation_errors(poses, ds),
                                   np.stack([model.orientation_error(q, x) for q, x in zip(poses, ds)]), atol=1e-15)
        np.testing.assert_allclose(model.orientation_jacobians(poses),
                                   np.stack([model.orientation_jacobian(q) for q in poses]), atol=1e-14)
        np.testing.assert_allclose(model.tilt_jacobians(poses),
                                   np.stack([model.tilt_jacobian(q) for q in poses]), atol=1e-14)
        np.testing.assert_allclose(model.tool_axis_deviations(poses, ds),
                                   [model.tool_axis_deviation(q, x) for q, x in zip(poses, ds)], atol=1e-15)


@pytest.mark.parametrize("value, found", [([0, 0, 0], "[0.0, 0.0, 0.0]"), ([1, 2], "[1, 2]"), ("z", "'z'")])
def test_bad_tool_axis_is_one_line(value, found):
    data = copy.deepcopy(TWO_ROTARY)
    data["stations"][0]["tool_axis"] = value
    with pytest.raises(ModelError) as err:
        machine_from_dict(data, source="bad.toml")
    text = str(err.value)
    assert "\n" not in text
    assert "bad.toml" in text and "tool_axis" in text and found in text
