"""Least-cost grade allocation for a machine: the glue between a model and the solver.

:func:`build_problem` turns a machine, a set of (station, pose) constraints and each
component's cost model into an :class:`~allocator.allocation.AllocationProblem`;
:func:`allocate` solves it exactly, grows the pose set until the chosen grades also meet
the target at their own critical pose(s), and checks the result by Monte Carlo on the
exact nonlinear model.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable, Mapping, Sequence

import numpy as np

from allocator.synthesis import montecarlo
from allocator import synthesis
from allocator.allocation import AllocationProblem, AllocationResult, relax, solve
from allocator.allocation.search import SearchPool
from allocator.errors import AllocatorError
from allocator.model.machine import Component, Machine
from allocator.model.tolerances import component_bands
from allocator.kinematics.errormodel import error_model

Constraint = tuple[str, dict[str, float]]


def component_cost(component: Component, grade: int) -> float:
    """Cost of one component at one grade, from its cost model.

    Reciprocal, Spotts and exponential models are evaluated at the tolerance (µm) of the
    component's first rule; a cost table is looked up by grade.
    """
    if component.cost is None:
        raise AllocatorError(
            f"component {component.name!r} has no cost model; allowed: add cost = {{ model = \"table\" | "
            "\"reciprocal\" | \"reciprocal_power\" | \"spotts\" | \"exponential\", ... }} to its table in the model file"
        )
    from allocator.model import standards

    rule = component.governs[0]
    t_um = standards.tolerance_um(rule.table, rule.size, grade, module_mm=rule.module)
    return float(component.cost.cost(grade, t_um))


def scheme_cost(machine: Machine, grades: Mapping[str, int]) -> float:
    """Total cost of a full grade assignment."""
    return sum(component_cost(machine.components[c], int(g)) for c, g in grades.items())


def _label(station: str, pose: Mapping[str, float]) -> str:
    return f"station {station} @ " + ",".join(f"{k}={v:.6g}" for k, v in pose.items())


def build_problem(
    machine: Machine,
    constraints: Sequence[Constraint],
    *,
    target: float,
    radius: float,
    grades: Mapping[str, Sequence[int]] | None = None,
) -> AllocationProblem:
    """The abstract allocation problem of ``machine`` at the given (station, pose) pairs.

    Parameters
    ----------
    constraints
        ``(station name, pose)`` pairs; the probability target must hold at each.
    grades
        Candidate grades per component; default: each component's whole range.
    """
    if not constraints:
        raise AllocatorError("allocation: no constraints; allowed: at least one (station, pose)")
    used = {p for st, _ in constraints for p in error_model(machine, st).parameters}
    parameters = tuple(p for p in machine.parameters if p in used)
    index = {p: i for i, p in enumerate(parameters)}
    names = tuple(machine.components)
    cand = {c: tuple(machine.components[c].grade_values) for c in names}
    for c, gs in (grades or {}).items():
        if c not in machine.components:
            raise AllocatorError(f"grades: unknown component {c!r}; components are: {', '.join(names)}")
        lo, hi = machine.components[c].grades
        bad = [g for g in gs if not lo <= g <= hi]
        if bad or not gs:
            raise AllocatorError(f"grades of {c!r}: found {list(gs)}; allowed: grades within {lo}..{hi}")
        cand[c] = tuple(sorted(set(int(g) for g in gs)))
    variances, costs = [], []
    for c in names:
        comp = machine.components[c]
        table = np.zeros((len(cand[c]), len(parameters)))
        for gi, g in enumerate(cand[c]):
            for p, band in component_bands(comp, g).items():
                if p in index:
                    table[gi, index[p]] = (band / 6.0) ** 2
        variances.append(table)
        costs.append(np.array([component_cost(comp, g) for g in cand[c]]))
    jacs = np.zeros((len(constraints), 3, len(parameters)))
    for i, (st, pose) in enumerate(constraints):
        model = error_model(machine, st)
        cols = [index[p] for p in model.parameters]
        jacs[i][:, cols] = model.jacobian(pose)
    return AllocationProblem(
        parameters=parameters, components=names, grades=tuple(cand[c] for c in names),
        variances=tuple(variances), costs=tuple(costs), fixed_variance=np.zeros(len(parameters)),
        jacobians=jacs, constraint_names=tuple(_label(st, pose) for st, pose in constraints),
        radius=float(radius), target=float(target),
    )


@dataclass
class Design:
    """The outcome of :func:`allocate`."""

    allocation: AllocationResult
    constraints: list[Constraint]
    critical: synthesis.CriticalPose
    pose_rounds: int
    monte_carlo: montecarlo.MonteCarloEstimate | None
    relaxation: dict | None
    solve_time_s: float
    """Wall time of the whole call: pose searches, every exact solve, Monte Carlo, relaxation."""
    exact_time_s: float = 0.0
    """Time in the exact search, summed over the pose rounds."""
    comparisons: dict[str, dict] = field(default_factory=dict)

    @property
    def grades(self) -> dict[str, int]:
        return self.allocation.grades

    @property
    def cost(self) -> float:
        return self.allocation.cost

    @property
    def probability(self) -> float:
        """The exact P at the chosen grades' own critical pose (over the stations considered)."""
        return self.critical.probability

    @property
    def optimal(self) -> bool:
        return self.allocation.optimal

    def to_dict(self) -> dict:
        return {
            "grades": self.grades, "cost": self.cost, "probability": self.probability,
            "optimal": self.optimal, "target": self.allocation.target, "radius": self.allocation.radius,
            "critical": self.critical.to_dict(),
            "monte_carlo": self.monte_carlo.to_dict() if self.monte_carlo else None,
            "constraints": [{"station": s, "pose": p} for s, p in self.constraints],
            "pose_rounds": self.pose_rounds, "solve_time_s": self.solve_time_s, "exact_time_s": self.exact_time_s,
            "allocation": self.allocation.to_dict(), "relaxation": self.relaxation,
            "comparisons": self.comparisons,
        }


