"""Exact CDF of a positive-weight generalized chi-square, and the Gaussian ball probability.

For ``e ~ N(0, Σ)`` with eigenvalues ``λ_i`` of ``Σ``,
``P(‖e‖ ≤ r) = P(Σ λ_i Z_i² ≤ r²)``: the CDF of ``Q = Σ w_i Z_i²`` with weights
``w_i ≥ 0`` at ``x = r²``.

Method
------
The Laplace transform of ``x ↦ P(Q ≤ x)`` is

    F(s) = s⁻¹ Π_i (1 + 2 w_i s)^(−1/2),

and the CDF is its Bromwich integral. Put ``s = z / x``; the CDF becomes

    P(Q ≤ x) = (1 / 2πi) ∫ e^z Π_i (1 + 2 (w_i / x) z)^(−1/2) dz / z,

which depends on the ratios ``w_i / x`` only. Every singularity of the integrand
(the pole at 0, the branch points at ``z = −x / (2 w_i)``) lies on the closed negative
real axis, wherever the weights are, so the contour can be Talbot's: the
optimised cotangent contour

    z(θ) = N (−0.6122 + 0.5017 θ cot(0.6407 θ) + 0.2645 i θ),   −π < θ < π,

with the N-point midpoint rule in θ. For transforms analytic off the negative
real axis this rule converges like ``3.89^(−N)`` (Weideman, SIAM J. Numer. Anal.
44 (2006) 2342; Trefethen, Weideman & Schmelzer, BIT 46 (2006) 653), i.e. it is
the error of a fixed rational approximation ``r_N(z) ≈ e^z`` on the negative real
axis, independent of where the branch points sit. This is why eigenvalue ratios
of 10⁶, or exact zeros (a factor of 1), cost nothing extra, unlike Ruben's series,
whose length grows like ``w_max / w_min``. The integrand takes conjugate values
at conjugate points, so only the N/2 nodes with θ > 0 are evaluated.

Error budget
------------
* quadrature: ``3.89^(−N)`` times the size of the integrand; N = 28 for k ≤ 10
  weights. For more weights the distribution concentrates, the nearest branch
  point moves to ``z ≈ −k/2`` and N grows like ``6 √k`` (see :func:`_nodes_for`),
  keeping the error under 1e-12 against the χ²_k CDF up to k = 20 and under 1e-11 up
  to k = 300 positive weights (9e-12 at 300, on 120 quantiles from 1e-9 to 1 − 1e-9;
  zeros are factors of exactly 1 and do not count). Beyond that the rounding below
  grows (5e-11 at k = 400, 1e-6 at 550) and the functions refuse the input rather
  than answer wrongly. Where a few weights dominate many small ones, that N is too
  many: the terms grow like ``e^(0.17 N)`` and their rounding (below) reached 4e-7 for
  one unit weight beside 297 of 1e-12 at N = 124, where N = 28 is already exact to
  1e-13. Counting only the dominant weights is no cure either, for many moderate ones
  shift Q more than a contour sized for the few resolves (P = 1 for 8.9e-4). So beyond
  10 weights each form climbs the ladder 28, 40, 56, … from the count its effective
  number of weights ``(Σw)²/Σw²`` needs (all of them for equal weights) up to its
  ``6 √k`` one, and takes the middle of the first three counts in a row whose sums
  agree to within their rounding (see :func:`_settled_nodes`): one or three unit
  weights beside 20–297 weights of 1e-1 to 1e-12 then agree with a quadrature oracle
  to within 2e-9 (that oracle's own error: against the χ² CDF shifted by the small
  weights' mean the differences are near 1e-13), equal weights with the χ²_k CDF as
  before. The searches' 3 × 3 covariances have N = 28 and errors near 1e-15.
* rounding: at most about ``ε_mach Σ_k |c_k| / sin(arg z_k)^(k/2)``, because
  ``|1 + u z| ≥ sin(arg z)`` for ``u ≥ 0``; that is 5e-14 for k = 3.

Both are absolute errors on P and both far under the 1e-9 the allocation needs;
the same absolute accuracy holds next to 1 (P = 1 − 1e-9 is good to ~1e-14). The
result is clipped to [0, 1].
"""

