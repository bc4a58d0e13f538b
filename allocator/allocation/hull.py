"""Linear necessary conditions for ``P(‖e‖ ≤ r) ≥ p`` from the convex hull in eigenvalue space.

The ball probability depends on ``Σ`` only through its eigenvalues ``λ`` and is
non-increasing in each of them (Anderson's inequality), so the feasible set
``F = {λ ≥ 0 : P(λ) ≥ p}`` is a symmetric down-set. It is not convex (the midpoint of
two rank-one boundary points fails), but every linear function has a valid upper bound
on it: for weights ``w₁ ≥ w₂ ≥ w₃ ≥ 0`` and any ``Σ`` with ``P ≥ p``, von Neumann's
trace inequality gives

    tr(W Σ) ≤ Σ_k w_k λ_k(Σ) ≤ h(w) = max_{λ ∈ F} w·λ,      W = V diag(w) Vᵀ,

for every orthonormal ``V``. ``w = (1, 0, 0)`` is the one-direction cut ``uᵀΣu ≤ c_nec``;
``w = (1, 1, 1)`` bounds the trace, which is far stronger where ``Σ`` has more than one
large eigenvalue. ``tr(W Σ)`` is linear in the grade one-hot vector, so these are cuts
for the MILP master.

``h`` is bounded from above with a certificate, not estimated: the simplex of
directions ``d = λ / Σλ`` is split into small triangles; for a triangle with
componentwise minimum ``d⁻`` and maximum ``d⁺`` of its corners, any feasible
``λ = s d`` in it has ``s d⁻ ≤ λ`` feasible, so ``s < s*(d⁻)`` (the scale at which
``d⁻`` leaves ``F``, bracketed by bisection from its infeasible side) and
``λ ≤ s*(d⁻) d⁺``. The corner points ``μ = s*(d⁻) d⁺`` therefore dominate ``F`` and
``h(w) ≤ max_μ w·μ``. The only inexactness left is the probability itself
(absolute error below 1e-12).

The feasible set shrinks as the target rises, so a bound at a lower target holds at a
higher one (a little looser). The searches take the bound at the target rounded down to
a multiple of 1e-3; those from 0.010 to 0.999 are shipped in ``data/hull_bounds.csv``
(written by ``experiments/hull_table.py``), so that a solve does not spend 0.05–0.15 s
on its table.
"""

from __future__ import annotations

import functools
import math
from importlib import resources

import numpy as np

from allocator.prob import necessary_variance_bound, quadratic_form_cdf, sufficient_variance_bound

__all__ = ["WEIGHTS", "GRID", "grid_target", "grid_weight_bounds", "weight_bounds"]

WEIGHTS = np.array([(1.0, 0.0, 0.0), (1.0, 0.5, 0.0), (1.0, 1.0, 0.0), (1.0, 0.5, 0.5), (1.0, 1.0, 0.5),
                    (1.0, 1.0, 1.0)])
"""Sorted weight vectors ``(1, a, b)``, ``1 ≥ a ≥ b ≥ 0``, whose bounds are tabulated.

Few on purpose: a finer set (15 weights) made each table up to several times slower (one
table per target), and beyond the trace cut hull cuts are rarely separated on the
benchmark instances: their candidates fail inside the hull."""

# First split of the simplex, refinement levels and the relative accuracy they aim at:
# a cell is split while, for some weight, its bound exceeds the best feasible value by more.
_EDGE = 24
_LEVELS = 3
_TOLERANCE = 5e-3
_BISECTIONS = 16
# At most this many cells are split per level (those with the largest excess): the
# time per target stays below ~0.2 s; the bound stays certified, only less tight.
_MOST_SPLIT = 50


def _initial_cells(n: int) -> np.ndarray:
    """``(K, 3, 3)`` corner directions of the small triangles that can meet d1 ≥ d2 ≥ d3."""
    cells = []
    for i in range(n):
        for j in range(n - i):
            k = n - i - j
            tris = [[(i, j, k), (i + 1, j, k - 1), (i, j + 1, k - 1)]]
            if k >= 2:
                tris.append([(i + 1, j, k - 1), (i, j + 1, k - 1), (i + 1, j + 1, k - 2)])
            for tri in tris:
                pts = np.array(tri, dtype=float) / n
                # A triangle cut by d1 = d2 or d2 = d3 has a corner on each side; the
                # tolerance of a cell width also keeps those near the corner (1/3, 1/3, 1/3).
                if np.any((pts[:, 0] >= pts[:, 1] - 2.0 / n) & (pts[:, 1] >= pts[:, 2] - 2.0 / n)):
                    cells.append(pts)
    return np.array(cells)


def _split(cells: np.ndarray) -> np.ndarray:
    a, b, c = cells[:, 0], cells[:, 1], cells[:, 2]
    ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
    return np.concatenate([np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))])


