"""The abstract grade-allocation problem: grades, variances, costs and constraint Jacobians.

The problem knows nothing about machines. A constraint ``i`` is a first-order error map
``e = J_i δ`` (a station at a pose); component ``j`` at grade ``g`` gives every error
parameter it governs a variance; the covariance of ``e`` at constraint ``i`` is

    Σ_i(g) = J_i diag(fixed + Σ_j variances[j][g_j]) J_iᵀ,

and an assignment is feasible when ``min_i P(‖e_i‖ ≤ radius) ≥ target``. Constraints may be
joined in groups (``groups``): a group's value is the product of its members' probabilities,
a lower bound of their joint probability by the Gaussian correlation inequality (Royen
2014: centred Gaussian errors, symmetric convex sets), and an assignment is then feasible
when the smallest group value meets the target. A constraint with another radius ``θ`` is
stated with its map scaled by ``radius / θ``.

Because Σ_i is linear in the variances, it is a sum of precomputed 3×3 blocks
``A_ijg = J_i diag(variances[j][g]) J_iᵀ`` plus a fixed block, so evaluating many
candidates is a gather and a sum.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Iterable, Mapping, Sequence

import numpy as np

from allocator.errors import ModelError
from allocator.prob.gchisq import unchecked_ball_probability
from allocator.prob.screen import BallScreen, eigenvalues_3x3

__all__ = ["AllocationProblem"]

# Rows decided exactly before pass / fail screens are built (about 0.1 s of contour sums,
# several times the ~15 ms the screens cost, so that small searches never pay for them).
_SCREEN_AFTER = 50_000
# Smaller batches go straight to the contour sum: the screen's own array operations cost
# about as much as the rows they would save.
_SCREEN_ROWS = 128

_WHERE = "<AllocationProblem>"


def _fail(key: str, found: object, allowed: str) -> ModelError:
    return ModelError(_WHERE, key, found, allowed)


def _as_float_array(value: object, key: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise _fail(key, value, f"a real array of shape {shape}") from None
    if arr.shape != shape:
        raise _fail(key, f"shape {arr.shape}", f"shape {shape}")
    if not np.all(np.isfinite(arr)):
        raise _fail(key, "non-finite entries", "finite numbers only")
    arr.setflags(write=False)
    return arr


def _names(value: Iterable[str], key: str) -> tuple[str, ...]:
    names = tuple(value)
    if not names:
        raise _fail(key, names, "at least one name")
    for name in names:
        if not isinstance(name, str) or not name:
            raise _fail(key, name, "non-empty strings")
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise _fail(key, f"duplicates {dup}", "unique names")
    return names


@dataclass(frozen=True, eq=False)
class AllocationProblem:
    """A least-cost grade allocation problem on abstract first-order error maps.

    Parameters
    ----------
    parameters
        Names of the ``n`` error parameters, in the column order of ``jacobians``.
    components
        Names of the ``J`` components that receive a grade.
    grades
        Per component, its candidate grades (integers, strictly ascending; a lower
        grade number is tighter, i.e. has smaller variances).
    variances
        Per component ``j`` an array ``(G_j, n)``: the variance (mm² or rad²) of every
        error parameter at each candidate grade; zero for parameters the component
        does not govern. Must be non-decreasing in grade: together with Anderson's
        inequality this makes the probability monotone, which the exact search uses.
    costs
        Per component an array ``(G_j,)``: the cost of each candidate grade. Tighter
        grades usually cost more, but that is not required.
    fixed_variance
        ``(n,)`` variance of the parameters governed by no component.
    jacobians
        ``(m, 3, n)`` first-order error maps, one per constraint (mm per parameter unit).
    constraint_names
        ``m`` names of the constraints, e.g. ``"station3@pose12"``.
    radius
        Allowed volumetric error (mm), > 0.
    target
        Required probability, in (0, 1).
    groups
        Optional, ``m`` group labels (ints), one per constraint; constraints with the same
        label must hold jointly, through the product of their probabilities. ``None``
        (the default) makes every constraint a group of its own.

    Raises
    ------
    ModelError
        When any field has the wrong shape, a non-finite value, a negative variance,
        variances that decrease with grade, or a target outside (0, 1).
    """

    parameters: tuple[str, ...]
    components: tuple[str, ...]
    grades: tuple[tuple[int, ...], ...]
    variances: tuple[np.ndarray, ...]
    costs: tuple[np.ndarray, ...]
    fixed_variance: np.ndarray
    jacobians: np.ndarray
    constraint_names: tuple[str, ...]
    radius: float
    target: float
    groups: tuple[int, ...] | None = None
    # Derived caches (set in __post_init__; excluded from init, repr and comparison).
    _fixed_blocks: np.ndarray = field(init=False, repr=False)
    _blocks: tuple[np.ndarray, ...] = field(init=False, repr=False)
    _offsets: np.ndarray = field(init=False, repr=False)
    _blocks_by_grade: np.ndarray = field(init=False, repr=False)
    _group_index: np.ndarray | None = field(init=False, repr=False)
    # Screens for meets_target ("table", built lazily) and the rows counted towards them.
    _screens: dict = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        parameters = _names(self.parameters, "parameters")
        components = _names(self.components, "components")
        constraint_names = _names(self.constraint_names, "constraint_names")
        n, n_comp, m = len(parameters), len(components), len(constraint_names)
        set_(self, "parameters", parameters)
        set_(self, "components", components)
        set_(self, "constraint_names", constraint_names)

        for key, seq in (("grades", self.grades), ("variances", self.variances), ("costs", self.costs)):
            if len(tuple(seq)) != n_comp:
                raise _fail(key, f"{len(tuple(seq))} entries", f"one per component ({n_comp})")

        grades: list[tuple[int, ...]] = []
        for name, gs in zip(components, self.grades):
            gs = tuple(gs)
            if not gs:
                raise _fail(f"grades[{name}]", gs, "at least one candidate grade")
            for g in gs:
                if isinstance(g, bool) or not isinstance(g, (int, np.integer)):
                    raise _fail(f"grades[{name}]", g, "integers")
            gs = tuple(int(g) for g in gs)
            if any(b <= a for a, b in zip(gs, gs[1:])):
                raise _fail(f"grades[{name}]", gs, "strictly ascending grade numbers")
            grades.append(gs)
        set_(self, "grades", tuple(grades))

        variances: list[np.ndarray] = []
        costs: list[np.ndarray] = []
        for name, gs, var, cost in zip(components, grades, self.variances, self.costs):
            var = _as_float_array(var, f"variances[{name}]", (len(gs), n))
            if np.any(var < 0):
                raise _fail(f"variances[{name}]", f"min {var.min():.3g}", "variances >= 0")
            drop = np.diff(var, axis=0)
            if np.any(drop < 0):
                g_at, k_at = np.unravel_index(np.argmin(drop), drop.shape)
                raise _fail(
                    f"variances[{name}]",
                    f"variance of {parameters[k_at]} falls from grade {gs[g_at]} to {gs[g_at + 1]}",
                    "variances non-decreasing in grade (looser grade, larger variance)",
                )
            cost = _as_float_array(cost, f"costs[{name}]", (len(gs),))
            variances.append(var)
            costs.append(cost)
        set_(self, "variances", tuple(variances))
        set_(self, "costs", tuple(costs))
        # Totals, and the costs above each component's cheapest grade, must be floats.
        with np.errstate(over="ignore"):
            reach = 2.0 * float(sum(np.max(np.abs(c)) for c in costs))
        if not math.isfinite(reach):
            raise _fail("costs", "totals beyond the floating-point range",
                        "costs whose magnitudes, summed over the components, stay below 8.9e307")

        fixed = _as_float_array(self.fixed_variance, "fixed_variance", (n,))
        if np.any(fixed < 0):
            raise _fail("fixed_variance", f"min {fixed.min():.3g}", "variances >= 0")
        set_(self, "fixed_variance", fixed)

        jac = _as_float_array(self.jacobians, "jacobians", (m, 3, n))
        set_(self, "jacobians", jac)

        try:
            radius = float(self.radius)
            target = float(self.target)
        except (TypeError, ValueError):
            raise _fail("radius/target", (self.radius, self.target), "real numbers") from None
        if not (math.isfinite(radius) and radius > 0):
            raise _fail("radius", self.radius, "a finite radius > 0 (mm)")
        if not (0.0 < target < 1.0):
            raise _fail("target", self.target, "a probability in (0, 1)")
        set_(self, "radius", radius)
        set_(self, "target", target)

        if self.groups is None:
            set_(self, "_group_index", None)
        else:
            labels = tuple(self.groups)
            if len(labels) != m or any(isinstance(g, bool) or not isinstance(g, (int, np.integer)) for g in labels):
                raise _fail("groups", labels, f"{m} integer labels, one per constraint")
            labels = tuple(int(g) for g in labels)
            set_(self, "groups", labels)
            _, index = np.unique(np.array(labels), return_inverse=True)
            set_(self, "_group_index", None if len(set(labels)) == m else index)

        # Blocks A_ijg = J_i diag(v_jg) J_iᵀ, stored per component as (m, G_j, 3, 3).
        set_(self, "_fixed_blocks", np.einsum("irk,k,isk->irs", jac, fixed, jac))
        blocks = tuple(np.einsum("irk,gk,isk->igrs", jac, v, jac) for v in variances)
        set_(self, "_blocks", blocks)
        set_(self, "_offsets", np.concatenate([[0], np.cumsum([len(g) for g in grades])]).astype(np.int64))
        # (N, m, 3, 3): every flat grade's blocks at every constraint, for batched gathers.
        set_(self, "_blocks_by_grade", np.ascontiguousarray(np.moveaxis(np.concatenate(blocks, axis=1), 1, 0)))
        set_(self, "_screens", {"rows": 0})

    # ------------------------------------------------------------------ sizes
    @property
    def n_parameters(self) -> int:
        """Number of error parameters ``n``."""
        return len(self.parameters)

    @property
    def n_components(self) -> int:
        """Number of components ``J``."""
        return len(self.components)

    @property
    def n_constraints(self) -> int:
        """Number of constraints ``m``."""
        return len(self.constraint_names)

    @property
    def n_grades(self) -> tuple[int, ...]:
        """Number of candidate grades ``G_j`` per component."""
        return tuple(len(g) for g in self.grades)

    @property
    def n_assignments(self) -> int:
        """Number of grade assignments, ``Π_j G_j``."""
        return math.prod(self.n_grades)

    @property
    def offsets(self) -> np.ndarray:
        """Start of each component's block in the flat one-hot vector (length ``J + 1``)."""
        return self._offsets

    @property
    def fixed_blocks(self) -> np.ndarray:
        """``(m, 3, 3)`` covariance contributed by the ungoverned parameters."""
        return self._fixed_blocks

    @property
    def blocks(self) -> tuple[np.ndarray, ...]:
        """Per component ``(m, G_j, 3, 3)`` covariance blocks ``J_i diag(v_jg) J_iᵀ``."""
        return self._blocks

    @property
    def flat_costs(self) -> np.ndarray:
        """Costs in the flat one-hot order (component-major, grade-minor)."""
        return np.concatenate(self.costs)

    @property
    def cost_scale(self) -> float:
        """``Σ_j max_g |c_jg|``: the largest magnitude a total cost can reach."""
        return float(sum(np.max(np.abs(c)) for c in self.costs))

    @property
    def flat_blocks(self) -> np.ndarray:
        """``(m, N, 3, 3)`` blocks in the flat one-hot order, ``N = Σ_j G_j``."""
        return np.concatenate(self._blocks, axis=1)

    # ------------------------------------------------------------ conversions
    def with_target(self, target: float) -> "AllocationProblem":
        """The same problem with another probability target."""
        return dataclasses.replace(self, target=target)

    def indices_of(self, grades: Mapping[str, int]) -> np.ndarray:
        """Grade indices (0 = tightest candidate) of an assignment given by grade numbers.

        Raises
        ------
        ModelError
            When a component is missing or a grade is not among its candidates.
        """
        missing = [c for c in self.components if c not in grades]
        if missing:
            raise _fail("grades", f"no grade for {missing}", "one grade per component")
        idx = np.empty(self.n_components, dtype=np.int64)
        for j, (name, gs) in enumerate(zip(self.components, self.grades)):
            g = grades[name]
            if g not in gs:
                raise _fail(f"grades[{name}]", g, f"one of {list(gs)}")
            idx[j] = gs.index(g)
        return idx

    def grades_of(self, indices: Sequence[int]) -> dict[str, int]:
        """Grade numbers, keyed by component, of an assignment given by grade indices."""
        return {name: gs[int(k)] for name, gs, k in zip(self.components, self.grades, indices)}

    def tightest(self) -> np.ndarray:
        """Grade indices of the all-tightest assignment."""
        return np.zeros(self.n_components, dtype=np.int64)

    def loosest(self) -> np.ndarray:
        """Grade indices of the all-loosest assignment."""
        return np.array(self.n_grades, dtype=np.int64) - 1

    def cheapest(self) -> np.ndarray:
        """Grade indices of each component's cheapest grade (the tightest of equal costs);
        its cost ``Σ_j min_g c_jg`` is below every assignment's."""
        return np.array([int(np.argmin(c)) for c in self.costs], dtype=np.int64)

    # ------------------------------------------------------------- evaluation
    def cost(self, indices: np.ndarray) -> np.ndarray | float:
        """Cost of one assignment ``(J,)`` or a batch ``(b, J)`` of grade indices."""
        idx = np.asarray(indices, dtype=np.int64)
        batch = np.atleast_2d(idx)
        total = np.zeros(batch.shape[0])
        for j, c in enumerate(self.costs):
            total += c[batch[:, j]]
        return float(total[0]) if idx.ndim == 1 else total

    def cost_floors(self) -> np.ndarray:
        """Per component, its cheapest grade's cost ``min_g c_jg``: every assignment costs at
        least their sum, and costs measured from them drop a constant per component."""
        return np.array([float(np.min(c)) for c in self.costs])

    def usable_floors(self) -> np.ndarray:
        """Per component, the least cost of a grade that some passing assignment can use.

        A grade can be used only if it passes with every other component at its tightest
        grade (P falls as any grade loosens), so a cheap grade that never passes (a credit
        on a grade too loose for the target) does not set the floor. Where even the
        tightest grades fail, ``min_g c_jg``.
        """
        tight = self.tightest()
        points = np.repeat(tight[None, :], int(self.offsets[-1]), axis=0)
        for j in range(self.n_components):
            points[self.offsets[j]:self.offsets[j + 1], j] = np.arange(self.n_grades[j])
        ok = np.asarray(self.meets_target(points))
        floors = self.cost_floors()
        for j, c in enumerate(self.costs):
            usable = ok[self.offsets[j]:self.offsets[j + 1]]
            if usable.any():
                floors[j] = float(np.min(c[usable]))
        return floors

    def excess(self, indices: np.ndarray, floors: np.ndarray | None = None) -> np.ndarray | float:
        """Cost above the cheapest grades, ``Σ_j (c_jg − floor_j)``, of one assignment or a batch.

        ``floors`` defaults to ``min_g c_jg`` (:meth:`usable_floors` gives tighter ones). A sum
        of terms each rounded relative to itself: a large fixed cost per component drops out
        instead of setting the rounding, as it does in :meth:`cost`.
        """
        idx = np.asarray(indices, dtype=np.int64)
        batch = np.atleast_2d(idx)
        total = np.zeros(batch.shape[0])
        floors = self.cost_floors() if floors is None else floors
        for j, c in enumerate(self.costs):
            total += (c - floors[j])[batch[:, j]]
        return float(total[0]) if idx.ndim == 1 else total

    def summation_error(self, size: float | np.ndarray) -> float | np.ndarray:
        """A bound on the rounding of :meth:`cost` (or :meth:`excess`) where the terms'
        magnitudes sum to ``size``: a sum of ``J`` terms is off by less than ``(J − 1)·ε/2·size``."""
        return self.n_components * float(np.finfo(float).eps) * size

    def covariances(self, indices: np.ndarray) -> np.ndarray:
        """Covariances ``(m, 3, 3)`` of one assignment, or ``(b, m, 3, 3)`` of a batch."""
        idx = np.asarray(indices, dtype=np.int64)
        batch = np.atleast_2d(idx)
        # One gather over the flat (grade-major) blocks and one sum over components.
        flat = batch + self._offsets[None, :-1]
        cov = self._blocks_by_grade[flat].sum(axis=1) + self._fixed_blocks[None]
        return cov[0] if idx.ndim == 1 else cov

    def probabilities(self, indices: np.ndarray) -> np.ndarray:
        """``P(‖e_i‖ ≤ radius)`` per constraint: ``(m,)`` for one assignment, ``(b, m)`` for a batch."""
        cov = self.covariances(indices)
        flat = cov.reshape(-1, 3, 3)
        # The covariances are sums of the blocks J D Jᵀ checked when the problem was made, so
        # ball_probability's input checks (a third of its time in the searches) are skipped;
        # the values are the same bits.
        p = unchecked_ball_probability(np.ascontiguousarray(flat, dtype=float), float(self.radius))
        return p.reshape(cov.shape[:-2])

    def combine(self, probabilities: np.ndarray) -> np.ndarray:
        """Per-constraint probabilities ``(..., m)`` → per-group values ``(..., n_groups)``.

        A group's value is the product of its members' probabilities (the Gaussian
        correlation bound of their joint probability); without groups it is the identity.
        """
        p = np.asarray(probabilities, dtype=float)
        if self._group_index is None:
            return p
        n_groups = int(self._group_index.max()) + 1
        out = np.ones(p.shape[:-1] + (n_groups,))
        for i, g in enumerate(self._group_index):
            out[..., g] *= p[..., i]
        return out

    def min_probability(self, indices: np.ndarray) -> np.ndarray | float:
        """The smallest group value (the smallest probability without groups), per assignment."""
        p = self.combine(self.probabilities(indices))
        return float(p.min()) if p.ndim == 1 else p.min(axis=1)

    def meets_target(self, indices: np.ndarray) -> np.ndarray | bool:
        """Whether the smallest group value reaches the target, per assignment.

        The same answer as ``min_probability(indices) >= target``. Where a certificate
        settles a probability (:class:`allocator.prob.screen.BallScreen`), the contour
        integral is skipped. An assignment with one constraint certainly below the target
        fails without the others being evaluated.
        """
        idx = np.asarray(indices, dtype=np.int64)
        ok = self.covariances_meet(self.covariances(np.atleast_2d(idx)))
        return bool(ok[0]) if idx.ndim == 1 else ok

    def covariances_meet(self, cov: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """Whether each point's groups all reach the target, from its covariances.

        Parameters
        ----------
        cov
            ``(b, r, 3, 3)`` covariances of ``b`` points at the constraints ``rows``.
        rows
            Constraint indices, whole groups only; default all ``m``.

        Returns
        -------
        numpy.ndarray
            Boolean ``(b,)``.
        """
        b, r = cov.shape[:2]
        flat = np.ascontiguousarray(cov, dtype=float).reshape(-1, 3, 3)
        label = None if self._group_index is None else (
            self._group_index if rows is None else self._group_index[np.asarray(rows)])
        table = self._screens.get("table")
        if table is None and len(flat) >= _SCREEN_ROWS:
            # Only batches the screens would serve count towards building them.
            self._screens["rows"] += len(flat)
            if self._screens["rows"] >= _SCREEN_AFTER:
                table = self._screens["table"] = self._build_screens()
        if table is None or len(flat) < _SCREEN_ROWS:
            prob = unchecked_ball_probability(flat, self.radius).reshape(b, r)
            return self._group_values(prob, label).min(axis=1) >= self.target
        # A member below the target fails its group (the other factors are ≤ 1); a group
        # whose members all pass target^(1/size) passes.
        # One eigendecomposition serves the fail level and every pass level.
        lam = eigenvalues_3x3(flat)
        single_pass, sure_fail = (v.reshape(b, r) for v in table["fail"].decide_eigenvalues(lam))
        point_fails = sure_fail.any(axis=1)
        size = table["size"] if rows is None else table["size"][np.asarray(rows)]
        sure_pass = single_pass & (size == 1)[None, :]
        for level_size, screen in table["pass"].items():
            at = np.flatnonzero(size == level_size)
            if len(at):
                part = lam.reshape(b, r, 3)[:, at].reshape(-1, 3)
                sure_pass[:, at] = screen.decide_eigenvalues(part)[0].reshape(b, -1)
        if label is not None:
            groups = np.unique(label)
            whole = np.ones((b, r), dtype=bool)
            for g in groups:
                members = label == g
                whole[:, members] = sure_pass[:, members].all(axis=1)[:, None]
            sure_pass = whole
        need = ~sure_pass & ~point_fails[:, None]
        prob = np.ones((b, r))
        if need.any():
            prob[need] = unchecked_ball_probability(flat[need.ravel()], self.radius)
        return ~point_fails & (self._group_values(prob, label).min(axis=1) >= self.target)

    def _group_values(self, prob: np.ndarray, label: np.ndarray | None) -> np.ndarray:
        """Group products ``(b, groups)`` of probabilities ``(b, r)`` whose rows carry ``label``."""
        if label is None:
            return prob
        return np.stack([prob[:, label == g].prod(axis=1) for g in np.unique(label)], axis=1)

    def _build_screens(self) -> dict:
        """The screens, built whole before they are published (one assignment), so that a
        thread sharing the problem sees either none or all of them."""
        sizes = np.ones(self.n_constraints, dtype=np.int64)
        if self._group_index is not None:
            sizes = np.bincount(self._group_index)[self._group_index]
        # Members of a group of k pass it together when each reaches target^(1/k).
        return {"fail": BallScreen(self.radius, self.target), "size": sizes,
                "pass": {int(k): BallScreen(self.radius, self.target ** (1.0 / k))
                         for k in np.unique(sizes) if k > 1}}

    def variance_vector(self, indices: Sequence[int]) -> np.ndarray:
        """``(n,)`` variance of every error parameter under an assignment."""
        v = self.fixed_variance.copy()
        for j, k in enumerate(indices):
            v += self.variances[j][int(k)]
        return v

    def variance_shares(self, indices: Sequence[int], constraint: int) -> dict[str, float]:
        """Share of ``E‖e‖² = trace Σ_i`` contributed by each component (and ``"fixed"``).

        This is the designer's view of which components bind at a constraint.
        """
        parts = {name: float(np.trace(self._blocks[j][constraint, int(indices[j])]))
                 for j, name in enumerate(self.components)}
        parts["fixed"] = float(np.trace(self._fixed_blocks[constraint]))
        total = sum(parts.values())
        if total <= 0:
            return {k: 0.0 for k in parts}
        return {k: v / total for k, v in parts.items()}
