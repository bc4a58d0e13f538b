"""Per-component error shapes: normal, uniform, truncated normal — all with the grade's σ.

A component's ``distribution`` key chooses the shape of its parameters' errors; the
standard deviation is always the grade's ``σ = t / 6`` (:mod:`allocator.model.tolerances`),
so the first-order covariance, and with it the exact probability, does not depend on the
shape. Only Monte Carlo sees the shape, which is what makes the comparison of the exact
(Gaussian) P against Monte Carlo show what the Gaussian assumption costs.

* ``normal``: ``N(0, σ²)``.
* ``uniform``: ``U(−√3 σ, √3 σ)`` (σ = t/6, so the support is ±0.29 t, inside the band).
* ``truncated_normal``: a normal density cut at ``±3σ`` (the band ``±t/2``) and
  renormalised, its underlying scale ``s`` chosen so that the standard deviation is
  exactly σ: the cut is at ``±c s`` with ``c = 3 τ(c)``, ``τ(c)`` the standard deviation
  of a unit normal truncated at ``±c`` (:data:`TRUNCATION_C` ≈ 2.955).

Draws are made from one standard-normal stream ``z`` (the Monte Carlo kernel's own) and
mapped through ``Φ`` and the inverse CDF of the shape, parameter by parameter. Correlations
act on ``z`` before the mapping (a Gaussian copula): for normal parameters ``ρ`` is exactly
the correlation of the errors; for the other shapes it is the correlation of the underlying
Gaussians (the errors' own correlation is slightly smaller, e.g. ``(6/π)·asin(ρ/2)`` for two
uniform parameters).
"""

from __future__ import annotations

import math

import numpy as np

from allocator import _lazy_module

# scipy.special is only needed when shapes are drawn; `import allocator` stays light.
special = _lazy_module("scipy.special")

SHAPES = ("normal", "uniform", "truncated_normal")


def _truncated_sd(c: float) -> float:
    """Standard deviation of a unit normal truncated at ``±c``."""
    mass = math.erf(c / math.sqrt(2.0))
    return math.sqrt(1.0 - 2.0 * c * math.exp(-0.5 * c * c) / math.sqrt(2.0 * math.pi) / mass)


def _solve_cut() -> float:
    """Root of ``c − 3 τ(c)`` on [1, 3] by bisection (plain floats: no scipy at import)."""
    low, high = 1.0, 3.0
    for _ in range(200):
        mid = 0.5 * (low + high)
        if mid - 3.0 * _truncated_sd(mid) < 0.0:
            low = mid
        else:
            high = mid
        if high - low <= 1e-15:
            break
    return 0.5 * (low + high)


TRUNCATION_C = _solve_cut()
"""Cut of the truncated normal in units of its underlying scale (``c = 3 τ(c)``)."""


def from_standard_normal(z: np.ndarray, sigma: np.ndarray, shapes: tuple[str, ...]) -> np.ndarray:
    """Map standard-normal draws ``z`` (N, n) to errors of the given σ and shape per column.

    Parameters
    ----------
    z
        Standard-normal draws, one column per parameter (possibly correlated).
    sigma
        ``(n,)`` standard deviations (mm or rad).
    shapes
        One of :data:`SHAPES` per column.

    Returns
    -------
    numpy.ndarray
        ``(N, n)`` errors with mean 0 and standard deviation ``sigma`` per column.
    """
    z = np.asarray(z, dtype=float)
    sigma = np.asarray(sigma, dtype=float)
    out = z * sigma
    kinds = np.array(shapes)
    uni = np.flatnonzero(kinds == "uniform")
    if uni.size:
        # 2Φ(z) − 1 = erf(z/√2) is uniform on (−1, 1), accurate in both tails.
        out[:, uni] = math.sqrt(3.0) * sigma[uni] * special.erf(z[:, uni] / math.sqrt(2.0))
    trunc = np.flatnonzero(kinds == "truncated_normal")
    if trunc.size:
        c = TRUNCATION_C
        half = special.erf(c / math.sqrt(2.0))
        # Inverse CDF of the truncated normal through the symmetric form erf⁻¹(u·erf(c/√2)).
        u = special.erf(z[:, trunc] / math.sqrt(2.0)) * half
        out[:, trunc] = (sigma[trunc] * 3.0 / c) * math.sqrt(2.0) * special.erfinv(u)
    return out
