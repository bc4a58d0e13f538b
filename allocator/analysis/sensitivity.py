"""Sensitivity of the volumetric error to the error parameters (paper §3.2, Eq. 6).

Workspace sensitivity (Eq. 6)::

    S_k = (1/V) ∫_V ∂e_v/∂δ_k (q, δ_b) dV ,   ∂e_v/∂δ = (e/‖e‖)ᵀ ∂e/∂δ (q, δ_b)

evaluated at the budget vector δ_b (e_v = ‖e‖ has no derivative at δ = 0), integrated by
a tensor Gauss–Legendre rule over the variable box. A linear parameter's S_k is
dimensionless (mm/mm), an angular one's is in mm/rad.

Local views at one pose: the gradient ∂e_v/∂δ_k at δ_b, the first-order Jacobian column
norms ‖J_k‖ (J = ∂e/∂δ at δ = 0), and the variance contributions
``c_k = σ_k² ‖J_k‖² / Σ_m σ_m² ‖J_m‖²`` — the share of E‖e‖² = trace(J diag σ² Jᵀ) owed
to parameter k under a tolerance scheme, which is what a designer acts on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from allocator.errors import AllocatorError
from allocator.kinematics.evaluate import evaluate_batch
from allocator.model.tolerances import DISTRIBUTIONS, variances
from allocator.kinematics.transforms import is_angular
from allocator.analysis.workspace import resolve_delta
from allocator.kinematics.errormodel import error_model

if TYPE_CHECKING:
    from allocator.model.machine import Machine


DEFAULT_LEVELS: tuple[tuple[int, ...], ...] = ((2, 2, 4), (4, 4, 8), (8, 8, 16), (12, 12, 24))


def split_linear_angular(values: Mapping[str, float]) -> tuple[dict[str, float], dict[str, float]]:
    """Split a parameter-keyed mapping into (linear, angular) parts, order kept."""
    lin = {k: float(v) for k, v in values.items() if not is_angular(k)}
    ang = {k: float(v) for k, v in values.items() if is_angular(k)}
    return lin, ang


def ranking(values: Mapping[str, float], top: int | None = None, *, by: str = "abs") -> list[tuple[str, float]]:
    """Parameters ordered from the largest value down.

    Parameters
    ----------
    values
        Parameter-keyed numbers (sensitivities, contributions …).
    top
        Keep only the first ``top`` (default: all).
    by
        ``"abs"`` (magnitude, the default: a sensitivity's sign is the budget sign's) or
        ``"value"`` (signed).
    """
    if by not in ("abs", "value"):
        raise AllocatorError(f"ranking: by = {by!r}; allowed: 'abs' or 'value'")
    key = (lambda kv: abs(kv[1])) if by == "abs" else (lambda kv: kv[1])
    ordered = sorted(((k, float(v)) for k, v in values.items()), key=key, reverse=True)
    return ordered if top is None else ordered[: int(top)]


# -- quadrature -------------------------------------------------------------------------

def gauss_legendre_box(bounds: np.ndarray, nodes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
    """Tensor Gauss–Legendre rule on a box.

    Exact for polynomials of degree ≤ 2·n_j − 1 in variable j.

    Parameters
    ----------
    bounds
        (d, 2) lower and upper bound of each variable.
    nodes
        Node count per variable.

    Returns
    -------
    points : ndarray, shape (Π n_j, d)
    weights : ndarray, shape (Π n_j,)
        Sum to the box volume.
    """
    bounds = np.asarray(bounds, dtype=float)
    if bounds.ndim != 2 or bounds.shape[1] != 2 or len(nodes) != bounds.shape[0]:
        raise AllocatorError(
            f"gauss_legendre_box: bounds shape {bounds.shape} and {len(nodes)} node counts; allowed: (d, 2) and d counts"
        )
    axes, ws = [], []
    for (lo, hi), n in zip(bounds, nodes):
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise AllocatorError(f"gauss_legendre_box: node count {n!r}; allowed: an integer >= 1")
        if not hi > lo:
            raise AllocatorError(f"gauss_legendre_box: range [{lo}, {hi}]; allowed: upper > lower")
        x, w = np.polynomial.legendre.leggauss(int(n))
        axes.append(0.5 * (hi - lo) * x + 0.5 * (hi + lo))
        ws.append(0.5 * (hi - lo) * w)
    grids = np.meshgrid(*axes, indexing="ij")
    wgrids = np.meshgrid(*ws, indexing="ij")
    points = np.stack([g.ravel() for g in grids], axis=1)
    weights = np.prod(np.stack([g.ravel() for g in wgrids], axis=1), axis=1)
    return points, weights


def _nodes(machine: "Machine", nodes: Sequence[int] | Mapping[str, int]) -> tuple[int, ...]:
    names = machine.variable_names
    if isinstance(nodes, Mapping):
        if set(nodes) != set(names):
            raise AllocatorError(f"nodes: found counts for {sorted(nodes)}; allowed: one count for each of {list(names)}")
        nodes = [nodes[n] for n in names]
    if len(nodes) != len(names):
        raise AllocatorError(f"nodes: found {len(nodes)} counts; allowed: {len(names)} (one per variable {list(names)})")
    return tuple(int(n) for n in nodes)


def ev_gradients(machine: "Machine", station: str | int, poses_internal: np.ndarray, delta: Mapping[str, float] | np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """e_v and ∂e_v/∂δ on a batch of internal poses, at δ (default: the budget vector).

    Returns
    -------
    ev : ndarray, shape (N,)
    grad : ndarray, shape (N, n_parameters)
    """
    model = error_model(machine, station)
    dvec = resolve_delta(model, delta)
    ev, _, grad = evaluate_batch(model.f_ev_and_gradients, np.atleast_2d(poses_internal), dvec)
    ev = ev.ravel()
    if np.any(ev <= 0) or not np.all(np.isfinite(grad)):
        bad = int(np.sum((ev <= 0) | ~np.all(np.isfinite(grad), axis=1)))
        raise AllocatorError(
            f"station {model.station.name}: e_v = 0 at {bad} of {len(ev)} poses, where ∂e_v/∂δ is undefined; allowed: a δ with e ≠ 0 everywhere (e.g. the budget vector)"
        )
    return ev, grad


# -- Eq. (6) ----------------------------------------------------------------------------

@dataclass
class Sensitivity:
    """Workspace-averaged ∂e_v/∂δ_k (paper Eq. 6) of one station.

    Attributes
    ----------
    station : str
    values : dict
        parameter → S_k (linear: mm/mm; angular: mm/rad).
    nodes : dict
        variable → Gauss–Legendre node count.
    mean_ev : float
        Workspace average of e_v (mm) by the same rule.
    """

    station: str
    values: dict[str, float]
    nodes: dict[str, int]
    mean_ev: float

    @property
    def linear(self) -> dict[str, float]:
        """S_k of the linear parameters (ex, ey, ez): the paper's Fig. 6(a)."""
        return split_linear_angular(self.values)[0]

    @property
    def angular(self) -> dict[str, float]:
        """S_k of the angular parameters (ax, ay, az), mm/rad: the paper's Fig. 6(b)."""
        return split_linear_angular(self.values)[1]

    def ranking(self, top: int | None = None, kind: str = "all") -> list[tuple[str, float]]:
        """Parameters by |S_k|, largest first; ``kind`` = ``"all"``, ``"linear"`` or ``"angular"``."""
        pick = {"all": self.values, "linear": self.linear, "angular": self.angular}
        if kind not in pick:
            raise AllocatorError(f"ranking: kind = {kind!r}; allowed: all, linear, angular")
        return ranking(pick[kind], top)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by parameter names."""
        return {
            "station": self.station,
            "nodes": dict(self.nodes),
            "rule": "tensor Gauss-Legendre",
            "mean_e_v_mm": self.mean_ev,
            "linear_mm_per_mm": self.linear,
            "angular_mm_per_rad": self.angular,
        }


def workspace_sensitivity(
    machine: "Machine",
    station: str | int,
    *,
    delta: Mapping[str, float] | np.ndarray | None = None,
    nodes: Sequence[int] | Mapping[str, int] = (12, 12, 24),
) -> Sensitivity:
    """Eq. (6): S_k = (1/V) ∫_V ∂e_v/∂δ_k dV by a tensor Gauss–Legendre rule.

    Parameters
    ----------
    machine
        The machine.
    station
        Station name or 1-based index.
    delta
        Where the gradient is taken (default: the budget vector).
    nodes
        Gauss–Legendre nodes per variable (order of :attr:`Machine.variable_names`, or a
        mapping). The integrand is smooth wherever e ≠ 0; see :func:`convergence`.

    Returns
    -------
    Sensitivity
    """
    counts = _nodes(machine, nodes)
    model = error_model(machine, station)
    points, weights = gauss_legendre_box(machine.bounds_internal(), counts)
    ev, grad = ev_gradients(machine, station, points, delta)
    w = weights / weights.sum()
    avg = w @ grad
    return Sensitivity(
        station=model.station.name,
        values={p: float(v) for p, v in zip(model.parameters, avg)},
        nodes=dict(zip(machine.variable_names, counts)),
        mean_ev=float(w @ ev),
    )


@dataclass
class Convergence:
    """S_k at increasing node counts, and the largest change between successive levels.

    Attributes
    ----------
    levels : list of dict
        variable → node count, per level.
    values : list of dict
        parameter → S_k, per level.
    max_abs_change : list of float
        max_k |S_k(level i+1) − S_k(level i)|, one fewer than the levels.
    """

    station: str
    levels: list[dict[str, int]]
    values: list[dict[str, float]]
    max_abs_change: list[float]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready table keyed by names."""
        return {
            "station": self.station,
            "levels": [
                {"nodes": lv, "S": vals, "max_abs_change_from_previous": (None if i == 0 else self.max_abs_change[i - 1])}
                for i, (lv, vals) in enumerate(zip(self.levels, self.values))
            ],
        }


