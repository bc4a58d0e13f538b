"""Exact generalized chi-square CDF and ball probability against independent oracles.

Oracles: closed forms (χ²_k, exponential, hypoexponential), a nested adaptive
quadrature written here that shares no code with the library, a 10⁷-sample
Monte Carlo, Anderson monotonicity, and scipy's own Wilson interval.
"""

from __future__ import annotations

import warnings

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import integrate, optimize, special, stats

from allocator.errors import AllocatorError
from allocator.prob import ball_probability, quadratic_form_cdf, wilson_interval

TOL = 1e-10  # asserted absolute error; the requirement is 1e-9


def _rotation(rng: np.random.Generator, d: int = 3) -> np.ndarray:
    q, r = np.linalg.qr(rng.standard_normal((d, d)))
    return q * np.sign(np.diag(r))


# ---------------------------------------------------------------- independent reference


def _phi(z: float) -> float:
    return np.exp(-0.5 * z * z) / np.sqrt(2.0 * np.pi)


def _cdf_one_term(y: float, w: float) -> float:
    """P(w Z² ≤ y), exact."""
    if y <= 0.0:
        return 0.0
    return float(special.erf(np.sqrt(y / (2.0 * w))))


def _condition(g, w: float, y: float) -> float:
    """2 ∫ φ(z) g(y − w z²) dz over w z² ≤ y: conditions on one term of weight w."""
    if y <= 0.0:
        return 0.0
    zmax = np.sqrt(y / w)
    if zmax > 14.0:
        # φ is below 1e-42 past 14, so the upper limit never binds.
        f = lambda z: _phi(z) * g(y - w * z * z)  # noqa: E731
        val = integrate.quad(f, 0.0, 14.0, epsabs=1e-15, epsrel=1e-14, limit=400, points=[0.5, 1, 2, 4, 8])[0]
    else:
        # z = zmax sin t turns the square-root edge at z = zmax into a smooth integrand.
        f = lambda t: _phi(zmax * np.sin(t)) * zmax * np.cos(t) * g(y * np.cos(t) ** 2)  # noqa: E731
        val = integrate.quad(f, 0.0, np.pi / 2.0, epsabs=1e-15, epsrel=1e-14, limit=400)[0]
    return 2.0 * val


def reference_cdf(weights, x: float) -> float:
    """P(Σ w_i Z_i² ≤ x) by nested adaptive quadrature, conditioning on the smaller weights
    and closing with the exact one-term CDF of the largest (up to three non-zero weights)."""
    w = sorted(float(v) for v in weights if v > 0.0)
    with warnings.catch_warnings():
        # The tolerances sit at machine precision on purpose; QUADPACK then reports
        # round-off in the nested integrands, which is the expected floor, not a failure.
        warnings.simplefilter("ignore", integrate.IntegrationWarning)
        return _nested(w, x)


def _nested(w: list[float], x: float) -> float:
    if not w:
        return 1.0 if x >= 0.0 else 0.0
    g = lambda y: _cdf_one_term(y, w[-1])  # noqa: E731
    for wi in reversed(w[:-1]):
        g = (lambda inner, wi: lambda y: _condition(inner, wi, y))(g, wi)
    return g(x)


def test_reference_reproduces_chi2_closed_forms():
    # The oracle itself must be right before it judges anything.
    for k in (1, 2, 3):
        for x in (1e-5, 0.3, 3.0, 40.0):
            assert abs(reference_cdf([2.0] * k, 2.0 * x) - stats.chi2.cdf(x, k)) < 1e-13


# ---------------------------------------------------------------- closed forms


def test_isotropic_matches_chi2_3():
    radii = np.geomspace(1e-3, 20.0, 300)
    for s in (1e-4, 0.37, 1.0, 25.0):
        cov = s * s * np.eye(3)
        got = ball_probability(cov, s * radii)
        want = stats.chi2.cdf(radii**2, 3)
        assert np.max(np.abs(got - want)) < 1e-12
        # the upper tail too, where 1 - P reaches 1e-9 and below
        assert np.max(np.abs((1.0 - got) - stats.chi2.sf(radii**2, 3))) < 1e-12


