"""Certain answers to ``P(‖e‖ ≤ r) ≥ level`` for 3-D Gaussian errors, without the contour integral.

A search asks thousands of times whether a covariance meets a probability level, and most
covariances are far from it. ``P`` depends on the eigenvalues ``λ₁ ≥ λ₂ ≥ λ₃`` only and
falls as any of them grows. Write ``λ₂ = ρ₂ λ₁``, ``λ₃ = ρ₃ λ₁``. At fixed ratios,
``P`` falls with ``λ₁``, so there is one ``L(ρ₂, ρ₃)`` at which it crosses the level.
``L`` falls in each ratio, so on a cell of a grid in ``(ρ₂, ρ₃)``:

- ``λ₁ ≤ L`` at the cell's upper corner proves ``P ≥ level``;
- ``λ₁ ≥ L`` at its lower corner proves ``P < level``.

:class:`BallScreen` tabulates ``L`` on the corners by bisection with the exact CDF
(:mod:`allocator.prob.gchisq`), and keeps a margin on each side for the contour's error
and for the closed-form eigenvalues it reads. Only rows inside a cell's band need the
exact probability. Both certain answers hold with a margin of 1e-9 in ``P``, far above
the 1e-12 error of the exact value. So an answer agrees with comparing the exact value
against the level.
"""

from __future__ import annotations

import math

import numpy as np

from allocator.errors import AllocatorError
from allocator.prob.gchisq import _cdf_checked

__all__ = ["BallScreen", "eigenvalues_3x3"]

# Margin in P on both sides of the level: certain answers hold with it.
_P_MARGIN = 1e-9
# Relative margin on λ₁, and absolute margin on the ratios, for the closed-form
# eigenvalues (their error is at most about √ε relative to λ₁, near a double eigenvalue).
_LAMBDA_MARGIN = 1e-6
_RATIO_MARGIN = 1e-6
# Bisection (in log λ₁) ends with brackets this narrow, relative: far inside _LAMBDA_MARGIN.
_BRACKET = 1e-8
# Factor-100 widenings of the initial bracket [x/100, 100 x] before a crossing counts as absent.
_EXPANSIONS = 8


def eigenvalues_3x3(cov: np.ndarray) -> np.ndarray:
    """Eigenvalues ``(m, 3)``, largest first, of symmetric 3 × 3 matrices ``(m, 3, 3)``, in closed form.

    The trigonometric solution of the characteristic cubic (Smith 1961): a few array
    operations instead of a LAPACK call per matrix. The error is at most about ``√ε ‖A‖``,
    near a double eigenvalue; this is fine for screening, not for the probability itself.
    """
    with np.errstate(invalid="ignore", over="ignore"):  # rows with inf or nan give nan
        return _eigenvalues_3x3(np.asarray(cov, dtype=float))


