"""Orientation error of the tool frame along one joint variable (the paper's Fig. 3(b)).

For a deterministic error vector δ — by default the model's budget vector, as in the
workspace analysis — the exact orientation error ``ε = log(R_act R_nomᵀ)^∨`` (rad, part
frame; :meth:`ErrorModel.orientation_error`) and the exact tool-axis deviation are
evaluated along one variable, the other variables held (by default at the station's
max-error pose, through which the paper draws its Fig. 3). Poses are in model units
(mm, degrees); results in rad.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from allocator.analysis.workspace import COMPONENTS, max_error_pose, resolve_delta, to_internal
from allocator.errors import AllocatorError
from allocator.kinematics.errormodel import error_model

if TYPE_CHECKING:
    from allocator.model.machine import Machine


def default_variable(machine: "Machine") -> str:
    """The variable Fig. 3(b) is drawn against: the last angle variable, else the first variable."""
    angles = [v for v in machine.variable_names if machine.variables[v].kind == "angle"]
    return angles[-1] if angles else machine.variable_names[0]


@dataclass
class OrientationSweep:
    """Orientation error and tool-axis deviation along one joint variable.

    Attributes
    ----------
    station, variable, unit : str
        Station name, swept variable and its model unit.
    values : ndarray, shape (N,)
        Swept values, model units.
    fixed : dict
        Values of the other variables (model units).
    eps : ndarray, shape (N, 3)
        Exact orientation error ε (rad, part frame), columns x, y, z.
    deviation : ndarray, shape (N,)
        Exact angle between actual and nominal tool axis (rad).
    """

    station: str
    variable: str
    unit: str
    values: np.ndarray
    fixed: dict[str, float]
    eps: np.ndarray
    deviation: np.ndarray

    def component(self, name: str) -> np.ndarray:
        """One component of ε (``"x"``, ``"y"``, ``"z"``), ``"norm"`` for ‖ε‖ or ``"tilt"`` for the deviation."""
        if name == "norm":
            return np.linalg.norm(self.eps, axis=1)
        if name == "tilt":
            return self.deviation
        if name not in COMPONENTS:
            raise AllocatorError(f"component {name!r}; allowed: x, y, z, norm, tilt")
        return self.eps[:, COMPONENTS.index(name)]

    def argmax(self, name: str, *, absolute: bool = False) -> float:
        """Swept value where a component is largest (``absolute``: in magnitude)."""
        vals = self.component(name)
        return float(self.values[int(np.argmax(np.abs(vals) if absolute else vals))])

    def maxima(self) -> dict[str, dict[str, float]]:
        """Per component of ε: where it is largest, where it is smallest, and both values (rad)."""
        out = {}
        for k in COMPONENTS:
            v = self.component(k)
            i, j = int(np.argmax(v)), int(np.argmin(v))
            out[k] = {"at_max": float(self.values[i]), "max_rad": float(v[i]),
                      "at_min": float(self.values[j]), "min_rad": float(v[j])}
        i = int(np.argmax(self.deviation))
        dev = self.deviation
        # A deviation flat to rounding has no meaningful place of its maximum.
        flat = bool(np.ptp(dev) <= 1e-9 * max(float(np.abs(dev).max()), 1e-300))
        out["tilt"] = {"at_max": float(self.values[i]), "max_rad": float(dev[i]), "min_rad": float(dev.min()),
                       "constant": flat}
        return out

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data keyed by names (rad)."""
        return {
            "station": self.station, "variable": self.variable, "unit": self.unit, "fixed": dict(self.fixed),
            "values": self.values.tolist(),
            "eps_x_rad": self.eps[:, 0].tolist(), "eps_y_rad": self.eps[:, 1].tolist(),
            "eps_z_rad": self.eps[:, 2].tolist(), "tool_axis_deviation_rad": self.deviation.tolist(),
            "maxima": self.maxima(),
        }


def orientation_sweep(
    machine: "Machine",
    station: str | int,
    variable: str | None = None,
    values: Sequence[float] | np.ndarray | None = None,
    *,
    fixed: Mapping[str, float] | None = None,
    delta: Mapping[str, float] | np.ndarray | None = None,
) -> OrientationSweep:
    """ε components and the tool-axis deviation along one variable, the others held.

    Parameters
    ----------
    machine
        The machine.
    station
        Station name or 1-based index.
    variable
        The swept variable; default :func:`default_variable`.
    values
        Swept values in model units; default 361 values over the range.
    fixed
        Values of the other variables (model units); those not given come from the
        station's max-error pose for the same δ.
    delta
        Error vector (parameter name → mm / rad, or a vector in the station's order);
        default the budget vector.

    Returns
    -------
    OrientationSweep
    """
    variable = default_variable(machine) if variable is None else variable
    if variable not in machine.variables:
        raise AllocatorError(f"variable {variable!r}: unknown; allowed: {', '.join(machine.variables)}")
    model = error_model(machine, station)
    var = machine.variables[variable]
    values = np.linspace(var.lower, var.upper, 361) if values is None else np.asarray(values, dtype=float).ravel()
    if values.size == 0:
        raise AllocatorError("orientation sweep: found no values; allowed: at least one value")
    held = {n: float(v) for n, v in (fixed or {}).items() if n != variable}
    for n in held:
        if n not in machine.variables:
            raise AllocatorError(f"fixed: unknown variable {n!r}; allowed: {', '.join(machine.variables)}")
    missing = [n for n in machine.variable_names if n != variable and n not in held]
    if missing:
        best = max_error_pose(machine, delta=delta, stations=[model.station.name])
        held.update({n: best.pose[n] for n in missing})
    held = {n: held[n] for n in machine.variable_names if n != variable}
    poses = np.empty((values.size, len(machine.variable_names)))
    for j, n in enumerate(machine.variable_names):
        poses[:, j] = values if n == variable else held[n]
    dvec = resolve_delta(model, delta)
    q = to_internal(machine, poses)
    return OrientationSweep(model.station.name, variable, var.unit, values, held,
                            model.orientation_errors(q, dvec), model.tool_axis_deviations(q, dvec))