def test_single_weight_matches_chi2_1():
    x = np.geomspace(1e-8, 60.0, 300)
    for w in (1e-3, 1.0, 7.5):
        got = quadratic_form_cdf([w], x)
        assert np.max(np.abs(got - stats.chi2.cdf(x / w, 1))) < 1e-12
        # the same law as a rank-one covariance in a rotated frame, with two zero weights
        rng = np.random.default_rng(1)
        u = rng.standard_normal(3)
        u /= np.linalg.norm(u)
        got_ball = ball_probability(w * np.outer(u, u), np.sqrt(x))
        assert np.max(np.abs(got_ball - stats.chi2.cdf(x / w, 1))) < 1e-12


def test_two_equal_weights_match_exponential():
    x = np.geomspace(1e-8, 100.0, 300)
    rng = np.random.default_rng(2)
    for w in (0.01, 1.0, 3.0):
        want = -np.expm1(-x / (2.0 * w))
        assert np.max(np.abs(quadratic_form_cdf([w, w], x) - want)) < 1e-12
        assert np.max(np.abs(quadratic_form_cdf([w, 0.0, w], x) - want)) < 1e-12
        q = _rotation(rng)
        cov = q @ np.diag([w, w, 0.0]) @ q.T
        assert np.max(np.abs(ball_probability(cov, np.sqrt(x)) - want)) < 1e-12


def test_equal_pairs_match_hypoexponential():
    # Pairs of equal weights make Q a sum of exponentials with means 2 w_i.
    x = np.geomspace(1e-4, 200.0, 200)
    for pairs in ([1.0, 0.3], [1.0, 0.1, 0.01], [2.0, 1e-3]):
        means = 2.0 * np.array(pairs)
        sf = np.zeros_like(x)
        for i, mi in enumerate(means):
            coef = np.prod([mi / (mi - mj) for j, mj in enumerate(means) if j != i])
            sf += coef * np.exp(-x / mi)
        got = quadratic_form_cdf(np.repeat(pairs, 2), x)
        assert np.max(np.abs(got - (1.0 - sf))) < 1e-11


@pytest.mark.parametrize("k", [4, 10, 25, 60])
def test_many_equal_weights_match_chi2_k(k):
    p = np.concatenate([np.geomspace(1e-6, 0.5, 40), 1.0 - np.geomspace(0.5, 1e-9, 40)])
    x = stats.chi2.ppf(p, k)
    assert np.max(np.abs(quadratic_form_cdf(np.full(k, 0.5), 0.5 * x) - p)) < 1e-10


@pytest.mark.parametrize(("k", "bound"), [(10, 1e-12), (20, 1e-12), (150, 1e-11), (300, 1e-11)])
def test_equal_weights_up_to_300_match_chi2_k_to_the_documented_error(k, bound):
    p = np.concatenate([np.geomspace(1e-9, 0.5, 60), 1.0 - np.geomspace(0.5, 1e-9, 60)])
    x = stats.chi2.ppf(p, k)
    assert np.max(np.abs(quadratic_form_cdf(np.ones(k), x) - stats.chi2.cdf(x, k))) < bound


@pytest.mark.parametrize("width", [11, 50, 150, 1000])
def test_zero_weights_change_nothing_alone_or_beside_a_long_form(width):
    # Three unit weights padded with zeros are χ²_3, alone and in a batch with a row whose
    # weights are all positive, and each row has the same bits either way.
    x3 = stats.chi2.ppf([1e-6, 1e-3, 0.1, 0.5, 0.9, 0.999, 1.0 - 1e-6], 3)
    padded = np.zeros(width)
    padded[:3] = 1.0
    full = np.ones(min(width, 300))
    full = np.concatenate([full, np.zeros(width - full.size)])
    for x in x3:
        alone = quadratic_form_cdf(padded, x)
        assert abs(alone - stats.chi2.cdf(x, 3)) < 1e-12
        batch = quadratic_form_cdf(np.stack([padded, full]), [x, float(full.sum())])
        assert batch[0] == alone
        assert batch[1] == quadratic_form_cdf(full, float(full.sum()))


