"""Workspace analysis of the volumetric error (paper §3.1).

The error vector ``e(q, δ)`` (tool point in the part frame, actual − nominal, mm) and its
norm ``e_v`` are evaluated for a deterministic error vector δ — by default the model's
budget vector (:func:`allocator.tolerances.budget_vector`) — along one joint variable
(:func:`sweep`, the paper's Figs. 3 and 4), on a 2-D grid (:func:`error_map`), over the
whole variable box of every station (:func:`compare_stations`, Fig. 5), and maximised
over stations × box (:func:`max_error_pose`).

Every function works for any number of joint variables (1 to 8 and beyond): the default
point sets come from :func:`allocator.analysis.designs.default_design` (a fixed budget of
points: a tensor grid while it fits, scrambled Sobol points beyond), and ``grid=`` overrides
them. :func:`influence` ranks the variables by a measured criterion, so that an error map
can be drawn over the two that matter most.

The angular error of the tool frame (the paper's Fig. 3(b)) has its own sweep in
:mod:`allocator.analysis.orientation`.

Poses in results are in model units (mm, degrees); internally mm and rad.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np
from allocator import _lazy_function

minimize = _lazy_function("scipy.optimize", "minimize")

from allocator.analysis import designs
from allocator.analysis.designs import PointDesign, is_full_circle
from allocator.errors import AllocatorError
from allocator.model.tolerances import budget_vector
from allocator.kinematics.errormodel import error_model

if TYPE_CHECKING:
    from allocator.kinematics.errormodel import ErrorModel
    from allocator.model.machine import Machine

COMPONENTS = ("x", "y", "z")
"""Names of the error-vector components (part frame)."""

# Default point budgets (tensor grid while it fits, Sobol beyond). On the reference machine
# (z, x, c) they give the grids it has always used: 8 × 6 × 24 for the max-error search and
# 15 × 11 × 72 for the station comparison.
MAX_ERROR_DEFAULTS = {"length": 8, "angle": 24, "budget": 1200}
COMPARISON_DEFAULTS = {"length": 15, "angle": 72, "budget": 12000}
INFLUENCE_POINTS = 256


# -- helpers shared with sensitivity --------------------------------------------------

def station_names(machine: "Machine", stations: Sequence[str | int] | None) -> list[str]:
    """Resolve a station selection (``None`` = all) to station names."""
    if stations is None:
        return [s.name for s in machine.stations]
    if len(stations) == 0:
        raise AllocatorError("stations: found an empty selection; allowed: None (all) or at least one station")
    return [machine.station(s).name for s in stations]


def resolve_delta(model: "ErrorModel", delta: Mapping[str, float] | np.ndarray | None) -> np.ndarray:
    """δ for one station as a vector; ``None`` means the machine's budget vector."""
    if delta is None:
        delta = budget_vector(model.machine)
    return model.delta_vector(delta)


def _check_variable(machine: "Machine", name: str) -> None:
    if name not in machine.variables:
        raise AllocatorError(f"variable {name!r}: unknown; allowed: {', '.join(machine.variables)}")


def grid_axes(machine: "Machine", grid: Sequence[int] | Mapping[str, int] | int, *, what: str = "grid") -> list[np.ndarray]:
    """Tensor-grid values per variable in model units (see :func:`designs.grid_axes`)."""
    return designs.grid_axes(machine, designs.check_counts(machine, grid, what))


def to_internal(machine: "Machine", poses_model: np.ndarray) -> np.ndarray:
    """(N, n_var) model-unit poses → internal units (mm, rad)."""
    out = np.array(poses_model, dtype=float, copy=True)
    for j, name in enumerate(machine.variable_names):
        out[:, j] = machine.variables[name].to_internal(out[:, j])
    return out


