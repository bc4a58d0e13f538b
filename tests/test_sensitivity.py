"""Tests of the sensitivity analysis (allocator.sensitivity).

Oracles: closed-form integrals of polynomials for the Gauss–Legendre rule (exact up to
degree 2n − 1, not beyond); a seeded Monte Carlo average over uniform poses of
finite-difference ∂e_v/∂δ (no symbolic gradient) for Eq. (6); a much finer rule for
convergence; finite-difference Jacobians and the full covariance Σ = J diag σ² Jᵀ for the
variance contributions.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from allocator import budget_vector, sigmas
from allocator.analysis import sensitivity as se
from allocator.errors import AllocatorError
from allocator.model import Machine
from allocator.model.tolerances import variances
from allocator.kinematics.errormodel import error_model

from .conftest import random_poses

POSE = {"z": 350.0, "x": -150.0, "c": 198.0}


# -- quadrature ------------------------------------------------------------------------

def _poly_integral(coefs: np.ndarray, lo: float, hi: float) -> float:
    """∫_lo^hi Σ_k coefs[k] t^k dt in closed form."""
    k = np.arange(len(coefs))
    return float(np.sum(coefs * (hi ** (k + 1) - lo ** (k + 1)) / (k + 1)))


@pytest.mark.parametrize("nodes", [(1, 2, 3), (3, 2, 4), (5, 6, 2)])
def test_gauss_legendre_is_exact_up_to_degree_2n_minus_1(nodes: tuple[int, int, int]) -> None:
    rng = np.random.default_rng(sum(nodes))
    bounds = np.array([[0.0, 350.0], [-150.0, 0.0], [0.0, 2 * np.pi]])
    # Scale each variable to the unit interval in the coefficients, so no term dominates.
    coefs = [rng.normal(size=2 * n) / np.maximum(np.abs(b).max(), 1.0) ** np.arange(2 * n) for n, b in zip(nodes, bounds)]
    pts, w = se.gauss_legendre_box(bounds, nodes)
    f = np.prod([np.polynomial.polynomial.polyval(pts[:, j], coefs[j]) for j in range(3)], axis=0)
    exact = np.prod([_poly_integral(coefs[j], *bounds[j]) for j in range(3)])
    assert w @ f == pytest.approx(exact, rel=1e-11)
    assert w.sum() == pytest.approx(np.prod(bounds[:, 1] - bounds[:, 0]), rel=1e-13)


def test_gauss_legendre_is_not_exact_beyond_degree_2n_minus_1() -> None:
    bounds = np.array([[-1.0, 2.0]])
    pts, w = se.gauss_legendre_box(bounds, [3])
    exact = (2.0**7 - (-1.0) ** 7) / 7  # ∫ t^6
    assert abs(w @ pts[:, 0] ** 6 - exact) > 1e-3 * exact


def test_gauss_legendre_rejects_bad_input() -> None:
    with pytest.raises(AllocatorError, match="upper > lower"):
        se.gauss_legendre_box(np.array([[1.0, 1.0]]), [2])
    with pytest.raises(AllocatorError, match="node count"):
        se.gauss_legendre_box(np.array([[0.0, 1.0]]), [0])


# -- Eq. (6) ---------------------------------------------------------------------------

def _fd_ev_gradient(machine: Machine, station: str, q: np.ndarray, dvec: np.ndarray) -> np.ndarray:
    """Central differences of e_v in δ, every row of q at once; (N, n)."""
    model = error_model(machine, station)
    n = len(dvec)
    out = np.empty((len(q), n))
    for k in range(n):
        h = 1e-3 * max(abs(dvec[k]), 1e-6)
        up, dn = dvec.copy(), dvec.copy()
        up[k] += h
        dn[k] -= h
        out[:, k] = (np.linalg.norm(model.errors(q, up), axis=1) - np.linalg.norm(model.errors(q, dn), axis=1)) / (2 * h)
    return out


def test_eq6_against_monte_carlo_over_uniform_poses(shoe_last: Machine) -> None:
    sens = se.workspace_sensitivity(shoe_last, 1, nodes=(12, 12, 24))
    model = error_model(shoe_last, 1)
    dvec = model.delta_vector(budget_vector(shoe_last))
    q = random_poses(shoe_last, np.random.default_rng(2024), 40_000)
    grad = _fd_ev_gradient(shoe_last, "1", q, dvec)
    mean, se_mean = grad.mean(axis=0), grad.std(axis=0, ddof=1) / np.sqrt(len(q))
    quad = np.array([sens.values[p] for p in model.parameters])
    assert np.all(np.abs(quad - mean) <= 4 * se_mean + 1e-9 * np.abs(mean))
    ev = np.linalg.norm(model.errors(q, dvec), axis=1)
    assert abs(sens.mean_ev - ev.mean()) <= 4 * ev.std(ddof=1) / np.sqrt(len(q))


def test_eq6_integrand_is_the_exact_gradient(shoe_last: Machine) -> None:
    rng = np.random.default_rng(5)
    q = random_poses(shoe_last, rng, 20)
    model = error_model(shoe_last, 3)
    dvec = model.delta_vector(budget_vector(shoe_last))
    ev, grad = se.ev_gradients(shoe_last, 3, q)
    assert ev == pytest.approx(np.linalg.norm(model.errors(q, dvec), axis=1), rel=1e-13)
    assert grad == pytest.approx(_fd_ev_gradient(shoe_last, "3", q, dvec), rel=1e-5, abs=1e-6)


def test_convergence_shrinks_and_reaches_a_finer_rule(shoe_last: Machine) -> None:
    conv = se.convergence(shoe_last, 1)
    assert len(conv.max_abs_change) == len(conv.levels) - 1
    assert conv.max_abs_change[-1] < conv.max_abs_change[0]
    fine = se.workspace_sensitivity(shoe_last, 1, nodes=(20, 20, 40))
    finest = conv.values[-1]
    worst = max(abs(finest[k] - fine.values[k]) / max(1.0, abs(fine.values[k])) for k in fine.values)
    assert worst < 1e-6
    json.dumps(conv.to_dict())


def test_eq6_split_and_ranking(shoe_last: Machine) -> None:
    sens = se.workspace_sensitivity(shoe_last, 2, nodes=(4, 4, 8))
    model = error_model(shoe_last, 2)
    assert set(sens.linear) | set(sens.angular) == set(model.parameters)
    assert not set(sens.linear) & set(sens.angular)
    assert all(p.rsplit(".", 1)[-1] in ("ax", "ay", "az") for p in sens.angular)
    ranked = sens.ranking(kind="linear")
    mags = [abs(v) for _, v in ranked]
    assert mags == sorted(mags, reverse=True)
    assert {k for k, _ in ranked} == set(sens.linear)
    assert sens.ranking(3) == se.ranking(sens.values)[:3]
    data = sens.to_dict()
    json.dumps(data)
    assert set(data["linear_mm_per_mm"]) == set(sens.linear)


def test_zero_error_vector_is_rejected(shoe_last: Machine) -> None:
    with pytest.raises(AllocatorError, match="e_v = 0"):
        se.workspace_sensitivity(shoe_last, 1, delta={}, nodes=(2, 2, 2))


# -- local views -------------------------------------------------------------------------

def _fd_jacobian(machine: Machine, station: str, pose) -> np.ndarray:
    """∂e/∂δ at δ = 0 by central differences of the exact error, (3, n)."""
    model = error_model(machine, station)
    n = len(model.parameters)
    h = 1e-7
    cols = []
    for k in range(n):
        d = np.zeros(n)
        d[k] = h
        cols.append((model.error(pose, d) - model.error(pose, -d)) / (2 * h))
    return np.array(cols).T


def test_local_sensitivity_against_finite_differences(shoe_last: Machine) -> None:
    loc = se.local_sensitivity(shoe_last, 1, POSE)
    model = error_model(shoe_last, 1)
    dvec = model.delta_vector(budget_vector(shoe_last))
    fd = _fd_ev_gradient(shoe_last, "1", shoe_last.pose_vector(POSE)[None, :], dvec)[0]
    assert [loc.gradient[p] for p in model.parameters] == pytest.approx(fd, rel=1e-5, abs=1e-6)
    norms = np.linalg.norm(_fd_jacobian(shoe_last, "1", POSE), axis=0)
    assert [loc.column_norms[p] for p in model.parameters] == pytest.approx(norms, rel=1e-6)
    assert loc.ev == pytest.approx(np.linalg.norm(model.error(POSE, dvec)), rel=1e-13)


def test_variance_contributions_against_the_covariance(shoe_last: Machine) -> None:
    vc = se.variance_contributions(shoe_last, 1, POSE, "primary")
    model = error_model(shoe_last, 1)
    jac = _fd_jacobian(shoe_last, "1", POSE)
    sig = sigmas(shoe_last, "primary")
    s2 = np.array([sig[p] ** 2 for p in model.parameters])
    cov = jac @ np.diag(s2) @ jac.T
    expect = 100.0 * s2 * np.sum(jac**2, axis=0) / np.trace(cov)
    assert sum(vc.by_parameter.values()) == pytest.approx(100.0, abs=1e-10)
    assert [vc.by_parameter[p] for p in model.parameters] == pytest.approx(expect, rel=1e-6, abs=1e-10)
    assert vc.total == pytest.approx(np.trace(cov), rel=1e-6)
    owner = shoe_last.governing_component
    for comp, share in vc.by_component.items():
        assert share == pytest.approx(sum(vc.by_parameter[p] for p in model.parameters if owner[p] == comp), abs=1e-12)
    assert vc.ungoverned == []
    json.dumps(vc.to_dict())


def test_variance_contributions_uniform_and_monte_carlo(shoe_last: Machine) -> None:
    # Uniform bands have variance (t/2)²/3 = 3·(t/6)² for every parameter: shares stay,
    # the total triples. And E‖J δ‖² from samples is trace(Σ).
    normal = se.variance_contributions(shoe_last, 4, POSE, "way1")
    uniform = se.variance_contributions(shoe_last, 4, POSE, "way1", distribution="uniform")
    assert uniform.by_parameter == pytest.approx(normal.by_parameter, rel=1e-12, abs=1e-14)
    assert uniform.total == pytest.approx(3.0 * normal.total, rel=1e-12)
    model = error_model(shoe_last, 4)
    var = variances(shoe_last, "way1")
    sd = np.sqrt([var[p] for p in model.parameters])
    rng = np.random.default_rng(99)
    d = rng.normal(size=(200_000, len(sd))) * sd
    e = d @ model.jacobian(POSE).T
    sq = np.sum(e**2, axis=1)
    assert abs(sq.mean() - normal.total) <= 4 * sq.std(ddof=1) / np.sqrt(len(sq))


def test_variance_contributions_by_grade_mapping(shoe_last: Machine) -> None:
    # Tightening the cutter support lowers its share and raises every other component's.
    loose = se.variance_contributions(shoe_last, 1, POSE, {"cutter support": 9})
    tight = se.variance_contributions(shoe_last, 1, POSE, {"cutter support": 5})
    assert tight.by_component["cutter support"] < loose.by_component["cutter support"]
    for comp in loose.by_component:
        if comp != "cutter support":
            assert tight.by_component[comp] > loose.by_component[comp]
    with pytest.raises(AllocatorError, match="distribution"):
        se.variance_contributions(shoe_last, 1, POSE, "primary", distribution="cauchy")
