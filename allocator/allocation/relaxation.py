"""Convex continuous relaxation of grade allocation (cvxpy + Clarabel).

Each component ``j`` takes convex-combination weights ``λ_jg ≥ 0``, ``Σ_g λ_jg = 1``
over its candidate grades, so its variance vector and its cost range over the convex
hull of the grade points (cost convex in σ²). The covariance at constraint ``i`` is
affine in ``λ``:

    Σ_i(λ) = J_i diag(fixed) J_iᵀ + Σ_jg λ_jg A_ijg.

Two linear matrix inequalities bracket the probability constraint:

- ``Σ_i(λ) ⪯ c_nec·I`` is *necessary* for ``P ≥ p`` (every projection ``uᵀe`` must
  meet the one-dimensional bound), so every discrete assignment that meets the target
  is feasible here and the optimum is a lower bound on the discrete cost.
- ``Σ_i(λ) ⪯ c_suf·I`` is *sufficient* (``λ_max ≤ r²/F⁻¹_{χ²₃}(p)``), so its optimum is
  a continuous design guaranteed to meet the target.

Between the two, the bound ``c`` is bisected so that the design meets the target
exactly (checked with the exact probability): the best continuous design found.

The lower bound is certified by weak duality from the LMI duals (any PSD dual gives a
valid bound), so solver tolerances cannot push it above the true relaxation optimum.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Any

from allocator import _lazy_module

cp = _lazy_module("cvxpy")
import numpy as np

from allocator.allocation.problem import AllocationProblem
from allocator.allocation.result import AllocationResult
from allocator.errors import SolverError
from allocator.prob import (
    ball_probability,
    necessary_variance_bound,
    sufficient_variance_bound,
)

__all__ = ["ContinuousDesign", "RelaxationResult", "relax"]

_SOLVER = "CLARABEL"


@dataclass
class ContinuousDesign:
    """A continuous (convex-combination) design and its exact probabilities.

    Attributes
    ----------
    cost
        ``Σ c_jg λ_jg``.
    weights
        Per component, the weight of each candidate grade.
    equivalent_grade
        Per component, ``Σ_g λ_jg·g``: where between the grades the design sits.
    variances
        Variance of every error parameter (mm² or rad²).
    probability
        Smallest exact probability over the constraints.
    probabilities
        Exact probability per constraint.
    """

    cost: float
    weights: dict[str, dict[int, float]]
    equivalent_grade: dict[str, float]
    variances: dict[str, float]
    probability: float
    probabilities: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dictionary."""
        return {
            "cost": self.cost,
            "weights": {c: {str(g): w for g, w in ws.items()} for c, ws in self.weights.items()},
            "equivalent_grade": dict(self.equivalent_grade),
            "variances": dict(self.variances),
            "probability": self.probability,
            "probabilities": dict(self.probabilities),
        }