def to_model(machine: "Machine", poses_internal: np.ndarray) -> np.ndarray:
    """(N, n_var) internal poses → model units (mm, deg)."""
    out = np.array(poses_internal, dtype=float, copy=True)
    for j, name in enumerate(machine.variable_names):
        out[:, j] = machine.variables[name].from_internal(out[:, j])
    return out


def _errors_model_units(model: "ErrorModel", poses_model: np.ndarray, dvec: np.ndarray) -> np.ndarray:
    return model.errors(to_internal(model.machine, poses_model), dvec)


def _pose_dict(machine: "Machine", row: np.ndarray) -> dict[str, float]:
    return {n: float(v) for n, v in zip(machine.variable_names, row)}


def _units(machine: "Machine") -> dict[str, str]:
    return {n: machine.variables[n].unit for n in machine.variable_names}


# -- sweeps ---------------------------------------------------------------------------

@dataclass
class Sweep:
    """Error along one joint variable, the others fixed.

    Attributes
    ----------
    station, variable, unit : str
        Station name, swept variable and its model unit (``mm`` / ``deg``).
    values : ndarray, shape (N,)
        Swept values, model units.
    fixed : dict
        Values of the other variables (model units).
    errors : ndarray, shape (N, 3)
        ``e`` in the part frame (mm), columns x, y, z.
    ev : ndarray, shape (N,)
        ``e_v = ‖e‖`` (mm).
    """

    station: str
    variable: str
    unit: str
    values: np.ndarray
    fixed: dict[str, float]
    errors: np.ndarray
    ev: np.ndarray

    def component(self, name: str) -> np.ndarray:
        """One error component (``"x"``, ``"y"``, ``"z"``) or ``"v"`` for e_v."""
        if name == "v":
            return self.ev
        if name not in COMPONENTS:
            raise AllocatorError(f"component {name!r}; allowed: x, y, z, v")
        return self.errors[:, COMPONENTS.index(name)]

    def argmax(self, name: str = "v", *, absolute: bool = False) -> float:
        """Swept value at which a component (or e_v) is largest (``absolute``: in magnitude)."""
        vals = self.component(name)
        return float(self.values[int(np.argmax(np.abs(vals) if absolute else vals))])

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by names."""
        return {
            "station": self.station,
            "variable": self.variable,
            "unit": self.unit,
            "fixed": dict(self.fixed),
            "values": self.values.tolist(),
            "e_x_mm": self.errors[:, 0].tolist(),
            "e_y_mm": self.errors[:, 1].tolist(),
            "e_z_mm": self.errors[:, 2].tolist(),
            "e_v_mm": self.ev.tolist(),
        }


def _fixed_values(
    machine: "Machine", station: str, fixed: Mapping[str, float] | str | None,
    dvec_delta: Mapping[str, float] | np.ndarray | None, skip: Sequence[str],
) -> dict[str, float]:
    """The held values of the variables not swept (model units)."""
    names = machine.variable_names
    if isinstance(fixed, str):
        if fixed not in ("max_error", "upper", "lower"):
            raise AllocatorError(f"fixed = {fixed!r}; allowed: a mapping, 'max_error', 'upper' or 'lower'")
        if fixed in ("upper", "lower"):
            return {n: float(getattr(machine.variables[n], fixed)) for n in names if n not in skip}
        given: Mapping[str, float] = {}
    else:
        given = dict(fixed or {})
    for n in given:
        _check_variable(machine, n)
    missing = [n for n in names if n not in skip and n not in given]
    out = {n: float(v) for n, v in given.items() if n not in skip}
    if missing:
        best = max_error_pose(machine, delta=dvec_delta, stations=[station])
        out.update({n: best.pose[n] for n in missing})
    return out


def sweep(
    machine: "Machine",
    station: str | int,
    variable: str,
    values: Sequence[float] | np.ndarray | None = None,
    *,
    fixed: Mapping[str, float] | str | None = None,
    delta: Mapping[str, float] | np.ndarray | None = None,
) -> Sweep:
    """Error components and e_v along one variable, the others held.

    Parameters
    ----------
    machine
        The machine.
    station
        Station name or 1-based index.
    variable
        The swept joint variable.
    values
        Swept values in model units (mm / deg). Default: 361 values over the range
        (every degree of a full turn).
    fixed
        Values of the other variables (model units). Variables not given are taken from
        the station's max-error pose (:func:`max_error_pose` with the same δ) — the paper
        draws its Figs. 3–4 through that pose. ``"upper"`` / ``"lower"`` hold every other
        variable at its range bound; ``"max_error"`` (or ``None``) holds all of them at the
        max-error pose.
    delta
        Error vector (parameter name → mm / rad) or a vector in the station's parameter
        order. Default: the budget vector.

    Returns
    -------
    Sweep
    """
    _check_variable(machine, variable)
    model = error_model(machine, station)
    name = model.station.name
    var = machine.variables[variable]
    if values is None:
        values = np.linspace(var.lower, var.upper, 361)
    values = np.asarray(values, dtype=float).ravel()
    if values.size == 0:
        raise AllocatorError("sweep: found no values; allowed: at least one value")
    held = _fixed_values(machine, name, fixed, delta, skip=[variable])
    poses = np.empty((values.size, len(machine.variable_names)))
    for j, n in enumerate(machine.variable_names):
        poses[:, j] = values if n == variable else held[n]
    dvec = resolve_delta(model, delta)
    err = _errors_model_units(model, poses, dvec)
    return Sweep(name, variable, var.unit, values, held, err, np.linalg.norm(err, axis=1))


# -- 2-D error map --------------------------------------------------------------------

@dataclass
class ErrorMap:
    """e_v on a grid of two variables, the others held.

    Attributes
    ----------
    values_a, values_b : ndarray
        Grid values of ``var_a`` (rows) and ``var_b`` (columns), model units.
    errors : ndarray, shape (n_a, n_b, 3)
        ``e`` (mm, part frame).
    ev : ndarray, shape (n_a, n_b)
        ``e_v`` (mm).
    """

    station: str
    var_a: str
    var_b: str
    units: dict[str, str]
    values_a: np.ndarray
    values_b: np.ndarray
    fixed: dict[str, float]
    errors: np.ndarray
    ev: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by names (rows = ``var_a``)."""
        return {
            "station": self.station,
            "rows": self.var_a,
            "columns": self.var_b,
            "units": dict(self.units),
            "fixed": dict(self.fixed),
            self.var_a: self.values_a.tolist(),
            self.var_b: self.values_b.tolist(),
            "e_v_mm": self.ev.tolist(),
            "max_e_v_mm": float(self.ev.max()),
        }