def convergence(
    machine: "Machine",
    station: str | int,
    *,
    levels: Sequence[Sequence[int]] = DEFAULT_LEVELS,
    delta: Mapping[str, float] | np.ndarray | None = None,
) -> Convergence:
    """Eq. (6) at several node counts, to show the rule has converged."""
    if len(levels) < 2:
        raise AllocatorError(f"convergence: found {len(levels)} levels; allowed: at least 2")
    results = [workspace_sensitivity(machine, station, delta=delta, nodes=lv) for lv in levels]
    names = list(results[0].values)
    changes = [
        float(max(abs(b.values[k] - a.values[k]) for k in names)) for a, b in zip(results, results[1:])
    ]
    return Convergence(results[0].station, [r.nodes for r in results], [r.values for r in results], changes)


# -- local views ----------------------------------------------------------------------

@dataclass
class LocalSensitivity:
    """Sensitivities at one pose.

    Attributes
    ----------
    gradient : dict
        parameter → ∂e_v/∂δ_k at δ (mm/mm or mm/rad).
    column_norms : dict
        parameter → ‖J_k‖, the first-order Jacobian column norm at δ = 0.
    ev : float
        e_v at the pose for δ (mm).
    """

    station: str
    pose: dict[str, float]
    ev: float
    gradient: dict[str, float]
    column_norms: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by names."""
        return {
            "station": self.station,
            "pose": dict(self.pose),
            "e_v_mm": self.ev,
            "gradient": dict(self.gradient),
            "jacobian_column_norm": dict(self.column_norms),
        }


def _pose_internal(machine: "Machine", pose: Mapping[str, float] | np.ndarray) -> np.ndarray:
    if isinstance(pose, Mapping):
        return machine.pose_vector(pose)
    vec = np.asarray(pose, dtype=float).ravel()
    if vec.size != len(machine.variable_names):
        raise AllocatorError(f"pose: found {vec.size} values; allowed: {len(machine.variable_names)} ({list(machine.variable_names)})")
    return vec


def local_sensitivity(
    machine: "Machine",
    station: str | int,
    pose: Mapping[str, float] | np.ndarray,
    *,
    delta: Mapping[str, float] | np.ndarray | None = None,
) -> LocalSensitivity:
    """∂e_v/∂δ_k at δ (default: budget) and ‖J_k‖ at one pose.

    ``pose`` is a model-unit mapping (mm, deg) or an internal vector (mm, rad).
    """
    model = error_model(machine, station)
    q = _pose_internal(machine, pose)
    ev, grad = ev_gradients(machine, station, q[None, :], delta)
    norms = np.linalg.norm(model.jacobian(q), axis=0)
    return LocalSensitivity(
        station=model.station.name,
        pose=machine.pose_mapping(q),
        ev=float(ev[0]),
        gradient={p: float(g) for p, g in zip(model.parameters, grad[0])},
        column_norms={p: float(n) for p, n in zip(model.parameters, norms)},
    )


@dataclass
class VarianceContributions:
    """Shares of E‖e‖² = trace(Σ), Σ = J diag(σ²) Jᵀ, at one pose.

    Attributes
    ----------
    by_parameter : dict
        parameter → c_k in percent (sums to 100).
    by_component : dict
        component → sum of its parameters' c_k, percent.
    total : float
        trace(Σ) = E‖e‖² (mm²).
    ungoverned : list of str
        Parameters no component governs (σ taken as 0).
    """

    station: str
    pose: dict[str, float]
    scheme: str | dict[str, int]
    by_parameter: dict[str, float]
    by_component: dict[str, float]
    total: float
    ungoverned: list[str]

    def ranking(self, top: int | None = None) -> list[tuple[str, float]]:
        """Parameters by contribution, largest first."""
        return ranking(self.by_parameter, top, by="value")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by names."""
        return {
            "station": self.station,
            "pose": dict(self.pose),
            "scheme": self.scheme if isinstance(self.scheme, str) else dict(self.scheme),
            "mean_square_error_mm2": self.total,
            "by_parameter_percent": dict(self.by_parameter),
            "by_component_percent": dict(self.by_component),
            "ungoverned": list(self.ungoverned),
        }


