"""Binomial confidence intervals for Monte Carlo probability estimates."""

from __future__ import annotations

import math

import numpy as np
from allocator import _lazy_module

special = _lazy_module("scipy.special")

from allocator.errors import AllocatorError
from allocator.prob._checks import finite_array, first_bad, show

__all__ = ["wilson_interval"]


def wilson_interval(
    successes: object, n: object, confidence: float = 0.95
) -> tuple[float, float] | tuple[np.ndarray, np.ndarray]:
    """Wilson score interval for a binomial proportion.

    With ``z = Φ⁻¹((1 + confidence)/2)`` and ``p̂ = successes / n`` the interval is
    ``(p̂ + z²/2n ± z sqrt(p̂(1 − p̂)/n + z²/4n²)) / (1 + z²/n)``. Unlike the normal
    (Wald) interval it stays inside [0, 1] and keeps close to nominal coverage at
    the sample sizes of a few hundred that the paper's procedure uses.

    Parameters
    ----------
    successes
        Number of successes, integer-valued, ``0 ≤ successes ≤ n``; scalar or array.
    n
        Number of trials, integer-valued, ≥ 1; scalar or array broadcastable with
        ``successes``.
    confidence
        Two-sided confidence level, 0 < confidence < 1.

    Returns
    -------
    tuple
        ``(lower, upper)``: floats for scalar inputs, arrays otherwise.

    Raises
    ------
    AllocatorError
        On non-integer or out-of-range counts, or a confidence outside (0, 1).
    """
    func = "wilson_interval"
    k = finite_array("successes", successes, func)
    m = finite_array("n", n, func)
    conf = finite_array("confidence", confidence, func)
    if conf.ndim != 0 or not 0.0 < float(conf) < 1.0:
        raise AllocatorError(f"{func}: confidence = {show(conf) if conf.ndim == 0 else conf.shape}; allowed: a scalar in (0, 1)")
    try:
        k, m = np.broadcast_arrays(k, m)
    except ValueError:
        raise AllocatorError(
            f"{func}: successes shape {k.shape} and n shape {m.shape} do not broadcast; allowed: broadcastable shapes"
        ) from None
    for name, arr in (("successes", k), ("n", m)):
        frac = arr != np.round(arr)
        if frac.any():
            idx = first_bad(frac) if arr.ndim else ()
            raise AllocatorError(f"{func}: {name} = {show(arr[idx])} is not a whole number; allowed: integers")
    bad = (m < 1) | (k < 0) | (k > m)
    if bad.any():
        idx = first_bad(bad) if bad.ndim else ()
        raise AllocatorError(
            f"{func}: successes = {show(k[idx])} with n = {show(m[idx])}; allowed: n >= 1 and 0 <= successes <= n"
        )
    z = math.sqrt(2.0) * float(special.erfinv(float(conf)))
    z2 = z * z
    denom = m + z2
    centre = (k + 0.5 * z2) / denom
    half = z * np.sqrt(k * (m - k) / m + 0.25 * z2) / denom
    lower = np.clip(centre - half, 0.0, 1.0)
    upper = np.clip(centre + half, 0.0, 1.0)
    if lower.ndim == 0:
        return float(lower), float(upper)
    return lower, upper