def error_map(
    machine: "Machine",
    station: str | int,
    var_a: str,
    var_b: str,
    *,
    n: tuple[int, int] = (41, 41),
    fixed: Mapping[str, float] | str | None = None,
    delta: Mapping[str, float] | np.ndarray | None = None,
) -> ErrorMap:
    """e_v on an ``n[0] × n[1]`` grid of ``var_a`` × ``var_b`` (both ranges, ends included).

    ``fixed`` and ``delta`` as in :func:`sweep`.
    """
    for v in (var_a, var_b):
        _check_variable(machine, v)
    if var_a == var_b:
        raise AllocatorError(f"error_map: var_a and var_b are both {var_a!r}; allowed: two different variables")
    if len(n) != 2 or any(isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 2 for k in n):
        raise AllocatorError(f"error_map: n = {n!r}; allowed: two integer counts >= 2")
    model = error_model(machine, station)
    name = model.station.name
    a = np.linspace(machine.variables[var_a].lower, machine.variables[var_a].upper, int(n[0]))
    b = np.linspace(machine.variables[var_b].lower, machine.variables[var_b].upper, int(n[1]))
    held = _fixed_values(machine, name, fixed, delta, skip=[var_a, var_b])
    ga, gb = np.meshgrid(a, b, indexing="ij")
    poses = np.empty((ga.size, len(machine.variable_names)))
    for j, v in enumerate(machine.variable_names):
        poses[:, j] = ga.ravel() if v == var_a else gb.ravel() if v == var_b else held[v]
    err = _errors_model_units(model, poses, resolve_delta(model, delta)).reshape(a.size, b.size, 3)
    return ErrorMap(name, var_a, var_b, _units(machine), a, b, held, err, np.linalg.norm(err, axis=2))