def _eigenvalues_3x3(a: np.ndarray) -> np.ndarray:
    # Each matrix is scaled by its largest entry first, so that no product below overflows
    # or underflows whatever the units (a zero matrix keeps scale 1).
    scale = np.abs(a).reshape(len(a), -1).max(axis=1, initial=0.0)
    scale = np.where(scale > 0, scale, 1.0)
    a = a / scale[:, None, None]
    a00, a11, a22 = a[:, 0, 0], a[:, 1, 1], a[:, 2, 2]
    a01, a02, a12 = a[:, 0, 1], a[:, 0, 2], a[:, 1, 2]
    q = (a00 + a11 + a22) / 3.0
    off = a01 * a01 + a02 * a02 + a12 * a12
    d0, d1, d2 = a00 - q, a11 - q, a22 - q
    p = np.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * off) / 6.0)
    # det(B) / 2 with B = (A − qI) / p, clipped against rounding (p = 0: three equal ones).
    inv = 1.0 / np.where(p > 0, p, 1.0)
    b0, b1, b2, b01, b02, b12 = d0 * inv, d1 * inv, d2 * inv, a01 * inv, a02 * inv, a12 * inv
    det = b0 * (b1 * b2 - b12 * b12) - b01 * (b01 * b2 - b12 * b02) + b02 * (b01 * b12 - b1 * b02)
    r = np.clip(det / 2.0, -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    top = q + 2.0 * p * np.cos(phi)
    low = q + 2.0 * p * np.cos(phi + 2.0 * math.pi / 3.0)
    mid = 3.0 * q - top - low
    top, mid, low = top * scale, mid * scale, low * scale
    return np.stack([top, mid, low], axis=1)


class BallScreen:
    """Certain pass / fail of ``P(‖e‖ ≤ radius) ≥ level`` for 3 × 3 covariances.

    Parameters
    ----------
    radius
        Ball radius, > 0.
    level
        Probability level, in (0, 1).
    cells
        Grid cells per ratio axis (the table has ``(cells + 1)²`` corners).

    Attributes
    ----------
    pass_at, fail_at : numpy.ndarray
        ``(cells + 1, cells + 1)`` thresholds of ``λ₁ / radius²`` at the grid corners
        ``(ρ₂, ρ₃)``: at most ``pass_at`` passes, at least ``fail_at`` fails (0 and inf
        where a corner decides nothing).

    Raises
    ------
    AllocatorError
        On a radius that is not finite and > 0, a level outside (0, 1), or cells < 1.

    Notes
    -----
    Building the table costs about 35 batched CDF calls over ``(cells + 1)²`` rows
    (about 15 ms for 10 cells), so it pays only when many covariances are screened.
    """

    def __init__(self, radius: float, level: float, cells: int = 10) -> None:
        self.radius, self.level, self.cells = float(radius), float(level), int(cells)
        if not (math.isfinite(self.radius) and self.radius > 0):
            raise AllocatorError(f"BallScreen: radius = {radius!r}; allowed: a finite radius > 0")
        if not 0.0 < self.level < 1.0:
            raise AllocatorError(f"BallScreen: level = {level!r}; allowed: a probability in (0, 1)")
        if self.cells < 1:
            raise AllocatorError(f"BallScreen: cells = {cells!r}; allowed: an integer >= 1")
        # P depends on λ / r² only: the table is in units of r², whatever the radius.
        x = 1.0
        grid = np.linspace(0.0, 1.0, self.cells + 1)
        r2, r3 = np.meshgrid(grid, grid, indexing="ij")
        shape = np.stack([np.ones(r2.size), r2.ravel(), r3.ravel()], axis=1)  # λ / λ₁ per corner

        # Pass thresholds are bisected at level + 2·margin, fail thresholds at level − 2·margin
        # (both in one batch), so that the margin in P holds whatever the CDF's slope.
        rows = np.concatenate([shape, shape])
        goal = np.repeat([self.level + 2.0 * _P_MARGIN, self.level - 2.0 * _P_MARGIN], len(shape))

        def meets(lam1: np.ndarray) -> np.ndarray:
            return _cdf_checked(lam1[:, None] * rows, np.full(len(lam1), x)) >= goal

        # Bracket every crossing (a goal at or beyond 0 or 1 has none: its rows stay
        # unbracketed and are dropped below), then bisect all of them at once.
        lo = np.full(len(rows), x / 100.0)
        hi = np.full(len(rows), x * 100.0)
        for _ in range(_EXPANSIONS):
            low, high = meets(lo), meets(hi)
            if low.all() and not high.any():
                break
            lo, hi = np.where(low, lo, lo / 100.0), np.where(high, hi * 100.0, hi)
        bracketed = meets(lo) & ~meets(hi)
        for _ in range(math.ceil(math.log2(float(np.log(hi / lo).max()) / _BRACKET))):
            mid = np.sqrt(lo * hi)
            ok = meets(mid)
            lo, hi = np.where(ok, mid, lo), np.where(ok, hi, mid)
        lo, hi = np.where(bracketed, lo, 0.0), np.where(bracketed, hi, np.inf)
        half = len(shape)
        pass_at = lo[:half] * (1.0 - _LAMBDA_MARGIN)
        fail_at = hi[half:] * (1.0 + _LAMBDA_MARGIN)
        # A corner whose margin does not verify decides nothing (0 passes no positive λ₁,
        # inf fails none), which keeps the table monotone. (A level within 2e-9 of 0 or 1.)
        usable = np.isfinite(pass_at) & (pass_at > 0), np.isfinite(fail_at)
        p_pass = _cdf_checked(np.where(usable[0], pass_at, 1.0)[:, None] * shape, np.full(half, x))
        p_fail = _cdf_checked(np.where(usable[1], fail_at, 1.0)[:, None] * shape, np.full(half, x))
        pass_at = np.where(usable[0] & (p_pass >= self.level + _P_MARGIN), pass_at, 0.0)
        fail_at = np.where(usable[1] & (p_fail <= self.level - _P_MARGIN), fail_at, np.inf)
        n = self.cells + 1
        self.pass_at = pass_at.reshape(n, n)
        self.fail_at = fail_at.reshape(n, n)

    def decide(self, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Rows ``(m, 3, 3)`` that certainly pass, and that certainly fail, the level.

        Returns
        -------
        passes, fails : numpy.ndarray
            Boolean ``(m,)`` each; a row in neither needs the exact probability.
        """
        return self.decide_eigenvalues(eigenvalues_3x3(cov))

    def decide_eigenvalues(self, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`decide` from the rows' eigenvalues ``(m, 3)``, largest first
        (:func:`eigenvalues_3x3`), for callers that screen them against several levels."""
        # Rows with non-finite eigenvalues are left to the exact path; a zero covariance
        # has P = 1, above every level.
        finite = np.isfinite(lam).all(axis=1)
        top = np.where(finite, lam[:, 0], 0.0)
        live = top > 0
        safe = np.where(live, top, 1.0)
        ratio = np.clip(np.where(finite[:, None], lam[:, 1:], 0.0) / safe[:, None], 0.0, 1.0)
        n = self.cells
        upper = np.minimum(np.floor((ratio + _RATIO_MARGIN) * n).astype(np.int64) + 1, n)
        lower = np.maximum(np.floor((ratio - _RATIO_MARGIN) * n).astype(np.int64), 0)
        with np.errstate(over="ignore", under="ignore"):
            unit = top / self.radius / self.radius
        passes = finite & (~live | (unit * (1.0 + _LAMBDA_MARGIN) <= self.pass_at[upper[:, 0], upper[:, 1]]))
        fails = finite & live & (unit * (1.0 - _LAMBDA_MARGIN) >= self.fail_at[lower[:, 0], lower[:, 1]])
        return passes, fails & ~passes
