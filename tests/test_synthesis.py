"""Tests of the first-order accuracy synthesis (allocator.synthesis).

Oracles, independent of allocator.tolerances and (except where said) allocator.prob:

- tolerance bands rebuilt from the model file parsed by tomllib and the standards
  tables (allocator.standards): linear band t, angular band t / span, σ = t / 6;
- P(‖e‖ ≤ r) for e ~ N(0, J diag σ² Jᵀ) by integration over the sphere of directions
  (Gauss-Legendre), itself checked against closed forms, and by a large numpy Monte Carlo of the Gaussian;
- a dense pose grid for the critical pose (covariances assembled here, P on the grid by
  the library's ball_probability, which test_probability_exact checks on its own);
- the closed-form variance of U(−t/2, t/2), (t/2)²/3, and the empirical variance of draws.
"""

from __future__ import annotations

import fnmatch
from typing import Any, Mapping

import numpy as np
import pytest
from scipy import stats

from allocator.synthesis import montecarlo
from allocator.model import standards
from allocator import synthesis
from allocator.errors import AllocatorError
from allocator.model import Machine
from allocator.prob import ball_probability
from allocator.kinematics.errormodel import error_model

from .conftest import parsed_model, random_poses

ANGULAR = ("ax", "ay", "az")
POSE = {"z": 350.0, "x": -150.0, "c": 198.0}
SCHEMES = ("primary", "way1", "way2", "way2_with_way1")


# -- independent oracles (shared with test_montecarlo and test_design) --------------------

def standard_bands(machine: Machine, grades: Mapping[str, int], model: str = "shoe_last") -> dict[str, float]:
    """Tolerance band of every governed parameter (mm / rad), from the TOML and the standards tables.

    Reads the rules from the model file with tomllib and the values with
    ``allocator.standards.tolerance_um``: nothing from allocator.tolerances.
    """
    raw: dict[str, Any] = parsed_model(model)["components"]
    bands: dict[str, float] = {}
    for comp, spec in raw.items():
        for rule in spec["governs"]:
            t_mm = standards.tolerance_um(rule["table"], rule["size"], grades[comp], module_mm=rule.get("module")) * 1e-3
            for pattern in rule["parameters"]:
                for p in machine.parameters:
                    if fnmatch.fnmatchcase(p, pattern):
                        bands[p] = t_mm / rule["span"] if p.rsplit(".", 1)[-1] in ANGULAR else t_mm
    return bands


def scheme_grades(scheme: str, model: str = "shoe_last") -> dict[str, int]:
    """A named scheme's grades, read from the TOML by tomllib."""
    return dict(parsed_model(model)["schemes"][scheme])


def standard_variances(machine: Machine, grades: Mapping[str, int], distribution: str = "normal",
                       model: str = "shoe_last") -> dict[str, float]:
    """σ² = (t/6)² (normal) or (t/2)²/3 (uniform over the band)."""
    bands = standard_bands(machine, grades, model)
    if distribution == "normal":
        return {p: (t / 6.0) ** 2 for p, t in bands.items()}
    return {p: (t / 2.0) ** 2 / 3.0 for p, t in bands.items()}


def independent_covariance(machine: Machine, grades: Mapping[str, int], station: str, pose: Mapping[str, float],
                           distribution: str = "normal") -> np.ndarray:
    """Σ = Σ_k σ_k² J_k J_kᵀ, summed column by column."""
    model = error_model(machine, station)
    jac = model.jacobian(pose)
    var = standard_variances(machine, grades, distribution)
    cov = np.zeros((3, 3))
    for k, p in enumerate(model.parameters):
        cov += var[p] * np.outer(jac[:, k], jac[:, k])
    return cov


def sphere_cdf(weights: np.ndarray, x: float, nodes: int = 100) -> float:
    """P(Σ w_i Z_i² ≤ x) for three positive weights, by integration over directions.

    With Z = ρ u (ρ ~ χ₃, u uniform on the unit sphere, independent), Σ w_i Z_i² =
    ρ² uᵀ diag(w) u, so P = E_u[F_χ²₃(x / uᵀ diag(w) u)]: a smooth integral over the
    sphere, done by Gauss-Legendre in cos θ and the midpoint rule (spectral for a periodic
    integrand) in φ. Unrelated to the Laplace-transform inversion the library uses.
    """
    w = np.asarray(weights, float)
    t, wt = np.polynomial.legendre.leggauss(nodes)
    phi = (np.arange(2 * nodes) + 0.5) * np.pi / nodes
    tt, pp = np.meshgrid(t, phi, indexing="ij")
    quad_form = (1 - tt**2) * (w[0] * np.cos(pp) ** 2 + w[1] * np.sin(pp) ** 2) + w[2] * tt**2
    values = stats.chi2.cdf(x / quad_form, 3)
    return float((wt[:, None] * values).sum() * (np.pi / nodes) / (4 * np.pi))


