"""Accuracy synthesis with the first-order model: covariance, exact probability, critical pose.

With ``e ≈ J δ`` and independent ``δ_k`` of variance ``σ_k²``, ``e ~ N(0, Σ)`` with
``Σ = J diag(σ²) Jᵀ`` and ``P(e_v ≤ r)`` is a generalized chi-square probability
(:func:`allocator.prob.ball_probability`). For the uniform model the same Σ is the
exact covariance; the Gaussian probability is then an approximation (Monte Carlo is exact).

With ``[[correlations]]`` in the model file the parameters have covariance ``D C D``
(``D = diag(σ)``, ``C`` the correlation matrix, :mod:`allocator.model.correlations`) and
``Σ = J D C D Jᵀ``. When no non-zero coefficient touches a station's parameters the
diagonal formula is used unchanged, so ρ = 0 gives the independent numbers exactly.
Per-component shapes (``distribution``) share the grade's σ, hence the same Σ.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np
from allocator import _lazy_function

minimize = _lazy_function("scipy.optimize", "minimize")

from allocator.errors import AllocatorError
from allocator.model.machine import Machine, Station
from allocator.prob import ball_probability
from allocator.model.tolerances import resolve_grades, variances
from allocator.kinematics.errormodel import error_model
from allocator.model.correlations import machine_correlation

if TYPE_CHECKING:
    from allocator.analysis.designs import PointDesign

DEFAULT_RADIUS = 0.05
"""The paper's limit on the volumetric error, mm."""

Grades = str | Mapping[str, int]


def _variance_vector(machine: Machine, grades: Grades, parameters: Sequence[str], distribution: str) -> np.ndarray:
    # "model" (per-component shapes) keeps the grade's σ for every shape.
    var = variances(machine, grades, "normal" if distribution == "model" else distribution)
    return np.array([var[p] for p in parameters])


def parameter_covariance(
    machine: Machine, grades: Grades, parameters: Sequence[str], distribution: str = "normal",
) -> tuple[np.ndarray, np.ndarray | None]:
    """Variances ``(n,)`` of ``parameters`` and their correlation matrix (None: independent).

    The covariance of the parameters is ``D C D`` with ``D = diag(sqrt(variances))``.
    """
    return _variance_vector(machine, grades, parameters, distribution), machine_correlation(machine, parameters)


def _sandwich(jac: np.ndarray, var: np.ndarray, corr: np.ndarray | None) -> np.ndarray:
    """``J diag(var) Jᵀ`` or ``J D C D Jᵀ`` for one Jacobian (r, n) or a stack (N, r, n)."""
    if corr is None:
        if jac.ndim == 2:
            return (jac * var) @ jac.T
        return np.einsum("nik,k,njk->nij", jac, var, jac)
    scaled = jac * np.sqrt(var)
    return scaled @ corr @ np.swapaxes(scaled, -1, -2)


def covariance(
    machine: Machine,
    grades: Grades,
    *,
    station: str | int | Station = 1,
    pose: Mapping[str, float],
    distribution: str = "normal",
) -> np.ndarray:
    """First-order covariance ``Σ = J diag(σ²) Jᵀ`` (mm²) of the error at one pose."""
    model = error_model(machine, station)
    jac = model.jacobian(pose)
    return _sandwich(jac, *parameter_covariance(machine, grades, model.parameters, distribution))


def _check_radius(radius: float) -> float:
    if not (isinstance(radius, (int, float)) and np.isfinite(radius) and radius > 0):
        raise AllocatorError(f"radius: found {radius!r}; allowed: a positive length in mm")
    return float(radius)


def probability(
    machine: Machine,
    grades: Grades,
    *,
    station: str | int | Station | None = None,
    pose: Mapping[str, float] | None = None,
    radius: float = DEFAULT_RADIUS,
    distribution: str = "normal",
) -> float:
    """Exact first-order probability ``P(e_v ≤ radius)`` for a grade assignment.

    Parameters
    ----------
    machine
        A loaded machine.
    grades
        A scheme name from the model file, or a mapping component → grade (partial
        mappings start from the first scheme).
    station, pose
        Where to evaluate; both default to the statistically critical pose of these
        grades (:func:`critical_pose`). A pose maps variable names to model units
        (mm, degrees).
    radius
        Limit on the volumetric error, mm.

    Returns
    -------
    float
    """
    radius = _check_radius(radius)
    if pose is None:
        crit = critical_pose(machine, grades, radius=radius, stations=None if station is None else [station])
        return crit.probability
    st = machine.station(1 if station is None else station)
    return float(ball_probability(covariance(machine, grades, station=st, pose=pose, distribution=distribution), radius))