def _scales(d: np.ndarray, target: float) -> tuple[np.ndarray, np.ndarray]:
    """A passing and a failing scale ``s`` of each direction ``d`` (rows), by bisection."""
    c_nec = necessary_variance_bound(target, 1.0)
    c_suf = sufficient_variance_bound(target, 1.0)
    top = d.max(axis=1)
    # λ_max ≤ c_suf passes and λ_max > c_nec fails: the initial bracket.
    s_lo = c_suf / top * (1.0 - 1e-12)
    s_hi = c_nec / top * (1.0 + 1e-9)
    for _ in range(_BISECTIONS):
        mid = np.sqrt(s_lo * s_hi)
        ok = quadratic_form_cdf(mid[:, None] * d, 1.0) >= target
        s_lo = np.where(ok, mid, s_lo)
        s_hi = np.where(ok, s_hi, mid)
    ok_lo = quadratic_form_cdf(s_lo[:, None] * d, 1.0) >= target
    fails_hi = quadratic_form_cdf(s_hi[:, None] * d, 1.0) < target
    # Rounding at the bracket ends: fall back to the bracket's bounds, which are exact.
    s_lo = np.where(ok_lo, s_lo, 0.0)
    s_hi = np.where(fails_hi, s_hi, c_nec / top * 1.01)
    return s_lo, s_hi


# Below this target no bound is tabulated (all h(w) = inf, no hull rows): the bracket of
# the bisection grows like 1/target² and leaves the floating-point range near 1e-78, and
# at such targets nearly every covariance passes, so the rows would cut nothing.
_LOWEST_TARGET = 1e-30


@functools.lru_cache(maxsize=64)
def _table(target: float) -> np.ndarray:
    w = WEIGHTS
    if target < _LOWEST_TARGET:
        none = np.full(len(w), np.inf)
        none.setflags(write=False)
        return none
    cells = _initial_cells(_EDGE)
    lb = np.zeros(len(w))
    for level in range(_LEVELS + 1):
        lo, hi = cells.min(axis=1), cells.max(axis=1)
        centre = cells.mean(axis=1)
        s_pass, _ = _scales(centre, target)
        _, s_fail = _scales(lo, target)
        lb = np.maximum(lb, ((s_pass[:, None] * centre) @ w.T).max(axis=0))
        ub = (s_fail[:, None] * hi) @ w.T  # (K, weights)
        live = ub >= lb[None, :]
        keep = live.any(axis=1)
        excess = np.where(live, ub / np.maximum(lb[None, :], 1e-300) - 1.0, 0.0).max(axis=1)
        coarse = excess > _TOLERANCE
        if level == _LEVELS or not coarse.any():
            break
        if coarse.sum() > _MOST_SPLIT:
            coarse = excess >= np.sort(excess)[-_MOST_SPLIT]
        cells = np.concatenate([cells[keep & ~coarse], _split(cells[coarse])])
    bound = np.where(live, ub, -np.inf).max(axis=0)
    bound = np.maximum(bound, lb)
    # The one-direction weight has a closed form (uᵀΣu ≤ c_nec, exact at rank one).
    one = np.all(w == (1.0, 0.0, 0.0), axis=1)
    bound[one] = np.minimum(bound[one], necessary_variance_bound(target, 1.0) * (1.0 + 1e-12))
    bound.setflags(write=False)
    return bound


_STEPS = 1000
GRID = 1.0 / _STEPS
"""Step of the target grid whose bounds are shared (and shipped, from 0.010 to 0.999)."""

_SHIPPED = "hull_bounds.csv"


def _grid_index(target: float) -> int:
    k = math.floor(target * _STEPS)
    return k if k / _STEPS <= target else k - 1


def grid_target(target: float) -> float:
    """The largest multiple of :data:`GRID` at or below ``target`` (``target`` itself below 0.01)."""
    return target if target < 0.01 else _grid_index(target) / _STEPS


@functools.lru_cache(maxsize=1)
def _shipped() -> dict[int, np.ndarray]:
    """Grid index (``target / GRID``) → bounds at radius 1, from the package's table; empty if absent."""
    try:
        lines = resources.files("allocator").joinpath("data", _SHIPPED).read_text().splitlines()
        # The columns must be this module's weights, in order; otherwise every table is computed.
        if lines[0] != _header():
            return {}
        rows = np.loadtxt(lines[1:], delimiter=",", ndmin=2)
    except (OSError, ValueError, IndexError):
        return {}
    out = {}
    for row in rows:
        bound = row[1:].copy()
        bound.setflags(write=False)
        out[int(round(row[0] * _STEPS))] = bound
    return out


def _header() -> str:
    """The shipped table's first line: ``target`` and one column per weight of :data:`WEIGHTS`."""
    return "target," + ",".join("w=(" + " ".join(f"{x:g}" for x in w) + ")" for w in WEIGHTS)


def grid_weight_bounds(target: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`weight_bounds` at :func:`grid_target` of ``target``: valid at ``target``.

    Read from the shipped table when it holds that grid target, computed otherwise.
    """
    target = float(target)
    held = _shipped().get(_grid_index(target)) if target >= 0.01 else None
    bound = _table(grid_target(target)) if held is None else held
    return WEIGHTS, bound * float(radius) ** 2


def weight_bounds(target: float, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Sorted weights ``(K, 3)`` and certified ``h(w)`` for ``P(‖e‖ ≤ radius) ≥ target``.

    ``P ≥ target`` implies ``Σ_k w_k λ_k(Σ) ≤ h(w)`` (eigenvalues sorted descending) for
    every row ``w`` of :data:`WEIGHTS`.
    """
    return WEIGHTS, _table(float(target)) * float(radius) ** 2