def independent_probability(machine: Machine, grades: Mapping[str, int], station: str, pose: Mapping[str, float],
                            radius: float = 0.05, distribution: str = "normal") -> float:
    cov = independent_covariance(machine, grades, station, pose, distribution)
    return sphere_cdf(np.linalg.eigvalsh(cov), radius**2)


def dense_grid(machine: Machine, counts: tuple[int, ...]) -> np.ndarray:
    """Internal-unit poses on a full tensor grid, ends included on every axis."""
    bounds = machine.bounds_internal()
    axes = [np.linspace(lo, hi, n) for (lo, hi), n in zip(bounds, counts)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(counts))


# -- the oracles check out --------------------------------------------------------------

@pytest.mark.parametrize("x", [0.3, 3.0, 7.81])
def test_sphere_oracle_matches_closed_forms(x: float) -> None:
    # Equal weights: Σ Z_i² is χ²₃.
    assert sphere_cdf(np.full(3, 2.5), 2.5 * x) == pytest.approx(stats.chi2.cdf(x, 3), abs=1e-12)
    # Weights 2, 2, ~0: 2 χ²₂ has CDF 1 − exp(−x/4).
    assert sphere_cdf(np.array([2.0, 2.0, 1e-9]), x, nodes=200) == pytest.approx(1 - np.exp(-x / 4), abs=1e-9)


def test_standard_bands_cover_every_parameter(shoe_last: Machine) -> None:
    bands = standard_bands(shoe_last, scheme_grades("primary"))
    assert set(bands) == set(shoe_last.parameters)
    assert all(t > 0 for t in bands.values())


# -- covariance -------------------------------------------------------------------------

def test_covariance_is_symmetric_psd_and_matches_independent_sum(shoe_last: Machine) -> None:
    rng = np.random.default_rng(11)
    grades = scheme_grades("primary")
    for station in ("1", "4", "6"):
        for q in random_poses(shoe_last, rng, 4):
            pose = shoe_last.pose_mapping(q)
            cov = synthesis.covariance(shoe_last, "primary", station=station, pose=pose)
            assert cov.shape == (3, 3)
            np.testing.assert_allclose(cov, cov.T, rtol=0, atol=1e-15 * np.abs(cov).max())
            eig = np.linalg.eigvalsh(cov)
            assert eig.min() >= -1e-12 * eig.max()
            np.testing.assert_allclose(cov, independent_covariance(shoe_last, grades, station, pose), rtol=1e-10)


def test_uniform_covariance_uses_variance_of_the_band(shoe_last: Machine) -> None:
    # U(−t/2, t/2) has variance (t/2)²/3 = t²/12, which is 3 times the normal model's (t/6)².
    cov_u = synthesis.covariance(shoe_last, "way1", station=2, pose=POSE, distribution="uniform")
    cov_n = synthesis.covariance(shoe_last, "way1", station=2, pose=POSE)
    grades = scheme_grades("way1")
    np.testing.assert_allclose(cov_u, independent_covariance(shoe_last, grades, "2", POSE, "uniform"), rtol=1e-10)
    np.testing.assert_allclose(cov_u, 3.0 * cov_n, rtol=1e-12)


def test_uniform_draws_have_the_band_variance(shoe_last: Machine) -> None:
    grades = scheme_grades("primary")
    bands = standard_bands(shoe_last, grades)
    deltas, _ = montecarlo.sample_errors(shoe_last, "primary", station=1, pose=POSE, samples=200_000, seed=5,
                                         distribution="uniform")
    for p, d in deltas.items():
        half = bands[p] / 2.0
        assert np.abs(d).max() <= half * (1 + 1e-12), p
        # The sample variance of 2·10⁵ uniforms has a relative sd of about 0.3 %.
        assert d.var() == pytest.approx(half**2 / 3.0, rel=0.015), p


def test_covariance_rejects_unknown_distribution(shoe_last: Machine) -> None:
    with pytest.raises(AllocatorError, match="distribution"):
        synthesis.covariance(shoe_last, "primary", station=1, pose=POSE, distribution="cauchy")


# -- probability ------------------------------------------------------------------------

@pytest.mark.parametrize("scheme", SCHEMES)
def test_probability_equals_independent_sphere_integral(shoe_last: Machine, scheme: str) -> None:
    grades = scheme_grades(scheme)
    for station, pose in (("1", POSE), ("6", {"z": 120.0, "x": -40.0, "c": 17.0})):
        got = synthesis.probability(shoe_last, scheme, station=station, pose=pose)
        assert got == pytest.approx(independent_probability(shoe_last, grades, station, pose), abs=1e-9)


def test_probability_of_a_grade_mapping_and_of_radius(shoe_last: Machine) -> None:
    grades = {"cutter support": 5, "x guide rail": 2, "z guide rail": 6, "worm gear": 9, "reducer housing": 4}
    for radius in (0.02, 0.05, 0.1):
        got = synthesis.probability(shoe_last, grades, station=3, pose=POSE, radius=radius)
        assert got == pytest.approx(independent_probability(shoe_last, grades, "3", POSE, radius), abs=1e-9)