# -- station comparison ---------------------------------------------------------------

@dataclass
class StationComparison:
    """Maxima over the workspace grid of |e_x|, |e_y|, |e_z| and e_v, per station (Fig. 5).

    Attributes
    ----------
    maxima : dict
        station → {"x", "y", "z", "v"} → max over the grid (mm).
    argmax : dict
        station → pose (model units) of the largest e_v.
    grid : dict
        variable → node count (tensor designs; empty for a Sobol design).
    design : PointDesign
        The point design; ``evaluated`` is the number of poses (with the box corners of a
        Sobol design).
    """

    maxima: dict[str, dict[str, float]]
    argmax: dict[str, dict[str, float]]
    grid: dict[str, int]
    design: PointDesign | None = None
    evaluated: int = 0

    @property
    def design_text(self) -> str:
        """How the workspace was sampled, one line (the tensor grid's counts, or the Sobol design)."""
        if self.design is None or self.design.kind == "tensor":
            return "grid " + ", ".join(f"{k} = {v}" for k, v in self.grid.items())
        return f"{self.design.text()} + box corners"

    @property
    def stations(self) -> list[str]:
        """Station names in machine order."""
        return list(self.maxima)

    @property
    def largest(self) -> str:
        """The station with the largest e_v."""
        return max(self.maxima, key=lambda s: self.maxima[s]["v"])

    def difference(self, first: str | None = None, last: str | None = None) -> dict[str, float]:
        """``maxima[first] − maxima[last]`` per component (default: first and last stations)."""
        first = first or self.stations[0]
        last = last or self.stations[-1]
        for s in (first, last):
            if s not in self.maxima:
                raise AllocatorError(f"station {s!r}: not in the comparison; stations are: {', '.join(self.maxima)}")
        return {k: self.maxima[first][k] - self.maxima[last][k] for k in ("x", "y", "z", "v")}

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by station names."""
        return {
            "grid": dict(self.grid),
            "design": self.design.to_dict() if self.design else {"kind": "tensor", "counts": dict(self.grid)},
            "poses_evaluated": self.evaluated,
            "max_abs_error_mm": {s: dict(m) for s, m in self.maxima.items()},
            "argmax_e_v": {s: dict(p) for s, p in self.argmax.items()},
            "largest_station": self.largest,
            "first_minus_last_mm": self.difference(),
        }


def _design(machine: "Machine", grid: Any, defaults: Mapping[str, int], seed: int) -> PointDesign:
    default = designs.default_design(machine, seed=seed, **defaults) if grid is None else None
    return designs.resolve_design(machine, grid, default)


def compare_stations(
    machine: "Machine",
    *,
    delta: Mapping[str, float] | np.ndarray | None = None,
    grid: int | Sequence[int] | Mapping[str, int] | PointDesign | None = None,
    stations: Sequence[str | int] | None = None,
    seed: int = 0,
) -> StationComparison:
    """Per station, the largest |e_x|, |e_y|, |e_z| and e_v over a workspace design.

    Parameters
    ----------
    machine
        The machine.
    delta
        Error vector (default: the budget vector). A mapping is read by every station's
        model, each taking its own parameters; a plain vector is read in each station's
        own parameter order, so pass one only together with a single station.
    grid
        Node counts per variable (one for all, one per variable in the order of
        :attr:`Machine.variable_names`, or a mapping) or a :class:`PointDesign`. Default:
        :func:`designs.default_design` with :data:`COMPARISON_DEFAULTS` (15 × 11 × 72 on
        the reference machine; scrambled Sobol points plus the box corners when no tensor
        grid fits the budget).
    stations
        Subset of stations (default: all).
    seed
        Scrambling seed of a default Sobol design.
    """
    design = _design(machine, grid, COMPARISON_DEFAULTS, seed)
    points = designs.design_points(machine, design, with_corners=True)
    internal = to_internal(machine, points)
    maxima: dict[str, dict[str, float]] = {}
    argmax: dict[str, dict[str, float]] = {}
    for name in station_names(machine, stations):
        model = error_model(machine, name)
        err = model.errors(internal, resolve_delta(model, delta))
        ev = np.linalg.norm(err, axis=1)
        absmax = np.abs(err).max(axis=0)
        maxima[name] = {"x": float(absmax[0]), "y": float(absmax[1]), "z": float(absmax[2]), "v": float(ev.max())}
        argmax[name] = _pose_dict(machine, points[int(np.argmax(ev))])
    return StationComparison(maxima, argmax, dict(design.counts), design, len(points))


# -- global maximum of e_v -------------------------------------------------------------

class _Objective:
    """−e_v and its gradient in the unit-box coordinates the optimiser works in.

    ``u_j = (q_j − lo_j) / (hi_j − lo_j)`` puts millimetres and radians on one scale, so
    L-BFGS-B's bounds and step lengths mean the same in every direction.
    """

    def __init__(self, model: "ErrorModel", dvec: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
        self.model, self.dvec, self.lo, self.scale = model, dvec, lo, hi - lo

    def pose(self, u: np.ndarray) -> np.ndarray:
        """Internal pose of the unit-box point ``u``."""
        return self.lo + self.scale * np.asarray(u, dtype=float)

    def __call__(self, u: np.ndarray) -> tuple[float, np.ndarray]:
        ev, dq, _ = self.model.f_ev_and_gradients(self.pose(u), self.dvec)
        return -float(ev), -np.asarray(dq, dtype=float).ravel() * self.scale


@dataclass
class MaxErrorPose:
    """The pose of largest e_v over stations × the variable box.

    Attributes
    ----------
    station : str
        Station of the maximum.
    pose : dict
        Variable → value (model units: mm, deg).
    value : float
        e_v at that pose (mm).
    error : dict
        Components x, y, z of ``e`` at that pose (mm, part frame).
    grid_best : dict
        The best grid point before refinement: ``station``, ``pose``, ``value``.
    per_station : dict
        station → {"pose", "value"}: each station's refined maximum.
    grid : dict
        variable → node count of the starting grid (empty for a Sobol design).
    design : PointDesign
        The starting design; ``evaluated`` poses per station (a Sobol design with the box
        corners).
    starts : int
        Refinement starts per station.
    """

    station: str
    pose: dict[str, float]
    value: float
    error: dict[str, float]
    grid_best: dict[str, Any]
    per_station: dict[str, dict[str, Any]]
    grid: dict[str, int]
    starts: int
    units: dict[str, str] = field(default_factory=dict)
    design: PointDesign | None = None
    evaluated: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by names."""
        return {
            "station": self.station,
            "pose": dict(self.pose),
            "units": dict(self.units),
            "value": self.value,
            "error_mm": dict(self.error),
            "grid_best": {k: (dict(v) if isinstance(v, dict) else v) for k, v in self.grid_best.items()},
            "per_station": {s: {"pose": dict(r["pose"]), "e_v_mm": r["value"]} for s, r in self.per_station.items()},
            "grid": dict(self.grid),
            "design": self.design.to_dict() if self.design else {"kind": "tensor", "counts": dict(self.grid)},
            "poses_evaluated_per_station": self.evaluated,
            "starts_per_station": self.starts,
        }


