"""Tests of the symbolic error model (allocator.errormodel) and the small-error transforms.

Oracles: central finite differences of the exact chain; the quadratic decay of the
first-order remainder; invariance of the part-frame error under a rigid motion of the
whole machine; an independent re-implementation of the chain with plain numpy 4×4
homogeneous matrices read from the TOML file by tomllib alone; scipy's Euler-angle
rotations; the naming rule ``<parent>-<child>.<slot>.<component>`` applied to the file.
"""

from __future__ import annotations

import math
import re
import sys
from typing import Any, Mapping

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from allocator.kinematics import transforms as tf
from allocator.errors import AllocatorError
from allocator.model import Machine, machine_from_dict
from allocator.kinematics.errormodel import error_model

from .conftest import parsed_model, random_poses

COMPONENTS = ("ex", "ey", "ez", "ax", "ay", "az")


def _all_models(shoe_last: Machine, vmc: Machine):
    return [error_model(shoe_last, s.name) for s in shoe_last.stations] + [error_model(vmc)]


def _random_delta(rng: np.random.Generator, names, linear: float, angular: float) -> np.ndarray:
    """Uniform δ in ±linear (mm) for e*, ±angular (rad) for a*."""
    scale = np.array([angular if n.rsplit(".", 1)[1].startswith("a") else linear for n in names])
    return rng.uniform(-1.0, 1.0, len(names)) * scale


# -- Jacobian and first-order model -------------------------------------------------------

def test_jacobian_matches_central_differences(shoe_last, vmc):
    rng = np.random.default_rng(20240611)
    step = 1e-6
    for model in _all_models(shoe_last, vmc):
        n = len(model.parameters)
        for q in random_poses(model.machine, rng, 3):
            jac = model.jacobian(q)
            assert jac.shape == (3, n)
            fd = np.empty((3, n))
            for k in range(n):
                d = np.zeros(n)
                d[k] = step
                fd[:, k] = (model.error(q, d) - model.error(q, -d)) / (2 * step)
            # Column-wise relative check: a column's size is its lever arm (mm/rad) or ~1.
            for k in range(n):
                scale = max(np.linalg.norm(jac[:, k]), 1.0)
                assert np.linalg.norm(fd[:, k] - jac[:, k]) <= 1e-6 * scale, (
                    model.station.name, model.parameters[k], fd[:, k], jac[:, k]
                )


def test_first_order_remainder_is_quadratic(shoe_last, vmc):
    rng = np.random.default_rng(7)
    hs = 1e-3 * 0.5 ** np.arange(7)
    for model in _all_models(shoe_last, vmc):
        q = random_poses(model.machine, rng, 1)[0]
        direction = rng.standard_normal(len(model.parameters))
        direction /= np.linalg.norm(direction)
        jac = model.jacobian(q)
        rem = np.array([np.linalg.norm(model.error(q, h * direction) - jac @ (h * direction)) for h in hs])
        lin = np.array([np.linalg.norm(jac @ (h * direction)) for h in hs])
        ratios = rem[:-1] / rem[1:]
        assert np.all((ratios > 3.5) & (ratios < 4.5)), (model.station.name, ratios)
        c = rem / hs**2
        assert c.max() / c.min() < 1.2, (model.station.name, c)
        # The remainder is second order relative to the first-order term itself.
        assert np.all(rem / lin < 10 * hs), (model.station.name, rem / lin)


def test_small_error_first_order_difference_is_quadratic():
    rng = np.random.default_rng(3)
    hs = 1e-2 * 0.5 ** np.arange(8)
    for _ in range(5):
        d = rng.standard_normal(6)
        diff = np.array([
            np.linalg.norm(tf.homogeneous(*tf.small_error(h * d)) - tf.small_error_first_order(h * d))
            for h in hs
        ])
        ratios = diff[:-1] / diff[1:]
        assert np.all((ratios > 3.5) & (ratios < 4.5)), ratios
        assert (diff / hs**2).max() / (diff / hs**2).min() < 1.2


