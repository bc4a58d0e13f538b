"""Grade allocation with correlated error parameters: when it stays exact, and what it does when not.

The exact search needs two things of the covariance at every constraint: it is a sum of
per-component terms (one 3×3 block per component and grade), and each term grows in the
Loewner order with the component's grade (then P is monotone in every grade, by
Anderson's inequality). With the parameter covariance ``D C D``:

* **Exact.** A cluster of correlated parameters (parameters joined by non-zero
  coefficients) that lies inside one component, whose parameters all scale by the same
  factor from grade to grade (they come from one rule, or from rules whose tolerances keep
  their ratio), contributes ``s(g)² · D₀ C D₀`` — additive and Loewner-monotone. Writing
  ``D₀ C D₀ = U Λ Uᵀ``, the cluster is replaced in the problem by independent *modes*
  ``z = Uᵀ δ`` with variances ``s(g)² λ_k`` and Jacobian columns ``J U``: the same
  covariance, exactly, in the diagonal form the search, brute force and relaxation use.
* **Not exact.** A cluster spanning components has cross terms ``J D_j C_jl D_l Jᵀ`` that
  depend on two grades at once; a cluster inside one component whose parameters scale
  differently between grades need not grow with the grade (with ρ near 1, loosening one
  parameter can cancel another). P need not be monotone in a grade, and the search's
  cuts are not valid. Then: the cluster's variances are multiplied by ``λ_max`` of its
  correlation matrix (``C ≼ λ_max I`` gives ``D C D ≼ λ_max D²``, so the surrogate's P is
  a lower bound of the true P for every assignment); the surrogate's proven optimum is
  therefore feasible; it is improved greedily (loosen one grade at a time while the true
  correlated P still meets the target at every constraint); and a lower bound of the least
  cost comes from the ``λ_min`` surrogate (``D C D ≽ λ_min D²``). The result reports a
  verified feasible design, ``exact = False`` with the reason, and the bound (when bound
  and cost meet, the design is proven optimal after all).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from allocator.errors import AllocatorError
from allocator.model.correlations import clusters_of, machine_correlation
from allocator.model.machine import Machine
from allocator.prob import ball_probability

RATIO_TOLERANCE = 1e-9
"""Relative spread of the grade-to-grade variance ratios still counted as one common scale."""


@dataclass(frozen=True)
class Cluster:
    """Correlated parameters of a problem and how the allocation treats them."""

    parameters: tuple[str, ...]
    components: tuple[str, ...]
    exact: bool
    reason: str
    eig_min: float
    eig_max: float


@dataclass
class CorrelationPlan:
    """How the correlations of one allocation problem are represented.

    ``exact`` is True when every cluster is exact (or there is none); ``reason`` names the
    first cluster that is not.
    """

    clusters: list[Cluster] = field(default_factory=list)

    @property
    def exact(self) -> bool:
        return all(c.exact for c in self.clusters)

    @property
    def reason(self) -> str:
        bad = [c for c in self.clusters if not c.exact]
        if not self.clusters:
            return "no correlated parameters"
        if not bad:
            return "every correlated cluster lies inside one component and scales with one factor: covariance additive and monotone"
        more = f" (and {len(bad) - 1} more cluster(s))" if len(bad) > 1 else ""
        return bad[0].reason + more

    def to_dict(self) -> dict:
        """JSON-ready summary keyed by cluster parameters."""
        return {"exact": self.exact, "reason": self.reason, "clusters": [
            {"parameters": list(c.parameters), "components": list(c.components), "exact": c.exact,
             "reason": c.reason, "eig_min": c.eig_min, "eig_max": c.eig_max} for c in self.clusters]}


def plan(machine: Machine, parameters: Sequence[str], tables: Mapping[str, np.ndarray],
         index: Mapping[str, int]) -> CorrelationPlan:
    """Classify the correlated clusters among ``parameters``.

    Parameters
    ----------
    tables
        Per component its ``(G, n)`` variance table over the candidate grades.
    index
        Parameter name → column of the tables.
    """
    owner = machine.governing_component
    out = CorrelationPlan()
    for members in clusters_of(machine, parameters):
        corr = machine_correlation(machine, members)
        lam = np.linalg.eigvalsh(corr) if corr is not None else np.ones(len(members))
        comps = tuple(dict.fromkeys(owner[p] for p in members))
        if len(comps) > 1:
            reason = (f"parameters of components {', '.join(repr(c) for c in comps)} are correlated: the covariance "
                      "has cross terms in two grades at once, so P need not be monotone in each grade")
            out.clusters.append(Cluster(members, comps, False, reason, float(lam.min()), float(lam.max())))
            continue
        v = tables[comps[0]][:, [index[p] for p in members]]
        ratio = v / v[:1]
        common = bool(np.all(np.abs(ratio - ratio[:, :1]) <= RATIO_TOLERANCE * np.abs(ratio[:, :1])))
        reason = "" if common else (
            f"correlated parameters of component {comps[0]!r} ({members[0]}, ...) scale differently between its "
            "grades: its covariance need not grow with its grade")
        out.clusters.append(Cluster(members, comps, common, reason, float(lam.min()), float(lam.max())))
    return out


def apply(machine: Machine, the_plan: CorrelationPlan, parameters: tuple[str, ...], tables: dict[str, np.ndarray],
          jacobians: np.ndarray, bound: str = "upper") -> tuple[tuple[str, ...], dict[str, np.ndarray], np.ndarray]:
    """The problem's parameters, variance tables and Jacobians with the correlations folded in.

    Exact clusters become independent modes (same covariance); the others are scaled by
    ``λ_max`` (``bound="upper"``: a feasible surrogate) or ``λ_min`` (``"lower"``: a cost bound).
    """
    if bound not in ("upper", "lower"):
        raise AllocatorError(f"correlation bound: found {bound!r}; allowed: 'upper' or 'lower'")
    index = {p: i for i, p in enumerate(parameters)}
    tables = {c: t.copy() for c, t in tables.items()}
    drop: list[int] = []
    new_names: list[str] = []
    new_cols: list[np.ndarray] = []
    new_vars: list[tuple[str, np.ndarray]] = []
    for k, cl in enumerate(the_plan.clusters):
        cols = [index[p] for p in cl.parameters]
        if not cl.exact:
            factor = cl.eig_max if bound == "upper" else max(cl.eig_min, 0.0)
            for c in cl.components:
                tables[c][:, cols] *= factor
            continue
        comp = cl.components[0]
        v = tables[comp][:, cols]
        sd0 = np.sqrt(v[0])
        corr = machine_correlation(machine, cl.parameters)
        lam, vec = np.linalg.eigh(sd0[:, None] * corr * sd0[None, :])
        lam = np.clip(lam, 0.0, None)
        scale2 = v[:, 0] / v[0, 0]  # s(g)², common to the cluster
        drop.extend(cols)
        for m in range(len(cols)):
            new_names.append(f"correlated[{k}].mode{m}")
            new_cols.append(jacobians[:, :, cols] @ vec[:, m])
            new_vars.append((comp, scale2 * lam[m]))
    if not new_names:
        return parameters, tables, jacobians
    keep = [i for i in range(len(parameters)) if i not in set(drop)]
    names = tuple(parameters[i] for i in keep) + tuple(new_names)
    jac = np.concatenate([jacobians[:, :, keep], np.stack(new_cols, axis=-1)], axis=-1)
    out: dict[str, np.ndarray] = {}
    for c, t in tables.items():
        extra = np.zeros((t.shape[0], len(new_names)))
        for m, (comp, var) in enumerate(new_vars):
            if comp == c:
                extra[:, m] = var
        out[c] = np.concatenate([t[:, keep], extra], axis=1)
    return names, out, jac


class TrueEvaluator:
    """The true correlated first-order P at the constraints of a problem (no surrogate).

    Used to verify and improve a non-exact design: groups (position and tilt of one pose)
    combine by product, as in the problem.
    """

    def __init__(self, machine: Machine, parameters: Sequence[str], jacobians: np.ndarray, radius: float,
                 groups: Sequence[int] | None) -> None:
        self.machine = machine
        self.parameters = tuple(parameters)
        self.jacobians = jacobians
        self.radius = float(radius)
        self.groups = None if groups is None else np.asarray(groups)
        self.corr = machine_correlation(machine, self.parameters)

    def probabilities(self, grades: Mapping[str, int]) -> np.ndarray:
        """Per constraint the true P under ``grades`` (``J D C D Jᵀ``, no surrogate)."""
        from allocator.model.tolerances import sigmas

        sd = sigmas(self.machine, grades)
        d = np.array([sd[p] for p in self.parameters])
        scaled = self.jacobians * d
        corr = np.eye(len(d)) if self.corr is None else self.corr
        cov = scaled @ corr @ np.swapaxes(scaled, -1, -2)
        return np.asarray(ball_probability(cov, self.radius), dtype=float)

    def batch_values(self, sd: np.ndarray) -> np.ndarray:
        """Group values ``(b, n_groups)`` for a batch of standard-deviation vectors ``(b, n)``."""
        scaled = self.jacobians[None] * sd[:, None, None, :]  # (b, m, r, n)
        if self.corr is None:
            cov = scaled @ np.swapaxes(scaled, -1, -2)
        else:
            cov = scaled @ self.corr @ np.swapaxes(scaled, -1, -2)
        p = np.asarray(ball_probability(cov.reshape(-1, 3, 3), self.radius), dtype=float).reshape(sd.shape[0], -1)
        if self.groups is None:
            return p
        out = np.ones((p.shape[0], int(self.groups.max()) + 1))
        for i, g in enumerate(self.groups):
            out[:, g] *= p[:, i]
        return out

    def values(self, grades: Mapping[str, int]) -> np.ndarray:
        """Per group (or constraint) value of the true P under ``grades``."""
        p = self.probabilities(grades)
        if self.groups is None:
            return p
        out = np.ones(int(self.groups.max()) + 1)
        for i, g in enumerate(self.groups):
            out[g] *= p[i]
        return out

    def value(self, grades: Mapping[str, int]) -> float:
        return float(self.values(grades).min())


ENUMERATION_LIMIT = 200_000
"""Largest number of grade assignments the non-exact route enumerates (in cost order)."""


def cheapest_by_enumeration(evaluator: "TrueEvaluator", candidates: Mapping[str, Sequence[int]],
                            component_cost: Callable[[str, int], float], target: float,
                            chunk: int = 2048) -> dict[str, int] | None:
    """The least-cost assignment whose true P meets the target, by enumeration in cost order.

    Needs no monotonicity: every assignment cheaper than the one returned was evaluated
    and fails. ``component_cost(component, grade)`` is one component's cost; assignments are
    ordered by their cost above each component's cheapest candidate, a sum of non-negative
    terms, so that a fixed cost per component (1e14 beside premiums of 1e-4) does not round
    the premiums away as differences of totals would. None when there are more than
    :data:`ENUMERATION_LIMIT` assignments, or when none meets the target.
    """
    from allocator.model.tolerances import sigmas

    names = list(candidates)
    sizes = [len(candidates[c]) for c in names]
    total = int(np.prod(sizes))
    if total > ENUMERATION_LIMIT:
        return None
    machine = evaluator.machine
    # Per component and grade: its cost above the component's cheapest, and the σ it gives
    # the evaluator's parameters.
    comp_cost = []
    for c in names:
        own = np.array([float(component_cost(c, g)) for g in candidates[c]])
        comp_cost.append(own - own.min())
    owner = machine.governing_component
    col = {p: i for i, p in enumerate(evaluator.parameters)}
    sd_tab = []
    for c in names:
        tab = np.zeros((len(candidates[c]), len(col)))
        for gi, g in enumerate(candidates[c]):
            sd = sigmas(machine, {**{d: candidates[d][0] for d in names}, c: g})
            for p, i in col.items():
                if owner[p] == c:
                    tab[gi, i] = sd[p]
        sd_tab.append(tab)
    idx = np.stack(np.unravel_index(np.arange(total), sizes), axis=1)
    costs = sum(comp_cost[j][idx[:, j]] for j in range(len(names)))
    order = np.argsort(costs, kind="stable")
    for a in range(0, total, chunk):
        batch = idx[order[a:a + chunk]]
        d = sum(sd_tab[j][batch[:, j]] for j in range(len(names)))  # (b, n)
        ok = evaluator.batch_values(d).min(axis=1) >= target
        if ok.any():
            first = batch[int(np.argmax(ok))]
            return {c: int(candidates[c][first[j]]) for j, c in enumerate(names)}
    return None


def improve(evaluator: TrueEvaluator, grades: Mapping[str, int], candidates: Mapping[str, Sequence[int]],
            component_cost: Callable[[str, int], float], target: float) -> dict[str, int]:
    """Loosen one grade at a time (largest saving first) while the true P meets the target.

    Savings are one component's cost difference, not a difference of totals, which a fixed
    cost per component would round away.
    """
    current = dict(grades)
    while True:
        best: tuple[float, dict[str, int]] | None = None
        for c, gs in candidates.items():
            looser = [g for g in gs if g > current[c]]
            if not looser:
                continue
            trial = {**current, c: min(looser)}
            saving = float(component_cost(c, current[c])) - float(component_cost(c, trial[c]))
            if saving <= 0 or (best is not None and saving <= best[0]):
                continue
            if evaluator.value(trial) >= target:
                best = (saving, trial)
        if best is None:
            return current
        current = best[1]
