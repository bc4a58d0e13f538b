"""Tests of the workspace analysis (allocator.workspace).

Oracles: dense grids evaluated here with the error model alone (the refined maximum must
not be beaten by any of them); single-pose re-evaluation with ``ErrorModel.error``;
central finite differences of e_v for the gradient the refinement uses; least-squares
fits of a + b·cos c + d·sin c for the sinusoidal dependence on the part angle that the
part-frame geometry implies; per-pose Python loops for the vectorised grids.
"""

from __future__ import annotations

import numpy as np
import pytest

from allocator import budget_vector
from allocator.analysis import workspace as ws
from allocator.errors import AllocatorError
from allocator.model import Machine
from allocator.kinematics.errormodel import error_model

from .conftest import random_poses


def _dense_best(machine: Machine, station: str, counts: tuple[int, ...], delta=None) -> float:
    """Largest e_v on a grid built here (ends included, full turns included twice)."""
    model = error_model(machine, station)
    b = machine.bounds_internal()
    axes = [np.linspace(lo, hi, n) for (lo, hi), n in zip(b, counts)]
    pts = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
    dvec = model.delta_vector(budget_vector(machine) if delta is None else delta)
    return float(np.linalg.norm(model.errors(pts, dvec), axis=1).max())


def _ev_at(machine: Machine, station: str, pose, delta=None) -> float:
    model = error_model(machine, station)
    return float(np.linalg.norm(model.error(pose, budget_vector(machine) if delta is None else delta)))


# -- max-error pose -------------------------------------------------------------------

@pytest.fixture(scope="module")
def shoe_max(shoe_last: Machine) -> ws.MaxErrorPose:
    return ws.max_error_pose(shoe_last)


def test_max_error_pose_not_beaten_by_dense_grids(shoe_last: Machine, shoe_max: ws.MaxErrorPose) -> None:
    dense_1 = _dense_best(shoe_last, "1", (30, 30, 180))
    dense_all = max(_dense_best(shoe_last, s.name, (12, 12, 72)) for s in shoe_last.stations)
    assert shoe_max.value >= max(dense_1, dense_all) - 1e-9
    assert shoe_max.value >= shoe_max.grid_best["value"]
    # The optimum of a smooth function: the dense grid comes within its resolution.
    assert shoe_max.value - dense_1 < 1e-3


def test_max_error_pose_value_reevaluated(shoe_last: Machine, shoe_max: ws.MaxErrorPose) -> None:
    again = _ev_at(shoe_last, shoe_max.station, shoe_max.pose)
    assert again == pytest.approx(shoe_max.value, rel=1e-12)
    model = error_model(shoe_last, shoe_max.station)
    err = model.error(shoe_max.pose, budget_vector(shoe_last))
    assert [shoe_max.error[k] for k in "xyz"] == pytest.approx(err.tolist(), rel=1e-12)
    for name, value in shoe_max.pose.items():
        var = shoe_last.variables[name]
        assert var.lower - 1e-9 <= value <= var.upper + 1e-9
    for name, rec in shoe_max.per_station.items():
        assert _ev_at(shoe_last, name, rec["pose"]) == pytest.approx(rec["value"], rel=1e-12)
        assert rec["value"] <= shoe_max.value


def test_max_error_pose_is_a_local_maximum(shoe_last: Machine, shoe_max: ws.MaxErrorPose) -> None:
    # No feasible nearby pose is better (box constraints respected, c periodic).
    rng = np.random.default_rng(7)
    model = error_model(shoe_last, shoe_max.station)
    q0 = shoe_last.pose_vector(shoe_max.pose)
    b = shoe_last.bounds_internal()
    steps = rng.normal(size=(400, 3)) * np.array([0.5, 0.5, 0.005])
    q = np.clip(q0 + steps, b[:, 0], b[:, 1])
    ev = np.linalg.norm(model.errors(q, model.delta_vector(budget_vector(shoe_last))), axis=1)
    assert ev.max() <= shoe_max.value + 1e-12