@dataclass
class CriticalPose:
    """The station and pose where ``P(e_v ≤ r)`` is smallest for a grade assignment."""

    station: str
    pose: dict[str, float]
    probability: float
    radius: float
    grades: dict[str, int]
    per_station: dict[str, dict] = field(default_factory=dict)
    design: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready data keyed by names (``design``: the starting point design)."""
        return {
            "station": self.station, "pose": self.pose, "probability": self.probability,
            "radius": self.radius, "grades": self.grades, "per_station": self.per_station,
            "design": dict(self.design),
        }


CRITICAL_DEFAULTS = {"length": 6, "angle": 24, "budget": 1200}
"""Default starting design of :func:`critical_pose`: 6 poses per length, 24 per full turn,
at most 1200 poses per station (6 × 6 × 24 on the reference machine; scrambled Sobol points
plus the box corners when no tensor grid fits; see :mod:`allocator.analysis.designs`)."""
# Probabilities closer than this are one value when the critical pose is chosen (absolute;
# the exact P is good to ~1e-12, so nothing this close can be told apart anyway).
_TIE = 1e-12


def _grid(machine: Machine, grid=None, *, seed: int = 0) -> tuple[np.ndarray, "PointDesign"]:
    """Starting poses (internal units) and their design; full-circle angles without a repeated end point."""
    from allocator.analysis import designs
    from allocator.analysis.workspace import to_internal

    default = designs.default_design(machine, seed=seed, **CRITICAL_DEFAULTS) if grid is None else None
    design = designs.resolve_design(machine, grid, default)
    return to_internal(machine, designs.design_points(machine, design, with_corners=True)), design


def probabilities_on_poses(
    machine: Machine, grades: Grades, station: str | int | Station, poses: np.ndarray, radius: float,
    distribution: str = "normal",
) -> np.ndarray:
    """Exact P at many internal-unit poses (N, n_var) of one station, vectorised."""
    model = error_model(machine, station)
    var, corr = parameter_covariance(machine, grades, model.parameters, distribution)
    cov = _sandwich(model.jacobians(poses), var, corr)
    return np.asarray(ball_probability(cov, radius))


def critical_pose(
    machine: Machine,
    grades: Grades,
    *,
    radius: float = DEFAULT_RADIUS,
    stations: Sequence[str | int | Station] | None = None,
    grid: "int | Sequence[int] | Mapping[str, int] | PointDesign | None" = None,
    refine: int = 3,
    seed: int = 0,
) -> CriticalPose:
    """Minimise the exact ``P(e_v ≤ r)`` over stations × the variable box.

    A starting design locates the basin; the best ``refine`` points of each station are
    refined by bounded L-BFGS-B.

    Parameters
    ----------
    machine, grades
        The machine and a grade assignment (scheme name or component → grade).
    radius
        Limit on e_v, mm.
    stations
        Stations searched (name or 1-based index; default: all).
    grid
        Starting design: node counts (one for all, one per variable, or a mapping) or a
        :class:`~allocator.analysis.designs.PointDesign`. Default: :data:`CRITICAL_DEFAULTS`
        — a bounded number of poses whatever the number of variables.
    refine
        Refinement starts per station.
    seed
        Scrambling seed of a default Sobol design.
    """
    radius = _check_radius(radius)
    assignment = resolve_grades(machine, grades)
    if isinstance(refine, bool) or not isinstance(refine, (int, np.integer)) or refine < 1:
        raise AllocatorError(f"critical_pose: refine = {refine!r}; allowed: an integer >= 1")
    poses, design = _grid(machine, grid, seed=seed)
    bounds = machine.bounds_internal()
    chosen = [machine.station(s) for s in (stations if stations is not None else machine.stations)]
    best: tuple[float, str, np.ndarray] | None = None
    per_station: dict[str, dict] = {}
    for st in chosen:
        model = error_model(machine, st)
        var, corr = parameter_covariance(machine, assignment, model.parameters, "normal")

        def p_at(q: np.ndarray) -> float:
            jac = model.jacobian(np.clip(q, bounds[:, 0], bounds[:, 1]))
            return float(ball_probability(_sandwich(jac, var, corr), radius))

        values = probabilities_on_poses(machine, assignment, st, poses, radius)
        # Symmetric poses (c and 180° − c, say) tie up to the last bits, which differ between
        # machines' floating-point kernels: values within _TIE count as equal, and the first
        # in the design's order wins, so that every machine reports the same pose.
        order = np.lexsort((np.arange(len(values)), np.round(values / _TIE)))[:refine]
        st_best = (float(values[order[0]]), poses[order[0]])
        scale = np.maximum(bounds[:, 1] - bounds[:, 0], 1e-9)
        for i in order:
            res = minimize(
                lambda u: p_at(bounds[:, 0] + u * scale), (poses[i] - bounds[:, 0]) / scale,
                method="L-BFGS-B", bounds=[(0.0, 1.0)] * len(scale), options={"maxiter": 60},
            )
            q = bounds[:, 0] + np.clip(res.x, 0, 1) * scale
            val = p_at(q)
            if val < st_best[0] - _TIE:
                st_best = (val, q)
        per_station[st.name] = {"pose": machine.pose_mapping(st_best[1]), "probability": st_best[0]}
        if best is None or st_best[0] < best[0] - _TIE:
            best = (st_best[0], st.name, st_best[1])
    assert best is not None  # chosen is never empty: a machine has at least one station
    return CriticalPose(best[1], machine.pose_mapping(best[2]), best[0], radius, assignment, per_station,
                        design.to_dict())