@pytest.mark.parametrize("radius", [1e-200, 1e-160, [1.0, 1e-170]])
def test_a_radius_whose_square_is_not_a_normal_float_is_refused(radius):
    # 1e-200 had ended in a ZeroDivisionError in the gradient, 1e-160 in NaN.
    from allocator.prob import ball_probability_gradient

    cov = np.zeros((2, 3, 3))
    with pytest.raises(AllocatorError, match=r"radius = 1e-[0-9]+.*allowed: radius >= 1e-150"):
        ball_probability(cov, radius)
    with pytest.raises(AllocatorError, match=r"allowed: radius >= 1e-150"):
        ball_probability_gradient(cov, radius if np.ndim(radius) == 0 else radius[1])
    assert ball_probability(cov, 1e-150).tolist() == [1.0, 1.0]


def test_a_subnormal_argument_gives_the_probability_of_its_scale():
    # 2 / x overflows below x ≈ 1.1e-308: Z² ≤ 1e10 (weights 1e-320, x 1e-310) had come out 0.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        got = quadratic_form_cdf(np.array([[1e-320], [1.0], [3e-321]]), [1e-310, 1.0, 3e-321])
    assert got[0] == pytest.approx(1.0, abs=1e-12)
    assert got[1] == pytest.approx(stats.chi2.cdf(1.0, 1), abs=1e-13)
    assert got[2] == pytest.approx(stats.chi2.cdf(1.0, 1), abs=1e-2)  # 3e-321 is subnormal: ratio to ~1 %
    assert quadratic_form_cdf([1e-320], 1e-310) == got[0]


def _two_group_cdf(a: float, p: int, b: float, q: int, x: float) -> float:
    """P(a χ²_p + b χ²_q ≤ x) by one-dimensional quadrature: an oracle independent of the
    contour sum (the χ²_q CDF integrated against the χ²_p density)."""
    from scipy import integrate

    # s = t² takes the s^(p/2 − 1) singularity of the density out of the integrand.
    top = math.sqrt(x / a)
    f = lambda t: 2.0 * t * stats.chi2.pdf(t * t, p) * stats.chi2.cdf((x - a * t * t) / b, q) if t > 0 else (  # noqa: E731
        2.0 / math.sqrt(2.0 * math.pi) * stats.chi2.cdf(x / b, q) if p == 1 else 0.0)
    cuts = [top * u for u in (0.01, 0.1, 0.3, 0.5, 0.7, 0.9, 0.99, 0.999)]
    # Where b χ²_q is nearly its mean b q (small b), the χ²_q CDF steps from 1 to 0 at
    # a t² = x − b q in a band too thin for the rule to find: split there.
    if 0.0 < x - b * q < x:
        cuts.append(math.sqrt((x - b * q) / a))
    cuts = sorted(c for c in set(cuts) if 0.0 < c < top)
    return integrate.quad(f, 0.0, top, points=cuts, limit=500, epsabs=1e-15, epsrel=1e-13)[0]


@pytest.mark.parametrize(("small", "count"), [(1e-2, 149), (1e-3, 149), (1e-3, 297), (1e-12, 297)])
def test_one_weight_beside_many_small_ones_matches_a_quadrature_oracle(small, count):
    # Many moderate weights add up to a shift of Q that a contour sized for one weight does
    # not resolve: sized by the effective number of weights, (Σw)²/Σw², the contour gave
    # P = 1 where it is 8.9e-4 (one unit weight beside 149 of 1e-3 at x = 0.1149). The
    # With the node count that equal weights need (124 for 298 weights) the rounding of the
    # terms, which grow like e^(0.17 N), had left these up to 4e-7 off.
    w = np.r_[1.0, np.full(count, small)]
    mean, sd = w.sum(), np.sqrt(2.0 * (w * w).sum())
    for x in sorted({mean * 0.1, mean * 0.3, 0.1149, mean, mean + 2 * sd, mean + 5 * sd}):
        want = _two_group_cdf(1.0, 1, small, count, x)
        assert abs(quadratic_form_cdf(w, x) - want) < 5e-11, (x, want)
        # The small weights are nearly a constant: Q is about Z² shifted by their sum.
        if small <= 1e-6:
            assert abs(quadratic_form_cdf(w, x) - stats.chi2.cdf(x - count * small, 1)) < 1e-12, x