def test_max_error_pose_across_the_angle_seam(shoe_last: Machine) -> None:
    # Turn the run-out of last 1 so that the maximum over c sits a few degrees below
    # 360° and the best start is c = 0: a search bounded to [0, 2π] stops at c = 0, the
    # periodic one has to cross the seam.
    model = error_model(shoe_last, 1)
    base = dict(budget_vector(shoe_last))
    radius = np.hypot(base["o-b1.mot.ex"], base["o-b1.mot.ey"])
    angles = np.arange(3600) / 10
    q_line = np.column_stack([np.full(3600, 350.0), np.zeros(3600), np.deg2rad(angles)])
    best = None
    for beta in np.deg2rad(np.arange(0, 360, 1.0)):
        d = dict(base, **{"o-b1.mot.ex": radius * np.cos(beta), "o-b1.mot.ey": radius * np.sin(beta)})
        ev = np.linalg.norm(model.errors(q_line, model.delta_vector(d)), axis=1)
        miss = abs(angles[int(np.argmax(ev))] - 356.0)
        if best is None or miss < best[0]:
            best = (miss, d)
    assert best is not None and best[0] < 1.0
    delta = best[1]
    found = ws.max_error_pose(shoe_last, delta=delta, stations=[1], grid=(3, 3, 4), starts=1)
    assert found.grid_best["pose"]["c"] == 0.0
    dense = _dense_best(shoe_last, "1", (20, 20, 3601), delta)
    assert found.value >= dense - 1e-9
    assert 350.0 < found.pose["c"] < 360.0
    assert _ev_at(shoe_last, "1", found.pose, delta) == pytest.approx(found.value, rel=1e-12)


def test_max_error_pose_on_the_vmc(vmc: Machine) -> None:
    found = ws.max_error_pose(vmc, grid=(4, 4, 4))
    dense = _dense_best(vmc, found.station, (25, 25, 25))
    assert found.value >= dense - 1e-9
    assert _ev_at(vmc, found.station, found.pose) == pytest.approx(found.value, rel=1e-12)


def test_refinement_gradient_matches_finite_differences(shoe_last: Machine) -> None:
    rng = np.random.default_rng(3)
    b = shoe_last.bounds_internal()
    for station in ("1", "4"):
        model = error_model(shoe_last, station)
        dvec = model.delta_vector(budget_vector(shoe_last))
        obj = ws._Objective(model, dvec, b[:, 0], b[:, 1])
        for u in rng.uniform(0.05, 0.95, size=(5, 3)):
            f, g = obj(u)
            # The objective is −e_v; e_v here comes from the exact error alone.
            assert f == pytest.approx(-np.linalg.norm(model.error(obj.pose(u), dvec)), rel=1e-13)
            # e = p(q, δ) − p(q, 0) cancels ~500 mm down to ~0.2 mm (about 1e-13 mm of
            # rounding), so the step is not taken smaller than this.
            h = 1e-4
            fd = np.empty(3)
            for j in range(3):
                up, dn = u.copy(), u.copy()
                up[j] += h
                dn[j] -= h
                fd[j] = -(np.linalg.norm(model.error(obj.pose(up), dvec)) - np.linalg.norm(model.error(obj.pose(dn), dvec))) / (2 * h)
            assert g == pytest.approx(fd, rel=1e-6, abs=1e-8)


# -- sweeps ----------------------------------------------------------------------------

@pytest.mark.parametrize("station", ["1", "6"])
@pytest.mark.parametrize("z, x", [(350.0, 0.0), (0.0, -150.0), (120.0, -60.0)])
def test_xy_errors_are_sinusoidal_in_the_part_angle(shoe_last: Machine, station: str, z: float, x: float) -> None:
    # The tool-side error is fixed in the base; the part frame turns with c, so its
    # x/y components are a first harmonic of c plus the constant run-out of the last.
    sw = ws.sweep(shoe_last, station, "c", np.arange(0.0, 360.0, 1.0), fixed={"z": z, "x": x})
    c = np.deg2rad(sw.values)
    design = np.column_stack([np.ones_like(c), np.cos(c), np.sin(c)])
    for comp in ("x", "y"):
        y = sw.component(comp)
        coef, *_ = np.linalg.lstsq(design, y, rcond=None)
        amplitude = np.hypot(coef[1], coef[2])
        assert amplitude > 1e-2
        assert np.abs(y - design @ coef).max() < 1e-9 * amplitude


