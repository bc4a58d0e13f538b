"""A certificate of ``P(e_v ≤ r) ≥ p`` over the whole continuous workspace (branch and bound).

:func:`allocator.synthesis.critical_pose` searches a finite design plus local refinement;
a narrow dip between its points would pass unseen. :func:`certify` instead covers the box
of joint variables with sub-boxes and proves a lower bound of the exact first-order
probability on each one.

The bound on a box ``B`` with centre ``c`` and half-widths ``h``:

1. **Jacobian deviation.** For every entry, ``|J_ij(q) − J_ij(c)| ≤ W_ij`` for all
   ``q ∈ B``, with ``W`` the smaller of two rigorous bounds, both from interval
   arithmetic on the CasADi expression graph (every operation rounded outward by one
   ulp): the interval hull of ``J`` over ``B`` minus ``J(c)``, and the mean-value form
   ``Σ_k sup_B |∂J_ij/∂q_k| · h_k``.
2. **Loewner bound.** With ``E = J(q) − J(c)``, ``D = diag(σ²)`` and any ``η > 0``,
   ``(a + b)(a + b)ᵀ ⪯ (1 + η) a aᵀ + (1 + 1/η) b bᵀ`` (expand
   ``(√η a − b/√η)(…)ᵀ ⪰ 0``) gives with ``a = J(c) D^½``, ``b = E D^½``::

       Σ(q) ⪯ (1 + η) Σ(c) + (1 + 1/η) s I,   s = ‖W D^½‖_F² ≥ ‖E D^½‖_2²,

   since ``b bᵀ ⪯ ‖b‖_2² I`` and ``|E| ≤ W`` entry-wise.
3. **Anderson's inequality.** For centred Gaussians, ``Σ₁ ⪯ Σ₂`` implies
   ``P(‖e₁‖ ≤ r) ≥ P(‖e₂‖ ≤ r)`` (the ball is symmetric and convex), so the ball
   probability of that matrix is a lower bound of ``P(q)`` on all of ``B``; every ``η``
   gives one, and the largest over a few ``η`` around the trace-minimising value is kept.

4. **Second-order Taylor bound** (usually the tighter one): along the segment from ``c``
   to ``q``, ``Σ(q) ⪯ Σ(c) + Σ_k h_k |∂_kΣ(c)| + ½ sup‖Σ''‖₂ I`` with ``|A|`` the matrix
   absolute value and ``Σ''`` bounded entry-wise from interval bounds of ``J``, ``∂J/∂q``
   and ``∂²J/∂q²``. Since P depends on Σ only up to rotations, the same bound is applied
   to ``Q(q) Σ(q) Q(q)ᵀ`` with ``Q = exp(Σ_k (q_k − c_k) Ω_k)``, ``Ω_k`` skew and chosen to
   cancel the part of ``∂_kΣ`` that only turns the error ellipsoid; its remainder grows by
   ``4‖Ω‖²‖Σ‖ + 4‖Ω‖‖Σ'‖`` (see :func:`box_lower_bounds`). Every choice of ``Ω`` and ``η``
   is valid; the largest of the few lower bounds tried is kept.

As ``h → 0``, ``W → 0`` and the bound tends to ``P(c)``. The search keeps the boxes of
every chosen station in one heap ordered by their bound, splits the worst box along the
variable that contributes most to ``W``, and stops when the smallest bound is within
``gap`` of the smallest probability seen at a box centre and at or above the target
(certified), when a centre falls below the target (the worst pose, refined locally), or
at ``max_boxes``.

The bound concerns the first-order model ``e = J(q) δ`` with Gaussian parameters, as the
exact probability does; the nonlinear chain is checked by Monte Carlo. Correlated
parameters (``[[correlations]]``, ``δ = diag(σ) F z`` with ``F Fᵀ = C``) are the same
problem for the Jacobian ``J(q) diag(σ) F`` with unit variances: its enclosures are
interval products of those of ``J``, and every bound above holds unchanged.
"""

from __future__ import annotations

import heapq
import time
import weakref
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import casadi as ca
import numpy as np

from allocator import _lazy_function
from allocator.errors import AllocatorError
from allocator.kinematics.errormodel import ErrorModel, error_model
from allocator.model.correlations import correlation_factor
from allocator.model.machine import Machine, Station
from allocator.model.tolerances import resolve_grades, variances
from allocator.prob import ball_probability
from allocator.synthesis.exact import DEFAULT_RADIUS, Grades, _check_radius