def test_a_large_rank_three_covariance_is_its_three_eigenvalues():
    # eigvalsh leaves ~397 round-off residues of ~1e-17 for the zero eigenvalues; they are
    # zeros, not 397 more weights, for the probability and for its gradient's value alike.
    from allocator.prob import ball_probability_gradient

    q, _ = np.linalg.qr(np.random.default_rng(0).normal(size=(400, 400)))
    cov = q[:, :3] @ np.diag([1.0, 0.5, 0.2]) @ q[:, :3].T
    cov = 0.5 * (cov + cov.T)
    from allocator.prob.gchisq import unchecked_ball_probability

    for r in (0.3, 1.0, 3.0):
        want = quadratic_form_cdf([1.0, 0.5, 0.2], r * r)
        assert abs(ball_probability(cov, r) - want) < 1e-12
        assert abs(ball_probability_gradient(cov[None], r)[0][0] - want) < 1e-12
        # The unchecked route (the searches' loops) zeroes the same residues: the same bits.
        assert unchecked_ball_probability(cov[None], r)[0] == ball_probability(cov, r)


@pytest.mark.parametrize("k", [3, 11, 301])
def test_empty_batches_give_empty_answers(k):
    from allocator.prob import ball_probability_gradient

    assert quadratic_form_cdf(np.zeros((0, k)), np.zeros(0)).shape == (0,)
    assert ball_probability(np.zeros((0, k, k)), 1.0).shape == (0,)
    value, grad = ball_probability_gradient(np.zeros((0, k, k)), 1.0)
    assert value.shape == (0,) and grad.shape == (0, k, k)


def test_more_than_300_positive_weights_are_refused_with_the_count():
    with pytest.raises(AllocatorError, match=r"quadratic_form_cdf: 301 positive weights; allowed: at most 300"):
        quadratic_form_cdf(np.ones(301), 301.0)
    with pytest.raises(AllocatorError, match=r"402 positive weights \(item 1\); allowed: at most 300"):
        quadratic_form_cdf(np.stack([np.r_[1.0, np.zeros(401)], np.ones(402)]), [1.0, 2.0])
    with pytest.raises(AllocatorError, match=r"ball_probability: 1000 positive eigenvalues; allowed: at most 300"):
        ball_probability(np.eye(1000), 30.0)
    assert quadratic_form_cdf(np.r_[np.ones(300), np.zeros(700)], 300.0) == pytest.approx(
        stats.chi2.cdf(300.0, 300), abs=1e-12)


# ---------------------------------------------------------------- hard cases vs the reference

HARD_WEIGHTS = [
    (1.0, 1.0, 1.0),
    (1.0, 1e-3, 1e-6),
    (1.0, 1.0, 1e-6),
    (1.0, 1e-6, 1e-6),
    (1.0, 0.3, 0.01),
    (1.0, 0.999, 0.998),
    (1.0, 0.5, 0.0),
    (1.0, 1e-6, 0.0),
    (1.0, 1.0, 0.0),
    (1.0, 0.0, 0.0),
    (3e-4, 2e-7, 1e-10),
]
HARD_P = [1e-6, 1e-4, 0.02, 0.5, 0.63, 0.95, 1.0 - 1e-6, 1.0 - 1e-9]


def _argument_for(weights, p: float) -> float:
    # Only picks where to test; the check itself is against the reference.
    top = 50.0 * max(weights)
    return optimize.brentq(lambda x: quadratic_form_cdf(weights, x) - p, 1e-300, top, xtol=1e-300, rtol=1e-15)


def test_hard_cases_against_nested_quadrature():
    refs = []
    for w in HARD_WEIGHTS:
        for p in HARD_P:
            x = _argument_for(w, p)
            ref = reference_cdf(w, x)
            refs.append(ref)
            got = quadratic_form_cdf(w, x)
            assert abs(got - ref) < TOL, (w, p, x, got, ref)
            # the same through a rotated covariance with those eigenvalues
            q = _rotation(np.random.default_rng(int(1e6 * p) % 9973))
            assert abs(ball_probability(q @ np.diag(w) @ q.T, np.sqrt(x)) - ref) < TOL
    # the points really span the required range of probabilities
    assert min(refs) < 2e-6 and max(refs) > 1.0 - 2e-9


