"""Tests of Monte Carlo synthesis on the nonlinear chain (allocator.montecarlo).

Oracles: the exact first-order Gaussian probability (synthesis.probability, itself checked
in test_synthesis against an independent integral), independent numpy draws of δ pushed
through the exact batch model ``ErrorModel.errors`` with tolerance bands rebuilt from the
TOML and the standards tables, binomial intervals written out here, and exact re-evaluation
of single draws with ``ErrorModel.error``.
"""

from __future__ import annotations

import copy
import math
from typing import Mapping

import numpy as np
import pytest
from scipy import stats

from allocator.synthesis import montecarlo
from allocator import synthesis
from allocator.errors import AllocatorError
from allocator.model import Machine, machine_from_dict
from allocator.kinematics.errormodel import error_model

from .test_synthesis import SCHEMES, scheme_grades, standard_bands

POSE = {"z": 350.0, "x": -150.0, "c": 198.0}
Z999 = float(stats.norm.ppf(0.9995))  # two-sided 99.9 %


def binomial_half_width(p: float, n: int, z: float = Z999) -> float:
    """Normal-approximation half-width of a proportion estimated from ``n`` draws."""
    return z * math.sqrt(max(p * (1 - p), 1e-12) / n)


def independent_fraction(machine: Machine, grades: Mapping[str, int], station: str, pose: Mapping[str, float],
                         radius: float, n: int, seed: int, distribution: str) -> float:
    """Fraction of numpy draws of δ with ‖e(q, δ)‖ ≤ r on the exact batch model."""
    model = error_model(machine, station)
    bands = standard_bands(machine, grades)
    t = np.array([bands[p] for p in model.parameters])
    rng = np.random.default_rng(seed)
    if distribution == "normal":
        delta = rng.standard_normal((n, len(t))) * (t / 6.0)
    else:
        delta = rng.uniform(-0.5, 0.5, (n, len(t))) * t
    poses = np.tile(machine.pose_vector(pose), (n, 1))
    e = model.errors(poses, delta)
    return float(np.mean(np.einsum("ij,ij->i", e, e) <= radius**2))


# -- agreement with the exact first-order probability -----------------------------------

