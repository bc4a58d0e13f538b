"""The machine description: variables, joints of a body tree, stations, components, schemes.

These are plain, validated, immutable records; :mod:`allocator.model.loader` builds them
from a TOML file. Lengths are in mm and angles in rad here (model files say degrees;
the loader converts once).
"""

from __future__ import annotations

import math

import fnmatch
import re
from dataclasses import dataclass, field
from functools import cached_property
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from allocator.kinematics.transforms import ERROR_COMPONENTS

JOINT_TYPES = ("fixed", "prismatic", "revolute")
SLOTS = ("pos", "mot")
VARIABLE_KINDS = ("length", "angle")


@dataclass(frozen=True)
class Variable:
    """A joint variable (machine axis).

    ``lower`` and ``upper`` are in the model file's units: mm for lengths, degrees for angles.
    """

    name: str
    kind: str
    lower: float
    upper: float
    description: str = ""

    @property
    def unit(self) -> str:
        """Unit of the model-file values: ``"mm"`` or ``"deg"``."""
        return "mm" if self.kind == "length" else "deg"

    def to_internal(self, value: float | np.ndarray) -> float | np.ndarray:
        """Convert a model-unit value (mm / deg) to internal units (mm / rad)."""
        return np.deg2rad(value) if self.kind == "angle" else value

    def from_internal(self, value: float | np.ndarray) -> float | np.ndarray:
        """Convert an internal value (mm / rad) to model units (mm / deg)."""
        return np.rad2deg(value) if self.kind == "angle" else value


@dataclass(frozen=True)
class Joint:
    """The joint between ``parent`` and ``child``: ``T = T_nom · E(δ_pos) · M(q) · E(δ_mot)``.

    ``translation`` (mm) and ``rotation`` (rad, fixed-axis X-Y-Z) give ``T_nom``; ``axis`` is
    the motion axis in the frame after ``T_nom``; ``errors`` maps a slot (``"pos"``,
    ``"mot"``) to the small errors present in it, in the order of
    :data:`allocator.transforms.ERROR_COMPONENTS`.
    """

    parent: str
    child: str
    type: str
    translation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[float, float, float] = (0.0, 0.0, 0.0)
    axis: tuple[float, float, float] | None = None
    variable: str | None = None
    errors: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    description: str = ""

    @property
    def label(self) -> str:
        """``parent-child``, the prefix of this joint's parameter names."""
        return f"{self.parent}-{self.child}"

    def parameter_names(self) -> tuple[str, ...]:
        """Names ``<parent>-<child>.<slot>.<component>`` of this joint's error parameters."""
        return tuple(
            f"{self.label}.{slot}.{c}"
            for slot in SLOTS
            for c in ERROR_COMPONENTS
            if c in self.errors.get(slot, ())
        )


@dataclass(frozen=True)
class Station:
    """A working station: the tool point of body ``tool`` seen from body ``part``.

    ``tool_axis`` is the unit tool direction in the tool body's frame (the spindle axis);
    it defines the tool-axis deviation (tilt) of the orientation error.
    """

    name: str
    part: str
    tool: str
    tool_point: tuple[float, float, float] = (0.0, 0.0, 0.0)
    description: str = ""
    tool_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)


@dataclass(frozen=True)
class Governs:
    """One rule of a component: these parameters take their tolerance from this table.

    A linear parameter's band is ``t`` (µm → mm); an angular one is ``t / span`` (rad).
    """

    parameters: tuple[str, ...]
    table: str
    size: float
    span: float | None = None
    module: float | None = None
    reason: str = ""


@dataclass(frozen=True)
class Component:
    """A machine part whose precision grade is a design decision."""

    name: str
    grades: tuple[int, int]
    governs: tuple[Governs, ...]
    cost: Any = None
    """The cost model (:class:`allocator.allocation.costs.CostModel`), or None."""
    description: str = ""
    distribution: str = "normal"
    """Shape of its parameters' errors, ``"normal" | "uniform" | "truncated_normal"``, all
    with the grade's σ (see :mod:`allocator.model.distributions`)."""

    @property
    def parameters(self) -> tuple[str, ...]:
        """Every parameter this component governs, in rule order."""
        return tuple(p for rule in self.governs for p in rule.parameters)

    @property
    def grade_values(self) -> tuple[int, ...]:
        """Allowed grades, tightest first."""
        return tuple(range(self.grades[0], self.grades[1] + 1))


@dataclass(frozen=True)
class Budget:
    """The deterministic error vector of the workspace analysis.

    Each parameter is set to ``sign · fraction · t / 2`` (``t`` its tolerance band under
    ``scheme``): ``fraction = 1`` puts every parameter at its 3σ worst case.
    """

    scheme: str
    fraction: float
    signs: Mapping[str, int]


@dataclass(frozen=True)
class Calibration:
    """Which model constants were fitted, and how (documentation carried into reports)."""

    constants: tuple[str, ...] = ()
    target: str = ""
    method: str = ""