def _wrap(machine: "Machine", q: np.ndarray) -> np.ndarray:
    """Bring full-circle angles back into [lower, lower + 2π)."""
    out = np.array(q, dtype=float)
    bounds = machine.bounds_internal()
    for j, name in enumerate(machine.variable_names):
        if is_full_circle(machine, name):
            out[j] = bounds[j, 0] + np.mod(out[j] - bounds[j, 0], 2 * np.pi)
    return out


def _refine(machine: "Machine", model: "ErrorModel", dvec: np.ndarray, start: np.ndarray) -> tuple[np.ndarray, float]:
    """Local maximisation of e_v from an internal start pose; returns (pose, e_v)."""
    bounds = machine.bounds_internal()
    lo, hi = bounds[:, 0], bounds[:, 1]
    obj = _Objective(model, dvec, lo, hi)
    periodic = [is_full_circle(machine, n) for n in machine.variable_names]
    # A full-circle angle has no bound: the optimiser may cross 0/360 and the result is
    # wrapped afterwards, so a maximum near the seam is not cut off.
    box = [(None, None) if p else (0.0, 1.0) for p in periodic]
    u0 = (start - lo) / obj.scale
    res = minimize(obj, u0, jac=True, method="L-BFGS-B", bounds=box, options={"maxiter": 500, "ftol": 1e-15, "gtol": 1e-12})
    q = _wrap(machine, obj.pose(res.x))
    value = float(np.linalg.norm(model.error(q, dvec)))
    return q, value