def test_random_cases_against_nested_quadrature():
    rng = np.random.default_rng(7)
    for _ in range(60):
        w = 10.0 ** rng.uniform(-6.0, 0.0, 3)
        w[rng.random(3) < 0.15] = 0.0
        w[0] = 10.0 ** rng.uniform(-2, 2)
        x = float(np.sum(w) * 10.0 ** rng.uniform(-4, 1.5))
        assert abs(quadratic_form_cdf(w, x) - reference_cdf(w, x)) < TOL


# ---------------------------------------------------------------- Monte Carlo


def _monte_carlo_count(cov: np.ndarray, radius: float, n: int, seed: int) -> int:
    rng = np.random.default_rng(seed)
    lam, vec = np.linalg.eigh(cov)
    root = vec * np.sqrt(np.maximum(lam, 0.0))
    hits, chunk = 0, 1_000_000
    for start in range(0, n, chunk):
        e = rng.standard_normal((min(chunk, n - start), 3)) @ root.T
        hits += int(np.count_nonzero(np.einsum("ij,ij->i", e, e) <= radius * radius))
    return hits


@pytest.mark.parametrize(
    ("eigs", "radius", "seed"),
    [((4.0, 1.0, 0.25), 2.0, 11), ((1.0, 1e-2, 1e-4), 0.8, 12), ((2.0, 0.7, 0.0), 3.5, 13)],
)
def test_exact_inside_monte_carlo_interval(eigs, radius, seed):
    q = _rotation(np.random.default_rng(seed))
    cov = q @ np.diag(eigs) @ q.T
    n = 10_000_000
    hits = _monte_carlo_count(cov, radius, n, seed)
    lo, hi = wilson_interval(hits, n, confidence=0.999)
    assert lo <= ball_probability(cov, radius) <= hi


# ---------------------------------------------------------------- Anderson monotonicity


@settings(max_examples=150, deadline=None)
@given(
    n=st.integers(1, 8),
    seed=st.integers(0, 2**32 - 1),
    which=st.integers(0, 7),
    factor=st.floats(1.0, 10.0),
    rel_radius=st.floats(0.01, 5.0),
)
def test_probability_does_not_increase_when_a_sigma_grows(n, seed, which, factor, rel_radius):
    rng = np.random.default_rng(seed)
    jac = rng.standard_normal((3, n)) * 10.0 ** rng.uniform(-3, 1, n)
    sigma = 10.0 ** rng.uniform(-3, 0, n)
    cov0 = jac @ np.diag(sigma**2) @ jac.T
    radius = rel_radius * np.sqrt(np.trace(cov0))
    sigma1 = sigma.copy()
    sigma1[which % n] *= factor
    cov1 = jac @ np.diag(sigma1**2) @ jac.T
    assert ball_probability(cov1, radius) <= ball_probability(cov0, radius) + 1e-12


# ---------------------------------------------------------------- batched and single


def test_batched_equals_single_item_by_item():
    rng = np.random.default_rng(3)
    covs = []
    for i in range(60):
        jac = rng.standard_normal((3, 1 + i % 5)) * 10.0 ** rng.uniform(-3, 0, 1 + i % 5)
        covs.append(jac @ jac.T)
    covs.append(np.zeros((3, 3)))
    covs = np.array(covs)
    radii = 10.0 ** rng.uniform(-2, 0.5, len(covs))
    batch = ball_probability(covs, radii)
    single = np.array([ball_probability(c, r) for c, r in zip(covs, radii)])
    assert batch.shape == (len(covs),)
    np.testing.assert_array_equal(batch, single)
    same_r = ball_probability(covs, 0.5)
    np.testing.assert_array_equal(same_r, [ball_probability(c, 0.5) for c in covs])
    # quadratic_form_cdf: batched rows, and one form at many arguments
    w = rng.uniform(0.0, 1.0, (40, 3))
    x = rng.uniform(0.01, 5.0, 40)
    np.testing.assert_array_equal(quadratic_form_cdf(w, x), [quadratic_form_cdf(a, b) for a, b in zip(w, x)])
    np.testing.assert_array_equal(quadratic_form_cdf(w[0], x), [quadratic_form_cdf(w[0], b) for b in x])
    # a batch large enough to be evaluated in several blocks
    big_w = rng.uniform(0.0, 1.0, (5000, 3))
    np.testing.assert_array_equal(quadratic_form_cdf(big_w, 1.0), [quadratic_form_cdf(a, 1.0) for a in big_w])


