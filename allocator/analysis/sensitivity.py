"""Sensitivity of the volumetric error to the error parameters (paper §3.2, Eq. 6).

Workspace sensitivity (Eq. 6)::

    S_k = (1/V) ∫_V ∂e_v/∂δ_k (q, δ_b) dV ,   ∂e_v/∂δ = (e/‖e‖)ᵀ ∂e/∂δ (q, δ_b)

evaluated at the budget vector δ_b (e_v = ‖e‖ has no derivative at δ = 0). The integral
over the variable box uses a tensor Gauss–Legendre rule while its node product stays under
a budget (:data:`TENSOR_DEFAULTS`; 12 × 12 × 24 on the reference machine), and beyond that
— many joint variables — randomised quasi-Monte Carlo: R independent scramblings of a Sobol
sequence (:mod:`scipy.stats.qmc`, seeded), whose spread gives a standard error. The result
says which rule was used and how many nodes. A linear parameter's S_k is dimensionless
(mm/mm), an angular one's is in mm/rad.

Local views at one pose: the gradient ∂e_v/∂δ_k at δ_b, the first-order Jacobian column
norms ‖J_k‖ (J = ∂e/∂δ at δ = 0), and the variance contributions
``c_k = σ_k² ‖J_k‖² / Σ_m σ_m² ‖J_m‖²`` — the share of E‖e‖² = trace(J diag σ² Jᵀ) owed
to parameter k under a tolerance scheme, which is what a designer acts on.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from allocator.analysis import designs
from allocator.errors import AllocatorError
from allocator.kinematics.evaluate import evaluate_batch
from allocator.model.tolerances import DISTRIBUTIONS, variances
from allocator.kinematics.transforms import is_angular
from allocator.analysis.workspace import resolve_delta
from allocator.kinematics.errormodel import error_model
from allocator.model.correlations import machine_correlation

if TYPE_CHECKING:
    from allocator.model.machine import Machine


DEFAULT_LEVELS: tuple[tuple[int, ...], ...] = ((2, 2, 4), (4, 4, 8), (8, 8, 16), (12, 12, 24))
"""The reference machine's convergence levels (what :func:`convergence` derives for it)."""

TENSOR_DEFAULTS = {"length": 12, "angle": 24, "budget": 4096, "floor_length": 4, "floor_angle": 8}
"""Preferred Gauss–Legendre nodes per kind, the node-product budget and the floors below
which a tensor rule is not used (:func:`allocator.analysis.designs.tensor_counts`)."""

SOBOL_POINTS = 1024
"""Sobol points per scramble of the default quasi-Monte Carlo rule."""

SOBOL_SCRAMBLES = 8
"""Independent scramblings; their spread gives the standard error."""