def max_error_pose(
    machine: "Machine",
    *,
    delta: Mapping[str, float] | np.ndarray | None = None,
    stations: Sequence[str | int] | None = None,
    grid: int | Sequence[int] | Mapping[str, int] | PointDesign | None = None,
    starts: int = 4,
    seed: int = 0,
) -> MaxErrorPose:
    """Global maximum of e_v over stations × the variable box.

    A coarse design per station (vectorised through :meth:`ErrorModel.errors`) supplies the
    ``starts`` best points of each station; each is refined by L-BFGS-B with the analytic
    gradient ∂e_v/∂q of :attr:`ErrorModel.f_ev_and_gradients`, in unit-box coordinates,
    with bounds on lengths and partial angle ranges and none on full-circle angles
    (wrapped into the range afterwards). The best refined point wins; it can only improve
    on the design (the design point itself is kept when refinement does not beat it).

    Parameters
    ----------
    machine
        The machine.
    delta
        Error vector (default: the budget vector); as in :func:`compare_stations`.
    stations
        Stations searched (default: all).
    grid
        Starting design: node counts (one for all, one per variable, or a mapping) or a
        :class:`PointDesign`. Default: :func:`designs.default_design` with
        :data:`MAX_ERROR_DEFAULTS` — 8 × 6 × 24 on the reference machine, at most 1200
        poses per station on any machine (scrambled Sobol points plus the box corners when
        no tensor grid above the floors fits).
    starts
        Refinement starts per station.
    seed
        Scrambling seed of a default Sobol design.

    Returns
    -------
    MaxErrorPose
    """
    if isinstance(starts, bool) or not isinstance(starts, (int, np.integer)) or starts < 1:
        raise AllocatorError(f"max_error_pose: starts = {starts!r}; allowed: an integer >= 1")
    design = _design(machine, grid, MAX_ERROR_DEFAULTS, seed)
    points_internal = to_internal(machine, designs.design_points(machine, design, with_corners=True))
    per_station: dict[str, dict[str, Any]] = {}
    grid_best: dict[str, Any] = {"value": -np.inf}
    best: tuple[str, np.ndarray, float] | None = None
    for name in station_names(machine, stations):
        model = error_model(machine, name)
        dvec = resolve_delta(model, delta)
        ev = np.linalg.norm(model.errors(points_internal, dvec), axis=1)
        order = np.argsort(ev)[::-1][: int(starts)]
        if ev[order[0]] > grid_best["value"]:
            grid_best = {"station": name, "pose": machine.pose_mapping(points_internal[order[0]]), "value": float(ev[order[0]])}
        st_q, st_v = points_internal[order[0]], float(ev[order[0]])
        for i in order:
            q, v = _refine(machine, model, dvec, points_internal[i])
            if v > st_v:
                st_q, st_v = q, v
        per_station[name] = {"pose": machine.pose_mapping(st_q), "value": st_v}
        if best is None or st_v > best[2]:
            best = (name, st_q, st_v)
    name, q, value = best  # type: ignore[misc]  # station_names never returns an empty list
    model = error_model(machine, name)
    err = model.error(q, resolve_delta(model, delta))
    return MaxErrorPose(
        station=name,
        pose=machine.pose_mapping(q),
        value=value,
        error=dict(zip(COMPONENTS, map(float, err))),
        grid_best=grid_best,
        per_station=per_station,
        grid=dict(design.counts),
        starts=int(starts),
        units=_units(machine),
        design=design,
        evaluated=len(points_internal),
    )