def test_small_error_and_nominal_rotation_conventions():
    """E(δ) = Trans · Rx · Ry · Rz (intrinsic XYZ); nominal rotations Rz · Ry · Rx (extrinsic xyz)."""
    rng = np.random.default_rng(11)
    for _ in range(5):
        d = rng.uniform(-0.5, 0.5, 6)
        rot, trans = tf.small_error(d)
        np.testing.assert_allclose(rot, Rotation.from_euler("XYZ", d[3:]).as_matrix(), atol=1e-15)
        np.testing.assert_allclose(trans, d[:3], atol=0)
        np.testing.assert_allclose(tf.rot_xyz(*d[3:]), Rotation.from_euler("xyz", d[3:]).as_matrix(), atol=1e-15)
        axis = rng.standard_normal(3)
        axis /= np.linalg.norm(axis)
        np.testing.assert_allclose(tf.rot_axis(axis, d[0]), Rotation.from_rotvec(axis * d[0]).as_matrix(), atol=1e-15)


# -- independent numpy oracle of the exact chain -------------------------------------------

def _h_rot(axis: str, a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    m = np.eye(4)
    i, j = {"x": (1, 2), "y": (2, 0), "z": (0, 1)}[axis]
    m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
    return m


def _h_trans(v) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = v
    return m


def _h_error(d6) -> np.ndarray:
    ex, ey, ez, ax, ay, az = d6
    return _h_trans([ex, ey, ez]) @ _h_rot("x", ax) @ _h_rot("y", ay) @ _h_rot("z", az)


def _oracle_transform(data: Mapping[str, Any], station: Mapping[str, Any], pose: Mapping[str, float],
                      delta: Mapping[str, float]) -> np.ndarray:
    """The tool frame in the part frame, from the parsed TOML only: T_part⁻¹ · T_tool (4×4)."""
    base, bodies, variables = data["machine"]["base"], data["bodies"], data["variables"]

    def joint(body: str) -> np.ndarray:
        b = bodies[body]
        rx, ry, rz = np.radians(b.get("rotation", [0.0, 0.0, 0.0]))
        t_nom = _h_trans(b.get("translation", [0.0, 0.0, 0.0])) @ _h_rot("z", rz) @ _h_rot("y", ry) @ _h_rot("x", rx)
        label = f"{b['parent']}-{body}"
        slots = {
            slot: _h_error([delta.get(f"{label}.{slot}.{c}", 0.0) if c in b.get("errors", {}).get(slot, []) else 0.0
                            for c in COMPONENTS])
            for slot in ("pos", "mot")
        }
        if b["joint"] == "fixed":
            motion = np.eye(4)
        else:
            axis = np.array(b["axis"], float) / np.linalg.norm(b["axis"])
            value = pose[b["variable"]]
            if b["joint"] == "prismatic":
                motion = _h_trans(axis * value)
            else:
                motion = np.eye(4)
                motion[:3, :3] = Rotation.from_rotvec(axis * math.radians(value)).as_matrix()
        return t_nom @ slots["pos"] @ motion @ slots["mot"]

    def to_base(body: str) -> np.ndarray:
        out = np.eye(4)
        while body != base:
            out = joint(body) @ out
            body = bodies[body]["parent"]
        return out

    return np.linalg.inv(to_base(station["part"])) @ to_base(station["tool"])


def _oracle_point(data: Mapping[str, Any], station: Mapping[str, Any], pose: Mapping[str, float],
                  delta: Mapping[str, float]) -> np.ndarray:
    """Tool point in the part frame, from the parsed TOML only: T_part⁻¹ · T_tool · p_t."""
    p_tool = np.append(np.array(station.get("tool_point", [0.0, 0.0, 0.0]), float), 1.0)
    return (_oracle_transform(data, station, pose, delta) @ p_tool)[:3]


@pytest.mark.parametrize("model_name, station_index", [("shoe_last", 0), ("shoe_last", 5), ("vmc_3axis", 0)])
def test_exact_error_matches_independent_numpy_chain(shoe_last, vmc, model_name, station_index):
    data = parsed_model(model_name)
    machine = shoe_last if model_name == "shoe_last" else vmc
    station = data["stations"][station_index]
    model = error_model(machine, station.get("name", str(station_index + 1)))
    rng = np.random.default_rng(1000 + station_index)
    for linear, angular in [(0.02, 1e-4), (1.0, 0.1)]:
        for _ in range(4):
            pose = {
                name: rng.uniform(*v["range"]) for name, v in data["variables"].items()
            }
            delta = dict(zip(model.parameters, _random_delta(rng, model.parameters, linear, angular)))
            expected = _oracle_point(data, station, pose, delta) - _oracle_point(data, station, pose, {})
            got = model.error(pose, delta)
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-12)
            np.testing.assert_allclose(model.nominal_point(pose), _oracle_point(data, station, pose, {}),
                                       rtol=0, atol=1e-12)


# -- rigid-motion invariance ----------------------------------------------------------------

