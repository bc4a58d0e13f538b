"""Variance bounds for ``P(‖e‖ ≤ r) ≥ p``, both linear in the parameter variances σ².

Sufficient: if ``Σ ⪯ c I`` then, by Anderson's inequality, ``P ≥ P(c χ²_d ≤ r²)``;
``c = r² / F⁻¹_{χ²_d}(p)`` makes the right side p. ``λ_max(Σ) ≤ c`` is the same
condition, an LMI in σ².

Necessary: ``‖e‖ ≤ r`` implies ``|uᵀe| ≤ r`` for every unit u, and ``uᵀe ~ N(0, uᵀΣu)``,
so ``P ≥ p`` forces ``P(|uᵀe| ≤ r) = 2Φ(r / sqrt(uᵀΣu)) − 1 ≥ p``, i.e.
``uᵀΣu ≤ r² / Φ⁻¹((1 + p)/2)²`` — one linear cut in σ² per direction u. A rank-one
Σ along u meets it with equality.
"""

from __future__ import annotations

import math
import numbers
import sys

from allocator import _lazy_module

special = _lazy_module("scipy.special")

from allocator.errors import AllocatorError
from allocator.prob._checks import positive_scalar, probability

__all__ = ["necessary_variance_bound", "sufficient_variance_bound"]


def sufficient_variance_bound(p: float, radius: float, dim: int = 3) -> float:
    """Largest variance c with ``λ_max(Σ) ≤ c ⇒ P(‖e‖ ≤ radius) ≥ p``.

    ``c = radius² / F⁻¹_{χ²_dim}(p)``; equality ``P = p`` holds at ``Σ = c I``.

    Parameters
    ----------
    p
        Target probability, 0 < p < 1.
    radius
        Ball radius, > 0.
    dim
        Dimension d of e (3 for a volumetric error), an integer ≥ 1.

    Returns
    -------
    float
        The bound c, in the square of the radius unit.

    Raises
    ------
    AllocatorError
        If p is not in (0, 1), radius is not > 0, or dim is not an integer ≥ 1.
    """
    func = "sufficient_variance_bound"
    p = probability(p, func)
    r = positive_scalar("radius", radius, func)
    if isinstance(dim, bool) or not isinstance(dim, numbers.Integral) or dim < 1:
        raise AllocatorError(f"{func}: dim = {dim!r}; allowed: an integer >= 1")
    # 1 - p is exact for p >= 1/2, so the upper-tail inverse keeps p close to 1 accurate.
    # F⁻¹_{χ²_d}(p) = 2 P⁻¹(d/2, p), through scipy.special: scipy.stats (the same functions
    # underneath) takes about a second to import, and a target off the shipped hull table
    # would pay it in its first solve.
    half = 0.5 * int(dim)
    q = 2.0 * special.gammaincinv(half, p) if p < 0.5 else 2.0 * special.gammainccinv(half, 1.0 - p)
    return r * r / float(q)


def necessary_variance_bound(p: float, radius: float) -> float:
    """Variance c with ``P(‖e‖ ≤ radius) ≥ p ⇒ uᵀΣu ≤ c`` for every unit vector u.

    ``c = radius² / Φ⁻¹((1 + p)/2)²``; a rank-one ``Σ = c u uᵀ`` gives ``P = p`` exactly.
    It holds in any dimension.

    Parameters
    ----------
    p
        Target probability, 0 < p < 1.
    radius
        Ball radius, > 0.

    Returns
    -------
    float
        The bound c, in the square of the radius unit; ``inf`` (no bound) when it exceeds
        the floating-point range, which ``c ≈ 2 radius² / (π p²)`` does for p below about
        1e-154 at radius 1.

    Raises
    ------
    AllocatorError
        If p is not in (0, 1) or radius is not > 0.
    """
    func = "necessary_variance_bound"
    p = probability(p, func)
    r = positive_scalar("radius", radius, func)
    # Φ⁻¹((1+p)/2) = √2 erfinv(p); the erfc form keeps p near 1 accurate, since 1 - p is exact.
    q = math.sqrt(2.0) * float(special.erfinv(p) if p < 0.5 else special.erfcinv(1.0 - p))
    if q * q >= sys.float_info.min:
        return r * r / (q * q)
    # q² is subnormal (imprecise) or 0 long before the quotient overflows: divide instead.
    return (r / q) * (r / q) if q > 0.0 else math.inf