@pytest.mark.parametrize("scheme", SCHEMES)
def test_mc_agrees_with_exact_at_the_critical_pose(shoe_last: Machine, scheme: str) -> None:
    crit = synthesis.critical_pose(shoe_last, scheme)
    n = 400_000
    est = montecarlo.simulate(shoe_last, scheme, station=crit.station, pose=crit.pose, samples=n, seed=17)
    assert est.samples == n and est.method == "mc" and est.station == crit.station
    assert est.p == est.hits / n
    # Grade-level errors are micrometres: the nonlinear terms are far below the MC resolution.
    assert abs(est.p - crit.probability) <= binomial_half_width(crit.probability, n)
    # The reported 95 % interval is Wilson's, written out here.
    z = stats.norm.ppf(0.975)
    centre = (est.p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z * math.sqrt(est.p * (1 - est.p) / n + z**2 / (4 * n**2)) / (1 + z**2 / n)
    assert est.ci == pytest.approx((centre - half, centre + half), abs=1e-12)


def test_mc_agrees_with_exact_at_other_stations_and_radii(shoe_last: Machine) -> None:
    n = 200_000
    for station, pose, radius in (("3", {"z": 10.0, "x": -20.0, "c": 45.0}, 0.03),
                                  ("5", POSE, 0.08), ("2", {"z": 200.0, "x": -75.0, "c": 300.0}, 0.05)):
        exact = synthesis.probability(shoe_last, "way1", station=station, pose=pose, radius=radius)
        est = montecarlo.simulate(shoe_last, "way1", station=station, pose=pose, radius=radius, samples=n, seed=4)
        assert abs(est.p - exact) <= binomial_half_width(exact, n), (station, radius)


def test_qmc_interval_contains_exact(shoe_last: Machine) -> None:
    crit = synthesis.critical_pose(shoe_last, "primary")
    est = montecarlo.simulate(shoe_last, "primary", station=crit.station, pose=crit.pose, samples=1 << 17,
                              seed=8, method="qmc")
    lo, hi = est.ci
    assert lo <= est.p <= hi
    half = max(hi - est.p, est.p - lo)
    # Generous: three times the 95 % t-interval of the scramblings.
    assert abs(est.p - crit.probability) <= 3 * half + 1e-12
    assert est.samples == 1 << 17 and est.method == "qmc"


def test_paper_procedure_is_nine_runs_of_827(shoe_last: Machine) -> None:
    crit = synthesis.critical_pose(shoe_last, "way2")
    est = montecarlo.simulate(shoe_last, "way2", station=crit.station, pose=crit.pose, seed=2, method="paper",
                              samples=5)  # ignored by the paper's procedure
    assert len(est.runs) == 9
    counts = [r * 827 for r in est.runs]
    assert all(abs(c - round(c)) < 1e-9 for c in counts)
    assert est.p == pytest.approx(np.mean(est.runs), abs=1e-15)
    assert est.samples == 827 * 9 and est.hits == round(sum(counts))
    assert len(set(est.runs)) > 1  # nine independent runs, not one repeated
    assert abs(est.p - crit.probability) <= binomial_half_width(crit.probability, 827 * 9)
    z = stats.norm.ppf(0.975)
    n, p = est.samples, est.hits / est.samples
    centre = (p + z**2 / (2 * n)) / (1 + z**2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / (1 + z**2 / n)
    assert est.ci == pytest.approx((centre - half, centre + half), abs=1e-12)
    assert est.to_dict()["runs"] == est.runs


# -- seeds -------------------------------------------------------------------------------

@pytest.mark.parametrize("method", ["mc", "qmc", "paper"])
def test_same_seed_same_result_different_seed_different(shoe_last: Machine, method: str) -> None:
    kw = dict(station=1, pose=POSE, samples=40_000, method=method)
    a = montecarlo.simulate(shoe_last, "primary", seed=123, **kw)
    b = montecarlo.simulate(shoe_last, "primary", seed=123, **kw)
    c = montecarlo.simulate(shoe_last, "primary", seed=124, **kw)
    assert (a.p, a.hits, a.ci, a.runs) == (b.p, b.hits, b.ci, b.runs)
    assert (a.p, a.runs) != (c.p, c.runs)


def test_same_seed_same_result_with_or_without_progress(shoe_last: Machine, capsys: pytest.CaptureFixture) -> None:
    # The default shows progress only when stderr is a terminal: the numbers must not
    # depend on where stderr goes.
    kw = dict(station=1, pose=POSE, samples=100_000, seed=7)
    quiet = montecarlo.simulate(shoe_last, "primary", progress=False, **kw)
    shown = montecarlo.simulate(shoe_last, "primary", progress=True, **kw)
    capsys.readouterr()
    assert shown.hits == quiet.hits


def test_sample_errors_is_seeded_and_exact(shoe_last: Machine) -> None:
    grades = scheme_grades("primary")
    model = error_model(shoe_last, 4)
    deltas, ev = montecarlo.sample_errors(shoe_last, "primary", station=4, pose=POSE, samples=50_000, seed=9)
    again, ev2 = montecarlo.sample_errors(shoe_last, "primary", station=4, pose=POSE, samples=50_000, seed=9)
    other, _ = montecarlo.sample_errors(shoe_last, "primary", station=4, pose=POSE, samples=50_000, seed=10)
    assert list(deltas) == list(model.parameters)
    assert all(np.array_equal(deltas[p], again[p]) for p in deltas) and np.array_equal(ev, ev2)
    assert not np.array_equal(deltas[model.parameters[0]], other[model.parameters[0]])
    bands = standard_bands(shoe_last, grades)
    for p, d in deltas.items():
        # σ = t / 6; the sample sd of 5·10⁴ normals is within 1 % with overwhelming odds.
        assert d.std() == pytest.approx(bands[p] / 6.0, rel=0.015), p
        assert abs(d.mean()) < 5 * bands[p] / 6.0 / math.sqrt(len(d)), p
    for i in (0, 1, 777, 49_999):
        delta = {p: deltas[p][i] for p in deltas}
        assert ev[i] == pytest.approx(np.linalg.norm(model.error(POSE, delta)), rel=1e-12)


def test_simulate_rejects_bad_arguments(shoe_last: Machine) -> None:
    with pytest.raises(AllocatorError, match="method"):
        montecarlo.simulate(shoe_last, "primary", station=1, pose=POSE, method="lhs")
    with pytest.raises(AllocatorError, match="seed"):
        montecarlo.simulate(shoe_last, "primary", station=1, pose=POSE, seed=-1)
    with pytest.raises(AllocatorError, match="samples"):
        montecarlo.simulate(shoe_last, "primary", station=1, pose=POSE, samples=0)
    with pytest.raises(AllocatorError, match="scheme"):
        montecarlo.simulate(shoe_last, "nope", station=1, pose=POSE, samples=10)


# -- uniform distribution ----------------------------------------------------------------

@pytest.mark.parametrize("radius", [0.05, 0.09])
def test_uniform_mc_agrees_with_independent_numpy_draws(shoe_last: Machine, radius: float) -> None:
    grades = scheme_grades("way2")
    n = 200_000
    est = montecarlo.simulate(shoe_last, "way2", station=1, pose=POSE, radius=radius, samples=n, seed=21,
                              distribution="uniform")
    ref = independent_fraction(shoe_last, grades, "1", POSE, radius, n, seed=99, distribution="uniform")
    assert est.distribution == "uniform"
    pooled = 0.5 * (est.p + ref)
    assert abs(est.p - ref) <= Z999 * math.sqrt(2 * pooled * (1 - pooled) / n)
    # Uniform over the band has 3x the variance of the normal model: P must be clearly lower.
    normal = synthesis.probability(shoe_last, "way2", station=1, pose=POSE, radius=radius)
    assert est.p < normal - 10 * binomial_half_width(normal, n)


def test_normal_mc_agrees_with_independent_numpy_draws(shoe_last: Machine) -> None:
    grades = scheme_grades("way1")
    n = 200_000
    est = montecarlo.simulate(shoe_last, "way1", station=6, pose=POSE, samples=n, seed=31)
    ref = independent_fraction(shoe_last, grades, "6", POSE, 0.05, n, seed=32, distribution="normal")
    pooled = 0.5 * (est.p + ref)
    assert abs(est.p - ref) <= Z999 * math.sqrt(2 * pooled * (1 - pooled) / n)


# -- machine yield -----------------------------------------------------------------------

def test_machine_yield_against_per_station_and_independent_draws(shoe_last: Machine) -> None:
    pose = {"z": 350.0, "x": -150.0, "c": 300.0}
    n = 100_000
    y = montecarlo.machine_yield(shoe_last, "primary", pose=pose, samples=n, seed=3)
    again = montecarlo.machine_yield(shoe_last, "primary", pose=pose, samples=n, seed=3)
    assert y == again
    per = y["per_station"]
    assert set(per) == {s.name for s in shoe_last.stations}
    assert y["p"] <= min(per.values()) + 1e-15
    lo, hi = y["ci"]
    assert lo <= y["p"] <= hi and y["samples"] == n
    for station, frac in per.items():
        est = montecarlo.simulate(shoe_last, "primary", station=station, pose=pose, samples=n, seed=50)
        pooled = 0.5 * (est.p + frac)
        assert abs(est.p - frac) <= Z999 * math.sqrt(2 * pooled * (1 - pooled) / n), station
        exact = synthesis.probability(shoe_last, "primary", station=station, pose=pose)
        assert abs(frac - exact) <= binomial_half_width(exact, n), station

    # Independent: one numpy draw of all 84 parameters shared by the six chains.
    grades = scheme_grades("primary")
    bands = standard_bands(shoe_last, grades)
    params = list(shoe_last.parameters)
    rng = np.random.default_rng(77)
    m = 60_000
    draws = rng.standard_normal((m, len(params))) * np.array([bands[p] / 6.0 for p in params])
    col = {p: i for i, p in enumerate(params)}
    ok = np.ones(m, dtype=bool)
    q = np.tile(shoe_last.pose_vector(pose), (m, 1))
    for s in shoe_last.stations:
        model = error_model(shoe_last, s)
        e = model.errors(q, draws[:, [col[p] for p in model.parameters]])
        ok &= np.einsum("ij,ij->i", e, e) <= 0.05**2
    ref = float(ok.mean())
    assert abs(y["p"] - ref) <= Z999 * math.sqrt(ref * (1 - ref) * (1 / n + 1 / m))


# -- kernel cache ------------------------------------------------------------------------

def test_kernel_cache_does_not_serve_another_machine(shoe_last_dict: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    """Two machines that CPython gives the same id() must not share a cached kernel.

    CPython reuses the id of a freed object for the next one of its size, so a cache
    keyed by id(machine) that does not keep the machine alive can hand a new machine the
    kernel of a dead one (seen in practice: a model loaded after another was freed got
    MC 0.631 against an exact 0.530). Forcing equal ids makes the case deterministic.
    """
    longer = copy.deepcopy(shoe_last_dict)
    for st in longer["stations"]:
        st["tool_point"] = [250.0, 0.0, 0.0]
    a = machine_from_dict(shoe_last_dict, source="a")
    b = machine_from_dict(longer, source="b")
    monkeypatch.setattr(montecarlo, "id", lambda obj: 1, raising=False)
    delta = np.full((1, 24), 1e-3)
    for machine in (a, b):
        kernel = montecarlo.kernel_for(machine, "1", POSE)
        got = kernel.count(delta, radius=1.0, return_values=True).values[0]
        want = np.linalg.norm(error_model(machine, 1).error(POSE, delta[0]))
        assert got == pytest.approx(want, rel=1e-12), machine.source