def allocate(
    machine: Machine,
    *,
    target: float = 0.667,
    radius: float = synthesis.DEFAULT_RADIUS,
    stations: Sequence[str | int] | None = None,
    poses: Sequence[Mapping[str, float]] | None = None,
    robust: bool = False,
    grades: Mapping[str, Sequence[int]] | None = None,
    reference: str | None = None,
    solver: str = "HIGHS",
    time_limit: float = 60.0,
    mc_samples: int = 1_000_000,
    seed: int = 0,
    with_relaxation: bool = True,
    max_rounds: int = 20,
    progress: Callable[[dict], None] | None = None,
) -> Design:
    """The cheapest grades with ``P(e_v ≤ radius) ≥ target``, proven optimal.

    Parameters
    ----------
    target, radius
        Probability target and limit on e_v (mm).
    stations
        Stations whose critical poses carry the constraint. Default: the critical station
        of the ``reference`` scheme (the paper's setting), or every station if ``robust``.
    poses
        A user's list of poses (model units) applied at every chosen station; default:
        each station's critical pose of the ``reference`` scheme.
    robust
        Constrain every station (the whole-machine design).
    reference
        Scheme whose critical pose seeds the pose set; default: the model's first scheme.
    mc_samples
        Monte Carlo check of the result on the nonlinear model; 0 skips it.
    progress
        Called with the search state after every master solve (plus ``"pose_round"``).

    Notes
    -----
    After each exact solve the chosen grades' own critical pose is searched over the
    workspace of the chosen stations (unless ``poses`` is given); if the target fails
    there, that pose joins the constraints and the problem is solved again. The result is
    optimal for the final constraint set, which holds the critical pose of the result.
    """
    start = time.perf_counter()
    reference = reference or next(iter(machine.schemes))
    if robust:
        chosen = [s.name for s in machine.stations] if stations is None else [machine.station(s).name for s in stations]
    elif stations is not None:
        chosen = [machine.station(s).name for s in stations]
    else:
        chosen = [synthesis.critical_pose(machine, reference, radius=radius).station]
    if poses is not None:
        constraints: list[Constraint] = [(st, dict(p)) for st in chosen for p in poses]
        for _, p in constraints:
            machine.pose_vector(p)
    else:
        crit_ref = synthesis.critical_pose(machine, reference, radius=radius, stations=chosen)
        constraints = [(st, crit_ref.per_station[st]["pose"]) for st in chosen]

    rounds = 0
    exact_time = 0.0
    # Cuts carry over between pose rounds: the constraint set only grows.
    pool = SearchPool()
    while True:
        rounds += 1
        problem = build_problem(machine, constraints, target=target, radius=radius, grades=grades)
        step = None if progress is None else (lambda state, k=rounds: progress({**state, "pose_round": k}))
        result = solve(problem, solver=solver, time_limit=time_limit, pool=pool, progress=step)
        exact_time += result.solve_time_s
        crit = synthesis.critical_pose(machine, result.grades, radius=radius, stations=chosen)
        if poses is not None or crit.probability >= target - 1e-12 or rounds >= max_rounds:
            break
        constraints.append((crit.station, crit.pose))
    if poses is not None:
        # With a user's pose list the constraint set is the definition of the problem.
        worst = min(result.probabilities, key=result.probabilities.get)
        i = list(result.probabilities).index(worst)
        st, p = constraints[i]
        crit = synthesis.CriticalPose(st, p, result.probability, radius, result.grades, {})
    mc = None
    if mc_samples:
        mc = montecarlo.simulate(machine, result.grades, station=crit.station, pose=crit.pose,
                                 radius=radius, samples=mc_samples, seed=seed)
    relaxation = None
    if with_relaxation:
        rel = relax(problem, discrete=result)
        relaxation = rel.to_dict() if hasattr(rel, "to_dict") else dict(rel.__dict__)
    return Design(result, constraints, crit, rounds, mc, relaxation, time.perf_counter() - start, exact_time)