def test_degenerate_covariance_and_arguments():
    assert ball_probability(np.zeros((3, 3)), 1e-9) == 1.0
    assert quadratic_form_cdf([0.0, 0.0], 0.0) == 1.0
    assert quadratic_form_cdf([1.0, 0.0], 0.0) == 0.0
    assert quadratic_form_cdf([1.0, 2.0], -1.0) == 0.0
    # far tails stay inside [0, 1]
    assert quadratic_form_cdf([1.0, 1.0, 1.0], 1e6) == 1.0
    assert 0.0 <= quadratic_form_cdf([1.0, 1.0, 1.0], 1e-200) < 1e-290
    # a round-off negative eigenvalue is accepted
    cov = np.diag([1.0, 0.5, -1e-17])
    assert abs(ball_probability(cov, 1.0) - ball_probability(np.diag([1.0, 0.5, 0.0]), 1.0)) < 1e-15


def test_gradient_where_the_square_overflows_keeps_its_value() -> None:
    # |1 + u z|² overflows beyond u ≈ 1e154 while |1 + u z| does not: the gradient's value
    # there is the probability itself, not 0 (which made the tangent planes 0/0).
    from allocator.prob.gchisq import ball_probability_gradient

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for s in (1e150, 1e154, 1e160, 1e200):
            cov = np.diag([s, 1.0, 1.0])[None]
            value, grad = ball_probability_gradient(cov, 1.0)
            assert value[0] == pytest.approx(ball_probability(cov[0], 1.0), rel=1e-12)
            assert value[0] > 0 and np.all(np.isfinite(grad)) and grad[0, 1, 1] < 0


def test_huge_scales_are_scale_free_and_silent():
    """P depends on Σ / r² only; at radii where ``_U_MAX · r²`` overflows (r ≳ 1e29) the
    range check must still hold, and quietly."""
    from allocator.prob import ball_probability_gradient

    cov = np.diag([1.0, 0.4, 0.1])
    reference = ball_probability(cov, 1.3)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        for scale in (1e40, 1e80, 1e150):
            assert abs(ball_probability(cov * scale**2, 1.3 * scale) - reference) < 1e-12
            batch = ball_probability(np.stack([cov * scale**2] * 2), 1.3 * scale)  # the batched path
            np.testing.assert_allclose(batch, reference, rtol=0, atol=1e-12)
            value, _ = ball_probability_gradient((cov * scale**2)[None], 1.3 * scale)
            assert abs(float(value[0]) - reference) < 1e-12
        # a covariance far beyond the radius is 0 in the batched path, not a warning
        assert ball_probability(np.stack([np.eye(3) * 1e300, cov]), 1e-10).tolist()[0] == 0.0


@pytest.mark.parametrize(
    ("call", "pattern"),
    [
        (lambda: quadratic_form_cdf([1.0, -0.1], 1.0), "negative"),
        (lambda: quadratic_form_cdf([1.0, np.nan], 1.0), "non-finite"),
        (lambda: quadratic_form_cdf([1.0, 1.0], np.inf), "non-finite"),
        (lambda: quadratic_form_cdf(np.ones((3, 2)), [1.0, 2.0]), "3 weight rows but 2"),
        (lambda: quadratic_form_cdf([], 1.0), "shape"),
        (lambda: ball_probability(np.diag([1.0, 1.0, -0.01]), 1.0), "positive semi-definite"),
        (lambda: ball_probability(np.array([[1.0, 0.5], [0.0, 1.0]]), 1.0), "not symmetric"),
        (lambda: ball_probability(np.eye(3), 0.0), "radius"),
        (lambda: ball_probability(np.eye(3), -1.0), "radius"),
        (lambda: ball_probability(np.eye(3), np.nan), "non-finite"),
        (lambda: ball_probability(np.ones((3, 2)), 1.0), "shape"),
        (lambda: ball_probability(np.full((3, 3), np.inf), 1.0), "non-finite"),
    ],
)
def test_bad_input_raises(call, pattern):
    with pytest.raises(AllocatorError, match=pattern):
        call()


# ---------------------------------------------------------------- Wilson interval