def test_sweep_matches_single_pose_evaluations(shoe_last: Machine) -> None:
    values = np.array([0.0, 50.0, 175.5, 350.0])
    sw = ws.sweep(shoe_last, 2, "z", values, fixed={"x": -40.0, "c": 123.0})
    model = error_model(shoe_last, 2)
    for i, z in enumerate(values):
        e = model.error({"z": z, "x": -40.0, "c": 123.0}, budget_vector(shoe_last))
        assert sw.errors[i] == pytest.approx(e, rel=1e-12, abs=1e-15)
        assert sw.ev[i] == pytest.approx(np.linalg.norm(e), rel=1e-12)


def test_sweep_defaults_hold_the_max_error_pose(shoe_last: Machine) -> None:
    best = ws.max_error_pose(shoe_last, stations=[1])
    sw = ws.sweep(shoe_last, 1, "c", [best.pose["c"]])
    assert sw.fixed == pytest.approx({k: v for k, v in best.pose.items() if k != "c"})
    assert sw.ev[0] == pytest.approx(best.value, rel=1e-12)
    upper = ws.sweep(shoe_last, 1, "x", [0.0], fixed="upper")
    assert upper.fixed == {"z": 350.0, "c": 360.0}


def test_error_map_nodes_match_single_poses(shoe_last: Machine) -> None:
    emap = ws.error_map(shoe_last, 3, "z", "c", n=(7, 9), fixed={"x": -100.0})
    assert emap.ev.shape == (7, 9)
    model = error_model(shoe_last, 3)
    for i, j in [(0, 0), (6, 8), (3, 2), (1, 7)]:
        pose = {"z": emap.values_a[i], "x": -100.0, "c": emap.values_b[j]}
        assert emap.ev[i, j] == pytest.approx(np.linalg.norm(model.error(pose, budget_vector(shoe_last))), rel=1e-12)


# -- station comparison -----------------------------------------------------------------

def test_compare_stations_against_a_pose_by_pose_loop(shoe_last: Machine) -> None:
    grid = (3, 4, 5)
    comp = ws.compare_stations(shoe_last, grid=grid)
    zs, xs = np.linspace(0, 350, 3), np.linspace(-150, 0, 4)
    cs = np.arange(5) * 72.0  # a full turn: 5 distinct angles
    budget = budget_vector(shoe_last)
    for st in shoe_last.stations:
        model = error_model(shoe_last, st.name)
        errs = np.array([model.error({"z": z, "x": x, "c": c}, budget) for z in zs for x in xs for c in cs])
        expect = {"x": np.abs(errs[:, 0]).max(), "y": np.abs(errs[:, 1]).max(), "z": np.abs(errs[:, 2]).max(),
                  "v": np.linalg.norm(errs, axis=1).max()}
        assert comp.maxima[st.name] == pytest.approx(expect, rel=1e-12)
    diff = comp.difference()
    assert diff["x"] == pytest.approx(comp.maxima["1"]["x"] - comp.maxima["6"]["x"])


def test_compare_stations_bounded_by_the_refined_maxima(shoe_last: Machine, shoe_max: ws.MaxErrorPose) -> None:
    comp = ws.compare_stations(shoe_last, grid=(6, 5, 24))
    for name, m in comp.maxima.items():
        assert m["v"] <= shoe_max.per_station[name]["value"] + 1e-12
        assert max(m["x"], m["y"], m["z"]) <= m["v"] + 1e-15
        assert m["v"] <= np.sqrt(m["x"] ** 2 + m["y"] ** 2 + m["z"] ** 2) + 1e-15


def test_results_are_keyed_by_names(shoe_last: Machine, shoe_max: ws.MaxErrorPose) -> None:
    import json

    data = shoe_max.to_dict()
    json.dumps(data)
    assert set(data["pose"]) == set(shoe_last.variable_names)
    assert set(data["per_station"]) == {s.name for s in shoe_last.stations}


def test_bad_inputs_raise(shoe_last: Machine) -> None:
    with pytest.raises(AllocatorError, match="variable 'q'"):
        ws.sweep(shoe_last, 1, "q", fixed={"x": 0, "c": 0})
    with pytest.raises(AllocatorError, match="counts"):
        ws.compare_stations(shoe_last, grid=(4, 4))
    with pytest.raises(AllocatorError, match=">= 2"):
        ws.max_error_pose(shoe_last, grid=(4, 1, 4))
    with pytest.raises(AllocatorError, match="station: found '9'"):
        ws.max_error_pose(shoe_last, stations=["9"])
    with pytest.raises(AllocatorError, match="two different"):
        ws.error_map(shoe_last, 1, "z", "z")