def test_uniform_probability_is_the_gaussian_with_uniform_variance(shoe_last: Machine) -> None:
    grades = scheme_grades("way2")
    got = synthesis.probability(shoe_last, "way2", station=1, pose=POSE, radius=0.08, distribution="uniform")
    assert got == pytest.approx(independent_probability(shoe_last, grades, "1", POSE, 0.08, "uniform"), abs=1e-9)


def test_probability_agrees_with_gaussian_monte_carlo(shoe_last: Machine) -> None:
    # e ~ N(0, Σ) drawn directly with numpy: 2·10⁶ draws, 99.9 % normal interval.
    grades = scheme_grades("primary")
    cov = independent_covariance(shoe_last, grades, "1", POSE)
    rng = np.random.default_rng(2024)
    e = rng.standard_normal((2_000_000, 3)) @ np.linalg.cholesky(cov).T
    frac = float(np.mean(np.einsum("ij,ij->i", e, e) <= 0.05**2))
    p = synthesis.probability(shoe_last, "primary", station=1, pose=POSE)
    half = stats.norm.ppf(0.9995) * np.sqrt(p * (1 - p) / len(e))
    assert abs(frac - p) <= half


def test_probability_without_pose_is_the_critical_one(shoe_last: Machine) -> None:
    crit = synthesis.critical_pose(shoe_last, "way1", stations=["2"])
    assert synthesis.probability(shoe_last, "way1", station="2") == pytest.approx(crit.probability, abs=1e-12)


def test_probability_rejects_bad_radius(shoe_last: Machine) -> None:
    for bad in (0.0, -0.05, float("nan"), float("inf")):
        with pytest.raises(AllocatorError, match="radius"):
            synthesis.probability(shoe_last, "primary", station=1, pose=POSE, radius=bad)


# -- critical pose ----------------------------------------------------------------------

def grid_minimum(machine: Machine, grades: Mapping[str, int], station: str, poses: np.ndarray,
                 radius: float, model_file: str = "shoe_last") -> tuple[float, np.ndarray]:
    model = error_model(machine, station)
    var = standard_variances(machine, grades, model=model_file)
    sig2 = np.array([var[p] for p in model.parameters])
    jac = model.jacobians(poses)
    cov = np.einsum("nik,k,njk->nij", jac, sig2, jac)
    values = np.asarray(ball_probability(cov, radius))
    i = int(np.argmin(values))
    return float(values[i]), poses[i]


@pytest.mark.parametrize("scheme,radius", [("primary", 0.05), ("way2", 0.05), ("way1", 0.03)])
def test_critical_pose_is_not_above_a_dense_grid(shoe_last: Machine, scheme: str, radius: float) -> None:
    grades = scheme_grades(scheme)
    crit = synthesis.critical_pose(shoe_last, scheme, radius=radius)
    poses = dense_grid(shoe_last, (15, 16, 73))  # 25 mm, 10 mm, 5° steps
    per_station = {s.name: grid_minimum(shoe_last, grades, s.name, poses, radius) for s in shoe_last.stations}
    grid_min = min(v for v, _ in per_station.values())
    assert crit.probability <= grid_min + 1e-9
    for name, (value, _) in per_station.items():
        assert crit.per_station[name]["probability"] <= value + 1e-9, name
    # The reported probability is the one at the reported pose, and the pose is inside the box.
    assert crit.probability == pytest.approx(
        independent_probability(shoe_last, grades, crit.station, crit.pose, radius), abs=1e-8)
    for v, value in crit.pose.items():
        var = shoe_last.variables[v]
        assert var.lower - 1e-9 <= value <= var.upper + 1e-9
    assert crit.grades == grades


def test_critical_pose_restricted_to_stations(shoe_last: Machine) -> None:
    grades = scheme_grades("primary")
    crit = synthesis.critical_pose(shoe_last, "primary", stations=[3, "4"])
    assert crit.station in ("3", "4") and set(crit.per_station) == {"3", "4"}
    poses = dense_grid(shoe_last, (8, 8, 37))
    grid_min = min(grid_minimum(shoe_last, grades, s, poses, 0.05)[0] for s in ("3", "4"))
    assert crit.probability <= grid_min + 1e-9


def test_critical_pose_on_the_vmc(vmc: Machine) -> None:
    # A second machine, whose probability varies over all three axes.
    grades = scheme_grades("standard", "vmc_3axis")
    crit = synthesis.critical_pose(vmc, "standard", radius=0.02)
    poses = dense_grid(vmc, (17, 11, 13))
    grid_min = min(grid_minimum(vmc, grades, s.name, poses, 0.02, "vmc_3axis")[0] for s in vmc.stations)
    assert crit.probability <= grid_min + 1e-9
    model = error_model(vmc, crit.station)
    var = standard_variances(vmc, grades, model="vmc_3axis")
    jac = model.jacobian(crit.pose)
    cov = (jac * np.array([var[p] for p in model.parameters])) @ jac.T
    assert crit.probability == pytest.approx(sphere_cdf(np.linalg.eigvalsh(cov), 0.02**2), abs=1e-9)
