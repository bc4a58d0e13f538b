"""The result of a grade allocation, keyed by component and constraint names."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

__all__ = ["AllocationResult"]


@dataclass
class AllocationResult:
    """A grade assignment with its cost, probabilities and how it was found.

    Attributes
    ----------
    grades
        Chosen grade per component.
    cost
        Total cost of the chosen grades.
    probability
        Smallest probability over the constraints (the one the target binds).
    probabilities
        ``P(‖e‖ ≤ r)`` per constraint name.
    optimal
        Whether the assignment is proven least-cost among all that meet the target, to the
        searches' relative margins (a bound within 1e-9 of the cost closes a box).
    iterations
        Master solves of the exact search: MILP solves for the persistent master and the
        cvxpy route, LP solves for the branch and bound searches (the tangent search's
        box LPs, the lattice search's hull-cut LP); assignments evaluated for brute force.
    cuts
        Number of cuts added, by kind (``"initial"``, ``"eigen"``, ``"no_good"``).
    solve_time_s
        Wall-clock time of the whole solve (s).
    solver
        Solver(s) used, e.g. ``"HIGHS"`` or ``"HIGHS>SCIPY"`` after a fallback.
    status
        ``"optimal"`` (or another word the method explains).
    target
        The probability target that was met.
    radius
        The error radius (mm) the probabilities refer to.
    lower_bound
        Certified lower bound on the least cost (equal to ``cost`` when optimal).
    gap
        ``(cost − lower_bound) / |cost|``: 0 when proven optimal.
    nodes
        Branch-and-bound nodes of the MILP master solves, summed, or the boxes the lattice
        search explored (0 when not counted).
    """

    grades: dict[str, int]
    cost: float
    probability: float
    probabilities: dict[str, float]
    optimal: bool
    iterations: int
    cuts: dict[str, int] = field(default_factory=dict)
    solve_time_s: float = 0.0
    solver: str = ""
    status: str = "optimal"
    target: float = float("nan")
    radius: float = float("nan")
    lower_bound: float = float("nan")
    gap: float = float("nan")
    nodes: int = 0

    def __post_init__(self) -> None:
        # A proven optimum is its own lower bound; older routes only set ``optimal``.
        if self.optimal and math.isnan(self.lower_bound):
            self.lower_bound = float(self.cost)
        if self.optimal and math.isnan(self.gap):
            self.gap = 0.0

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dictionary (plain ints, floats and strings)."""
        return {
            "grades": {k: int(v) for k, v in self.grades.items()},
            "cost": float(self.cost),
            "probability": float(self.probability),
            "probabilities": {k: float(v) for k, v in self.probabilities.items()},
            "optimal": bool(self.optimal),
            "iterations": int(self.iterations),
            "cuts": {k: int(v) for k, v in self.cuts.items()},
            "solve_time_s": float(self.solve_time_s),
            "solver": self.solver,
            "status": self.status,
            "target": float(self.target),
            "radius_mm": float(self.radius),
            "lower_bound": _finite_or_none(self.lower_bound),
            "gap": _finite_or_none(self.gap),
            "search": {"master_solves": int(self.iterations), "nodes": int(self.nodes),
                       "cuts": int(sum(self.cuts.values()))},
        }


def _finite_or_none(x: float) -> float | None:
    # JSON has no NaN or infinity.
    return float(x) if math.isfinite(x) else None