from __future__ import annotations

import functools
import math
from typing import Callable

import numpy as np

from allocator.errors import AllocatorError
from allocator.prob._checks import finite_array, first_bad, index_text, show, where

__all__ = ["ball_probability", "ball_probability_gradient", "quadratic_form_cdf"]

# Weideman's optimised cotangent-contour parameters (σ, μ, α, ν).
_SIGMA, _MU, _ALPHA, _NU = 0.6122, 0.5017, 0.6407, 0.2645

# Entries of the (rows, k, nodes) work arrays per block in batched evaluation: about
# 1000 rows of a k = 3 form, which keeps them in cache (measured fastest) and bounds
# memory for very large batches or many weights.
_BLOCK_ENTRIES = 1 << 15

# Above this 2 w_max / x the probability is below erf(1e-125) ≈ 1.1e-125; it is
# returned as 0 so that 2 w / x cannot overflow.
_U_MAX = 1e250

RADIUS_MIN = 1e-150
"""Smallest radius accepted: below it r² is subnormal or 0, and 2 / r² overflows (a radius
of 1e-200 had ended in a ZeroDivisionError in the gradient, 1e-160 in NaN)."""

# Positive weights (eigenvalues) a form may have: the error bound is measured to here.
_K_MAX = 300

# Below this x, 2 / x overflows (the smallest normal float times 2 / max).
_X_TINY = 2.0 / np.finfo(float).max

# Relative size of the negative eigenvalues and asymmetry that round-off can explain.
_PSD_RTOL = 1e-10
_SYM_RTOL = 1e-9


def _nodes_for(counts: np.ndarray) -> np.ndarray:
    """Contour points N per form, from its number of positive weights k⁺ (``counts``).

    N = 28 keeps the quadrature error near 1e-15 for k⁺ ≤ 10. More equal weights
    concentrate Q around its mean, putting a branch point of order k/2 at z ≈ −k/2,
    close to the left end of the contour (Re z ≈ −1.36 N); N ≈ 20 + 6 √k⁺ (even) keeps it
    well inside, measured against the χ²_k CDF up to k = 300. Zeros are factors of 1 and
    do not count: counting them would stretch the contour, whose right end ``e^(0.17 N)``
    must then cancel (three unit weights beside 997 zeros had come out 0.19 off; beside 47
    zeros in a batch with a row of 50 weights, 3e-11).
    """
    n = np.ceil(20.0 + 6.0 * np.sqrt(counts)).astype(np.int64)
    return np.where(counts <= 10, 28, n + n % 2)


# Node counts tried, from the fewest up, for rows of more than 10 positive weights (see
# _settled_nodes); every row ends at its _nodes_for count at the latest.
_LADDER = (28, 40, 56, 80, 112, 160, 224)
# Two node counts agree when their sums differ by at most this many times the rounding
# scale ε k⁺ Σ |terms| of the larger: each term is a product of k⁺ factors, each rounded.
# (One unit weight beside 297 of 1e-12, x = 8.07: the sums of 56, 80 and 112 nodes are
# 2e-11, 5e-11 and 1e-7 off, 0.3-0.6 of that scale.)
_AGREE = 10.0


def _effective_node_count(u: np.ndarray) -> np.ndarray:
    """:func:`_nodes_for` the effective number of weights ``(Σu)² / Σu²`` per row.

    Q's relative spread is ``sqrt(2 / k_eff)``; k equal weights have ``k_eff = k`` and so
    keep their node count. No row starts its ladder below it: for many equal weights the
    sums of fewer nodes are off by O(1) and vary with x, so that two of them can agree by
    chance (k = 200 at x = 169.972 had settled at N = 40 on P = 1 against 0.061)."""
    total = u.sum(axis=1)
    squares = (u * u).sum(axis=1)
    return _nodes_for(np.divide(total * total, squares, out=np.zeros_like(total), where=squares > 0))


