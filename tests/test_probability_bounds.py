"""Sufficient and necessary variance bounds against closed forms and random covariances."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from allocator.errors import AllocatorError
from allocator.prob import ball_probability, necessary_variance_bound, sufficient_variance_bound

P_TARGETS = [1e-6, 0.1, 0.5, 0.63, 0.9, 0.9973, 1.0 - 1e-9]


def _rotation(rng: np.random.Generator, d: int = 3) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((d, d)))
    return q * np.sign(np.diag(r))


@pytest.mark.parametrize("p", P_TARGETS)
@pytest.mark.parametrize("radius", [1e-3, 1.0, 40.0])
def test_sufficient_bound_is_exact_for_isotropic(p, radius):
    c = sufficient_variance_bound(p, radius)
    # closed form: ‖e‖²/c ~ χ²_3 at Σ = c I
    assert abs(stats.chi2.cdf(radius**2 / c, 3) - p) < 1e-12
    assert abs(ball_probability(c * np.eye(3), radius) - p) < 1e-10


@pytest.mark.parametrize("dim", [1, 2, 5])
def test_sufficient_bound_other_dimensions(dim):
    for p in (0.2, 0.63, 0.999):
        c = sufficient_variance_bound(p, 2.0, dim=dim)
        assert abs(ball_probability(c * np.eye(dim), 2.0) - p) < 1e-10


def test_sufficient_bound_holds_for_random_covariances():
    rng = np.random.default_rng(10)
    for _ in range(300):
        p = float(rng.choice(P_TARGETS))
        radius = 10.0 ** rng.uniform(-2, 1)
        c = sufficient_variance_bound(p, radius)
        # λ_max = c exactly, the rest anywhere below, zeros included
        rest = c * rng.uniform(0.0, 1.0, 2) ** rng.choice([1.0, 6.0])
        rest[rng.random(2) < 0.2] = 0.0
        q = _rotation(rng)
        cov = q @ np.diag([c, *rest]) @ q.T
        assert ball_probability(cov, radius) >= p - 1e-10


@pytest.mark.parametrize("p", P_TARGETS)
def test_necessary_bound_is_exact_for_rank_one(p):
    rng = np.random.default_rng(int(p * 1e6) % 1000)
    radius = 0.7
    c = necessary_variance_bound(p, radius)
    # closed form: uᵀe ~ N(0, c), so P(|uᵀe| ≤ r) = 2Φ(r/√c) − 1
    assert abs((2.0 * stats.norm.cdf(radius / np.sqrt(c)) - 1.0) - p) < 1e-12
    u = rng.standard_normal(3)
    u /= np.linalg.norm(u)
    assert abs(ball_probability(c * np.outer(u, u), radius) - p) < 1e-10
    # any larger variance along u misses the target
    assert ball_probability(1.001 * c * np.outer(u, u), radius) < p


@pytest.mark.parametrize("radius", [0.05, 1.0, 40.0])
def test_necessary_bound_at_tiny_targets_is_the_closed_form_or_no_bound(radius):
    # Φ⁻¹((1 + p)/2) → p √(π/2) as p → 0, so c → 2 r² / (π p²), which stays a float down to
    # p ≈ 1e-154 · r; beyond, the bound is inf (none), not a division by an underflowed q².
    for p in (1e-30, 1e-100, 1e-150):
        assert necessary_variance_bound(p, radius) == pytest.approx(2.0 * radius**2 / (np.pi * p * p), rel=1e-12)
    for p in (1e-160, 1e-200, 1e-300, 5e-324):
        assert necessary_variance_bound(p, radius) == np.inf


def test_necessary_bound_holds_for_random_covariances():
    rng = np.random.default_rng(11)
    radius = 1.0
    checked = 0
    for _ in range(2000):
        p = float(rng.choice([0.5, 0.63, 0.9, 0.9973]))
        c = necessary_variance_bound(p, radius)
        # near-rank-one covariances put λ_max close to the bound while P stays near p
        q = _rotation(rng)
        eigs = c * rng.uniform(0.5, 1.05) * np.array([1.0, *(rng.uniform(0, 1, 2) ** 8 * rng.uniform(0, 0.3))])
        cov = q @ np.diag(eigs) @ q.T
        if ball_probability(cov, radius) >= p:
            checked += 1
            assert np.linalg.eigvalsh(cov)[-1] <= c * (1.0 + 1e-12)
            dirs = rng.standard_normal((20, 3))
            dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
            assert np.all(np.einsum("ij,jk,ik->i", dirs, cov, dirs) <= c * (1.0 + 1e-12))
    assert checked > 300


def test_bounds_order():
    # a sufficient covariance must also satisfy the necessary condition
    for p in P_TARGETS:
        assert sufficient_variance_bound(p, 1.0) <= necessary_variance_bound(p, 1.0)


@pytest.mark.parametrize(
    "call",
    [
        lambda: sufficient_variance_bound(0.0, 1.0),
        lambda: sufficient_variance_bound(1.0, 1.0),
        lambda: sufficient_variance_bound(0.5, 0.0),
        lambda: sufficient_variance_bound(0.5, 1.0, dim=0),
        lambda: sufficient_variance_bound(0.5, 1.0, dim=2.5),
        lambda: sufficient_variance_bound(np.nan, 1.0),
        lambda: necessary_variance_bound(-0.1, 1.0),
        lambda: necessary_variance_bound(1.5, 1.0),
        lambda: necessary_variance_bound(0.5, -2.0),
        lambda: necessary_variance_bound(0.5, np.inf),
    ],
)
def test_bad_input_raises(call):
    with pytest.raises(AllocatorError):
        call()