class Machine:
    """A tree-structured machine loaded from a model file.

    Use :func:`allocator.load_model` to build one. A machine is a description only; the
    error model of a station is :func:`allocator.error_model` ``(machine, station)``.
    """

    def __init__(
        self,
        *,
        name: str,
        base: str,
        variables: Mapping[str, Variable],
        joints: Mapping[str, Joint],
        stations: tuple[Station, ...],
        components: Mapping[str, Component],
        schemes: Mapping[str, Mapping[str, int]],
        budget: Budget,
        calibration: Calibration,
        description: str = "",
        source: str = "<dict>",
        correlations: tuple = (),
    ) -> None:
        self.name = name
        self.base = base
        self.variables = MappingProxyType(dict(variables))
        self.joints = MappingProxyType(dict(joints))
        self.stations = stations
        self.components = MappingProxyType(dict(components))
        self.schemes = MappingProxyType({k: MappingProxyType(dict(v)) for k, v in schemes.items()})
        self.budget = budget
        self.calibration = calibration
        self.description = description
        self.source = source
        self.correlations = tuple(correlations)
        """``[[correlations]]`` groups (:class:`allocator.model.correlations.Correlation`)."""

    def __repr__(self) -> str:
        return (
            f"Machine({self.name!r}, {len(self.joints)} joints, {len(self.stations)} stations, "
            f"{len(self.parameters)} error parameters, {len(self.components)} components)"
        )

    # -- tree -------------------------------------------------------------------------
    def path_to_base(self, body: str) -> list[Joint]:
        """Joints from the base down to ``body`` (base first)."""
        path: list[Joint] = []
        while body != self.base:
            joint = self.joints[body]
            path.append(joint)
            body = joint.parent
        return path[::-1]

    def chain(self, station: Station) -> tuple[list[Joint], list[Joint]]:
        """Joints from the common ancestor down to the part, and down to the tool."""
        part, tool = self.path_to_base(station.part), self.path_to_base(station.tool)
        shared = 0
        while shared < min(len(part), len(tool)) and part[shared] is tool[shared]:
            shared += 1
        return part[shared:], tool[shared:]

    # -- parameters -------------------------------------------------------------------
    @cached_property
    def parameters(self) -> tuple[str, ...]:
        """Every error parameter of the machine, joints in file order."""
        return tuple(p for j in self.joints.values() for p in j.parameter_names())

    def match(self, pattern: str) -> tuple[str, ...]:
        """Parameters whose names match the shell-style ``pattern``."""
        return tuple(p for p in self.parameters if fnmatch.fnmatchcase(p, pattern))

    @cached_property
    def governing_component(self) -> Mapping[str, str]:
        """Parameter name → name of the component that governs it."""
        return MappingProxyType(
            {p: c.name for c in self.components.values() for p in c.parameters}
        )

    # -- stations ---------------------------------------------------------------------
    def station(self, station: str | int | Station) -> Station:
        """Look a station up by name, by 1-based index, or pass one through.

        An int is an index. A string is a name first, then (if it is ASCII digits) an
        index: a station named ``"2"`` is found by that name even when it is not the second.
        """
        from ..errors import AllocatorError, did_you_mean
        from .loader import display_source

        if isinstance(station, Station):
            return station
        if isinstance(station, str):
            for s in self.stations:
                if s.name == station.strip():
                    return s
        index: int | None = None
        if isinstance(station, (int, np.integer)) and not isinstance(station, bool):
            index = int(station)
        elif isinstance(station, str) and re.fullmatch(r"[0-9]{1,18}", station.strip()):
            # ASCII digits only: str.isdigit() also passes '²', which int() refuses, and
            # int() refuses strings past 4300 digits; no machine has 10^18 stations.
            index = int(station.strip())
        if index is not None and 1 <= index <= len(self.stations):
            return self.stations[index - 1]
        names = ", ".join(s.name for s in self.stations)
        raise AllocatorError(
            f"{display_source(self.source)}: station: found {station!r}; allowed: a station name ({names}) "
            f"or a 1-based index 1..{len(self.stations)}" + did_you_mean(station, [s.name for s in self.stations])
        )

    # -- poses ------------------------------------------------------------------------
    @property
    def variable_names(self) -> tuple[str, ...]:
        """Joint variable names in pose-vector order."""
        return tuple(self.variables)

    def pose_vector(self, pose: Mapping[str, float]) -> np.ndarray:
        """Model-unit pose mapping → internal vector (mm, rad) in :attr:`variable_names` order.

        Missing variables are an error; values outside the range are allowed (a user may
        probe an overtravel) but unknown names are not.
        """
        from ..errors import AllocatorError, did_you_mean

        unknown = set(pose) - set(self.variables)
        if unknown:
            first = sorted(unknown)[0]
            raise AllocatorError(
                f"pose: found unknown variable(s) {sorted(unknown)}; allowed: {list(self.variables)}"
                + did_you_mean(first, self.variables)
            )
        missing = [v for v in self.variables if v not in pose]
        if missing:
            raise AllocatorError(
                f"pose: missing variable(s) {missing}; a pose gives every one of {list(self.variables)}"
            )
        for v in self.variables:
            value = pose[v]
            try:
                ok = not isinstance(value, bool) and math.isfinite(float(value))
            except (TypeError, ValueError, OverflowError):
                ok = False
            if not ok:
                raise AllocatorError(f"pose: {v}: found {value!r}; allowed: a finite number in model units")
        return np.array([float(self.variables[v].to_internal(float(pose[v]))) for v in self.variables])

    def pose_mapping(self, vector: np.ndarray) -> dict[str, float]:
        """Internal pose vector → model-unit mapping."""
        return {
            v: float(self.variables[v].from_internal(float(x)))
            for v, x in zip(self.variables, np.asarray(vector, float))
        }

    def bounds_internal(self) -> np.ndarray:
        """Variable ranges in internal units, shape (n_variables, 2)."""
        return np.array(
            [[self.variables[v].to_internal(self.variables[v].lower),
              self.variables[v].to_internal(self.variables[v].upper)] for v in self.variables]
        )