def _xyz_fixed_angles_deg(r: np.ndarray) -> list[float]:
    """Angles (deg) with r = Rz(c) · Ry(b) · Rx(a), away from the gimbal lock."""
    b = -math.asin(r[2, 0])
    a = math.atan2(r[2, 1], r[2, 2])
    c = math.atan2(r[1, 0], r[0, 0])
    return [math.degrees(a), math.degrees(b), math.degrees(c)]


def _random_rigid(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    angles = rng.uniform(-1.2, 1.2, 3)  # |pitch| < 90°, no gimbal lock
    return Rotation.from_euler("xyz", angles).as_matrix(), rng.uniform(-500.0, 500.0, 3)


def _moved_by_world(data: dict[str, Any], rot: np.ndarray, trans: np.ndarray) -> dict[str, Any]:
    """A new base 'world' with the old base hung below it by the rigid transform."""
    old = data["machine"]["base"]
    data["machine"]["base"] = "world"
    data["bodies"] = {
        old: {"parent": "world", "joint": "fixed", "translation": list(trans),
              "rotation": _xyz_fixed_angles_deg(rot)},
        **data["bodies"],
    }
    return data


def _moved_children(data: dict[str, Any], rot: np.ndarray, trans: np.ndarray) -> dict[str, Any]:
    """Every child of the base gets the rigid transform composed in front of its offset."""
    base = data["machine"]["base"]
    for body in data["bodies"].values():
        if body["parent"] != base:
            continue
        r_nom = Rotation.from_euler("xyz", body.get("rotation", [0.0, 0.0, 0.0]), degrees=True).as_matrix()
        t_nom = np.array(body.get("translation", [0.0, 0.0, 0.0]), float)
        body["translation"] = list(rot @ t_nom + trans)
        body["rotation"] = _xyz_fixed_angles_deg(rot @ r_nom)
    return data


# The VMC's part is its base, so moving only the base's children would not be a rigid
# motion of the whole machine there: it gets the new-base form only.
@pytest.mark.parametrize("model_name, how, seed", [
    ("shoe_last", "world", 1), ("shoe_last", "children", 2), ("vmc_3axis", "world", 3),
])
def test_error_invariant_under_rigid_motion_of_whole_machine(shoe_last, vmc, model_name, how, seed):
    machine = shoe_last if model_name == "shoe_last" else vmc
    data = parsed_model(model_name)
    rng = np.random.default_rng(seed)
    rot, trans = _random_rigid(rng)
    moved = machine_from_dict((_moved_by_world if how == "world" else _moved_children)(data, rot, trans))
    assert moved.parameters == machine.parameters
    for station in machine.stations:
        ref, new = error_model(machine, station.name), error_model(moved, station.name)
        assert new.parameters == ref.parameters
        for q in random_poses(machine, rng, 3):
            d = _random_delta(rng, ref.parameters, 0.05, 2e-4)
            e_ref, e_new = ref.error(q, d), new.error(q, d)
            np.testing.assert_allclose(e_new, e_ref, rtol=0, atol=1e-10)
            assert abs(np.linalg.norm(e_new) - np.linalg.norm(e_ref)) <= 1e-10
            np.testing.assert_allclose(new.nominal_point(q), ref.nominal_point(q), rtol=0, atol=1e-9)
            np.testing.assert_allclose(new.jacobian(q), ref.jacobian(q), rtol=0, atol=1e-9)


# -- parameter names and the delta mapping --------------------------------------------------

NAME_RULE = re.compile(r"^(?P<parent>[^.\-]+)-(?P<child>[^.\-]+)\.(?P<slot>pos|mot)\.(?P<c>e[xyz]|a[xyz])$")


@pytest.mark.parametrize("model_name", ["shoe_last", "vmc_3axis"])
def test_parameter_names_follow_the_rule_from_the_file(shoe_last, vmc, model_name):
    machine = shoe_last if model_name == "shoe_last" else vmc
    data = parsed_model(model_name)
    expected = {
        f"{b['parent']}-{child}.{slot}.{c}"
        for child, b in data["bodies"].items()
        for slot, comps in b.get("errors", {}).items()
        for c in comps
    }
    assert set(machine.parameters) == expected
    assert len(machine.parameters) == len(expected)
    for name in machine.parameters:
        m = NAME_RULE.match(name)
        assert m, name
        assert data["bodies"][m["child"]]["parent"] == m["parent"]


def test_shoe_last_chains_have_24_parameters_and_share_the_slides(shoe_last):
    sets = []
    for st in shoe_last.stations:
        model = error_model(shoe_last, st.name)
        assert len(model.parameters) == 24 == len(set(model.parameters))
        sets.append(set(model.parameters))
    shared = set.intersection(*sets)
    assert shared == {f"{j}.pos.{c}" for j in ("o-a1", "a1-a2") for c in COMPONENTS}
    # Apart from the shared slides, each chain holds its own cutter support and last.
    for i, st in enumerate(shoe_last.stations, start=1):
        own = sets[i - 1] - shared
        assert {n.split(".")[0] for n in own} == {f"a2-t{i}", f"o-b{i}"}


def test_delta_mapping_unknown_missing_and_foreign_names(shoe_last):
    model = error_model(shoe_last, 1)
    q = np.array([200.0, -80.0, 1.3])
    with pytest.raises(AllocatorError, match="unknown parameter 'o-a1.pos.bx'"):
        model.error(q, {"o-a1.pos.bx": 1e-3})
    with pytest.raises(AllocatorError):
        model.error(q, np.zeros(len(model.parameters) + 1))
    # Missing names are zero: a one-entry mapping equals the full vector with one entry.
    for k, name in enumerate(model.parameters):
        full = np.zeros(len(model.parameters))
        full[k] = 3e-4
        np.testing.assert_array_equal(model.error(q, {name: 3e-4}), model.error(q, full))
    np.testing.assert_array_equal(model.error(q, {}), np.zeros(3))
    # A parameter of another station's chain cannot move this station's tool point.
    np.testing.assert_array_equal(model.error(q, {"a2-t2.pos.ex": 0.1, "o-b6.pos.ax": 0.01}), np.zeros(3))


# -- batch API -----------------------------------------------------------------------------

@pytest.mark.parametrize("path", ["default", "casadi_vm"])
def test_batches_equal_single_evaluations(shoe_last, vmc, monkeypatch, tmp_path, path):
    if path == "casadi_vm":
        # Without a C compiler the batch falls back to CasADi's mapped VM (one warning).
        from allocator.kinematics import evaluate
        from allocator.compiled import codegen

        monkeypatch.setattr(evaluate, "_CACHE", {})
        monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
        monkeypatch.setenv("ALLOCATOR_CACHE_DIR", str(tmp_path / "cache"))
        monkeypatch.setattr(codegen, "_fallback_warned", False)
        with pytest.warns(codegen.CompilerFallbackWarning):
            model = error_model(shoe_last, 1)
            model.errors(random_poses(shoe_last, np.random.default_rng(0), 2), np.zeros(len(model.parameters)))
        assert not evaluate.compiled(model.f_error).compiled
    rng = np.random.default_rng(5)
    for model in [error_model(shoe_last, 1), error_model(shoe_last, 4), error_model(vmc)]:
        n = len(model.parameters)
        poses = random_poses(model.machine, rng, 7)
        shared = _random_delta(rng, model.parameters, 0.05, 1e-3)
        per_row = np.array([_random_delta(rng, model.parameters, 0.05, 1e-3) for _ in poses])
        e_shared = model.errors(poses, shared)
        e_rows = model.errors(poses, per_row)
        jacs = model.jacobians(poses)
        assert e_shared.shape == e_rows.shape == (7, 3) and jacs.shape == (7, 3, n)
        for i, q in enumerate(poses):
            np.testing.assert_allclose(e_shared[i], model.error(q, shared), rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(e_rows[i], model.error(q, per_row[i]), rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(jacs[i], model.jacobian(q), rtol=1e-12, atol=1e-13)


def test_pose_mapping_is_in_model_units(shoe_last):
    model = error_model(shoe_last, 2)
    pose = {"z": 123.0, "x": -45.0, "c": 210.0}
    internal = np.array([123.0, -45.0, math.radians(210.0)])
    np.testing.assert_array_equal(model.pose_vector(pose), internal)
    d = {"o-b2.mot.ex": 0.01, "o-b2.pos.ax": 1e-4, "a1-a2.pos.az": 2e-4}
    np.testing.assert_array_equal(model.error(pose, d), model.error(internal, d))
    with pytest.raises(AllocatorError, match="missing variable"):
        model.pose_vector({"z": 1.0, "x": -1.0})
    with pytest.raises(AllocatorError, match="unknown variable"):
        model.pose_vector({"z": 1.0, "x": -1.0, "c": 0.0, "y": 0.0})