def test_a_grid_of_too_many_poses_is_refused_before_it_is_built(shoe_last: Machine) -> None:
    import allocator
    from allocator.analysis import designs
    from allocator.analysis.sensitivity import workspace_sensitivity

    # Each count is allowed, their product (10^12 poses, 7 TiB of mesh) is not.
    many = r"^grid: found 1000000000000 poses \(z = 10000, x = 10000, c = 10000\); allowed: at most 2000000 poses in all"
    with pytest.raises(AllocatorError, match=many):
        ws.compare_stations(shoe_last, grid=10_000)
    with pytest.raises(AllocatorError, match=many):
        ws.max_error_pose(shoe_last, grid={"z": 10_000, "x": 10_000, "c": 10_000})
    with pytest.raises(AllocatorError, match="at most 2000000 poses"):
        allocator.critical_pose(shoe_last, "way2", grid=(np.int64(2**40),) * 3)  # no int64 wrap-round
    with pytest.raises(AllocatorError, match="at most 2000000 poses"):
        workspace_sensitivity(shoe_last, 1, nodes=200)
    with pytest.raises(AllocatorError, match="Sobol points; allowed: 1 to 2000000"):
        ws.compare_stations(shoe_last, grid=designs.PointDesign("sobol", {}, 2**40, 0))
    assert designs.check_counts(shoe_last, (125, 125, 128)) == {"z": 125, "x": 125, "c": 128}  # exactly the limit


def test_random_poses_never_exceed_the_maximum(shoe_last: Machine, shoe_max: ws.MaxErrorPose) -> None:
    rng = np.random.default_rng(11)
    q = random_poses(shoe_last, rng, 50_000)
    for st in shoe_last.stations:
        model = error_model(shoe_last, st.name)
        ev = np.linalg.norm(model.errors(q, model.delta_vector(budget_vector(shoe_last))), axis=1)
        assert ev.max() <= shoe_max.value + 1e-12


def test_figures_write_png_files(shoe_last: Machine, shoe_max: ws.MaxErrorPose, tmp_path) -> None:
    import matplotlib

    from allocator.report import figures as fg
    from allocator.analysis import sensitivity as se

    sw_c = ws.sweep(shoe_last, 1, "c", np.arange(0.0, 360.0, 10.0), fixed={"z": 350.0, "x": 0.0})
    sw_z = ws.sweep(shoe_last, 1, "z", np.linspace(0, 350, 5), fixed={"x": 0.0, "c": 0.0})
    sw_x = ws.sweep(shoe_last, 1, "x", np.linspace(-150, 0, 5), fixed={"z": 350.0, "c": 0.0})
    rng = np.random.default_rng(0)
    paths = [
        fg.fig3(sw_c, tmp_path / "fig3.png"),
        fg.fig4(sw_z, sw_x, tmp_path / "fig4.png"),
        fg.fig5(ws.compare_stations(shoe_last, grid=(3, 3, 4)), tmp_path / "fig5.png"),
        fg.fig6(se.workspace_sensitivity(shoe_last, 1, nodes=(2, 2, 4)), tmp_path / "fig6.png"),
        fg.error_map_figure(ws.error_map(shoe_last, 1, "z", "c", n=(5, 7), fixed={"x": 0.0}), tmp_path / "map.png"),
        fg.variance_figure(se.variance_contributions(shoe_last, 1, shoe_max.pose, "primary"), tmp_path / "var.png"),
        fg.convergence_figure(se.convergence(shoe_last, 1, levels=[(2, 2, 2), (3, 3, 3)]), tmp_path / "conv.png"),
        fg.histogram_parameters({"o-a1.pos.ex": rng.normal(size=100), "o-a1.pos.ax": rng.normal(size=100)}, tmp_path / "sub" / "h7.png"),
        fg.histogram_volumetric(np.abs(rng.normal(size=100)), 0.5, tmp_path / "h8.png"),
    ]
    for p in paths:
        with open(p, "rb") as fh:
            assert fh.read(8) == b"\x89PNG\r\n\x1a\n"
    assert matplotlib.get_backend().lower() == "agg"