def variance_contributions(
    machine: "Machine",
    station: str | int,
    pose: Mapping[str, float] | np.ndarray,
    scheme: str | Mapping[str, int],
    *,
    distribution: str = "normal",
) -> VarianceContributions:
    """c_k = σ_k² ‖J_k‖² / Σ_m σ_m² ‖J_m‖² (percent) at one pose under a scheme.

    Parameters
    ----------
    machine, station
        The machine and station.
    pose
        Model-unit mapping or internal vector.
    scheme
        A scheme name or a component → grade mapping.
    distribution
        ``"normal"`` (σ = t/6) or ``"uniform"`` (variance (t/2)²/3).
    """
    if distribution not in DISTRIBUTIONS:
        raise AllocatorError(f"distribution {distribution!r}; allowed: {', '.join(DISTRIBUTIONS)}")
    model = error_model(machine, station)
    q = _pose_internal(machine, pose)
    var_all = variances(machine, scheme, distribution)
    ungoverned = [p for p in model.parameters if p not in var_all]
    var = np.array([var_all.get(p, 0.0) for p in model.parameters])
    jac = model.jacobian(q)
    parts = var * np.sum(jac * jac, axis=0)
    total = float(parts.sum())
    if not total > 0:
        raise AllocatorError(f"station {model.station.name}: trace(Σ) = {total} at this pose; allowed: a pose where some governed parameter moves the tool point")
    share = 100.0 * parts / total
    by_param = {p: float(s) for p, s in zip(model.parameters, share)}
    by_comp: dict[str, float] = {}
    owner = machine.governing_component
    for p, s in by_param.items():
        key = owner.get(p, "(ungoverned)")
        by_comp[key] = by_comp.get(key, 0.0) + s
    return VarianceContributions(
        station=model.station.name,
        pose=machine.pose_mapping(q),
        scheme=scheme if isinstance(scheme, str) else dict(scheme),
        by_parameter=by_param,
        by_component=by_comp,
        total=total,
        ungoverned=ungoverned,
    )