minimize = _lazy_function("scipy.optimize", "minimize")

__all__ = ["Certificate", "certify", "IntervalFunction", "box_lower_bounds"]

_ETA_FACTORS = np.array([0.25, 0.5, 1.0, 2.0, 4.0])
"""Multiples of the trace-minimising η tried on every box (each gives a valid bound)."""

BATCH = 512
"""Boxes split per round: the bounds of their children are evaluated together."""

_TWO_PI = 2.0 * np.pi


# -- interval arithmetic on a CasADi expression graph ---------------------------------------
def _down(x: np.ndarray) -> np.ndarray:
    return np.nextafter(x, -np.inf)


def _up(x: np.ndarray) -> np.ndarray:
    return np.nextafter(x, np.inf)


def _contains(lo: np.ndarray, hi: np.ndarray, phase: float) -> np.ndarray:
    """Whether ``[lo, hi]`` holds a point ``phase + 2kπ`` (erring towards yes)."""
    k = np.ceil((lo - phase) / _TWO_PI - 1e-12)
    return phase + k * _TWO_PI <= hi + 1e-12


def _sin(lo: np.ndarray, hi: np.ndarray, shift: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Interval of ``sin(x + shift)`` (``shift = π/2`` gives cos without a rounded addition)."""
    f = np.cos if shift else np.sin
    a, b = f(lo), f(hi)
    # libm sin/cos are within a few ulp: widen by far more than that.
    out_lo, out_hi = np.minimum(a, b) - 4e-16, np.maximum(a, b) + 4e-16
    top, bottom = (0.0, np.pi) if shift else (np.pi / 2, -np.pi / 2)
    out_hi = np.where(_contains(lo, hi, top), 1.0, out_hi)
    out_lo = np.where(_contains(lo, hi, bottom), -1.0, out_lo)
    wide = hi - lo >= _TWO_PI
    return np.where(wide, -1.0, np.maximum(out_lo, -1.0)), np.where(wide, 1.0, np.minimum(out_hi, 1.0))


def _mul(a: tuple, b: tuple) -> tuple[np.ndarray, np.ndarray]:
    p = np.stack([a[0] * b[0], a[0] * b[1], a[1] * b[0], a[1] * b[1]])
    return _down(p.min(axis=0)), _up(p.max(axis=0))


def _div(a: tuple, b: tuple) -> tuple[np.ndarray, np.ndarray]:
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = (_down(1.0 / b[1]), _up(1.0 / b[0]))
        lo, hi = _mul(a, inv)
    zero = (b[0] <= 0) & (b[1] >= 0)
    return np.where(zero, -np.inf, lo), np.where(zero, np.inf, hi)


class IntervalFunction:
    """Interval evaluation of a one-input, one-output CasADi SX Function, vectorised over boxes.

    Parameters
    ----------
    fun
        A Function ``q ↦ y`` built from SX (its output is densified here, column-major).

    Notes
    -----
    Each operation's result is rounded outward by one ulp, ``sin`` and ``cos`` are
    widened by 4e-16 and clipped to ``[−1, 1]``, and a division by an interval holding 0
    gives ``(−∞, ∞)``; the result encloses the exact range of ``y`` over the box (with the
    usual overestimation of interval arithmetic, which vanishes as the box shrinks).
    """

    _UNARY = {ca.OP_NEG, ca.OP_SQ, ca.OP_TWICE, ca.OP_SIN, ca.OP_COS, ca.OP_SQRT, ca.OP_ASSIGN, ca.OP_FABS}
    _BINARY = {ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV}

    def __init__(self, fun: ca.Function) -> None:
        q = ca.SX.sym("q", fun.size1_in(0))
        dense = ca.Function("dense", [q], [ca.densify(fun(q))])
        names = {getattr(ca, a): a for a in dir(ca) if a.startswith("OP_")}
        self.n_in = dense.size1_in(0)
        self.n_out = dense.numel_out(0)
        self._work = dense.sz_w()
        self._program = []
        for k in range(dense.n_instructions()):
            op = dense.instruction_id(k)
            if op not in self._UNARY | self._BINARY | {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST}:
                raise AllocatorError(
                    f"certificate: operation {names.get(op, op)} in the Jacobian's expression has no interval rule; "
                    "allowed: + - * / neg sq sqrt sin cos fabs"
                )
            self._program.append((op, tuple(dense.instruction_input(k)), tuple(dense.instruction_output(k)),
                                  float(dense.instruction_constant(k)) if op == ca.OP_CONST else 0.0))

    def __call__(self, lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Enclosure ``(y_lo, y_hi)``, each ``(N, n_out)``, of ``y`` over the boxes ``[lo, hi]`` ``(N, n_in)``."""
        lo, hi = np.atleast_2d(np.asarray(lo, float)), np.atleast_2d(np.asarray(hi, float))
        n = len(lo)
        w: list = [None] * self._work
        out_lo, out_hi = np.zeros((n, self.n_out)), np.zeros((n, self.n_out))
        for op, args, res, const in self._program:
            if op == ca.OP_INPUT:
                w[res[0]] = (lo[:, args[1]], hi[:, args[1]])
            elif op == ca.OP_OUTPUT:
                out_lo[:, res[1]], out_hi[:, res[1]] = w[args[0]]
            elif op == ca.OP_CONST:
                w[res[0]] = (np.full(n, const), np.full(n, const))
            elif op == ca.OP_ADD:
                a, b = w[args[0]], w[args[1]]
                w[res[0]] = (_down(a[0] + b[0]), _up(a[1] + b[1]))
            elif op == ca.OP_SUB:
                a, b = w[args[0]], w[args[1]]
                w[res[0]] = (_down(a[0] - b[1]), _up(a[1] - b[0]))
            elif op == ca.OP_MUL:
                w[res[0]] = _mul(w[args[0]], w[args[1]])
            elif op == ca.OP_DIV:
                w[res[0]] = _div(w[args[0]], w[args[1]])
            elif op == ca.OP_NEG:
                a = w[args[0]]
                w[res[0]] = (-a[1], -a[0])
            elif op == ca.OP_ASSIGN:
                w[res[0]] = w[args[0]]
            elif op == ca.OP_TWICE:
                a = w[args[0]]
                w[res[0]] = (2.0 * a[0], 2.0 * a[1])
            elif op in (ca.OP_SQ, ca.OP_FABS):
                a = w[args[0]]
                m_lo = np.where((a[0] <= 0) & (a[1] >= 0), 0.0, np.minimum(np.abs(a[0]), np.abs(a[1])))
                m_hi = np.maximum(np.abs(a[0]), np.abs(a[1]))
                w[res[0]] = (_down(m_lo * m_lo), _up(m_hi * m_hi)) if op == ca.OP_SQ else (m_lo, m_hi)
            elif op == ca.OP_SQRT:
                a = w[args[0]]
                w[res[0]] = (_down(np.sqrt(np.maximum(a[0], 0.0))), _up(np.sqrt(np.maximum(a[1], 0.0))))
            elif op == ca.OP_SIN:
                w[res[0]] = _sin(*w[args[0]])
            else:  # OP_COS
                w[res[0]] = _sin(*w[args[0]], shift=np.pi / 2)
        return out_lo, out_hi


# -- the bound on a batch of boxes ----------------------------------------------------------
class _StationBounds:
    """Interval enclosures of one station's ``J``, ``∂J/∂q`` and ``∂²J/∂q²``."""

    def __init__(self, model: ErrorModel) -> None:
        q = model._q
        jac = ca.densify(model._jac)
        djac = ca.densify(ca.jacobian(ca.vec(jac), q))
        self.model = model
        self.n_par = len(model.parameters)
        self.n_var = q.numel()
        self.f_jac = IntervalFunction(ca.Function("J", [q], [jac]))
        self.f_djac = IntervalFunction(ca.Function("dJ", [q], [djac]))
        self.f_d2jac = IntervalFunction(ca.Function("d2J", [q], [ca.densify(ca.jacobian(ca.vec(djac), q))]))


_BOUNDS: "weakref.WeakKeyDictionary[ErrorModel, _StationBounds]" = weakref.WeakKeyDictionary()


def _station_bounds(model: ErrorModel) -> _StationBounds:
    if model not in _BOUNDS:
        _BOUNDS[model] = _StationBounds(model)
    return _BOUNDS[model]


def _abs_sym(a: np.ndarray) -> np.ndarray:
    """Matrix absolute value ``V |Λ| Vᵀ`` of symmetric 3×3 matrices (batched)."""
    lam, vec = np.linalg.eigh(a)
    return np.einsum("...ik,...k,...jk->...ij", vec, np.abs(lam), vec)


def _times(lo: np.ndarray, hi: np.ndarray, mat: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Enclosure of ``X @ mat`` for every ``X`` in ``[lo, hi]`` (midpoint-radius form).

    The rounding of the midpoint-radius split and of the two products is below
    ``γ (|mid| + rad) @ |mat|`` with ``γ`` of the order of ``n ε`` (Higham's ``γ_n``);
    twice that is added on either side, and ``n + 3`` of the smallest subnormal for
    results that underflow. An infinite bound makes every entry it reaches ``(−∞, ∞)``.
    """
    infinite = ~(np.isfinite(lo) & np.isfinite(hi))
    if infinite.any():
        lo, hi = np.where(infinite, 0.0, lo), np.where(infinite, 0.0, hi)
    mid, rad = 0.5 * (lo + hi), 0.5 * (hi - lo)
    absm = np.abs(mat)
    n = mat.shape[0]
    gamma = 2.0 * (n + 3) * np.finfo(float).eps
    centre, width = mid @ mat, rad @ absm
    slack = width + gamma * ((np.abs(mid) + rad) @ absm) + (n + 3) * np.finfo(float).smallest_subnormal
    out_lo, out_hi = _down(centre - slack), _up(centre + slack)
    if infinite.any():
        reached = (infinite.astype(float) @ (absm > 0).astype(float)) > 0
        out_lo, out_hi = np.where(reached, -np.inf, out_lo), np.where(reached, np.inf, out_hi)
    return out_lo, out_hi


def _whitened(var: np.ndarray, factor: np.ndarray | None) -> np.ndarray | None:
    """``L = diag(σ) F`` with ``L Lᵀ`` the parameters' covariance, or None when they are independent."""
    return None if factor is None else np.sqrt(var)[:, None] * np.asarray(factor, float)


def _covariances(jac: np.ndarray, var: np.ndarray, factor: np.ndarray | None) -> np.ndarray:
    """``J diag(σ²) Jᵀ``, or ``J L Lᵀ Jᵀ`` with correlations, for one Jacobian or a stack."""
    mat = _whitened(var, factor)
    if mat is None:
        return (jac * var) @ np.swapaxes(jac, -1, -2)
    a = jac @ mat
    return a @ np.swapaxes(a, -1, -2)


def box_lower_bounds(
    model: ErrorModel, var: np.ndarray, lo: np.ndarray, hi: np.ndarray, radius: float,
    factor: np.ndarray | None = None,
) -> dict[str, np.ndarray]:
    """Rigorous lower bounds of the exact first-order P on boxes of joint space (internal units).

    Two upper bounds of ``Σ(q)`` over the box, each valid in the Loewner order, give two
    lower bounds of P (Anderson); the larger is kept:

    * the perturbation bound of the module notes, ``(1 + η) Σ(c) + (1 + 1/η) s I``;
    * a second-order Taylor bound along the segment from ``c`` to ``q``:
      ``Σ(q) = Σ(c) + Σ_k Δ_k A_k + ∫₀¹ (1 − t) Σ''(t) dt`` with ``A_k = ∂Σ/∂q_k (c)``,
      so ``Σ(q) ⪯ Σ(c) + Σ_k h_k |A_k| + ½ λ_max(B) I``, ``|A|`` the matrix absolute
      value and ``B ≥ |Σ''|`` entry-wise from ``Σ'' = J'' D Jᵀ + 2 J' D J'ᵀ + J D J''ᵀ``
      with interval bounds of ``|J|``, ``|J'| ≤ Σ_k sup|∂_k J| h_k`` and
      ``|J''| ≤ Σ_kl sup|∂_kl J| h_k h_l`` (spectral norm is monotone on non-negative
      matrices). Its loss is first order only through the indefinite part of ``A_k``.

    Parameters
    ----------
    model
        The station's error model.
    var
        Parameter variances ``σ²`` in the model's parameter order.
    lo, hi
        Box corners, ``(N, n_var)``, internal units (mm, rad).
    radius
        Limit on e_v, mm.
    factor
        ``F`` (n_par, m) with ``F Fᵀ`` the parameters' correlation matrix
        (:func:`allocator.model.correlations.correlation_factor`); None for independent
        parameters. With ``L = diag(σ) F`` the error is ``J(q) L z`` with ``z`` standard
        normal, so every bound here applies to ``J L`` with unit variances; the
        enclosures of ``J L`` and its derivatives come from those of ``J`` by interval
        matrix products.

    Returns
    -------
    dict
        ``centre`` (N, n_var), ``p_centre`` (N,) the exact P there, ``lower`` (N,) the bound
        and ``split`` (N,) the variable contributing most to the bound's loss.
    """
    sb = _station_bounds(model)
    lo, hi = np.atleast_2d(lo), np.atleast_2d(hi)
    var = np.asarray(var, float)
    n, d, n_par = len(lo), sb.n_var, sb.n_par
    centre, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    jc = model.jacobians(centre)
    white = _whitened(var, factor)
    if white is not None:
        jc, var = jc @ white, np.ones(white.shape[1])
    m = var.size
    cov = (jc * var) @ np.swapaxes(jc, -1, -2)
    p_c = np.asarray(ball_probability(cov, radius), float)
    eye = np.eye(3)

    def shaped(pair: tuple[np.ndarray, np.ndarray], *lead: int) -> tuple[np.ndarray, np.ndarray]:
        # CasADi flattens column-major: (…, parameter, row) → (…, row, parameter).
        a_lo, a_hi = (np.swapaxes(a.reshape(n, *lead, n_par, 3), -1, -2) for a in pair)
        return (a_lo, a_hi) if white is None else _times(a_lo, a_hi, white)

    enclosures = [*shaped(sb.f_jac(lo, hi)), *shaped(sb.f_djac(lo, hi), d),   # (N, 3, m), (N, d, 3, m)
                  *shaped(sb.f_d2jac(lo, hi), d, d)]                          # (N, l, k, 3, m)
    # An enclosure that is not finite (a division by an interval holding 0) bounds nothing:
    # such a box gets the bound 0, and its enclosures are zeroed so the rest stays finite.
    unbounded = np.zeros(n, dtype=bool)
    for a in enclosures:
        unbounded |= ~np.isfinite(a).reshape(n, -1).all(axis=1)
    if unbounded.any():
        enclosures = [np.where(unbounded.reshape((n,) + (1,) * (a.ndim - 1)), 0.0, a) for a in enclosures]
    j_lo, j_hi, g_lo, g_hi, h_lo, h_hi = enclosures
    sup_j = np.maximum(np.abs(j_lo), np.abs(j_hi))
    w_hull = np.maximum(np.maximum(j_hi - jc, jc - j_lo), 0.0)
    sup_g = np.maximum(np.abs(g_lo), np.abs(g_hi))
    w1 = np.einsum("ndik,nd->nik", sup_g, half) * (1 + 1e-12)
    sup_h = np.maximum(np.abs(h_lo), np.abs(h_hi))
    hh = (half[:, :, None] * half[:, None, :]).reshape(n, d * d)
    w2 = np.einsum("npim,np->nim", sup_h.reshape(n, d * d, 3, m), hh, optimize=True) * (1 + 1e-12)

    # Bound 1: the perturbation bound with W the smaller of the hull and mean-value widths.
    w = np.minimum(w_hull, w1)
    s = np.einsum("nik,k->n", w * w, var) * (1 + 1e-12)
    best = p_c.copy()
    moving = s > 0
    lower1 = np.where(moving, 0.0, p_c)
    if moving.any():
        cm, sm = cov[moving], s[moving]
        tr = np.maximum(np.trace(cm, axis1=1, axis2=2), 1e-300)
        eta0 = np.sqrt(3.0 * sm / tr)
        got = np.zeros(len(sm))
        for f in _ETA_FACTORS:
            eta = np.maximum(eta0 * f, 1e-12)
            ub = (1 + eta)[:, None, None] * cm + ((1 + 1 / eta) * sm)[:, None, None] * eye
            got = np.maximum(got, np.asarray(ball_probability(ub, radius), float))
        lower1[moving] = got

    # Bound 2: second-order Taylor in the Loewner order.
    g_c_lo, g_c_hi = shaped(sb.f_djac(centre, centre), d)
    g_c = 0.5 * (g_c_lo + g_c_hi)
    a_k = (g_c * var) @ np.swapaxes(jc, -1, -2)[:, None]
    a_k = a_k + np.swapaxes(a_k, -1, -2)
    abs_a = _abs_sym(a_k)
    # g_c is known to within its (ulp-wide) enclosure: cover that too, through ‖·‖_F.
    g_err = (0.5 * (g_c_hi - g_c_lo) * var) @ np.swapaxes(sup_j, -1, -2)[:, None]
    err_norm = 2 * np.sqrt((g_err ** 2).sum(axis=(-1, -2)))
    bmat = np.einsum("nik,k,njk->nij", w2, var, sup_j)
    bmat = bmat + np.swapaxes(bmat, -1, -2) + 2 * np.einsum("nik,k,njk->nij", w1, var, w1)
    norm_dd = np.linalg.eigvalsh(bmat)[:, -1]                                  # ≥ sup ‖Σ''‖₂
    err = np.einsum("nd,nd->n", half, err_norm)
    lower2 = np.zeros(n)
    # P is invariant under rotations of e: bounding Q(q) Σ(q) Q(q)ᵀ with Q = exp(Σ_k Δ_k Ω_k)
    # instead, Ω_k skew, removes the part of A_k that only turns the ellipsoid (its
    # off-diagonal part in Σ(c)'s eigenbasis) at the price of the Ω terms in the remainder:
    # ‖(QΣQᵀ)''‖ ≤ 4‖Ω‖²‖Σ‖ + 4‖Ω‖‖Σ'‖ + ‖Σ''‖. Ω = 0 is the plain Taylor bound; every Ω is valid.
    lam, vec = np.linalg.eigh(cov)
    a_eig = np.einsum("nji,ndjk,nkl->ndil", vec, a_k, vec)
    dl = lam[:, None, :] - lam[:, :, None]                                     # λ_j − λ_i
    norm_s = norm_ds = None
    for tau in (None, 0.3, 0.03):
        if tau is None:
            omega_norm = np.zeros(n)
            a_rot = abs_a
        else:
            if norm_s is None:
                norm_s = np.linalg.eigvalsh(np.einsum("nik,k,njk->nij", sup_j, var, sup_j))[:, -1]
                bd = np.einsum("nik,k,njk->nij", w1, var, sup_j)
                norm_ds = np.linalg.eigvalsh(bd + np.swapaxes(bd, -1, -2))[:, -1]
            t2 = (tau * lam[:, -1]) ** 2
            om = -a_eig * (dl / (dl * dl + t2[:, None, None]))[:, None]
            om = om - np.swapaxes(om, -1, -2)
            om = 0.5 * om                                                      # exactly skew
            rot = a_eig + om * lam[:, None, None, :] - lam[:, None, :, None] * om
            a_rot = _abs_sym(0.5 * (rot + np.swapaxes(rot, -1, -2)))
            a_rot = np.einsum("nij,ndjk,nlk->ndil", vec, a_rot, vec)
            omega_norm = np.einsum("nd,nd->n", half, np.linalg.norm(om, ord=2, axis=(-2, -1)))
        first = np.einsum("nd,ndij->nij", half, a_rot) + err[:, None, None] * eye
        second = norm_dd if tau is None else 4 * omega_norm ** 2 * norm_s + 4 * omega_norm * norm_ds + norm_dd
        ub2 = cov + first + (0.5 * second * (1 + 1e-9))[:, None, None] * eye
        ub2 = ub2 + (1e-12 * np.trace(ub2, axis1=1, axis2=2))[:, None, None] * eye
        lower2 = np.maximum(lower2, np.asarray(ball_probability(ub2, radius), float))
    lower = np.minimum(np.maximum(lower1, lower2), best)
    lower[unbounded] = 0.0

    # Split where the Taylor bound loses most: first-order share plus the second-order row.
    trace_abs = np.trace(abs_a, axis1=-2, axis2=-1)                       # (N, d)
    sec = (sup_h.reshape(n, d, d, 3 * m) * (sup_j * var).reshape(n, 1, 1, 3 * m)).sum(-1)   # (N, l, k)
    score = half * trace_abs + half * (sec * half[:, None, :]).sum(-1)
    split = np.argmax(np.where(np.isfinite(score), score, np.inf), axis=1)
    split[unbounded] = np.argmax(half[unbounded], axis=1)
    return {"centre": centre, "p_centre": p_c, "lower": lower, "split": split, "s": s}


# -- the search -----------------------------------------------------------------------------
@dataclass
class Certificate:
    """The outcome of :func:`certify`.

    Attributes
    ----------
    certified
        True when the bound proves ``P ≥ target`` on the whole workspace of every chosen station.
    status
        ``"certified"``, ``"refuted"`` (a pose with ``P < target`` was found: ``worst_pose``)
        or ``"undecided"`` (``max_boxes`` reached with the bound still below ``target``).
        A certificate may have a gap wider than asked when the budget ran out first.
    lower_bound
        Proven: ``P(q) ≥ lower_bound`` for every pose of every chosen station.
    worst_pose, worst_station, worst_probability
        The pose (model units) with the smallest exact P seen; ``worst_probability`` is an
        upper bound of the minimum, so ``gap = worst_probability − lower_bound``.
    boxes
        Boxes whose bound was evaluated (all stations).
    per_station
        Per station name: ``lower_bound``, ``worst_pose``, ``worst_probability``, ``boxes``.
    """

    certified: bool
    status: str
    lower_bound: float
    worst_station: str
    worst_pose: dict[str, float]
    worst_probability: float
    boxes: int
    gap: float
    gap_requested: float
    target: float
    radius: float
    grades: dict[str, int]
    seconds: float
    per_station: dict[str, dict] = field(default_factory=dict)
    correlated: bool = False
    """Whether ``[[correlations]]`` of the model entered the bound."""

    def to_dict(self) -> dict:
        """JSON-ready data keyed by names."""
        return {
            "certified": self.certified, "status": self.status, "lower_bound": self.lower_bound,
            "worst_station": self.worst_station, "worst_pose": self.worst_pose,
            "worst_probability": self.worst_probability, "boxes": self.boxes, "gap": self.gap,
            "gap_requested": self.gap_requested, "target": self.target, "radius": self.radius,
            "grades": self.grades, "seconds": self.seconds, "per_station": self.per_station,
            "correlated": self.correlated,
        }


def _check_options(target: float, gap: float, max_boxes: int) -> None:
    if not (isinstance(target, (int, float)) and 0 <= target <= 1):
        raise AllocatorError(f"certify: target = {target!r}; allowed: a probability in [0, 1]")
    if not (isinstance(gap, (int, float)) and np.isfinite(gap) and gap > 0):
        raise AllocatorError(f"certify: gap = {gap!r}; allowed: a positive number (absolute, in probability)")
    if isinstance(max_boxes, bool) or not isinstance(max_boxes, (int, np.integer)) or max_boxes < 1:
        raise AllocatorError(f"certify: max_boxes = {max_boxes!r}; allowed: a positive integer")


def _refine(model: ErrorModel, var: np.ndarray, factor: np.ndarray | None, q0: np.ndarray, bounds: np.ndarray,
            radius: float):
    """Local descent of the exact P from a refuting centre (bounded L-BFGS-B); never worse than ``q0``."""
    scale = np.maximum(bounds[:, 1] - bounds[:, 0], 1e-9)

    def p_at(u: np.ndarray) -> float:
        jac = model.jacobian(np.clip(bounds[:, 0] + u * scale, bounds[:, 0], bounds[:, 1]))
        return float(ball_probability(_covariances(jac, var, factor), radius))

    res = minimize(p_at, (q0 - bounds[:, 0]) / scale, method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(scale),
                   options={"maxiter": 40})
    q = np.clip(bounds[:, 0] + np.clip(res.x, 0, 1) * scale, bounds[:, 0], bounds[:, 1])
    return q, p_at((q - bounds[:, 0]) / scale)


def certify(
    machine: Machine,
    grades: Grades,
    *,
    radius: float = DEFAULT_RADIUS,
    target: float = 0.667,
    stations: Sequence[str | int | Station] | None = None,
    gap: float = 1e-3,
    max_boxes: int = 200_000,
    stop_at_target: bool = False,
) -> Certificate:
    """Prove ``P(e_v ≤ radius) ≥ target`` over the whole workspace, or find a pose where it fails.

    Parameters
    ----------
    machine, grades
        The machine and a grade assignment (scheme name or component → grade).
    radius
        Limit on e_v, mm.
    target
        The probability to certify.
    stations
        Stations covered (name or 1-based index; default: all).
    gap
        Stop once the proven bound is within ``gap`` (absolute) of the smallest P seen;
        the search continues past it while the bound is below ``target`` and no pose below
        ``target`` has been found.
    max_boxes
        Budget of boxes; reaching it gives ``status = "undecided"`` with the achieved gap.
    stop_at_target
        Stop as soon as the bound reaches ``target`` whatever the gap (what an allocation
        needs: a yes or a worst pose).

    Returns
    -------
    Certificate
        ``lower_bound ≤ min P ≤ worst_probability`` always holds; see the module notes for
        the bound on each box.
    """
    start = time.perf_counter()
    radius = _check_radius(radius)
    _check_options(target, gap, max_boxes)
    assignment = resolve_grades(machine, grades)
    var_all = variances(machine, assignment, "normal")
    chosen = [machine.station(s) for s in (stations if stations is not None else machine.stations)]
    if not chosen:
        raise AllocatorError("certify: stations = []; allowed: at least one station")
    bounds = machine.bounds_internal()
    models = [error_model(machine, st) for st in chosen]
    var = [np.array([var_all[p] for p in m.parameters]) for m in models]
    factors = [correlation_factor(machine, m.parameters) for m in models]
    heap: list = []
    counter = 0
    boxes = [0] * len(models)
    worst = [(np.inf, None)] * len(models)

    def push(k: int, lo: np.ndarray, hi: np.ndarray) -> None:
        nonlocal counter
        res = box_lower_bounds(models[k], var[k], lo, hi, radius, factors[k])
        boxes[k] += len(lo)
        i = int(np.argmin(res["p_centre"]))
        if res["p_centre"][i] < worst[k][0]:
            worst[k] = (float(res["p_centre"][i]), res["centre"][i].copy())
        for j in range(len(lo)):
            heapq.heappush(heap, (float(res["lower"][j]), counter, k, lo[j], hi[j], int(res["split"][j])))
            counter += 1

    from allocator.synthesis.exact import _grid

    # The starting design (box corners included) and a local descent from its best point
    # only seed the smallest P seen: they tighten the stopping test early and never enter
    # the bound.
    seeds, _ = _grid(machine)
    for k in range(len(models)):
        jac = models[k].jacobians(seeds)
        p_seed = np.asarray(ball_probability(_covariances(jac, var[k], factors[k]), radius), float)
        i = int(np.argmin(p_seed))
        worst[k] = (float(p_seed[i]), seeds[i].copy())
        for j in np.argsort(p_seed)[:3]:
            q, p = _refine(models[k], var[k], factors[k], seeds[j], bounds, radius)
            if p < worst[k][0]:
                worst[k] = (p, q)
        push(k, bounds[:, 0][None, :].copy(), bounds[:, 1][None, :].copy())

    def upper() -> float:
        return min(w[0] for w in worst)

    status = "undecided"
    while True:
        up = upper()
        if up < target:
            status = "refuted"
            break
        threshold = target if stop_at_target else max(up - gap, target)
        if heap[0][0] >= threshold:
            status = "certified"
            break
        if sum(boxes) >= max_boxes:
            break
        popped = []
        while heap and heap[0][0] < threshold and len(popped) < BATCH:
            popped.append(heapq.heappop(heap))
        for k in range(len(models)):
            mine = [e for e in popped if e[2] == k]
            if not mine:
                continue
            lo = np.array([e[3] for e in mine])
            hi = np.array([e[4] for e in mine])
            axis = np.array([e[5] for e in mine])
            rows = np.arange(len(mine))
            mid = 0.5 * (lo[rows, axis] + hi[rows, axis])
            hi_left, lo_right = hi.copy(), lo.copy()
            hi_left[rows, axis], lo_right[rows, axis] = mid, mid
            push(k, np.vstack([lo, lo_right]), np.vstack([hi_left, hi]))

    per_lower = [np.inf] * len(models)
    for e in heap:
        per_lower[e[2]] = min(per_lower[e[2]], e[0])
    if status == "refuted":
        k = int(np.argmin([w[0] for w in worst]))
        q, p = _refine(models[k], var[k], factors[k], worst[k][1], bounds, radius)
        if p < worst[k][0]:
            worst[k] = (p, q)
    lower = float(min(per_lower))
    if status == "undecided" and lower >= target:
        status = "certified"  # the budget ended the search before the gap, not before the proof
    k_worst = int(np.argmin([w[0] for w in worst]))
    per_station = {
        m.station.name: {"lower_bound": float(per_lower[k]), "worst_pose": machine.pose_mapping(worst[k][1]),
                         "worst_probability": worst[k][0], "boxes": boxes[k]}
        for k, m in enumerate(models)
    }
    up = upper()
    return Certificate(
        certified=status == "certified", status=status, lower_bound=lower,
        worst_station=models[k_worst].station.name, worst_pose=machine.pose_mapping(worst[k_worst][1]),
        worst_probability=up, boxes=sum(boxes), gap=float(up - lower), gap_requested=float(gap),
        target=float(target), radius=radius, grades=dict(assignment), seconds=time.perf_counter() - start,
        per_station=per_station, correlated=any(f is not None for f in factors),
    )