def test_wilson_interval_matches_scipy():
    for k, n in ((0, 10), (3, 10), (521, 827), (827, 827), (1, 1_000_000)):
        for conf in (0.9, 0.95, 0.999):
            ci = stats.binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
            lo, hi = wilson_interval(k, n, conf)
            assert abs(lo - ci.low) < 1e-12 and abs(hi - ci.high) < 1e-12


def test_wilson_interval_coverage():
    rng = np.random.default_rng(2024)
    n, p = 827, 0.63
    hits = rng.binomial(n, p, size=20000)
    lo, hi = wilson_interval(hits, n)
    coverage = np.mean((lo <= p) & (p <= hi))
    assert 0.93 <= coverage <= 0.97


@pytest.mark.parametrize(
    "args", [(5, 4), (-1, 4), (2.5, 4), (1, 0), (1, 4, 1.0), (1, 4, 0.0), (np.nan, 4)]
)
def test_wilson_bad_input_raises(args):
    with pytest.raises(AllocatorError):
        wilson_interval(*args)


@pytest.mark.parametrize("count", [20, 297])
def test_three_dominant_weights_beside_many_tiny_ones_are_a_shifted_chi_square(count):
    # Each form settles on the middle of the first three node counts whose sums agree; the
    # gradient takes the same nodes, so that value and gradient agree, and the gradient is the
    # derivative of the value (central differences in each eigenvalue).
    from allocator.prob import ball_probability_gradient

    small = 1e-9
    w = np.r_[1.0, 0.7, 0.4, np.full(count, small)]
    x = np.array([0.5, 2.0, 4.0, 9.0])
    got = quadratic_form_cdf(np.tile(w, (len(x), 1)), x)
    for xi, gi in zip(x, got):
        assert gi == quadratic_form_cdf(w, xi)  # the same bits alone and in the batch
        # Σ small Z² is small · count to within small · sqrt(2 count): a shift of x, and
        # three weights take the fixed 28 nodes (an independent route).
        assert abs(gi - quadratic_form_cdf(w[:3], xi - count * small)) < 1e-12, xi
    cov = np.diag(w)
    for r in (0.7, 1.5, 3.0):
        value, grad = ball_probability_gradient(cov[None], r)
        assert abs(value[0] - ball_probability(cov, r)) < 1e-12
        for i in (0, 2, 3):
            # Central differences at the large weights; forward ones at a tiny weight, with a
            # step well above it (a step of its size would mostly difference rounding).
            h = 1e-6 * w[i] if w[i] > 1e-3 else 1e-6
            up, down = cov.copy(), cov.copy()
            up[i, i] += h
            down[i, i] -= h if w[i] > 1e-3 else 0.0
            fd = (ball_probability(up, r) - ball_probability(down, r)) / (2 * h if w[i] > 1e-3 else h)
            assert abs(grad[0, i, i] - fd) < 1e-6 * max(1.0, abs(fd)), (r, i)


@pytest.mark.parametrize(("k", "x"), [(200, 169.9720015208877), (300, 265.982270542979),
                                      (300, 293.6104462804699), (150, 133.08722123233457)])
def test_many_equal_weights_keep_their_node_count_where_fewer_nodes_agree_by_chance(k, x):
    # At these x the sums of 40 and 56 nodes, both off by O(1), cross: a ladder that
    # settled on two agreeing counts had given P = 1 for 0.061 (k = 200), and through
    # ball_probability_gradient the unclipped 89.6 with a gradient of trace +9 594.
    from allocator.prob import ball_probability_gradient

    want = stats.chi2.cdf(x, k)
    assert abs(quadratic_form_cdf(np.ones(k), x) - want) < 1e-11
    r = math.sqrt(x)
    assert abs(ball_probability(np.eye(k), r) - want) < 1e-11
    value, grad = ball_probability_gradient(np.eye(k)[None], r)
    assert abs(value[0] - want) < 1e-11
    # ∂P/∂λ_i at equal weights: by symmetry each is the derivative in the common scale s of
    # P(s χ²_k ≤ x) at s = 1, divided by k: −x f_k(x) / k.
    assert np.allclose(np.diag(grad[0]), -x * stats.chi2.pdf(x, k) / k, rtol=1e-7, atol=1e-12)