_LEVEL_FRACTIONS = (1 / 6, 1 / 3, 2 / 3, 1.0)
RULES = ("auto", "tensor", "sobol")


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
        variable → Gauss–Legendre node count (tensor rule; empty for Sobol).
    mean_ev : float
        Workspace average of e_v (mm) by the same rule.
    rule : str
        ``"tensor Gauss-Legendre"`` or ``"scrambled Sobol"``.
    points : int
        Integrand evaluations (all scrambles together for Sobol).
    standard_error : dict or None
        parameter → standard error of S_k over the independent scrambles (Sobol only;
        a tensor rule's error is shown by :func:`convergence`).
    scrambles, seed : int or None
        Sobol rule: number of independent scramblings and the seed they derive from.
    """

    station: str
    values: dict[str, float]
    nodes: dict[str, int]
    mean_ev: float
    rule: str = "tensor Gauss-Legendre"
    points: int = 0
    standard_error: dict[str, float] | None = None
    scrambles: int | None = None
    seed: int | None = None

    @property
    def linear(self) -> dict[str, float]:
        """S_k of the linear parameters (ex, ey, ez): the paper's Fig. 6(a)."""
        return split_linear_angular(self.values)[0]

    @property
    def angular(self) -> dict[str, float]:
        """S_k of the angular parameters (ax, ay, az), mm/rad: the paper's Fig. 6(b)."""
        return split_linear_angular(self.values)[1]

    @property
    def rule_text(self) -> str:
        """The rule in words, e.g. ``Gauss–Legendre nodes z = 12, x = 12, c = 24``."""
        if self.rule.startswith("tensor"):
            return "Gauss–Legendre nodes " + ", ".join(f"{k} = {v:.4g}" for k, v in self.nodes.items())
        worst = max(self.standard_error.values()) if self.standard_error else float("nan")
        return (f"scrambled Sobol, {self.scrambles} × {self.points // max(self.scrambles or 1, 1)} points "
                f"(seed {self.seed}), max standard error {worst:.2g}")

    def ranking(self, top: int | None = None, kind: str = "all") -> list[tuple[str, float]]:
        """Parameters by |S_k|, largest first; ``kind`` = ``"all"``, ``"linear"`` or ``"angular"``."""
        pick = {"all": self.values, "linear": self.linear, "angular": self.angular}
        if kind not in pick:
            raise AllocatorError(f"ranking: kind = {kind!r}; allowed: all, linear, angular")
        return ranking(pick[kind], top)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by parameter names."""
        out: dict[str, Any] = {
            "station": self.station,
            "nodes": dict(self.nodes),
            "rule": self.rule,
            "points": self.points,
            "mean_e_v_mm": self.mean_ev,
            "linear_mm_per_mm": self.linear,
            "angular_mm_per_rad": self.angular,
        }
        if self.standard_error is not None:
            lin, ang = split_linear_angular(self.standard_error)
            out.update(scrambles=self.scrambles, seed=self.seed,
                       standard_error={"linear_mm_per_mm": lin, "angular_mm_per_rad": ang},
                       max_standard_error=max(self.standard_error.values()))
        return out


def _check_positive(name: str, value: Any, minimum: int = 1) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise AllocatorError(f"{name}: found {value!r}; allowed: an integer >= {minimum}")
    return int(value)


def choose_rule(
    machine: "Machine", nodes: Sequence[int] | Mapping[str, int] | int | None = None, rule: str = "auto",
) -> tuple[str, dict[str, int] | None]:
    """(rule, tensor nodes) that :func:`workspace_sensitivity` would use.

    ``"auto"``: the given ``nodes``, else the default tensor counts when they fit the
    budget (:data:`TENSOR_DEFAULTS`), else Sobol.
    """
    if rule not in RULES:
        raise AllocatorError(f"rule: found {rule!r}; allowed: {', '.join(RULES)}")
    if rule == "sobol":
        return "sobol", None
    if nodes is not None:
        return "tensor", designs.check_counts(machine, nodes, "nodes", minimum=1)
    counts = designs.tensor_counts(machine, **TENSOR_DEFAULTS)
    if counts is None and rule == "tensor":
        raise AllocatorError(
            f"nodes: no default tensor rule fits {TENSOR_DEFAULTS['budget']} nodes for {len(machine.variable_names)} "
            "variables; allowed: explicit node counts, or rule 'sobol'"
        )
    return ("tensor", counts) if counts is not None else ("sobol", None)


def workspace_sensitivity(
    machine: "Machine",
    station: str | int,
    *,
    delta: Mapping[str, float] | np.ndarray | None = None,
    nodes: Sequence[int] | Mapping[str, int] | int | None = None,
    rule: str = "auto",
    points: int = SOBOL_POINTS,
    scrambles: int = SOBOL_SCRAMBLES,
    seed: int = 0,
) -> Sensitivity:
    """Eq. (6): S_k = (1/V) ∫_V ∂e_v/∂δ_k dV, by Gauss–Legendre or scrambled Sobol points.

    Parameters
    ----------
    machine
        The machine.
    station
        Station name or 1-based index.
    delta
        Where the gradient is taken (default: the budget vector).
    nodes
        Gauss–Legendre nodes per variable (one for all, one per variable in the order of
        :attr:`Machine.variable_names`, or a mapping); giving them selects the tensor rule.
        Default: :data:`TENSOR_DEFAULTS` (12 per length, 24 per full-circle angle, shrunk to
        fit 4096 nodes), Sobol when even the floors do not fit. The integrand is smooth
        wherever e ≠ 0; see :func:`convergence`.
    rule
        ``"auto"`` (above), ``"tensor"`` or ``"sobol"``.
    points, scrambles, seed
        Sobol rule: points per scramble (rounded down to a power of two), independent
        scramblings (≥ 2, for the standard error) and the seed they derive from.

    Returns
    -------
    Sensitivity
    """
    kind, counts = choose_rule(machine, nodes, rule)
    model = error_model(machine, station)
    if kind == "tensor":
        assert counts is not None  # choose_rule returns counts with the tensor rule
        pts, weights = gauss_legendre_box(machine.bounds_internal(), list(counts.values()))
        ev, grad = ev_gradients(machine, station, pts, delta)
        w = weights / weights.sum()
        return Sensitivity(
            station=model.station.name,
            values={p: float(v) for p, v in zip(model.parameters, w @ grad)},
            nodes=dict(counts),
            mean_ev=float(w @ ev),
            points=len(pts),
        )
    points = _check_positive("points", points)
    scrambles = _check_positive("scrambles", scrambles, 2)
    from allocator.analysis.workspace import to_internal

    estimates, means = [], []
    for child in np.random.SeedSequence(int(seed)).spawn(scrambles):
        u = designs.sobol_unit(len(machine.variable_names), points, child)
        ev, grad = ev_gradients(machine, station, to_internal(machine, designs.unit_to_model(machine, u)), delta)
        estimates.append(grad.mean(axis=0))
        means.append(ev.mean())
    est = np.array(estimates)
    se = est.std(axis=0, ddof=1) / np.sqrt(scrambles)
    return Sensitivity(
        station=model.station.name,
        values={p: float(v) for p, v in zip(model.parameters, est.mean(axis=0))},
        nodes={},
        mean_ev=float(np.mean(means)),
        rule="scrambled Sobol",
        points=int(scrambles * len(u)),
        standard_error={p: float(v) for p, v in zip(model.parameters, se)},
        scrambles=scrambles,
        seed=int(seed),
    )


@dataclass
class Convergence:
    """S_k at increasing node counts, and the largest change between successive levels.

    Attributes
    ----------
    levels : list of dict
        variable → node count per level (tensor rule), or ``{"points": n}`` (Sobol points
        per scramble).
    values : list of dict
        parameter → S_k, per level.
    max_abs_change : list of float
        max_k |S_k(level i+1) − S_k(level i)|, one fewer than the levels.
    rule : str
        The rule of every level.
    max_standard_error : list of float or None
        Sobol rule: max_k of the standard error of S_k, per level.
    """

    station: str
    levels: list[dict[str, int]]
    values: list[dict[str, float]]
    max_abs_change: list[float]
    rule: str = "tensor Gauss-Legendre"
    max_standard_error: list[float] | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready table keyed by names."""
        rows = []
        for i, (lv, vals) in enumerate(zip(self.levels, self.values)):
            row: dict[str, Any] = {"nodes": lv, "S": vals,
                                   "max_abs_change_from_previous": (None if i == 0 else self.max_abs_change[i - 1])}
            if self.max_standard_error is not None:
                row["max_standard_error"] = self.max_standard_error[i]
            rows.append(row)
        return {"station": self.station, "rule": self.rule, "levels": rows}


def _tensor_levels(counts: Mapping[str, int]) -> list[dict[str, int]]:
    """The default rule's counts scaled by 1/6, 1/3, 2/3 and 1 (the reference machine's levels)."""
    out: list[dict[str, int]] = []
    for f in _LEVEL_FRACTIONS:
        lv = {k: max(1, int(round(n * f))) for k, n in counts.items()}
        if not out or lv != out[-1]:
            out.append(lv)
    if len(out) < 2:
        out.append({k: 2 * n for k, n in counts.items()})
    return out


def convergence(
    machine: "Machine",
    station: str | int,
    *,
    levels: Sequence[Sequence[int]] | None = None,
    delta: Mapping[str, float] | np.ndarray | None = None,
    nodes: Sequence[int] | Mapping[str, int] | int | None = None,
    rule: str = "auto",
    points: int = SOBOL_POINTS,
    scrambles: int = SOBOL_SCRAMBLES,
    seed: int = 0,
) -> Convergence:
    """Eq. (6) at several node counts, to show the rule has converged.

    ``levels`` gives explicit tensor levels. Otherwise the rule of
    :func:`workspace_sensitivity` (same ``nodes`` / ``rule``) is repeated at coarser
    resolution: a tensor rule at 1/6, 1/3, 2/3 and all of its nodes per variable (on the
    reference machine :data:`DEFAULT_LEVELS`), a Sobol rule at 1/16, 1/4 and all of its
    points per scramble, each with its standard error.
    """
    if levels is not None:
        if len(levels) < 2:
            raise AllocatorError(f"convergence: found {len(levels)} levels; allowed: at least 2")
        results = [workspace_sensitivity(machine, station, delta=delta, nodes=lv) for lv in levels]
    else:
        kind, counts = choose_rule(machine, nodes, rule)
        if kind == "tensor":
            assert counts is not None  # choose_rule returns counts with the tensor rule
            results = [workspace_sensitivity(machine, station, delta=delta, nodes=lv) for lv in _tensor_levels(counts)]
        else:
            top = 2 ** int(np.floor(np.log2(_check_positive("points", points))))
            sizes = sorted({max(2, top // 16), max(2, top // 4), top})
            if len(sizes) < 2:
                sizes = [top, 2 * top]
            results = [workspace_sensitivity(machine, station, delta=delta, rule="sobol", points=n,
                                             scrambles=scrambles, seed=seed) for n in sizes]
    names = list(results[0].values)
    changes = [
        float(max(abs(b.values[k] - a.values[k]) for k in names)) for a, b in zip(results, results[1:])
    ]
    if results[0].standard_error is None:
        return Convergence(results[0].station, [r.nodes for r in results], [r.values for r in results], changes)
    return Convergence(
        results[0].station,
        [{"points": r.points // (r.scrambles or 1)} for r in results],
        [r.values for r in results], changes, rule=results[0].rule,
        max_standard_error=[max(r.standard_error.values()) for r in results],  # type: ignore[union-attr]
    )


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
    """Shares of E‖e‖² = trace(Σ), Σ = J D C D Jᵀ (``D = diag(σ)``, ``C`` the correlations), at one pose.

    Attributes
    ----------
    by_parameter : dict
        parameter → c_k in percent (sums to 100; with correlations a share can be
        negative, where a parameter's correlated partners cancel part of its error).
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
        """Parameters by the size of their share, largest first.

        Without correlations every share is positive; with them a negative share (partners
        that cancel part of the parameter's error) ranks by its magnitude.
        """
        return ranking(self.by_parameter, top)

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
    """Each parameter's share c_k of trace(Σ) = E‖e‖² (percent) at one pose under a scheme.

    Independent parameters: ``c_k = σ_k² ‖J_k‖² / Σ_m σ_m² ‖J_m‖²``.

    With ``[[correlations]]`` in the model, ``trace(Σ) = Σ_km σ_k σ_m C_km J_k·J_m`` and
    parameter ``k`` gets its row of that sum, ``c_k ∝ σ_k Σ_m C_km σ_m J_k·J_m`` (the
    Euler allocation: the shares still add up to trace(Σ), and reduce to the formula above
    when ``C = I``).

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
    corr = machine_correlation(machine, list(model.parameters))
    if corr is None:
        parts = var * np.sum(jac * jac, axis=0)
    else:
        sd = np.sqrt(var)
        parts = sd * ((corr * sd[None, :]) * (jac.T @ jac)).sum(axis=1)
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
