"""Point designs over the joint-variable box, for any number of variables.

Workspace maxima, station comparison, the Eq. (6) integral and the critical-pose search
all evaluate the error model on many poses. A tensor grid is the natural choice while its
point count is small, but it grows as ``n^d``: 24 points per variable is 13 824 poses for
three variables and 1.1 · 10¹¹ for eight. :func:`default_design` therefore works from a
fixed total budget of points:

1. start from preferred counts per variable kind (lengths, full-circle angles; a partial
   angle range gets a share of the full-circle count in proportion to its span);
2. while the tensor product exceeds the budget, shrink one variable at a time to the
   largest count that fits — lengths before angles (with constant error parameters the
   error is affine in each prismatic variable, so a length needs few samples, while an
   angle enters through sines and cosines), shorter ranges first — never below a floor;
3. if even the floors exceed the budget, use scrambled Sobol points (:mod:`scipy.stats.qmc`,
   seeded), ``2^m ≤ budget`` of them.

On the three-variable reference machine the tensor counts of step 2 are those it has always
used, so its results do not change.

Poses here are in model units (mm, degrees).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import numpy as np

from allocator.errors import AllocatorError

if TYPE_CHECKING:
    from allocator.model.machine import Machine

_FULL_CIRCLE_DEG = 360.0

MAX_POSES = 2_000_000
"""Most poses of one design (the product of a tensor grid's counts, or Sobol points). Every
station is evaluated on all of them at once: on the shipped machines a critical-pose search
takes 0.7–1.3 kB and 10–75 µs per pose and station (measured at 10^6 poses), so this is at
most ~2.6 GB and ~2.5 minutes per station, while ``--grid 10000`` on three variables asked
for 7 TiB."""

def is_full_circle(machine: "Machine", variable: str) -> bool:
    """True for an angle variable whose range covers a whole turn (periodic)."""
    var = machine.variables[variable]
    return var.kind == "angle" and (var.upper - var.lower) >= _FULL_CIRCLE_DEG - 1e-9


@dataclass(frozen=True)
class PointDesign:
    """A set of poses over the variable box: a tensor grid or scrambled Sobol points.

    Attributes
    ----------
    kind : str
        ``"tensor"`` or ``"sobol"``.
    counts : dict
        variable → node count (tensor designs; empty for Sobol).
    points : int
        Number of poses (Sobol: without the optional box corners).
    seed : int or None
        Scrambling seed (Sobol designs).
    """

    kind: str
    counts: dict[str, int] = field(default_factory=dict)
    points: int = 0
    seed: int | None = None

    def text(self) -> str:
        """One-line description, e.g. ``grid z = 8, x = 6, c = 24`` or ``1024 scrambled Sobol points (seed 0)``."""
        if self.kind == "tensor":
            return "grid " + ", ".join(f"{k} = {v}" for k, v in self.counts.items())
        return f"{self.points} scrambled Sobol points (seed {self.seed})"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description."""
        out: dict[str, Any] = {"kind": self.kind, "points": self.points}
        if self.kind == "tensor":
            out["counts"] = dict(self.counts)
        else:
            out["seed"] = self.seed
        return out


def check_counts(machine: "Machine", grid: int | Sequence[int] | Mapping[str, int], what: str = "grid", *, minimum: int = 2) -> dict[str, int]:
    """Node counts per variable (name → count, in :attr:`Machine.variable_names` order).

    ``grid`` is one integer for every variable, a sequence with one per variable, or a
    mapping naming every variable.
    """
    names = list(machine.variable_names)
    if isinstance(grid, (int, np.integer)) and not isinstance(grid, bool):
        counts = [grid] * len(names)
    elif isinstance(grid, Mapping):
        if set(grid) != set(names):
            raise AllocatorError(f"{what}: found counts for {sorted(grid)}; allowed: one count for each of {names}")
        counts = [grid[n] for n in names]
    else:
        counts = list(grid)
        if len(counts) != len(names):
            raise AllocatorError(f"{what}: found {len(counts)} counts; allowed: {len(names)} (one per variable {names})")
    for n, c in zip(names, counts):
        if isinstance(c, bool) or not isinstance(c, (int, np.integer)) or c < minimum:
            raise AllocatorError(f"{what}: {n} = {c!r}; allowed: an integer count >= {minimum}")
    # Python integers: a product of numpy int64 counts could wrap round and pass.
    total = math.prod(int(c) for c in counts)
    if total > MAX_POSES:
        given = ", ".join(f"{n} = {int(c)}" for n, c in zip(names, counts))
        raise AllocatorError(
            f"{what}: found {total} poses ({given}); allowed: at most {MAX_POSES} poses in all (the product of the counts)"
        )
    return {n: int(c) for n, c in zip(names, counts)}


def _preferred(machine: "Machine", name: str, length: int, angle: int) -> int:
    var = machine.variables[name]
    if var.kind != "angle" or is_full_circle(machine, name):
        return length if var.kind != "angle" else angle
    # A partial angle range: its share of the full-circle count, ends included.
    return max(3, int(np.ceil(angle * (var.upper - var.lower) / _FULL_CIRCLE_DEG)) + 1)


def tensor_counts(
    machine: "Machine", *, length: int, angle: int, budget: int, floor_length: int = 3, floor_angle: int = 8,
) -> dict[str, int] | None:
    """Tensor counts under ``budget`` points (steps 1–2 of the module text), or ``None`` if none fits."""
    names = list(machine.variable_names)
    counts = {n: _preferred(machine, n, length, angle) for n in names}
    floors = {
        n: floor_length if machine.variables[n].kind != "angle" else min(floor_angle, counts[n])
        for n in names
    }
    counts = {n: max(c, floors[n]) for n, c in counts.items()}

    def span(n: str) -> float:
        var = machine.variables[n]
        return float(var.upper - var.lower)

    order = sorted(names, key=lambda n: (machine.variables[n].kind == "angle", span(n)))
    for n in order:
        total = int(np.prod(list(counts.values()), dtype=np.int64)) if counts else 1
        if total <= budget:
            break
        others = total // counts[n]
        counts[n] = max(floors[n], min(counts[n], budget // others))
    total = int(np.prod(list(counts.values()), dtype=np.int64))
    return counts if total <= budget else None


def default_design(
    machine: "Machine", *, length: int, angle: int, budget: int, floor_length: int = 3, floor_angle: int = 8,
    seed: int = 0,
) -> PointDesign:
    """A tensor grid under ``budget`` points if one fits above the floors, else scrambled Sobol points."""
    counts = tensor_counts(machine, length=length, angle=angle, budget=budget,
                           floor_length=floor_length, floor_angle=floor_angle)
    if counts is not None:
        return PointDesign("tensor", counts, int(np.prod(list(counts.values()))))
    return PointDesign("sobol", {}, 2 ** int(np.floor(np.log2(budget))), int(seed))


def resolve_design(machine: "Machine", grid: Any, default: PointDesign | None, what: str = "grid", *, minimum: int = 2) -> PointDesign:
    """A ``grid=`` argument as a :class:`PointDesign`.

    ``grid`` is ``None`` (then ``default``), one count for every variable, one count per
    variable (in :attr:`Machine.variable_names` order or by name), or a :class:`PointDesign`.
    """
    if isinstance(grid, PointDesign):
        if grid.kind not in ("tensor", "sobol"):
            raise AllocatorError(f"{what}: design kind {grid.kind!r}; allowed: tensor, sobol")
        if grid.kind == "tensor":
            counts = check_counts(machine, grid.counts, what, minimum=minimum)
            return PointDesign("tensor", counts, int(np.prod(list(counts.values()))))
        if not 1 <= grid.points <= MAX_POSES:
            raise AllocatorError(f"{what}: {grid.points} Sobol points; allowed: 1 to {MAX_POSES}")
        return grid
    if grid is None:
        if default is None:
            raise AllocatorError(f"{what}: no grid given and no default")
        return default
    counts = check_counts(machine, grid, what, minimum=minimum)
    return PointDesign("tensor", counts, int(np.prod(list(counts.values()))))


def grid_axes(machine: "Machine", counts: Mapping[str, int]) -> list[np.ndarray]:
    """Grid values per variable in model units.

    Lengths and partial angle ranges: ``n`` equally spaced values including both ends.
    Full-circle angles: ``n`` values ``lower + k·360/n`` (the end equals the start, so it is
    left out rather than counted twice).
    """
    axes = []
    for name in machine.variable_names:
        var = machine.variables[name]
        axes.append(np.linspace(var.lower, var.upper, counts[name], endpoint=not is_full_circle(machine, name)))
    return axes


def mesh(axes: Sequence[np.ndarray]) -> np.ndarray:
    """All grid points, (N, n_var), first variable slowest."""
    return np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)


def sobol_unit(d: int, n: int, seed: int | np.random.SeedSequence) -> np.ndarray:
    """``n`` scrambled Sobol points in [0, 1)^d (``n`` is rounded down to a power of two)."""
    from scipy.stats import qmc

    m = max(0, int(np.floor(np.log2(max(int(n), 1)))))
    return qmc.Sobol(d, scramble=True, seed=np.random.default_rng(seed)).random_base2(m)


def unit_to_model(machine: "Machine", u: np.ndarray) -> np.ndarray:
    """Unit-box points → model-unit poses (a full-circle angle maps [0, 1) onto one turn)."""
    lo = np.array([machine.variables[n].lower for n in machine.variable_names], dtype=float)
    hi = np.array([machine.variables[n].upper for n in machine.variable_names], dtype=float)
    return lo + np.asarray(u, dtype=float) * (hi - lo)


def corners(machine: "Machine") -> np.ndarray:
    """The 2^d vertices of the variable box (model units); for a full-circle angle only its start.

    With constant error parameters the error is affine in each prismatic variable, so e_v is
    convex along each length and its maximum lies on the length bounds: the vertices are
    where a sampled design most needs points.
    """
    levels = []
    for n in machine.variable_names:
        var = machine.variables[n]
        levels.append(np.array([var.lower]) if is_full_circle(machine, n) else np.array([var.lower, var.upper]))
    return mesh(levels)


def design_points(machine: "Machine", design: PointDesign, *, with_corners: bool = False) -> np.ndarray:
    """The poses of a design, (N, n_var), model units; ``with_corners`` adds the box vertices to a Sobol design."""
    if design.kind == "tensor":
        return mesh(grid_axes(machine, design.counts))
    pts = unit_to_model(machine, sobol_unit(len(machine.variable_names), design.points, int(design.seed or 0)))
    return np.vstack([pts, corners(machine)]) if with_corners else pts
