"""The VMC's first-order model against the closed-form 21-error equations of a serial XYZ machine.

The oracle is the classic rigid-body model of a three-axis machine with constant
geometric errors: Hocken, Simpson, Borchardt, Lazar, Reeve and Stein, "Three dimensional
metrology", CIRP Annals 26/2 (1977) 403–408; Zhang, Veale, Charlton, Borchardt and
Hocken, "Error compensation of coordinate measuring machines", CIRP Annals 34/1 (1985)
445–448; Zhang, Ouyang, Lu, Hocken, Veale and Donmez, "A displacement method for machine
geometry calibration", CIRP Annals 37/1 (1988) 515–518; Schwenke, Knapp, Haitjema,
Weckenmann, Schmitt and Delbressine, "Geometric error measurement and compensation of
machines — an update", CIRP Annals 57/2 (2008) 660–675. To first order, the tool-point
error is the sum over the axes of

    e = Σ_axes [ δ_axis + ε_axis × r_axis ]

with δ_axis the translational errors of an axis (positioning and two straightness
errors), ε_axis its rotational errors (roll, pitch, yaw) and r_axis the Abbe offset: the
vector from the point where the axis's error acts to the tool point. The squareness
errors are rotations between consecutive axes that act over the travel of the axes
after them (here: S_xy over the Y and Z travel, S_yz and S_xz over the Z travel).

Geometry of models/vmc_3axis.toml (no nominal rotations, so all frames are parallel to
the table frame and the axis errors are expressed in it):

* X: column on the table, motion x along x, motion errors after the motion; the error
  acts at (x, 0, 0).
* Y: saddle on the column at a height H, squareness about z before the motion (at
  (x, 0, H)), motion y, motion errors at (x, y, H).
* Z: ram on the saddle at an offset L along x, squareness about x and y before the
  motion (at (x + L, y, H)), motion z, motion errors at (x + L, y, H + z).
* Tool point: (0, 0, −T) in the ram frame, so P = (x + L, y, H + z − T) on the table.

Hence the Abbe offsets r = P − (where the error acts):

* r_X = (L, y, H + z − T),  r_Sxy = (L, y, z − T),  r_Y = (L, 0, z − T),
* r_Sz = (0, 0, z − T),     r_Z = (0, 0, −T),

and with a × r = (a_y r_z − a_z r_y, a_z r_x − a_x r_z, a_x r_y − a_y r_x) the equations
below are written out component by component, by hand.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from .conftest import parsed_model, random_poses
from allocator.kinematics.errormodel import error_model


@pytest.fixture(scope="module")
def geometry() -> dict[str, float]:
    """H, L, T from the model file, after checking the file has the geometry derived above."""
    data = parsed_model("vmc_3axis")
    b = data["bodies"]
    assert data["machine"]["base"] == "table"
    assert [(k, v["parent"], v["joint"], v["axis"], v["variable"]) for k, v in b.items()] == [
        ("column", "table", "prismatic", [1, 0, 0], "x"),
        ("saddle", "column", "prismatic", [0, 1, 0], "y"),
        ("ram", "saddle", "prismatic", [0, 0, 1], "z"),
    ]
    assert all(v.get("rotation", [0, 0, 0]) == [0, 0, 0] for v in b.values())
    assert b["column"].get("translation", [0, 0, 0]) == [0, 0, 0]
    h = b["saddle"]["translation"]
    l_ = b["ram"]["translation"]
    assert h[0] == h[1] == 0 and l_[1] == l_[2] == 0
    assert {k: v["errors"] for k, v in b.items()} == {
        "column": {"mot": ["ex", "ey", "ez", "ax", "ay", "az"]},
        "saddle": {"pos": ["az"], "mot": ["ex", "ey", "ez", "ax", "ay", "az"]},
        "ram": {"pos": ["ax", "ay"], "mot": ["ex", "ey", "ez", "ax", "ay", "az"]},
    }
    (station,) = data["stations"]
    assert (station["part"], station["tool"]) == ("table", "ram")
    tp = station["tool_point"]
    assert tp[0] == tp[1] == 0
    return {"H": float(h[2]), "L": float(l_[0]), "T": -float(tp[2])}


def closed_form_jacobian(x: float, y: float, z: float, g: dict[str, float]) -> dict[str, tuple[float, float, float]]:
    """∂e/∂δ of the 21-error equations, one (e_x, e_y, e_z) column per error, by name."""
    H, L, T = g["H"], g["L"], g["T"]
    X, Y, Z = "table-column.mot", "column-saddle.mot", "saddle-ram.mot"
    # e_x = exX + exY + exZ + ayX (H + z − T) − azX y − Sxy y + ayY (z − T) + Sxz (z − T) − ayZ T
    # e_y = eyX + eyY + eyZ − axX (H + z − T) + azX L + Sxy L − axY (z − T) + azY L − Syz (z − T) + axZ T
    # e_z = ezX + ezY + ezZ + axX y − ayX L − ayY L
    return {
        f"{X}.ex": (1.0, 0.0, 0.0),
        f"{X}.ey": (0.0, 1.0, 0.0),
        f"{X}.ez": (0.0, 0.0, 1.0),
        f"{X}.ax": (0.0, -(H + z - T), y),
        f"{X}.ay": (H + z - T, 0.0, -L),
        f"{X}.az": (-y, L, 0.0),
        "column-saddle.pos.az": (-y, L, 0.0),       # S_xy: squareness of Y to X
        f"{Y}.ex": (1.0, 0.0, 0.0),
        f"{Y}.ey": (0.0, 1.0, 0.0),
        f"{Y}.ez": (0.0, 0.0, 1.0),
        f"{Y}.ax": (0.0, -(z - T), 0.0),
        f"{Y}.ay": (z - T, 0.0, -L),
        f"{Y}.az": (0.0, L, 0.0),
        "saddle-ram.pos.ax": (0.0, -(z - T), 0.0),  # S_yz: squareness of Z to Y
        "saddle-ram.pos.ay": (z - T, 0.0, 0.0),     # S_xz: squareness of Z to X
        f"{Z}.ex": (1.0, 0.0, 0.0),
        f"{Z}.ey": (0.0, 1.0, 0.0),
        f"{Z}.ez": (0.0, 0.0, 1.0),
        f"{Z}.ax": (0.0, T, 0.0),
        f"{Z}.ay": (-T, 0.0, 0.0),
        f"{Z}.az": (0.0, 0.0, 0.0),                 # the tool point lies on the Z axis: no Abbe arm
    }


def _poses(vmc) -> np.ndarray:
    corners = np.array(list(itertools.product(*[(v.lower, v.upper) for v in vmc.variables.values()])))
    return np.vstack([corners, random_poses(vmc, np.random.default_rng(21), 6)])


def test_all_21_columns_equal_the_closed_form(vmc, geometry):
    model = error_model(vmc, "spindle")
    assert model.variables == ("x", "y", "z")
    for q in _poses(vmc):
        expected = closed_form_jacobian(*q, geometry)
        assert set(model.parameters) == set(expected) and len(model.parameters) == 21
        got = model.jacobian_by_name(q)
        for name, column in expected.items():
            np.testing.assert_allclose(got[name], column, rtol=1e-12, atol=1e-12, err_msg=f"{name} at {q}")


def test_nominal_tool_point_is_the_derived_one(vmc, geometry):
    model = error_model(vmc, "spindle")
    H, L, T = geometry["H"], geometry["L"], geometry["T"]
    for x, y, z in _poses(vmc):
        np.testing.assert_allclose(model.nominal_point([x, y, z]), [x + L, y, H + z - T], rtol=0, atol=1e-12)


def test_exact_error_of_grade_sized_errors_is_the_closed_form_to_second_order(vmc, geometry):
    """With every error at its 3σ value the exact chain departs from e = Σ δ + ε × r by O(ε·δ)."""
    model = error_model(vmc, "spindle")
    rng = np.random.default_rng(4)
    budget = np.array([1e-2 if n.rsplit(".", 1)[1].startswith("e") else 2e-5 for n in model.parameters])
    for q in _poses(vmc):
        delta = budget * rng.choice([-1.0, 1.0], len(budget))
        cf = closed_form_jacobian(*q, geometry)
        linear = sum(np.array(cf[n]) * d for n, d in zip(model.parameters, delta))
        # Second-order terms: a product of two of the 12 angles times an arm under 1 m, or
        # an angle times one of the 9 translations.
        bound = 12**2 / 2 * 2e-5**2 * 1000.0 + 12 * 9 * 2e-5 * 1e-2
        assert np.linalg.norm(model.error(q, delta) - linear) < bound
        assert np.linalg.norm(linear) > 100 * bound