def _settled_nodes(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row of u (m, k > 10): the contour sum and the node count it was taken with.

    The node count that keeps equal weights accurate (:func:`_nodes_for`, up to ~124 for
    k = 300) is far too many where a few weights dominate many small ones: the terms grow
    like ``e^(0.17 N)`` and their rounding (4e-7 at N = 124 for one unit weight beside 297
    of 1e-12) swamps a quadrature error that fewer nodes already make negligible. So the
    node counts of _LADDER from the row's :func:`_effective_node_count` up are tried in
    turn, its own :func:`_nodes_for` last, and a row settles on the first count whose sum
    agrees with those of the counts below and above it, each pair to within _AGREE times
    the larger count's rounding scale ``ε k⁺ Σ |terms|``: the quadrature error, which falls like
    ``3.89^(−N)``, is then below that level, and two sums that are both wrong would have
    to cross twice at the same x. A row that never settles keeps the sum of its
    :func:`_nodes_for`. Each row is decided on its own values, so it gives the same bits
    alone or in any batch.
    """
    m = u.shape[0]
    positive = np.count_nonzero(u, axis=1)
    top = _nodes_for(positive)
    floor = np.minimum(_effective_node_count(u), top)
    value, nodes = np.empty(m), top.copy()
    settled = np.zeros(m, dtype=bool)
    eps = np.finfo(float).eps
    # Per row: the sum of the last count tried, that count, and whether it agreed with the one before.
    last, agreed = np.full(m, np.nan), np.zeros(m, dtype=bool)
    last_level = np.zeros(m, dtype=np.int64)

    def step(rows: np.ndarray, level: np.ndarray | int) -> None:
        levels = np.broadcast_to(np.asarray(level), rows.shape)
        for lv in np.unique(levels):
            part = rows[levels == lv]
            current, scale = _contour_terms_at(u[part], int(lv))
            agree = np.abs(current - last[part]) <= _AGREE * eps * positive[part] * scale  # NaN: False
            done = agree & agreed[part]  # three counts in a row agree: the middle one
            value[part[done]], nodes[part[done]] = last[part[done]], last_level[part[done]]
            settled[part[done]] = True
            last[part], agreed[part], last_level[part] = current, agree, lv

    for level in _LADDER:
        rows = np.flatnonzero(~settled & (floor <= level) & (top > level))
        if len(rows):
            step(rows, level)
    # Each unsettled row's own count: the last chance for its ladder to settle, and else
    # its value (that count's sum, as for equal weights).
    rest = np.flatnonzero(~settled)
    if len(rest):
        step(rest, top[rest])
        plain = rest[~settled[rest]]
        value[plain], nodes[plain] = last[plain], top[plain]
    return value, nodes


def _by_node_count(u: np.ndarray, evaluate: Callable[[np.ndarray, int], object], n: np.ndarray) -> object:
    """``evaluate(rows, N)`` over the rows of u grouped by their node counts ``n``, so that a
    row gives the same bits alone or in any batch; results are arrays (or tuples of arrays)
    whose first axis is the row."""
    levels = np.unique(n)
    if len(levels) == 1:
        return evaluate(u, int(levels[0]))
    parts = {int(v): evaluate(u[n == v], int(v)) for v in levels}
    first = next(iter(parts.values()))
    if isinstance(first, tuple):
        outs = tuple(np.empty((u.shape[0],) + f.shape[1:]) for f in first)
        for v, part in parts.items():
            for out, piece in zip(outs, part):
                out[n == v] = piece
        return outs
    out = np.empty((u.shape[0],) + first.shape[1:])
    for v, part in parts.items():
        out[n == v] = part
    return out


def _check_count(w: np.ndarray, func: str, what: str) -> None:
    """Refuse forms with more positive weights than the error bound is measured for."""
    if w.shape[-1] <= _K_MAX or w.size == 0:
        return
    counts = np.count_nonzero(np.atleast_2d(w) > 0.0, axis=-1)
    i = int(np.argmax(counts))
    if counts[i] > _K_MAX:
        at = f" (item {i})" if w.ndim > 1 and w.shape[0] > 1 else ""
        raise AllocatorError(
            f"{func}: {counts[i]} positive {what}{at}; allowed: at most {_K_MAX}, the most for which "
            f"the contour sum's error is measured below 1e-11"
        )


@functools.lru_cache(maxsize=16)
def _talbot_nodes(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Upper-half nodes and weights, as real arrays (Re z, Im z, Re c, Im c).

    P ≈ Re Σ_k c_k Π_i (1 + u_i z_k)^(−1/2) over the nodes with θ > 0.
    """
    theta = -np.pi + (np.arange(n) + 0.5) * (2.0 * np.pi / n)
    theta = theta[theta > 0.0]
    cot = 1.0 / np.tan(_ALPHA * theta)
    z = n * (-_SIGMA + _MU * theta * cot + 1j * _NU * theta)
    dz = n * (_MU * cot - _MU * _ALPHA * theta / np.sin(_ALPHA * theta) ** 2 + 1j * _NU)
    # 1/(2πi) · (2π/n) · e^z z'/z, doubled for the conjugate lower half.
    c = (2.0 / n) * np.exp(z) * dz / (1j * z)
    parts = tuple(np.ascontiguousarray(v) for v in (z.real, z.imag, c.real, c.imag))
    for v in parts:
        v.setflags(write=False)
    return parts  # type: ignore[return-value]


def _beyond_range(w_max: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Whether ``u = 2 w_max / x`` exceeds _U_MAX (x ≥ 0), compared as ``2 w_max > _U_MAX x``.

    ``_U_MAX x`` overflows to inf for x beyond ~1e58 (radii beyond ~1e29), where no finite
    weight exceeds it; that is the intended answer, so the overflow is not warned about.
    (With ``2 w_max`` overflowing as well, weights near 1.8e308, inf > inf is False and the
    row goes to the contour sum, whose value at such u is still right, ~1e-126.)"""
    with np.errstate(over="ignore"):
        return 2.0 * w_max > _U_MAX * x


def _contour_sum(u: np.ndarray) -> np.ndarray:
    """Unclipped contour sum for rows of u = 2 w / x, shape (m, k), finite, ≥ 0, ≤ _U_MAX."""
    if u.shape[1] <= 10 or u.shape[0] == 0:
        return _contour_sum_at(u, 28)
    return _settled_nodes(u)[0]


def _contour_sum_at(u: np.ndarray, nodes: int) -> np.ndarray:
    """:func:`_contour_sum` with ``nodes`` contour points."""
    return _terms_at(u, nodes).sum(axis=1)


def _contour_terms_at(u: np.ndarray, nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """The contour sum with ``nodes`` points and the sum of its terms' magnitudes (the scale
    of its rounding error), per row."""
    terms = _terms_at(u, nodes)
    return terms.sum(axis=1), np.abs(terms).sum(axis=1)


def _terms_at(u: np.ndarray, nodes: int) -> np.ndarray:
    """The terms ``(m, nodes / 2)`` of the contour sum with ``nodes`` points."""
    zr, zi, cr, ci = _talbot_nodes(nodes)
    rows = max(1, _BLOCK_ENTRIES // (u.shape[1] * zr.shape[0]))
    if u.shape[0] > rows:
        return np.concatenate([_terms_at(u[i : i + rows], nodes) for i in range(0, u.shape[0], rows)])
    # Real arithmetic on 1 + u z = a + i b. The product of the principal roots
    # Π (1 + u_i z)^(−1/2) is Π |1 + u_i z|^(−1/2) · exp(−(i/2) Σ arg(1 + u_i z)); summing
    # the arguments (each in [0, π) for Im z > 0), not taking one root of the product,
    # keeps every factor on its own principal branch.
    uu = u[:, :, None]
    a = 1.0 + uu * zr
    b = uu * zi
    # Each factor |1 + u z|^(−1/2) is bounded (|1 + u z| ≥ sin arg z) and hypot cannot
    # overflow, so the product can only underflow, towards the right limit, for tiny P.
    modulus = (1.0 / np.sqrt(np.hypot(a, b))).prod(axis=1)
    half_arg = 0.5 * np.arctan2(b, a).sum(axis=1)
    # Elementwise products and row sums, not a matrix product, so that a row gives the
    # same bits whether it is evaluated alone or inside a batch.
    return modulus * (cr * np.cos(half_arg) + ci * np.sin(half_arg))


def _cdf_one(w: np.ndarray, x: float) -> float:
    """CDF of one form, valid weights (k,) ≥ 0 and finite x: the single-evaluation fast path."""
    w_max = float(w.max())
    if w_max == 0.0:
        return 1.0 if x >= 0.0 else 0.0
    if x <= 0.0 or 2.0 * w_max > _U_MAX * x:
        return 0.0
    value = float(_contour_sum(_scaled(w[None, :], np.array([x])))[0])
    return min(max(value, 0.0), 1.0)


def _scaled(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """``u = 2 w / x`` per row: as ``(2 / x) w``, except where ``2 / x`` overflows (a
    subnormal x), there ``(2 w) / x`` (``quadratic_form_cdf([1e-320], 1e-310)`` had been 0)."""
    tiny = x < _X_TINY
    if not tiny.any():
        return (2.0 / x)[:, None] * w
    with np.errstate(over="ignore"):  # the overflowing rows are done again below
        u = (2.0 / x)[:, None] * w
    u[tiny] = (2.0 * w[tiny]) / x[tiny, None]
    return u


def _cdf_checked(w: np.ndarray, x: np.ndarray) -> np.ndarray:
    """CDF for valid weights (m, k) ≥ 0 and arguments x (m,), all finite."""
    w_max = w.max(axis=1)
    degenerate = w_max == 0.0
    # Q = 0 almost surely: P(Q ≤ x) = 1 for x ≥ 0.
    out = np.where(degenerate & (x >= 0.0), 1.0, 0.0)
    live = ~degenerate & (x > 0.0) & ~_beyond_range(w_max, x)
    if live.all():
        return np.clip(_contour_sum(_scaled(w, x)), 0.0, 1.0)
    if live.any():
        out[live] = np.clip(_contour_sum(_scaled(w[live], x[live])), 0.0, 1.0)
    return out


def quadratic_form_cdf(weights: object, x: object) -> float | np.ndarray:
    """CDF of a positive-weight generalized chi-square, ``P(Σ_i w_i Z_i² ≤ x)``.

    The ``Z_i`` are independent standard normals. Absolute error below 1e-12 for
    any weights up to 10 positive ones and below 1e-12 up to 20 equal ones (ratios of
    10⁶ and exact zeros included), below 1e-11 for up to 300 equal weights, and within
    2e-9 of a quadrature oracle (the oracle's own error) where a few weights dominate
    up to 300 small ones; see the module notes for the method and its error budget.

    Parameters
    ----------
    weights
        Non-negative weights, shape ``(k,)`` for one form or ``(m, k)`` for a batch
        of m forms, ``k ≥ 1``.
    x
        Argument, a scalar or shape ``(m,)``. With ``(k,)`` weights and ``(m,)``
        arguments the one form is evaluated at every argument.

    Returns
    -------
    float or numpy.ndarray
        A float for ``(k,)`` weights and a scalar ``x``, otherwise shape ``(m,)``.

    Raises
    ------
    AllocatorError
        On negative or non-finite weights, non-finite ``x``, shapes that do not
        match, or more than 300 positive weights in a form (the error bound above is
        measured to there).
    """
    func = "quadratic_form_cdf"
    w = finite_array("weights", weights, func)
    xs = finite_array("x", x, func)
    if w.ndim not in (1, 2) or w.shape[-1] == 0:
        raise AllocatorError(f"{func}: weights have shape {w.shape}; allowed: (k,) or (m, k) with k >= 1")
    if xs.ndim > 1:
        raise AllocatorError(f"{func}: x has shape {xs.shape}; allowed: a scalar or (m,)")
    negative = w < 0.0
    if negative.any():
        idx = first_bad(negative)
        raise AllocatorError(f"{func}: weight {show(w[idx])} at index {index_text(idx)} is negative; allowed: weights >= 0")
    _check_count(w, func, "weights")
    scalar = w.ndim == 1 and xs.ndim == 0
    if w.ndim == 2 and xs.ndim == 1 and xs.shape[0] != w.shape[0]:
        raise AllocatorError(
            f"{func}: {w.shape[0]} weight rows but {xs.shape[0]} arguments x; allowed: equal counts or a scalar x"
        )
    if scalar:
        return _cdf_one(w, float(xs))
    w2 = np.atleast_2d(w)
    m = w.shape[0] if w.ndim == 2 else xs.shape[0]
    w2 = np.broadcast_to(w2, (m, w2.shape[1]))
    x1 = np.broadcast_to(xs, (m,))
    return _cdf_checked(w2, x1)


def _contour_sum_gradient(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Contour sum and its derivative in every ``u_i``, rows of u (m, k) as in :func:`_contour_sum`.

    ``∂/∂u_i Π_j (1 + u_j z)^(−1/2) = −(z / 2) (1 + u_i z)⁻¹ Π_j (1 + u_j z)^(−1/2)``: the
    derivative is the Bromwich integral of another transform analytic off the negative real
    axis, so the same contour and nodes give it with the same kind of error.
    """
    if u.shape[1] <= 10 or u.shape[0] == 0:
        return _contour_sum_gradient_at(u, 28)
    # At the node counts the values settle at (_settled_nodes), so that value and gradient
    # come from the same rule.
    return _by_node_count(u, _contour_sum_gradient_at, _settled_nodes(u)[1])  # type: ignore[return-value]


def _contour_sum_gradient_at(u: np.ndarray, nodes: int) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_contour_sum_gradient` with ``nodes`` contour points."""
    zr, zi, cr, ci = _talbot_nodes(nodes)
    uu = u[:, :, None]
    a = 1.0 + uu * zr
    b = uu * zi
    with np.errstate(over="ignore"):
        den = a * a + b * b
    # |1 + u z|² overflows beyond u ≈ 1e154: there |1 + u z| itself (hypot) still is a float.
    wide = ~np.isfinite(den)
    if wide.any():
        r = np.hypot(a, b)
        safe = np.where(wide, 1.0, den)
        modulus = np.where(wide, 1.0 / np.sqrt(r), 1.0 / np.sqrt(np.sqrt(safe))).prod(axis=1)
        qr = np.where(wide, (zr * (a / r) + zi * (b / r)) / r, (zr * a + zi * b) / safe)
        qi = np.where(wide, (zi * (a / r) - zr * (b / r)) / r, (zi * a - zr * b) / safe)
    else:
        modulus = (1.0 / np.sqrt(np.sqrt(den))).prod(axis=1)
        qr = (zr * a + zi * b) / den
        qi = (zi * a - zr * b) / den
    half_arg = 0.5 * np.arctan2(b, a).sum(axis=1)
    cos, sin = np.cos(half_arg), np.sin(half_arg)
    # h = c · exp(−i Σ arg / 2); value = Re(h) · modulus, derivative = −½ Re(h q_i) · modulus
    # with q_i = z / (1 + u_i z).
    hr = cr * cos + ci * sin
    hi = ci * cos - cr * sin
    value = (modulus * hr).sum(axis=1)
    grad = -0.5 * (modulus[:, None, :] * (hr[:, None, :] * qr - hi[:, None, :] * qi)).sum(axis=2)
    return value, grad


def ball_probability_gradient(cov: object, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """``P(‖e‖ ≤ radius)`` and its gradient ``∂P/∂Σ`` for a stack of covariances.

    ``P`` depends on ``Σ`` through its eigenvalues only and is symmetric in them, so its
    gradient is ``V diag(∂P/∂λ) Vᵀ`` in the eigenbasis ``V`` of ``Σ`` (Lewis 1996, for
    spectral functions), with ``∂P/∂λ`` from the derivative of the contour integral of
    :func:`quadratic_form_cdf`. The gradient is negative semi-definite (Anderson).

    Parameters
    ----------
    cov
        Covariances, shape ``(m, d, d)``, symmetric positive semi-definite.
    radius
        Ball radius, > 0.

    Returns
    -------
    probability : numpy.ndarray
        ``(m,)``, unclipped (within about 1e-12 of ``[0, 1]``).
    gradient : numpy.ndarray
        ``(m, d, d)``, symmetric.

    Raises
    ------
    AllocatorError
        As :func:`ball_probability`.
    """
    func = "ball_probability_gradient"
    s = finite_array("cov", cov, func)
    if s.ndim != 3 or s.shape[-1] != s.shape[-2] or s.shape[-1] == 0:
        raise AllocatorError(f"{func}: cov has shape {s.shape}; allowed: (m, d, d) with d >= 1")
    r = float(_radii(float(radius), s.shape[0], func))
    _eigenvalues_stack(s, func)  # the same checks as ball_probability
    return _gradient_of(s, r, func)


def _gradient_of(s: np.ndarray, r: float, func: str) -> tuple[np.ndarray, np.ndarray]:
    lam, vec = np.linalg.eigh(s)
    lam = _round_off_zeroed(lam)  # as ball_probability: residues of zero are not weights
    x = r * r
    if np.any(_beyond_range(lam.max(axis=1, initial=0.0), x)):
        raise AllocatorError(f"{func}: an eigenvalue exceeds {_U_MAX:g} x radius^2 / 2; allowed: smaller covariances")
    value, grad_u = _contour_sum_gradient((2.0 / x) * lam)
    d_lam = (2.0 / x) * grad_u
    return value, np.einsum("mik,mk,mjk->mij", vec, d_lam, vec)


def unchecked_ball_probability(cov: np.ndarray, radius: float) -> np.ndarray:
    """:func:`ball_probability` of a float stack ``(m, d, d)`` and a float radius > 0, without the input checks.

    For covariances the caller has built as sums ``J D Jᵀ`` with ``D ≥ 0`` (finite,
    symmetric and positive semi-definite by construction), in loops where the checks
    cost more than the contour sum. Round-off eigenvalues are zeroed as there.
    """
    lam = _round_off_zeroed(np.linalg.eigvalsh(cov))
    return _cdf_checked(lam, np.full(lam.shape[0], radius * radius))


def unchecked_ball_probability_gradient(cov: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`ball_probability_gradient` without the input checks, for covariances as in
    :func:`unchecked_ball_probability` (one eigendecomposition instead of two)."""
    return _gradient_of(cov, float(radius), "ball_probability_gradient")


def _radii(radius: object, m: int | None, func: str) -> np.ndarray:
    """Radii as an array broadcastable against m items (m None: a single covariance)."""
    if isinstance(radius, float) and RADIUS_MIN <= radius < math.inf:
        # The common call, checked without array round trips.
        return np.asarray(radius)
    r = finite_array("radius", radius, func)
    if r.ndim > 1 or (r.ndim == 1 and m is not None and r.shape[0] != m):
        raise AllocatorError(f"{func}: radius has shape {r.shape}; allowed: a scalar or ({m},)")
    small = r < RADIUS_MIN
    if small.any():
        idx = first_bad(small) if r.ndim else None
        value = r[idx] if r.ndim else r
        raise AllocatorError(f"{func}: radius = {show(value)}{where(idx)}; allowed: radius >= {RADIUS_MIN:g} "
                             "(its square must be a normal floating-point number)")
    return r


def ball_probability(cov: object, radius: object) -> float | np.ndarray:
    """Probability that a zero-mean Gaussian vector lies in a ball, ``P(‖e‖ ≤ radius)``.

    With ``e ~ N(0, cov)`` and ``λ_i`` the eigenvalues of ``cov`` this is
    :func:`quadratic_form_cdf` with weights ``λ_i`` at ``radius²``. A batch is one
    ``eigvalsh`` call on the stack and one vectorised contour sum.

    Parameters
    ----------
    cov
        Covariance, shape ``(d, d)`` or a stack ``(m, d, d)``; symmetric positive
        semi-definite (negative eigenvalues down to ``-1e-10`` times the largest
        are taken as round-off and set to zero; singular covariances are fine).
    radius
        Ball radius, > 0, a scalar or shape ``(m,)`` (one per covariance, or several
        radii for a single covariance). Same length unit as ``sqrt(cov)``.

    Returns
    -------
    float or numpy.ndarray
        A float for one covariance and a scalar radius, otherwise shape ``(m,)``.

    Raises
    ------
    AllocatorError
        On non-finite entries, a non-square or asymmetric matrix, a negative
        eigenvalue beyond round-off, more than 300 positive eigenvalues (for ``d > 10``,
        those within ``d ε λ_max`` of zero count as zero), or a radius below :data:`RADIUS_MIN`.
    """
    func = "ball_probability"
    s = finite_array("cov", cov, func)
    if s.ndim not in (2, 3) or s.shape[-1] != s.shape[-2] or s.shape[-1] == 0:
        raise AllocatorError(f"{func}: cov has shape {s.shape}; allowed: (d, d) or (m, d, d) with d >= 1")
    if s.ndim == 2:
        r = _radii(radius, None, func)
        lam = _eigenvalues_one(s, func)
        if r.ndim == 0:
            r2 = float(r)
            return _cdf_one(lam, r2 * r2)
        return _cdf_checked(np.broadcast_to(lam, (r.shape[0], lam.shape[0])), r * r)
    r = _radii(radius, s.shape[0], func)
    lam = _eigenvalues_stack(s, func)
    return _cdf_checked(lam, np.broadcast_to(r * r, (lam.shape[0],)))


def _asymmetry_error(func: str, item: int | None, asym: float, scale: float) -> AllocatorError:
    return AllocatorError(
        f"{func}: cov{where(item)} is not symmetric: max |C - C^T| = {show(asym)} against max |C| = "
        f"{show(scale)}; allowed: asymmetry <= {_SYM_RTOL:g} x max |C|"
    )


def _indefinite_error(func: str, item: int | None, low: float, top: float) -> AllocatorError:
    return AllocatorError(
        f"{func}: cov{where(item)} is not positive semi-definite: eigenvalue {show(low)} with largest "
        f"|eigenvalue| {show(top)}; allowed: eigenvalues >= -{_PSD_RTOL:g} x largest"
    )


def _eigenvalues_one(s: np.ndarray, func: str) -> np.ndarray:
    """Eigenvalues (d,) of one finite covariance, checked and with round-off negatives zeroed."""
    scale = float(np.abs(s).max())
    asym = float(np.abs(s - s.T).max())
    if asym > _SYM_RTOL * scale:
        raise _asymmetry_error(func, None, asym, scale)
    # eigvalsh reads one triangle only, so the round-off asymmetry allowed above is ignored.
    lam = np.linalg.eigvalsh(s)
    low = float(lam[0])
    top = max(-low, float(lam[-1]))
    if low < -_PSD_RTOL * top:
        raise _indefinite_error(func, None, low, top)
    return _counted(_round_off_zeroed(lam[None, :]), func)[0]


def _eigenvalues_stack(s: np.ndarray, func: str) -> np.ndarray:
    """Eigenvalues (m, d) of a finite stack of covariances, checked as in :func:`_eigenvalues_one`."""
    scale = np.abs(s).max(axis=(1, 2), initial=0.0)
    asym = np.abs(s - np.swapaxes(s, 1, 2)).max(axis=(1, 2), initial=0.0)
    bad = asym > _SYM_RTOL * scale
    if bad.any():
        i = int(np.argmax(bad))
        raise _asymmetry_error(func, i, float(asym[i]), float(scale[i]))
    lam = np.linalg.eigvalsh(s)
    top = np.maximum(-lam[:, 0], lam[:, -1])
    bad = lam[:, 0] < -_PSD_RTOL * top
    if bad.any():
        i = int(np.argmax(bad))
        raise _indefinite_error(func, i, float(lam[i, 0]), float(top[i]))
    return _counted(_round_off_zeroed(lam), func)


def _round_off_zeroed(lam: np.ndarray) -> np.ndarray:
    """Eigenvalues (m, d) with round-off negatives set to zero and, for d > 10, the positive
    ones within eigvalsh's round-off of zero (``d ε λ_max``) as well: a rank-3 covariance of
    size 400 has ~397 residues near 1e-17, which would count as weights and stretch the
    contour (see :func:`_nodes_for`). Up to d = 10 the node count is fixed and the
    values are the same bits as before."""
    lam = np.maximum(lam, 0.0)
    d = lam.shape[-1]
    if d <= 10:
        return lam
    floor = d * np.finfo(float).eps * lam.max(axis=-1, keepdims=True)
    return np.where(lam <= floor, 0.0, lam)


def _counted(lam: np.ndarray, func: str) -> np.ndarray:
    _check_count(lam, func, "eigenvalues")
    return lam
