"""Tangent cuts from the log-concavity of the probability in the log-variances.

Write every variance of the problem as ``v = e^u``: the variance ``variances[j][g, k]``
that component ``j`` gives parameter ``k`` at grade ``g`` is its own coordinate ``u_jk``
(a parameter governed by two components gets two coordinates, whose variances add), and
``Σ_i(u) = Σ_jk e^{u_jk} J_i[:, k] J_i[:, k]ᵀ + fixed``.

**Theorem.** ``u ↦ log P(‖e_i‖ ≤ r)`` is concave.

*Proof.* Let ``D, D'`` be diagonal with entries ``e^u``, ``e^{u'}``; their geometric mean
``D # D'`` has entries ``e^{(u+u')/2}``. (The fixed variances are coordinates of ``u`` held
constant; a concave function stays concave on such a slice, so they need no extra care.)
``Φ(D) = J D Jᵀ`` is a positive linear map, so
``Φ(D # D') ⪯ Φ(D) # Φ(D')`` (Ando 1979), and P falls in the Loewner order (Anderson
1955): ``P(Φ(D # D')) ≥ P(A # B)`` with ``A = Φ(D)``, ``B = Φ(D')``. For every ``k``,
``λ₁(Λᵏ(A # B)) = λ₁(ΛᵏA # ΛᵏB) ≤ (λ₁(ΛᵏA) λ₁(ΛᵏB))^{1/2}`` (the geometric mean is
monotone and commutes with antisymmetric powers), i.e. the log-eigenvalues of ``A # B``
are majorised by ``m = (ℓ(A) + ℓ(B)) / 2``, the mean of the sorted log-eigenvalues. Now
``f(ℓ) = P(Σ_k e^{ℓ_k} Z_k² ≤ r²)`` is log-concave: ``{(ℓ, w) : Σ_k e^{ℓ_k + w_k} ≤ r²}``
is convex, ``w_k = log Z_k²`` has the log-concave density ``∝ exp(w/2 − e^w / 2)``, and
marginals of log-concave functions are log-concave (Prékopa 1973). Being symmetric,
``log f`` is also Schur-concave, so ``log P(A # B) = log f(ℓ(A # B)) ≥ log f(m) ≥
(log P(A) + log P(B)) / 2``. Midpoint concavity and continuity give concavity. ∎

A concave function lies below its tangent planes, so for any point ``ū``, every
assignment that meets ``P_i ≥ p`` satisfies

    Σ_jk w_ijk (u_jk − ū_jk) ≤ log P_i(ū) − log p,    w_ijk = −∂ log P_i / ∂u_jk ≥ 0,

which is linear in the grade one-hot vector: column ``(j, g)`` has the coefficient
``Σ_k w_ijk (log variances[j][g, k] − ū_jk)``. A group (product of probabilities) is the
sum of its members' cuts. Unlike the hull cuts, which hold for every covariance with
``P ≥ p`` and so must admit rank-one ones, these cuts touch the feasible set: the cut at
a boundary point is tight there. A fractional one-hot vector is read as the point whose
``u`` is the mixture of its grades' log-variances (the geometric mean of the variances),
which is where the linear row is evaluated.

A grade whose variance is zero has ``u = −∞``: the cut holds for it whatever the others
are. Its coefficient is set just low enough that the row holds there for every choice of
the other components.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from allocator.allocation.problem import AllocationProblem
from allocator.prob.gchisq import unchecked_ball_probability, unchecked_ball_probability_gradient

__all__ = ["Tangent", "TangentCuts"]

# Tangent points where some probability falls below this are moved towards the tightest
# grades first: the contour's absolute error (1e-12) is then a small relative error in
# log P and in its gradient.
_SMALLEST_P = 1e-6
# Relative slack on the right-hand side, for the rounding in P, its gradient and the sums.
_SLACK = 1e-9


@dataclass(frozen=True)
class Tangent:
    """A tangent plane of one group's ``log P``, free of the target.

    Every assignment with group value ``≥ p`` satisfies
    ``coefficients · x ≤ log_value − log p`` (one-hot ``x``), with the ``infinite``
    columns (grades of variance zero) at ``−∞``.
    """

    coefficients: np.ndarray
    infinite: np.ndarray
    log_value: float
    group: int


class TangentCuts:
    """Separator of tangent cuts for one allocation problem.

    Parameters
    ----------
    problem
        The allocation problem. Its grade one-hot columns are in ``problem.offsets`` order.
    """

    def __init__(self, problem: AllocationProblem) -> None:
        self.problem = problem
        self.n_columns = int(problem.offsets[-1])
        self.component = np.repeat(np.arange(problem.n_components), problem.n_grades)
        variances = np.concatenate(problem.variances, axis=0)  # (N, n)
        governed = np.stack([(v > 0).any(axis=0) for v in problem.variances])  # (J, n)
        # One coordinate per (component, parameter) pair the component governs.
        self.pair_component, self.pair_parameter = np.nonzero(governed)
        K = len(self.pair_parameter)
        own = self.component[:, None] == self.pair_component[None, :]  # (N, K)
        var = np.where(own, variances[:, self.pair_parameter], 0.0)
        self.own = own
        self.pair_variance = var
        self.zero = own & (var <= 0)
        self.has_zero = bool(self.zero.any())
        self.pair_log = np.where(own & (var > 0), np.log(np.where(var > 0, var, 1.0)), 0.0)
        self.scatter = np.zeros((K, problem.n_parameters))
        self.scatter[np.arange(K), self.pair_parameter] = 1.0
        index = problem._group_index
        self.group = np.arange(problem.n_constraints) if index is None else np.asarray(index)
        self.n_groups = int(self.group.max()) + 1
        # Constraint → group incidence (m, groups): a group's cut is the sum of its members'.
        self.members = (self.group[:, None] == np.arange(self.n_groups)[None, :]).astype(float)
        self.starts = problem.offsets[:-1]
        self.log_target = math.log(problem.target)
        self.evaluations = 0

    # ----------------------------------------------------------------- points
    def onehot(self, indices: np.ndarray) -> np.ndarray:
        """The one-hot vector ``(N,)`` of an assignment given by grade indices."""
        x = np.zeros(self.n_columns)
        x[self.problem.offsets[:-1] + np.asarray(indices, dtype=np.int64)] = 1.0
        return x

    def point_variances(self, x: np.ndarray) -> np.ndarray:
        """Variance ``(K,)`` per governed (component, parameter) pair at the point of ``x``.

        The geometric mean of the grades' variances, weighted by the (fractional) one-hot
        ``x``; the arithmetic mean where a grade with weight has variance zero (any point
        is a valid tangent point). A batch ``(b, N)`` gives ``(b, K)``.
        """
        p = self.problem
        xs = np.clip(np.atleast_2d(np.asarray(x, dtype=float)), 0.0, None)
        total = np.add.reduceat(xs, p.offsets[:-1], axis=1)
        total = np.where(total > 0, total, 1.0)
        lam = xs / total[:, self.component]
        out = np.exp(lam @ self.pair_log)
        if self.has_zero:
            zero_used = ((lam > 0).astype(float) @ self.zero) > 0
            if zero_used.any():
                out = np.where(zero_used, lam @ self.pair_variance, out)
        return out[0] if np.asarray(x).ndim == 1 else out

    def _covariances(self, vpair: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        p = self.problem
        jac = p.jacobians if rows is None else p.jacobians[rows]
        total = np.atleast_2d(vpair) @ self.scatter + p.fixed_variance  # (b, n)
        return np.einsum("irk,bk,isk->birs", jac, total, jac)

    def _rows(self, groups: np.ndarray | None) -> np.ndarray | None:
        """The constraints of ``groups`` (all when None)."""
        if groups is None or self.problem._group_index is None:
            return groups
        return np.flatnonzero(self.members[:, groups].any(axis=1))

    def _combine(self, prob: np.ndarray, rows: np.ndarray | None, groups: np.ndarray | None) -> np.ndarray:
        """``log`` of the group products ``(..., groups)`` of probabilities ``(..., rows)``."""
        if rows is None:
            values = self.problem.combine(prob)
        elif self.problem._group_index is None:
            values = prob
        else:
            member = self.group[rows]
            values = np.stack([prob[..., member == g].prod(axis=-1) for g in groups], axis=-1)
        return np.log(np.maximum(values, 1e-300))

    def log_values(self, x: np.ndarray, groups: np.ndarray | None = None) -> np.ndarray:
        """``Σ log P_i`` per group at the point of ``x`` (exact at one-hot vectors); batches ``(b, N)``.

        ``groups`` (indices) restricts the evaluation to those groups, in that order.
        """
        rows = self._rows(groups)
        cov = self._covariances(self.point_variances(np.atleast_2d(x)), rows)
        b = cov.shape[0]
        prob = unchecked_ball_probability(cov.reshape(-1, 3, 3), self.problem.radius).reshape(b, -1)
        self.evaluations += b
        out = self._combine(prob, rows, groups)
        return out[0] if np.asarray(x).ndim == 1 else out

    def meets(self, x: np.ndarray, groups: np.ndarray | None = None) -> np.ndarray:
        """Whether the points of a batch ``(b, N)`` reach the target in ``groups`` (default all).

        The same answer as comparing the group values at those points with the target,
        screened as in :meth:`AllocationProblem.meets_target`.
        """
        rows = self._rows(groups)
        cov = self._covariances(self.point_variances(np.atleast_2d(x)), rows)
        self.evaluations += cov.shape[0]
        return self.problem.covariances_meet(cov, rows)

    def _gradient(self, vpair: np.ndarray, rows: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        self.evaluations += 1
        return unchecked_ball_probability_gradient(self._covariances(vpair, rows)[0], self.problem.radius)

    # ------------------------------------------------------------------- cuts
    def cuts(self, x: np.ndarray, *, violated_only: bool = True, tolerance: float = 0.0,
             groups: np.ndarray | None = None) -> list[tuple[np.ndarray, float]]:
        """Tangent cuts ``a·x ≤ b`` at the point of ``x``, one per group.

        Parameters
        ----------
        x
            A one-hot vector of an assignment, or a fractional one (an LP point).
        violated_only
            Return only the cuts whose tangent point fails by more than ``tolerance`` (in
            log-probability). The tangent point is ``x``'s own, moved towards the tightest
            grades when some probability there is below 1e-6; with weight on a grade of
            variance zero the row then need not be violated by ``x`` itself.
        tolerance
            See ``violated_only``.
        groups
            Consider only these groups (indices); default all. A group that passes at both
            ends of a segment passes along it (concavity), so a line search between a
            passing point and ``x`` needs only the groups that fail at ``x``.

        Returns
        -------
        list of (numpy.ndarray, float)
            Coefficients ``(N,)`` and right-hand side; every assignment that meets the
            target satisfies every returned row.
        """
        return [self.finish(part) for part in self.tangents(x, violated_only=violated_only, tolerance=tolerance,
                                                            groups=groups)]

    def tangents(self, x: np.ndarray, *, violated_only: bool = True, tolerance: float = 0.0,
                 groups: np.ndarray | None = None) -> list[Tangent]:
        """The tangent planes behind :meth:`cuts`, free of the target (same arguments).

        A plane holds for every target: :meth:`finish` makes it a row for this problem's
        target, so that a Pareto front or a budget search reuses it at the next target.
        """
        p = self.problem
        rows = self._rows(groups)
        vpair = self.point_variances(x)
        prob, grad = self._gradient(vpair, rows)
        if prob.min() < _SMALLEST_P:
            vpair, prob, grad = self._lift(x)
            rows = groups = None
        jac = p.jacobians if rows is None else p.jacobians[rows]
        members = self.members if rows is None else self.members[rows]
        log_group = self._combine(prob, rows, groups)
        rhs_all = log_group - self.log_target
        label = np.arange(self.n_groups) if groups is None else np.asarray(groups)
        pick = np.flatnonzero(rhs_all < -tolerance) if violated_only else np.arange(len(label))
        if not len(pick):
            return []
        wanted = label[pick]
        # −∂ log P_i / ∂u_jk = −v̄_jk j_ikᵀ G_i j_ik / P_i ≥ 0 (G is negative semi-definite).
        # A probability that underflowed to 0 gives no slope (0, not 0/0).
        slope = -np.einsum("irk,irs,isk->ik", jac, grad, jac)
        s = np.divide(slope, prob[:, None], out=np.zeros_like(slope), where=prob[:, None] > 0)  # (rows, n)
        s = np.maximum(s, 0.0)[:, self.pair_parameter]  # (m, K)
        live = self.own & (vpair[None, :] > 0)
        with np.errstate(divide="ignore"):
            log_vb = np.log(vpair)
        finite = live & ~self.zero
        weight = np.where(finite, vpair[None, :] * (self.pair_log - np.where(vpair > 0, log_vb, 0.0)[None, :]), 0.0)
        coeff = weight @ (s.T @ members[:, wanted])  # (N, wanted groups)
        if self.has_zero:
            infinite = ((live & self.zero).astype(float) @ ((s.T > 0) @ members[:, wanted])) > 0
        else:
            infinite = np.zeros(coeff.shape, dtype=bool)
        return [Tangent(coeff[:, k], infinite[:, k], float(log_group[q]), int(wanted[k])) for k, q in enumerate(pick)]

    def finish(self, plane: Tangent) -> tuple[np.ndarray, float]:
        """The row ``a·x ≤ b`` of a tangent plane at this problem's target.

        ``−∞`` coefficients (grades of variance zero) become finite ones that keep the row
        valid, and a relative slack is added to the right-hand side.
        """
        a, inf, rhs = plane.coefficients, plane.infinite, plane.log_value - self.log_target
        offs = self.problem.offsets
        J = self.problem.n_components
        top = np.maximum.reduceat(np.where(inf, -np.inf, a), self.starts)
        top = np.where(np.isfinite(top), top, 0.0)
        if inf.any():
            a = a.copy()
            for j in range(J):
                seg = slice(offs[j], offs[j + 1])
                if not inf[seg].any():
                    continue
                finite = a[seg][~inf[seg]]
                # With component j at such a grade the row holds for every other choice, and
                # j's largest coefficient (which the others' argument used) is unchanged.
                low = min(rhs - (top.sum() - top[j]) - 1.0, float(finite.min(initial=top[j])))
                a[seg] = np.where(inf[seg], low, a[seg])
        slack = _SLACK * (1.0 + float(np.abs(top).sum()) + abs(rhs))
        return a, rhs + slack

    def _lift(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Move the point towards the tightest grades until every probability is ≥ _SMALLEST_P."""
        tight = self.onehot(self.problem.tightest())
        lo, hi = 0.0, 1.0
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            prob, _ = self._gradient(self.point_variances((1.0 - mid) * tight + mid * x))
            if prob.min() >= _SMALLEST_P:
                lo = mid
            else:
                hi = mid
        vpair = self.point_variances((1.0 - lo) * tight + lo * x)
        prob, grad = self._gradient(vpair)
        return vpair, prob, grad