# -- which variables matter ------------------------------------------------------------

@dataclass
class Influence:
    """How strongly each joint variable moves e_v over the workspace, one station.

    ``values[j] = E[(∂e_v/∂u_j)²]`` with ``u_j`` the variable scaled to [0, 1] over its
    range: a derivative-based global sensitivity measure (it bounds the total Sobol index,
    ν_j / π² ≥ total variance share × Var e_v, so a variable that changes e_v through any
    interaction scores too), estimated on a seeded scrambled Sobol design.

    Attributes
    ----------
    station : str
    values : dict
        variable → E[(∂e_v/∂u_j)²] (mm²), in machine order.
    points : int
        Size of the design.
    seed : int
    """

    station: str
    values: dict[str, float]
    points: int
    seed: int

    @property
    def order(self) -> list[str]:
        """Variables from the most to the least influential (ties: machine order)."""
        names = list(self.values)
        return sorted(names, key=lambda n: (-self.values[n], names.index(n)))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by variable names."""
        return {
            "station": self.station,
            "criterion": "mean squared derivative of e_v in range-scaled variables, E[(de_v/du_j)^2] (mm^2)",
            "values_mm2": dict(self.values),
            "order": self.order,
            "design": f"{self.points} scrambled Sobol points (seed {self.seed})",
        }


def influence(
    machine: "Machine",
    station: str | int,
    *,
    delta: Mapping[str, float] | np.ndarray | None = None,
    points: int = INFLUENCE_POINTS,
    seed: int = 0,
) -> Influence:
    """Rank the joint variables by E[(∂e_v/∂u_j)²] over a Sobol design (see :class:`Influence`)."""
    if isinstance(points, bool) or not isinstance(points, (int, np.integer)) or points < 2:
        raise AllocatorError(f"influence: points = {points!r}; allowed: an integer >= 2")
    model = error_model(machine, station)
    dvec = resolve_delta(model, delta)
    u = designs.sobol_unit(len(machine.variable_names), points, seed)
    q = to_internal(machine, designs.unit_to_model(machine, u))
    bounds = machine.bounds_internal()
    scale = bounds[:, 1] - bounds[:, 0]
    from allocator.kinematics.evaluate import evaluate_batch

    _, dq, _ = evaluate_batch(model.f_ev_and_gradients, q, dvec)
    dq = np.asarray(dq, dtype=float).reshape(len(q), -1) * scale
    # Where e = 0 exactly, e_v has no derivative; such isolated poses carry no weight.
    dq = np.where(np.isfinite(dq), dq, 0.0)
    nu = np.mean(dq * dq, axis=0)
    return Influence(model.station.name, dict(zip(machine.variable_names, map(float, nu))), len(q), int(seed))
