"""Rare failures: ``P(e_v > r)`` by importance sampling on the nonlinear chain.

Plain Monte Carlo needs about ``100 / p_fail`` samples for a 20 % interval, which is
10¹¹ at ``p_fail = 1e-9``. This module reaches such probabilities with 10⁴–10⁵
samples of the exact nonlinear error model.

Method (directional importance sampling)
----------------------------------------
Write ``δ = s ⊙ z`` with ``z ~ N(0, I_n)`` (normal parameters, ``s`` = σ). To first
order ``e = A z`` with ``A = J diag(s)`` (3 × n), whose thin SVD ``A = U diag(σ_i) Vᵀ``
has ``k ≤ 3`` non-zero singular values. (Correlated normal parameters, ``δ = s ⊙ (F z)``
with ``F Fᵀ`` their correlation matrix, are the same problem with ``A = J diag(s) F``:
``z`` stays standard normal, and only the map from ``z`` to ``δ`` changes.) Split
``z = V y + z_⊥`` with ``y = Vᵀ z``: under the nominal law ``y ~ N(0, I_k)`` and
``z_⊥`` are independent, and the first-order error depends on ``y`` alone. Write ``y = R u`` with ``u`` uniform on the unit sphere
and ``R ~ χ_k`` independent of ``u``. In direction ``u`` the first-order failure set is
``R > ρ(u) = r / ‖diag(σ) u‖``.

The proposal keeps ``z_⊥`` and ``u`` at their nominal laws and draws ``R`` from
``χ_k`` truncated to ``R > t(u) = (1 − margin) ρ(u)``. The likelihood ratio of that
proposal is exactly ``w(u) = P(χ²_k > t(u)²)``, whatever the error function, so

    p_fail = E_q[ w(u) · 1{‖f(s ⊙ F z)‖ > r} ]

is unbiased for the nonlinear chain ``f`` as long as no failure lies inside the
truncation radius (``margin`` leaves room for the nonlinearity, which at tolerance
scale is a relative 10⁻⁴ or less; the estimate reports the closest failure it saw,
``min_radius_ratio``, and warns when it comes near the truncation).

Why not a mixture of Gaussians shifted to the design points ``±(r/σ_i) v_i``: when
two or three σ_i are close the failure set is a shell, the mixture leaves the
directions between the design points uncovered, and the weights there exceed those at
the design points by ``exp(0.42 ρ²)`` (10⁷ at ``p_fail ≈ 1e-9``): the estimate then
hides its own error. Here every weight is at most ``P(χ²_k > t_min²)`` whatever the
spread of the σ_i; the estimator's relative variance per sample is of the order of
``ρ²/2`` in the worst (rank-one) case and 0 in the isotropic linear case.

The 95 % interval is the normal interval of the mean of the ``w · 1`` terms;
``ess = (Σ h)² / Σ h²`` over those terms, so that the relative standard error is
about ``1/√ess``. Every draw comes from ``SeedSequence(seed)``: chunk ``c`` of
:data:`CHUNK` samples uses child ``c``, so the numbers depend on (seed, samples) only.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass
from typing import Callable, Mapping

import numpy as np

from allocator import _lazy_module
from allocator.errors import AllocatorError
from allocator.kinematics.errormodel import error_model
from allocator.model.machine import Machine, Station
from allocator.model.tolerances import resolve_grades, scales
from allocator.prob import ball_probability
from allocator.synthesis.checks import check_seed
from allocator.synthesis.montecarlo import transform_for

stats = _lazy_module("scipy.stats")

__all__ = ["ImportanceEstimate", "failure_probability", "normal_factor", "radius_for_failure", "simulate", "CHUNK", "DEFAULT_MARGIN", "DEFAULT_SAMPLES"]

CHUNK = 1 << 15
"""Samples per chunk; chunk ``c`` draws from child ``c`` of the seed (defines the numbers)."""

DEFAULT_MARGIN = 0.02
"""Truncation at ``(1 − margin) ρ(u)``: 2 % room for the nonlinearity. Near ρ ≈ 6 (p_fail
≈ 1e-9) about half of the samples then fail; a wider margin costs samples, not accuracy."""

DEFAULT_SAMPLES = 100_000

# Φ⁻¹(0.975), written out so that importing the module loads no scipy.stats.
_Z95 = 1.959963984540054
_RANK_RTOL = 1e-12

Norms = Callable[[np.ndarray], np.ndarray]
"""``δ (m, n) ↦ ‖e‖ (m,)`` in mm: the nonlinear chain or a first-order model."""


@dataclass
class ImportanceEstimate:
    """An importance-sampling estimate of ``p_fail = P(e_v > r)``.

    Attributes
    ----------
    p_fail, ci_fail
        Estimate and its 95 % interval.
    p, ci
        ``1 − p_fail`` and its interval (as the other methods report).
    ess
        Effective sample size ``(Σ h)² / Σ h²`` of the terms ``h = w · 1{fail}``.
    samples, failures
        Samples drawn and how many of them failed.
    rank
        Number ``k`` of first-order error directions sampled.
    margin, min_radius_ratio
        Truncation margin, and the smallest ``R / ρ(u)`` of a failing sample (1 for a
        linear model; a value near ``1 − margin`` means the truncation may cut failures).
    p_fail_first_order
        ``1 − P(e_v ≤ r)`` of the exact first-order (generalized chi-square) model at
        the same pose, for comparison.
    """

    p_fail: float
    ci_fail: tuple[float, float]
    ess: float
    samples: int
    failures: int
    seed: int
    rank: int
    margin: float
    min_radius_ratio: float
    radius: float
    p_fail_first_order: float = math.nan
    station: str = ""
    pose: dict[str, float] | None = None
    chain: str = "nonlinear"
    correlated: bool = False
    elapsed_s: float = 0.0

    @property
    def p(self) -> float:
        """``P(e_v ≤ r) = 1 − p_fail``."""
        return 1.0 - self.p_fail

    @property
    def ci(self) -> tuple[float, float]:
        """95 % interval of :attr:`p`."""
        return (1.0 - self.ci_fail[1], 1.0 - self.ci_fail[0])

    @property
    def relative_half_width(self) -> float:
        """Half the interval width over the estimate (``inf`` without failures)."""
        return 0.5 * (self.ci_fail[1] - self.ci_fail[0]) / self.p_fail if self.p_fail > 0 else math.inf

    def to_dict(self) -> dict:
        """JSON-ready data."""
        return {
            "method": "is", "p_fail": self.p_fail, "ci_fail": list(self.ci_fail), "p": self.p,
            "ci": list(self.ci), "ess": self.ess, "samples": self.samples, "failures": self.failures,
            "seed": self.seed, "rank": self.rank, "margin": self.margin,
            "min_radius_ratio": self.min_radius_ratio, "radius": self.radius,
            "p_fail_first_order": self.p_fail_first_order, "station": self.station,
            "pose": self.pose, "chain": self.chain, "distribution": "normal", "correlated": self.correlated,
            "relative_half_width": self.relative_half_width, "elapsed_s": self.elapsed_s,
        }


def _check(samples: int, seed: int, margin: float, radius: float) -> None:
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 2:
        raise AllocatorError(f"samples: found {samples!r}; allowed: an integer >= 2")
    check_seed(seed)
    if not (isinstance(margin, (int, float)) and 0.0 <= margin < 1.0):
        raise AllocatorError(f"margin: found {margin!r}; allowed: a number in [0, 1)")
    if not (isinstance(radius, (int, float, np.floating)) and math.isfinite(radius) and radius > 0):
        raise AllocatorError(f"radius: found {radius!r}; allowed: a positive length in mm")


def failure_probability(
    norms: Norms,
    jacobian: np.ndarray,
    scale: np.ndarray,
    radius: float,
    *,
    samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    margin: float = DEFAULT_MARGIN,
    factor: np.ndarray | None = None,
) -> ImportanceEstimate:
    """``P(‖f(δ)‖ > radius)`` for ``δ = scale ⊙ (factor z)``, ``z ~ N(0, I)``, by directional importance sampling.

    Parameters
    ----------
    norms
        ``δ (m, n) ↦ ‖f(δ)‖ (m,)``, mm: the nonlinear chain, or any error function whose
        first-order part is ``jacobian``.
    jacobian
        First-order map ``∂e/∂δ`` at δ = 0, shape (d, n); it only shapes the proposal.
    scale
        σ of every parameter, shape (n,).
    radius
        Limit on ‖e‖, mm.
    samples, seed
        Number of draws and their seed (same seed, same numbers).
    margin
        Truncation at ``(1 − margin)`` times the first-order failure radius.
    factor
        ``F`` (n, m) with ``F Fᵀ`` the parameters' correlation matrix; None (the default)
        for independent parameters, ``F = I``.

    Returns
    -------
    ImportanceEstimate
        Without station, pose or first-order value (see :func:`simulate`).
    """
    _check(samples, seed, margin, radius)
    jac = np.asarray(jacobian, dtype=float)
    s = np.asarray(scale, dtype=float)
    if jac.ndim != 2 or s.shape != (jac.shape[1],) or not (np.all(np.isfinite(jac)) and np.all(np.isfinite(s))):
        raise AllocatorError(
            f"importance sampling: jacobian shape {jac.shape} and scale shape {s.shape}; "
            "allowed: a finite (d, n) Jacobian and n finite sigmas"
        )
    fac = None if factor is None else np.asarray(factor, dtype=float)
    if fac is not None and (fac.ndim != 2 or fac.shape[0] != s.size or not np.all(np.isfinite(fac))):
        raise AllocatorError(f"importance sampling: factor shape {fac.shape} for {s.size} parameters; "
                             f"allowed: a finite ({s.size}, m) matrix F whose F Fᵀ is their correlation matrix")
    start = time.perf_counter()
    a = jac * s if fac is None else (jac * s) @ fac
    _, sv, vt = np.linalg.svd(a, full_matrices=False)
    keep = sv > _RANK_RTOL * (sv[0] if sv.size else 0.0)
    sv, vt = sv[keep], vt[keep]
    k = int(sv.size)
    if k == 0:
        raise AllocatorError("importance sampling: the first-order error is identically zero at this pose "
                             "(all sigmas or the Jacobian vanish); allowed: a pose where some error moves the tool")
    n = s.size if fac is None else fac.shape[1]
    r = float(radius)
    kappa = 1.0 - float(margin)
    total, total_sq, fails, closest, w_max = 0.0, 0.0, 0, math.inf, 0.0
    done = 0
    for c, child in enumerate(np.random.SeedSequence(int(seed)).spawn(-(-int(samples) // CHUNK))):
        m = min(CHUNK, int(samples) - done)
        gen = np.random.Generator(np.random.PCG64(child))
        z = gen.standard_normal((m, n))
        u = gen.standard_normal((m, k))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        rho = r / np.linalg.norm(u * sv, axis=1)
        t2 = (kappa * rho) ** 2
        weight = stats.chi2.sf(t2, k)
        # 1 - random() lies in (0, 1]: isf never sees 0, so R stays finite.
        rad = np.sqrt(stats.chi2.isf(weight * (1.0 - gen.random(m)), k))
        # Where the tail underflows isf returns nan; those samples carry weight 0 anyway.
        rad = np.where(np.isfinite(rad), np.maximum(rad, kappa * rho), kappa * rho)
        z += ((rad[:, None] * u) - z @ vt.T) @ vt
        delta = z * s if fac is None else (z @ fac.T) * s
        ev = np.asarray(norms(np.ascontiguousarray(delta)), dtype=float)
        if ev.shape != (m,):
            raise AllocatorError(f"importance sampling: norms returned shape {ev.shape}; allowed: ({m},)")
        failed = ev > r
        h = np.where(failed, weight, 0.0)
        total += float(h.sum())
        total_sq += float(np.dot(h, h))
        fails += int(failed.sum())
        w_max = max(w_max, float(weight.max()))
        if failed.any():
            closest = min(closest, float(np.min(rad[failed] / rho[failed])))
        done += m
    n_tot = int(samples)
    p_fail = total / n_tot
    if fails:
        var = max(total_sq / n_tot - p_fail * p_fail, 0.0) * n_tot / (n_tot - 1)
        half = _Z95 * math.sqrt(var / n_tot)
        ci = (max(0.0, p_fail - half), min(1.0, p_fail + half))
        ess = total * total / total_sq
    else:
        # No failure seen: every sample could have contributed at most w_max; the
        # one-sided 95 % bound of a zero count, scaled by it (rule of three).
        ci = (0.0, min(1.0, 3.0 * w_max / n_tot))
        ess = 0.0
    if fails and closest < 1.0 - 0.5 * margin:
        warnings.warn(
            f"importance sampling: a failure at {closest:.4f} of the first-order radius, near the truncation at "
            f"{kappa:.4f}; failures may lie inside it: rerun with a larger margin", RuntimeWarning, stacklevel=2,
        )
    return ImportanceEstimate(
        p_fail=p_fail, ci_fail=ci, ess=ess, samples=n_tot, failures=fails, seed=int(seed), rank=k,
        margin=float(margin), min_radius_ratio=closest, radius=r, correlated=fac is not None,
        elapsed_s=time.perf_counter() - start,
    )


def simulate(
    machine: Machine,
    grades: str | Mapping[str, int],
    *,
    station: str | int | Station,
    pose: Mapping[str, float],
    radius: float = 0.05,
    samples: int = DEFAULT_SAMPLES,
    seed: int = 0,
    margin: float = DEFAULT_MARGIN,
    chain: str = "nonlinear",
    distribution: str = "model",
) -> ImportanceEstimate:
    """``P(e_v > radius)`` at one station and pose by importance sampling.

    Parameters
    ----------
    machine, grades
        The machine and a scheme name or component → grade mapping.
    station, pose
        Where; a pose maps variable names to model units (mm, degrees).
    radius
        Limit on e_v, mm.
    samples, seed, margin
        As in :func:`failure_probability`.
    chain
        ``"nonlinear"`` (the compiled exact chain) or ``"first-order"`` (``‖J δ‖``,
        whose exact value is the generalized chi-square probability).
    distribution
        ``"normal"``, or ``"model"`` when the model's errors are normal: the proposal
        relies on the Gaussian's rotational symmetry. Correlations in the model file
        (``[[correlations]]``) are kept either way.

    Returns
    -------
    ImportanceEstimate
        With the exact first-order ``p_fail_first_order`` at the same pose.
    """
    if distribution not in ("normal", "model"):
        raise AllocatorError(f"importance sampling: distribution {distribution!r}; allowed: 'normal' or 'model' "
                             "(use --method mc for the uniform model)")
    if chain not in ("nonlinear", "first-order"):
        raise AllocatorError(f"chain: found {chain!r}; allowed: 'nonlinear' or 'first-order'")
    _check(samples, seed, margin, radius)
    start = time.perf_counter()
    assignment = resolve_grades(machine, grades)
    model = error_model(machine, station)
    factor = normal_factor(machine, assignment, model.parameters, distribution)
    sc = scales(machine, assignment, "normal")
    s = np.array([sc[p] for p in model.parameters])
    jac = model.jacobian(pose)
    if chain == "nonlinear":
        from allocator.synthesis.montecarlo import kernel_for

        kernel = kernel_for(machine, model.station, pose)

        def norms(delta: np.ndarray) -> np.ndarray:
            return kernel.count(delta, radius=radius, return_values=True).values
    else:
        def norms(delta: np.ndarray) -> np.ndarray:
            return np.linalg.norm(delta @ jac.T, axis=1)

    est = failure_probability(norms, jac, s, radius, samples=samples, seed=seed, margin=margin, factor=factor)
    if factor is None:
        cov = (jac * s * s) @ jac.T
    else:
        a = (jac * s) @ factor
        cov = a @ a.T
    est.p_fail_first_order = float(1.0 - ball_probability(cov, float(radius)))
    est.station = model.station.name
    est.pose = {k: float(v) for k, v in pose.items()}
    est.chain = chain
    est.elapsed_s = time.perf_counter() - start
    return est


def normal_factor(machine: Machine, grades, parameters, distribution: str = "model") -> np.ndarray | None:
    """``F`` with ``F Fᵀ`` the correlation matrix of ``parameters``, or None when they are independent.

    Raises
    ------
    AllocatorError
        When some of them are not normal under ``distribution``: the proposal relies on
        the Gaussian's rotational symmetry.
    """
    tr = transform_for(machine, grades, parameters, distribution)
    if tr is None:
        return None
    owner = machine.governing_component
    shaped = {owner[p]: sh for p, sh in zip(parameters, tr.shapes) if sh != "normal"}
    if shaped:
        named = ", ".join(f"{c!r} ({sh})" for c, sh in sorted(shaped.items()))
        raise AllocatorError(f"importance sampling: {machine.name!r} has non-normal errors: distribution of "
                             f"{named} in the model file; allowed: normal errors, independent or correlated "
                             "(use --method mc, or --distribution normal)")
    return tr.factor


def radius_for_failure(cov: np.ndarray, p_fail: float) -> float:
    """The radius r at which the first-order ``P(‖e‖ > r)`` of ``cov`` (3×3, mm²) equals ``p_fail``.

    Bisection on the exact ball probability; used to set up rare-failure comparisons at
    a chosen first-order level.
    """
    if not (isinstance(p_fail, (int, float)) and 0.0 < p_fail < 1.0):
        raise AllocatorError(f"p_fail: found {p_fail!r}; allowed: a probability strictly between 0 and 1")
    lo, hi = 0.0, 20.0 * float(np.sqrt(np.trace(cov)))
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if 1.0 - ball_probability(cov, mid) > p_fail else (lo, mid)
    return 0.5 * (lo + hi)
