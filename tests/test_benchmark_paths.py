"""Correctness of the baselines the benchmark measures (not their speed).

* The numpy (N, 4, 4) stack chain of ``experiments/benchmark.py`` is an independent
  implementation of the error model; it must equal ``ErrorModel.errors`` on the same
  draws, on the shipped models and on a variant with tilted frames and axes.
* The 20-component variant of ``experiments/robust_many_components.py`` must govern
  every chain parameter exactly once, each per-station copy only its own station's
  joints, and, with the same grade on every copy, give the original model's
  tolerances, costs and probabilities.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

from allocator import sigmas
from allocator.allocation import design
from allocator import synthesis
from allocator.model import Machine, machine_from_dict
from allocator.kinematics.errormodel import error_model

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))

import benchmark  # noqa: E402
import robust_many_components as rmc  # noqa: E402

from .conftest import random_poses  # noqa: E402

STACK_TOL = 1e-12  # mm


def _draws(machine: Machine, model, rng: np.random.Generator, n: int, inflate: float) -> np.ndarray:
    sig = sigmas(machine, next(iter(machine.schemes)))
    scale = np.array([sig[p] for p in model.parameters])
    return inflate * scale * rng.standard_normal((n, len(model.parameters)))


def _check_stack_against_model(machine: Machine, seed: int, n_poses: int = 4, n_draws: int = 500) -> float:
    rng = np.random.default_rng(seed)
    worst = 0.0
    for st in machine.stations:
        model = error_model(machine, st)
        for q in random_poses(machine, rng, n_poses):
            # Draws up to 10σ make the nonlinear (second-order) terms visible too.
            delta = _draws(machine, model, rng, n_draws, inflate=10.0)
            exact = model.errors(np.broadcast_to(q, (n_draws, q.size)), delta)
            stacked = benchmark.homogeneous_errors(model, q, delta)
            assert stacked.shape == exact.shape
            worst = max(worst, float(np.max(np.abs(stacked - exact))))
    return worst


def test_numpy_stack_equals_error_model_on_shoe_last(shoe_last: Machine) -> None:
    assert _check_stack_against_model(shoe_last, seed=11) <= STACK_TOL


def test_numpy_stack_equals_error_model_on_vmc(vmc: Machine) -> None:
    assert _check_stack_against_model(vmc, seed=12) <= STACK_TOL


def test_numpy_stack_equals_error_model_with_tilted_frames_and_axes(shoe_last_dict: dict) -> None:
    # The shipped models have no nominal rotations and axis-aligned motions; tilt both,
    # on the tool and on the part side of two stations.
    bodies = shoe_last_dict["bodies"]
    bodies["t1"]["rotation"] = [12.0, -25.0, 40.0]
    bodies["b1"]["rotation"] = [-7.0, 3.0, 95.0]
    bodies["b1"]["axis"] = [0.2, -0.1, 1.0]
    bodies["a2"]["axis"] = [1.0, 0.3, -0.2]
    bodies["a2"]["rotation"] = [0.0, 30.0, 0.0]
    bodies["t6"]["rotation"] = [180.0, 0.0, -60.0]
    machine = machine_from_dict(shoe_last_dict, source="<tilted>")
    tilted = Machine(name=machine.name, base=machine.base, variables=machine.variables, joints=machine.joints,
                     stations=(machine.stations[0], machine.stations[5]), components=machine.components,
                     schemes=machine.schemes, budget=machine.budget, calibration=machine.calibration)
    assert _check_stack_against_model(tilted, seed=13, n_poses=3) <= STACK_TOL


def test_numpy_stack_nominal_point_is_the_model_nominal_point(shoe_last: Machine) -> None:
    model = error_model(shoe_last, 3)
    q = random_poses(shoe_last, np.random.default_rng(5), 1)[0]
    point = benchmark.homogeneous_points(model, q, np.zeros((1, len(model.parameters))))[0]
    assert np.max(np.abs(point - model.nominal_point(q))) <= 1e-10


def test_mc_sample_count_gives_the_half_width() -> None:
    for p in (0.05, 0.63, 0.99):
        for h in (1e-2, 1e-3, 1e-4):
            n = benchmark.mc_samples_for(p, h)
            half = lambda m: 1.959963984540054 * math.sqrt(p * (1 - p) / m)  # noqa: E731
            assert half(n) <= h < half(n - 1)


# ------------------------------------------------------------------ many components
@pytest.fixture(scope="module")
def many() -> Machine:
    return rmc.many_component_machine()


def _chain_parameters(machine: Machine, station) -> set[str]:
    part, tool = machine.chain(station)
    return {p for j in [*part, *tool] for p in j.parameter_names()}


def test_many_component_machine_has_20_components_governing_every_chain_parameter_once(many: Machine) -> None:
    assert len(many.components) == 20
    on_chains = set().union(*(_chain_parameters(many, st) for st in many.stations))
    governed = [p for c in many.components.values() for p in c.parameters]
    assert len(governed) == len(set(governed))
    assert set(governed) == on_chains


def test_per_station_components_govern_only_their_station(many: Machine, shoe_last: Machine) -> None:
    for st in many.stations:
        own_joints = {many.joints[st.tool].label, many.joints[st.part].label}
        for base in rmc.PER_STATION:
            comp = many.components[f"{base} {st.name}"]
            assert comp.parameters
            assert {p.split(".")[0] for p in comp.parameters} <= own_joints
    # Together the copies govern exactly what the lumped component did.
    for base in rmc.PER_STATION:
        copies = [p for st in many.stations for p in many.components[f"{base} {st.name}"].parameters]
        assert sorted(copies) == sorted(shoe_last.components[base].parameters)
    for shared in ("x guide rail", "z guide rail"):
        assert many.components[shared].parameters == shoe_last.components[shared].parameters


def test_schemes_give_the_original_tolerances_and_costs(many: Machine, shoe_last: Machine) -> None:
    assert list(many.schemes) == list(shoe_last.schemes)
    for name in shoe_last.schemes:
        assert sigmas(many, name) == pytest.approx(sigmas(shoe_last, name), rel=1e-15, abs=0)
        cost_many = design.scheme_cost(many, many.schemes[name])
        assert cost_many == pytest.approx(design.scheme_cost(shoe_last, shoe_last.schemes[name]), rel=1e-12)


def test_primary_scheme_gives_the_original_probabilities(many: Machine, shoe_last: Machine) -> None:
    crit = synthesis.critical_pose(shoe_last, "primary")
    for st in shoe_last.stations:
        p_orig = synthesis.probability(shoe_last, "primary", station=st.name, pose=crit.pose)
        p_many = synthesis.probability(many, "primary", station=st.name, pose=crit.pose)
        assert abs(p_many - p_orig) <= 1e-12
    crit_many = synthesis.critical_pose(many, "primary")
    assert crit_many.station == crit.station
    assert abs(crit_many.probability - crit.probability) <= 1e-9