@dataclass
class RelaxationResult:
    """Continuous relaxation results: a lower bound and continuous designs.

    Attributes
    ----------
    lower_bound
        Certified lower bound on the least discrete cost (``inf`` when even the
        necessary LMI is infeasible, i.e. the target is unreachable).
    necessary_cost
        Optimum of the necessary-LMI relaxation (the bound before certification).
    necessary_design
        Its design (not guaranteed to meet the target).
    sufficient_cost, sufficient_design
        Optimum and design of the sufficient LMI (meets the target), or None when
        no design satisfies it.
    continuous_cost, continuous_design
        Best continuous design found that meets the target exactly: the isotropic
        bound bisected between the two LMIs, then polished locally on the exact
        probability constraint (SLSQP), also from the discrete result when given.
        ``continuous_cost`` is an upper bound on the continuous optimum, which lies in
        ``[lower_bound, continuous_cost]``. None when no design was found.
    discrete_cost
        Cost of a discrete result, when one was given.
    cost_lost_to_discrete
        ``discrete_cost − continuous_cost``: what restricting to catalogue grades costs
        (against the best continuous design found).
    gap_to_lower_bound
        ``discrete_cost − lower_bound`` (≥ 0).
    c_necessary, c_sufficient
        The variance bounds (mm²) of the two LMIs.
    solves
        Number of SDP solves.
    solve_time_s
        Wall-clock time (s).
    """

    lower_bound: float
    necessary_cost: float
    necessary_design: ContinuousDesign | None
    sufficient_cost: float | None
    sufficient_design: ContinuousDesign | None
    continuous_cost: float | None
    continuous_design: ContinuousDesign | None
    c_necessary: float
    c_sufficient: float
    discrete_cost: float | None = None
    cost_lost_to_discrete: float | None = None
    gap_to_lower_bound: float | None = None
    solves: int = 0
    solve_time_s: float = 0.0
    solver: str = _SOLVER
    notes: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dictionary (``inf`` lower bound written as None)."""

        def num(x: float | None) -> float | None:
            return None if x is None or not np.isfinite(x) else float(x)

        def des(d: ContinuousDesign | None) -> dict[str, Any] | None:
            return None if d is None else d.to_dict()

        return {
            "lower_bound": num(self.lower_bound),
            "necessary_cost": num(self.necessary_cost),
            "necessary_design": des(self.necessary_design),
            "sufficient_cost": num(self.sufficient_cost),
            "sufficient_design": des(self.sufficient_design),
            "continuous_cost": num(self.continuous_cost),
            "continuous_design": des(self.continuous_design),
            "c_necessary_mm2": self.c_necessary,
            "c_sufficient_mm2": self.c_sufficient,
            "discrete_cost": num(self.discrete_cost),
            "cost_lost_to_discrete": num(self.cost_lost_to_discrete),
            "gap_to_lower_bound": num(self.gap_to_lower_bound),
            "solves": self.solves,
            "solve_time_s": self.solve_time_s,
            "solver": self.solver,
            "notes": list(self.notes),
        }


class _LMIProblem:
    """``min cᵀλ  s.t.  λ ≥ 0, one-hot sums 1, Σ_i(λ)/c_ref ⪯ bound·I`` with ``bound`` a Parameter."""

    def __init__(self, problem: AllocationProblem, c_ref: float) -> None:
        self.problem = problem
        self.c_ref = c_ref
        n_vars = int(problem.offsets[-1])
        costs = problem.flat_costs
        # Costs are measured from each component's cheapest grade (a constant per component
        # on the simplex Σλ = 1) and scaled to order one for the interior-point solver: with
        # 1e8 on every component the solver's tolerances, relative to the total, had taken
        # a fifth off the certified bound, and with 1e12 it was -14 450 for 3.96.
        floors = problem.cost_floors()
        self.fixed_cost = float(math.fsum(floors))
        # The rounding of adding the fixed costs back, taken off the certified bound.
        self.fixed_rounding = float(problem.summation_error(math.fsum(np.abs(floors))))
        premiums = costs - np.repeat(floors, np.diff(problem.offsets))
        self.cost_scale = max(float(np.abs(premiums).max()), 1e-300)
        self.costs = premiums / self.cost_scale
        self.blocks = problem.flat_blocks / c_ref  # (m, N, 3, 3)
        self.fixed = problem.fixed_blocks / c_ref  # (m, 3, 3)
        self.lam = cp.Variable(n_vars, nonneg=True)
        self.bound = cp.Parameter(nonneg=True, value=1.0)
        onehot = np.zeros((problem.n_components, n_vars))
        for j in range(problem.n_components):
            onehot[j, problem.offsets[j]:problem.offsets[j + 1]] = 1.0
        self.onehot = onehot
        cons = [onehot @ self.lam == 1]
        self.lmis = []
        for i in range(problem.n_constraints):
            flat = self.blocks[i].reshape(n_vars, 9)
            sigma = cp.reshape(self.fixed[i].ravel() + flat.T @ self.lam, (3, 3), order="C")
            lmi = self.bound * np.eye(3) - sigma >> 0
            self.lmis.append(lmi)
        cons += self.lmis
        self.cvx = cp.Problem(cp.Minimize(self.costs @ self.lam), cons)
        self.solves = 0

    def solve(self, bound: float) -> np.ndarray | None:
        """Weights at the optimum, or None when the LMI is infeasible."""
        self.bound.value = bound
        self.solves += 1
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                self.cvx.solve(solver=_SOLVER)
        except cp.SolverError as exc:
            raise SolverError(
                f"continuous relaxation: {_SOLVER} failed on the LMI with bound {bound * self.c_ref:.4g} mm² "
                f"({exc}); check that clarabel is installed (pip install clarabel)"
            ) from None
        status = self.cvx.status
        if status in (cp.INFEASIBLE, cp.INFEASIBLE_INACCURATE):
            return None
        if status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE) or self.lam.value is None:
            raise SolverError(
                f"continuous relaxation: {_SOLVER} returned status '{status}' on the LMI with bound "
                f"{bound * self.c_ref:.4g} mm²; the problem may be badly scaled"
            )
        lam = np.clip(np.asarray(self.lam.value, dtype=float), 0.0, None)
        # Renormalise each component's weights: the solver meets Σλ = 1 only to tolerance.
        for j in range(self.problem.n_components):
            sl = slice(self.problem.offsets[j], self.problem.offsets[j + 1])
            lam[sl] /= lam[sl].sum()
        return lam

    def certified_lower_bound(self, bound: float) -> float:
        """Weak-duality bound from the current LMI duals (valid for any PSD dual)."""
        duals = []
        for lmi in self.lmis:
            y = lmi.dual_value
            if y is None:
                return -np.inf
            y = 0.5 * (np.asarray(y, dtype=float) + np.asarray(y, dtype=float).T)
            w, v = np.linalg.eigh(y)
            duals.append((v * np.clip(w, 0.0, None)) @ v.T)  # nearest PSD matrix
        # reduced cost of every λ_n: c_n + Σ_i ⟨Y_i, A_in⟩
        reduced = self.costs.copy()
        slack = 0.0
        for i, y in enumerate(duals):
            reduced += np.einsum("nrs,rs->n", self.blocks[i], y)
            slack += float(np.sum(y * (bound * np.eye(3) - self.fixed[i])))
        total = 0.0
        for j in range(self.problem.n_components):
            total += float(reduced[self.problem.offsets[j]:self.problem.offsets[j + 1]].min())
        return (total - slack) * self.cost_scale + self.fixed_cost - self.fixed_rounding

    def design(self, lam: np.ndarray) -> ContinuousDesign:
        p = self.problem
        var = p.fixed_variance.copy()
        weights: dict[str, dict[int, float]] = {}
        equiv: dict[str, float] = {}
        for j, name in enumerate(p.components):
            w = lam[p.offsets[j]:p.offsets[j + 1]]
            var += w @ p.variances[j]
            weights[name] = {g: float(x) for g, x in zip(p.grades[j], w)}
            equiv[name] = float(w @ np.array(p.grades[j], dtype=float))
        cov = np.einsum("irk,k,isk->irs", p.jacobians, var, p.jacobians)
        probs = np.asarray(ball_probability(cov, p.radius), dtype=float)
        return ContinuousDesign(
            cost=float(p.flat_costs @ lam),
            weights=weights,
            equivalent_grade=equiv,
            variances=dict(zip(p.parameters, map(float, var))),
            probability=float(probs.min()),
            probabilities=dict(zip(p.constraint_names, map(float, probs))),
        )


def _one_hot(problem: AllocationProblem, result: AllocationResult) -> np.ndarray:
    lam = np.zeros(int(problem.offsets[-1]))
    for j, k in enumerate(problem.indices_of(result.grades)):
        lam[problem.offsets[j] + k] = 1.0
    return lam


def _weights_of(problem: AllocationProblem, design: ContinuousDesign) -> np.ndarray:
    return np.concatenate([[design.weights[c][g] for g in gs]
                           for c, gs in zip(problem.components, problem.grades)])


def _min_probability(problem: AllocationProblem, lam: np.ndarray) -> np.ndarray:
    """Exact probability per constraint, for one ``(N,)`` or a batch ``(b, N)`` of weights."""
    lam2 = np.atleast_2d(lam)
    cov = problem.fixed_blocks[None] + np.einsum("bn,inrs->birs", lam2, problem.flat_blocks)
    p = np.asarray(ball_probability(cov.reshape(-1, 3, 3), problem.radius)).reshape(lam2.shape[0], -1)
    return p[0] if np.ndim(lam) == 1 else p


def _polish(problem: AllocationProblem, lam0: np.ndarray, max_iter: int = 100) -> np.ndarray:
    """Local descent of the cost on the exact constraint ``P_i(λ) ≥ p`` from a feasible start.

    SLSQP with forward-difference gradients of P (all perturbations in one batched
    probability call). The SLSQP point may violate the constraint by its tolerance, so
    the result is the furthest point on the segment from the start that meets it exactly.
    """
    from scipy.optimize import minimize

    n_vars = lam0.size
    costs = problem.flat_costs
    scale = max(float(np.abs(costs).max()), 1e-300)
    target = problem.target
    step = 1e-6
    onehot = np.zeros((problem.n_components, n_vars))
    for j in range(problem.n_components):
        onehot[j, problem.offsets[j]:problem.offsets[j + 1]] = 1.0

    def cons(lam: np.ndarray) -> np.ndarray:
        return _min_probability(problem, lam) - target

    def cons_jac(lam: np.ndarray) -> np.ndarray:
        pts = np.vstack([lam, lam + step * np.eye(n_vars)])
        p = _min_probability(problem, pts)
        return ((p[1:] - p[0]) / step).T  # (m, N)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        res = minimize(
            lambda lam: float(costs @ lam) / scale,
            lam0,
            jac=lambda lam: costs / scale,
            method="SLSQP",
            bounds=[(0.0, 1.0)] * n_vars,
            constraints=[
                {"type": "eq", "fun": lambda lam: onehot @ lam - 1.0, "jac": lambda lam: onehot},
                {"type": "ineq", "fun": cons, "jac": cons_jac},
            ],
            options={"maxiter": max_iter, "ftol": 1e-10},
        )
    lam1 = np.clip(np.asarray(res.x, dtype=float), 0.0, None)
    for j in range(problem.n_components):
        sl = slice(problem.offsets[j], problem.offsets[j + 1])
        total = lam1[sl].sum()
        lam1[sl] = lam1[sl] / total if total > 0 else lam0[sl]
    thetas = np.array([1.0, 0.9999, 0.999, 0.99, 0.95, 0.9, 0.75, 0.5, 0.25, 0.0])
    pts = lam0[None] + thetas[:, None] * (lam1 - lam0)[None]
    ok = _min_probability(problem, pts).min(axis=1) >= target
    return pts[int(np.argmax(ok))] if ok.any() else lam0


def relax(
    problem: AllocationProblem,
    *,
    discrete: AllocationResult | None = None,
    refine: bool = True,
    refine_tol: float = 1e-4,
) -> RelaxationResult:
    """Continuous relaxation: a lower bound on the discrete cost and continuous designs.

    Parameters
    ----------
    problem
        The allocation problem.
    discrete
        A discrete result (e.g. from ``solve``) to compare against.
    refine
        Search for the cheapest continuous design that meets the target exactly:
        bisect the isotropic LMI bound between the sufficient and the necessary one,
        then polish locally with the exact probability (from the discrete result too).
    refine_tol
        Relative width of the bisection bracket at which it stops.

    Returns
    -------
    RelaxationResult

    Raises
    ------
    SolverError
        When Clarabel fails or returns an unexpected status.
    """
    start = time.perf_counter()
    c_nec = float(necessary_variance_bound(problem.target, problem.radius))
    c_suf = float(sufficient_variance_bound(problem.target, problem.radius))
    lmi = _LMIProblem(problem, c_nec)
    notes: list[str] = []

    lam_nec = lmi.solve(1.0)
    if lam_nec is None:
        lower, nec_cost, nec_design = np.inf, np.inf, None
        notes.append("necessary LMI infeasible: no assignment, discrete or continuous, meets the target")
    else:
        nec_cost = float(lmi.cvx.value) * lmi.cost_scale + lmi.fixed_cost
        certified = lmi.certified_lower_bound(1.0)
        if np.isfinite(certified):
            # Weak duality: never above the primal optimum, whatever the solver tolerance.
            lower = min(certified, nec_cost)
        else:
            lower = nec_cost
            notes.append("no LMI duals returned: lower bound is the primal optimum, not certified")
        # Every assignment costs at least its components' cheapest grades: with one grade
        # priced 1e12 (which sets the solver's scale) the dual bound had read -13 640 where
        # they sum to 13.05.
        lower = max(lower, lmi.fixed_cost - lmi.fixed_rounding)
        nec_design = lmi.design(lam_nec)

    suf_cost = suf_design = cont_cost = cont_design = None
    if lam_nec is not None:
        ratio = c_suf / c_nec
        lam_suf = lmi.solve(ratio)
        if lam_suf is None:
            notes.append("sufficient LMI infeasible: no continuous design is guaranteed by the eigenvalue bound")
        else:
            suf_design = lmi.design(lam_suf)
            suf_cost = suf_design.cost
            cont_design = suf_design
            if refine:
                lo, hi = ratio, 1.0
                # Invariant: design at `lo` meets the target (checked exactly).
                if nec_design is not None and nec_design.probability >= problem.target:
                    cont_design, lo, hi = nec_design, 1.0, 1.0
                while hi - lo > refine_tol * hi:
                    mid = 0.5 * (lo + hi)
                    lam_mid = lmi.solve(mid)
                    d = lmi.design(lam_mid) if lam_mid is not None else None
                    if d is not None and d.probability >= problem.target:
                        lo = mid
                        if d.cost <= cont_design.cost:
                            cont_design = d
                    else:
                        hi = mid

    if refine and lam_nec is not None:
        starts = []
        if cont_design is not None:
            starts.append(_weights_of(problem, cont_design))
        if discrete is not None:
            starts.append(_one_hot(problem, discrete))
        for lam0 in starts:
            lam_loc = _polish(problem, lam0)
            d = lmi.design(lam_loc)
            if d.probability >= problem.target and (cont_design is None or d.cost < cont_design.cost):
                cont_design = d
    cont_cost = cont_design.cost if cont_design is not None else None

    result = RelaxationResult(
        lower_bound=float(lower),
        necessary_cost=float(nec_cost),
        necessary_design=nec_design,
        sufficient_cost=suf_cost,
        sufficient_design=suf_design,
        continuous_cost=cont_cost,
        continuous_design=cont_design,
        c_necessary=c_nec,
        c_sufficient=c_suf,
        solves=lmi.solves,
        notes=notes,
    )
    if discrete is not None:
        result.discrete_cost = float(discrete.cost)
        result.gap_to_lower_bound = float(discrete.cost - lower)
        if cont_cost is not None:
            result.cost_lost_to_discrete = float(discrete.cost - cont_cost)
    result.solve_time_s = time.perf_counter() - start
    return result
