"""Least-cost grade allocation for a machine: the glue between a model and the solver.

:func:`build_problem` turns a machine, a set of (station, pose) constraints and each
component's cost model into an :class:`~allocator.allocation.AllocationProblem`;
:func:`allocate` solves it exactly, grows the pose set until the chosen grades also meet
the target at their own critical pose(s), and checks the result by Monte Carlo on the
exact nonlinear model.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from allocator.synthesis import montecarlo
from allocator import synthesis
from allocator.allocation import AllocationProblem, AllocationResult, relax, solve
from allocator.allocation.exact import METHODS
from allocator.allocation import correlated
from allocator.allocation.search import SearchPool
from allocator.errors import AllocatorError
from allocator.model.machine import Component, Machine
from allocator.model.tolerances import component_bands
from allocator.kinematics.errormodel import error_model
from allocator.synthesis import orientation
from allocator.synthesis.orientation import check_angle_limit
from allocator.synthesis.certificate import Certificate, certify as certify_workspace

Constraint = tuple[str, dict[str, float]]


def component_cost(component: Component, grade: int, source: str | None = None) -> float:
    """Cost of one component at one grade, from its cost model.

    Reciprocal, Spotts and exponential models are evaluated at the tolerance (µm) of the
    component's first rule; a cost table is looked up by grade. ``source`` (the model
    file) starts the error line of a component without a cost model.
    """
    if component.cost is None:
        from allocator.model.loader import display_source

        file = f"{display_source(source)}: " if source else ""
        raise AllocatorError(
            f"{file}components.{component.name}.cost: found nothing (no cost model); allowed: cost = {{ model = \"table\" | "
            "\"reciprocal\" | \"reciprocal_power\" | \"spotts\" | \"exponential\", ... } in the component's table of the model file"
        )
    from allocator.model import standards

    rule = component.governs[0]
    t_um = standards.tolerance_um(rule.table, rule.size, grade, module_mm=rule.module)
    return float(component.cost.cost(grade, t_um))


def scheme_cost(machine: Machine, grades: Mapping[str, int]) -> float:
    """Total cost of a full grade assignment."""
    return sum(component_cost(machine.components[c], int(g), machine.source) for c, g in grades.items())


def _label(station: str, pose: Mapping[str, float]) -> str:
    return f"station {station} @ " + ",".join(f"{k}={v:.6g}" for k, v in pose.items())


TILT_PREFIX = "tilt of "
"""Prefix of a tilt constraint's name; the rest is its position constraint's name."""


def build_problem(
    machine: Machine,
    constraints: Sequence[Constraint],
    *,
    target: float,
    radius: float,
    grades: Mapping[str, Sequence[int]] | None = None,
    angle_limit: float | None = None,
    correlation_bound: str | None = "upper",
    groups: Sequence[int] | None = None,
) -> AllocationProblem:
    """The abstract allocation problem of ``machine`` at the given (station, pose) pairs.

    Parameters
    ----------
    constraints
        ``(station name, pose)`` pairs; the probability target must hold at each.
    grades
        Candidate grades per component; default: each component's whole range.
    angle_limit
        Limit θ (rad) on the tool-axis deviation. With it, every pose also carries a tilt
        constraint, its map the tilt Jacobian scaled by ``radius / θ`` (so that it shares
        the problem's radius), grouped with the position constraint of the same station and
        pose: the pair must hold jointly through the product ``P_pos · P_tilt``, a lower
        bound of the joint probability (Gaussian correlation inequality).
    correlation_bound
        How ``[[correlations]]`` enter (:mod:`allocator.allocation.correlated`): clusters
        inside one component with one scale become independent modes (exact); the others
        are bounded, ``"upper"`` (a surrogate whose optimum is feasible) or ``"lower"`` (a
        cost bound). ``None`` ignores the correlations (the independent problem).
    groups
        One label per constraint (not with ``angle_limit``): constraints with the same label
        must hold jointly through the product of their probabilities (the machine-yield
        bound of :func:`allocate` with ``yield_target``). Their names get a ``#group``
        suffix, so one (station, pose) may sit in several groups.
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
        costs.append(np.array([component_cost(comp, g, machine.source) for g in cand[c]]))
    m = len(constraints)
    theta = None if angle_limit is None else check_angle_limit(angle_limit)
    jacs = np.zeros((m if theta is None else 2 * m, 3, len(parameters)))
    for i, (st, pose) in enumerate(constraints):
        model = error_model(machine, st)
        cols = [index[p] for p in model.parameters]
        jacs[i][:, cols] = model.jacobian(pose)
        if theta is not None:
            jacs[m + i][:, cols] = model.tilt_jacobian(pose) * (float(radius) / theta)
    if correlation_bound is not None:
        tabs = dict(zip(names, variances))
        how = correlated.plan(machine, parameters, tabs, index)
        if how.clusters:
            parameters, tabs, jacs = correlated.apply(machine, how, parameters, tabs, jacs, correlation_bound)
            variances = [tabs[c] for c in names]
    labels = [_label(st, pose) for st, pose in constraints]
    extra = {}
    if theta is not None:
        labels += [TILT_PREFIX + name for name in labels]
        extra["groups"] = tuple(range(m)) * 2
    elif groups is not None:
        if len(groups) != m:
            raise AllocatorError(f"build_problem: {len(groups)} group labels; allowed: one per constraint ({m})")
        labels = [f"{name} #{int(g)}" for name, g in zip(labels, groups)]
        extra["groups"] = tuple(int(g) for g in groups)
    return AllocationProblem(
        parameters=parameters, components=names, grades=tuple(cand[c] for c in names),
        variances=tuple(variances), costs=tuple(costs), fixed_variance=np.zeros(len(parameters)),
        jacobians=jacs, constraint_names=tuple(labels),
        radius=float(radius), target=float(target), **extra,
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
    angle_limit: float | None = None
    """Limit on the tool-axis deviation (rad), or None for position alone."""
    joint_monte_carlo: orientation.JointEstimate | None = None
    """With an angle limit: P(e_v ≤ r and deviation ≤ θ) by Monte Carlo at the critical pose."""
    correlations: dict = field(default_factory=lambda: {"exact": True, "reason": "no correlated parameters",
                                                        "clusters": []})
    """How ``[[correlations]]`` entered (:func:`correlation_plan`); with ``exact`` False the
    design is verified feasible, ``lower_bound`` bounds the least cost."""

    @property
    def exact(self) -> bool:
        """Whether the search was exact (False: correlations across components or scales)."""
        return bool(self.correlations["exact"])
    certificate: Certificate | None = None
    """With ``certify=True``: the workspace certificate of the final grades."""
    machine_yield: dict | None = None
    """With ``yield_target``: the bound Π P_i, each station's P at its worst pose, the Monte
    Carlo yield at those poses and the per-station optimum it is compared with."""

    @property
    def p_tilt(self) -> float | None:
        """Exact first-order P(deviation ≤ θ) at the critical pose (None without an angle limit)."""
        return getattr(self.critical, "p_tilt", None) if self.angle_limit is not None else None

    @property
    def joint_bound(self) -> float | None:
        """``P_pos · P_tilt`` at the critical pose, the value the target binds (None without a limit)."""
        return getattr(self.critical, "joint_bound", None) if self.angle_limit is not None else None

    @property
    def grades(self) -> dict[str, int]:
        return self.allocation.grades

    @property
    def cost(self) -> float:
        return self.allocation.cost

    @property
    def probability(self) -> float:
        """The exact P(e_v ≤ r) at the chosen grades' own critical pose (over the stations considered).

        With an angle limit the critical pose is that of the joint bound; P(e_v ≤ r) is at
        least the joint bound there and at every other pose the search covers.
        """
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
            "comparisons": self.comparisons, "exact": self.exact, "correlations": self.correlations,
        } | ({} if self.certificate is None else {"certificate": self.certificate.to_dict()}) | (
            {} if self.machine_yield is None else {"machine_yield": self.machine_yield}) | (
            {} if self.angle_limit is None else {
            "angle_limit": self.angle_limit, "p_tilt": self.p_tilt, "joint_bound": self.joint_bound,
            "joint_monte_carlo": self.joint_monte_carlo.to_dict() if self.joint_monte_carlo else None,
        })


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
    grid: Any = None,
    angle_limit: float | None = None,
    progress: Callable[[dict], None] | None = None,
    certify: bool = False,
    certify_boxes: int = 200_000,
    yield_target: float | None = None,
    method: str = "auto",
    workers: int = 1,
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
    grid
        Starting design of every critical-pose search (see :func:`synthesis.critical_pose`;
        default: its bounded default design).
    angle_limit
        Limit θ (rad) on the tool-axis deviation. The target then binds the joint bound
        ``P(e_v ≤ r) · P(deviation ≤ θ)`` (a lower bound of the joint probability by the
        Gaussian correlation inequality) at every constraint pose, the critical-pose search
        minimises that product, and the Monte Carlo check estimates the joint probability.
    progress
        Called with the search state after every master solve (plus ``"pose_round"``).
    certify
        After the pose search passes, prove the target on the whole continuous workspace of
        the chosen stations (:func:`allocator.certify`, at most ``certify_boxes`` boxes); a
        pose where it fails joins the constraints and the problem is solved again.
    yield_target
        Instead of ``target`` per station: the least-cost grades whose machine-yield bound
        ``Π_i P_i`` (each chosen station — default every one — at its own worst pose) is at
        least ``yield_target``. By the Gaussian correlation inequality the bound is below
        the probability that every station is within ``radius`` at once (one error draw),
        at those poses and at any single pose. Each round adds one group: the worst poses
        of the last grades. The result reports the Monte Carlo yield at those poses and the
        extra cost over the per-station optimum (every station ``P ≥ yield_target``).
    method
        Search of every exact solve: :func:`allocator.allocation.solve`'s ``method``. The
        default keeps the persistent HiGHS master, whose cuts carry over between pose
        rounds; ``"tangent"`` or ``"lattice"`` start each round afresh, and prove large
        problems where every component acts on most constraints sooner.
    workers
        Processes for the tangent branch and bound: :func:`allocator.allocation.solve`'s
        ``workers``.

    Notes
    -----
    After each exact solve the chosen grades' own critical pose is searched over the
    workspace of the chosen stations (unless ``poses`` is given); if the target fails
    there, that pose joins the constraints and the problem is solved again. The result is
    optimal for the final constraint set, which holds the critical pose of the result.

    With ``[[correlations]]`` (:mod:`allocator.allocation.correlated`) the search stays
    exact when every correlated cluster lies inside one component and scales with one
    factor between its grades (``design.exact``). Otherwise P need not be monotone in a
    grade: ``design.exact`` is False with the reason in ``design.correlations``; each round
    then enumerates the assignments on the correlated P in cost order when there are few
    enough (proven optimal for the constraint set), else takes the ``λ_max`` surrogate's
    optimum (feasible) and loosens it greedily, and the result carries the ``λ_min``
    surrogate's cost bound: a verified feasible design, ``optimal`` only if bound and cost meet.
    """
    start = time.perf_counter()
    theta = None if angle_limit is None else check_angle_limit(angle_limit)
    reference = reference or next(iter(machine.schemes))
    if method not in METHODS:
        raise AllocatorError(f"allocate: method = {method!r}; allowed: {', '.join(METHODS)}")
    if yield_target is not None:
        return _allocate_yield(machine, yield_target=yield_target, radius=radius, stations=stations, grades=grades,
                               reference=reference, solver=solver, method=method, time_limit=time_limit,
                               workers=workers, mc_samples=mc_samples,
                               seed=seed, with_relaxation=with_relaxation, max_rounds=max_rounds, grid=grid,
                               progress=progress, refused={"poses": poses, "angle_limit": angle_limit,
                                                           "certify": certify or None})
    if certify and (theta is not None or poses is not None):
        raise AllocatorError("allocate: certify with " + ("an angle limit" if theta is not None else "a pose list")
                             + "; allowed: certify alone, which covers P(e_v <= r) over the whole workspace")

    def critical(grades_, stations_=None):
        """The worst pose of what the target binds: P_pos alone, or the joint bound."""
        if theta is None:
            return synthesis.critical_pose(machine, grades_, radius=radius, stations=stations_, grid=grid)
        return orientation.joint_critical_pose(machine, grades_, radius=radius, angle_limit=theta, stations=stations_,
                                               grid=grid)

    def value(crit_) -> float:
        return crit_.probability if theta is None else crit_.joint_bound

    if robust:
        chosen = [s.name for s in machine.stations] if stations is None else [machine.station(s).name for s in stations]
    elif stations is not None:
        chosen = [machine.station(s).name for s in stations]
    else:
        chosen = [critical(reference).station]
    if poses is not None:
        constraints: list[Constraint] = [(st, dict(p)) for st in chosen for p in poses]
        for _, p in constraints:
            machine.pose_vector(p)
    else:
        crit_ref = critical(reference, chosen)
        constraints = [(st, crit_ref.per_station[st]["pose"]) for st in chosen]

    how = correlation_plan(machine, constraints, grades)
    rounds = 0
    exact_time = 0.0
    cert: Certificate | None = None
    # Cuts carry over between pose rounds: the constraint set only grows.
    pool = SearchPool()
    while True:
        rounds += 1
        problem = build_problem(machine, constraints, target=target, radius=radius, grades=grades,
                                angle_limit=theta)
        step = None if progress is None else (lambda state, k=rounds: progress({**state, "pose_round": k}))
        result = solve(problem, solver=solver, method=method, time_limit=time_limit, pool=pool, progress=step,
                       workers=workers)
        exact_time += result.solve_time_s
        if not how.exact:
            # The surrogate's optimum is feasible for the true P; loosen what it over-tightened.
            result = _correlated_result(machine, constraints, result, radius=radius, target=target,
                                        grades=grades, angle_limit=theta, lower_bound=False)
        if poses is not None:
            break  # a user's pose list defines the problem: no workspace search
        crit = critical(result.grades, chosen)
        if rounds >= max_rounds:
            break
        if value(crit) < target - 1e-12:
            constraints.append((crit.station, crit.pose))
            continue
        if certify:
            cert = certify_workspace(machine, result.grades, radius=radius, target=target, stations=chosen,
                                     max_boxes=certify_boxes, stop_at_target=True)
            if cert.status == "refuted":
                constraints.append((cert.worst_station, cert.worst_pose))
                continue
        break
    if certify and (cert is None or cert.grades != result.grades):
        cert = certify_workspace(machine, result.grades, radius=radius, target=target, stations=chosen,
                                 max_boxes=certify_boxes, stop_at_target=True)
    if poses is not None:
        # With a user's pose list the constraint set is the definition of the problem.
        names = [_label(st, p) for st, p in constraints]
        per_pose = [result.probabilities[name] for name in names]
        if theta is not None:
            per_pose = [p * result.probabilities[TILT_PREFIX + names[i]] for i, p in enumerate(per_pose)]
        i = int(np.argmin(per_pose))
        st, p = constraints[i]
        p_pos = result.probabilities[names[i]]
        if theta is None:
            crit = synthesis.CriticalPose(st, p, p_pos, radius, result.grades, {})
        else:
            crit = orientation.JointCriticalPose(
                st, p, p_pos, radius, result.grades, {}, angle_limit=theta,
                p_tilt=result.probabilities[TILT_PREFIX + names[i]], joint_bound=per_pose[i])
    if not how.exact:
        result = _correlated_result(machine, constraints, result, radius=radius, target=target, grades=grades,
                                    angle_limit=theta, lower_bound=True, solver=solver, time_limit=time_limit)
    mc = joint_mc = None
    if mc_samples:
        mc = montecarlo.simulate(machine, result.grades, station=crit.station, pose=crit.pose,
                                 radius=radius, samples=mc_samples, seed=seed)
        if theta is not None:
            joint_mc = orientation.joint_monte_carlo(machine, result.grades, station=crit.station, pose=crit.pose,
                                                     radius=radius, angle_limit=theta, samples=mc_samples, seed=seed)
    relaxation = None
    if with_relaxation:
        rel = relax(problem, discrete=result)
        relaxation = rel.to_dict() if hasattr(rel, "to_dict") else dict(rel.__dict__)
    return Design(result, constraints, crit, rounds, mc, relaxation, time.perf_counter() - start, exact_time,
                  angle_limit=theta, joint_monte_carlo=joint_mc, certificate=cert,
                  correlations=correlation_plan(machine, constraints, grades).to_dict())


def correlation_plan(machine: Machine, constraints: Sequence[Constraint],
                     grades: Mapping[str, Sequence[int]] | None = None) -> correlated.CorrelationPlan:
    """How the correlations among the constraints' parameters enter the allocation (exact or not)."""
    raw = build_problem(machine, constraints, target=0.5, radius=1.0, grades=grades, correlation_bound=None)
    index = {p: i for i, p in enumerate(raw.parameters)}
    return correlated.plan(machine, raw.parameters, dict(zip(raw.components, raw.variances)), index)


def _correlated_result(machine: Machine, constraints: Sequence[Constraint], surrogate: AllocationResult, *,
                       radius: float, target: float, grades, angle_limit, lower_bound: bool,
                       solver: str = "HIGHS", time_limit: float = 60.0) -> AllocationResult:
    """A non-exact (correlated) design: improved from the surrogate's, checked on the true P.

    With ``lower_bound`` the ``λ_min`` surrogate is solved too, for a bound on the least cost;
    when the bound meets the cost the design is proven optimal after all.
    """
    from allocator.errors import InfeasibleError

    raw = build_problem(machine, constraints, target=target, radius=radius, grades=grades,
                        angle_limit=angle_limit, correlation_bound=None)
    evaluator = correlated.TrueEvaluator(machine, raw.parameters, raw.jacobians, radius, raw.groups)
    cand = dict(zip(raw.components, raw.grades))
    costing = lambda c, g: component_cost(machine.components[c], int(g), machine.source)  # noqa: E731
    enumerated = correlated.cheapest_by_enumeration(evaluator, cand, costing, target)
    chosen = enumerated or correlated.improve(evaluator, surrogate.grades, cand, costing, target)
    cost = scheme_cost(machine, chosen)
    bound = cost if enumerated else float("nan")
    proven = bool(enumerated)
    if lower_bound and not enumerated:
        # The bound and the design are compared on their cost above each component's
        # cheapest grade (a constant per component, the same optima): as totals, the rounding
        # of 5e14 of fixed costs had closed a gap of 0.11 in premiums of ~1.2.
        floors = raw.cost_floors().tolist()
        low = build_problem(machine, constraints, target=target, radius=radius, grades=grades,
                            angle_limit=angle_limit, correlation_bound="lower")
        low = dataclasses.replace(low, costs=tuple(c - f for c, f in zip(low.costs, floors)))
        premium = float(raw.excess(raw.indices_of(chosen)))
        try:
            # A time-limited solve's lower bound, not its cost, bounds the optimum.
            least = solve(low, solver=solver, time_limit=time_limit).lower_bound
        except InfeasibleError:
            least = float("inf")  # cannot happen with a feasible design; kept honest
        proven = least >= premium - 2.0 * raw.summation_error(max(abs(premium), abs(least)))
        # In the problem's units, less the rounding of adding the floors back.
        fixed = math.fsum(floors)
        bound = cost if proven else min(cost, fixed + least - raw.summation_error(math.fsum(map(abs, floors))))
    probabilities = dict(zip(raw.constraint_names, map(float, evaluator.probabilities(chosen))))
    return AllocationResult(
        grades=chosen, cost=cost, probability=evaluator.value(chosen), probabilities=probabilities,
        optimal=bool(proven),
        iterations=surrogate.iterations, cuts=dict(surrogate.cuts), solve_time_s=surrogate.solve_time_s,
        solver=surrogate.solver,
        status=("optimal (enumerated on the correlated P)" if enumerated else
                "optimal (bounds meet)" if proven else "feasible (correlated; not proven optimal)"),
        target=target, radius=radius, lower_bound=bound,
        gap=(cost - bound) / abs(cost) if np.isfinite(bound) and cost else float("nan"),
        nodes=surrogate.nodes,
    )


def yield_bound(
    machine: Machine, grades, *, radius: float = synthesis.DEFAULT_RADIUS,
    stations: Sequence[str | int] | None = None, grid: Any = None,
) -> dict:
    """The machine-yield lower bound ``Π_i P_i``, each chosen station at its own worst pose.

    For centred Gaussian errors and symmetric convex events ``{‖J_i δ‖ ≤ r}`` the Gaussian
    correlation inequality (Royen 2014) gives ``P(∩_i) ≥ Π_i P_i``; with each ``P_i`` the
    minimum over the station's workspace (:func:`synthesis.critical_pose`), the product is
    also below the yield at every single pose.

    Returns
    -------
    dict
        ``bound``, and ``per_station``: name → ``{"probability", "pose"}``.
    """
    chosen = [s.name for s in machine.stations] if stations is None else [machine.station(s).name for s in stations]
    crit = synthesis.critical_pose(machine, grades, radius=radius, stations=chosen, grid=grid)
    per = {s: {"probability": float(crit.per_station[s]["probability"]), "pose": dict(crit.per_station[s]["pose"])}
           for s in chosen}
    return {"bound": float(np.prod([v["probability"] for v in per.values()])), "per_station": per}


def _allocate_yield(machine: Machine, *, yield_target: float, radius: float, stations, grades, reference: str,
                    solver: str, method: str, time_limit: float, workers: int, mc_samples: int, seed: int,
                    with_relaxation: bool,
                    max_rounds: int, grid: Any, progress, refused: Mapping[str, Any]) -> Design:
    """:func:`allocate` with ``yield_target``: one group of stations per round, joined by their product."""
    start = time.perf_counter()
    given = [k for k, v in refused.items() if v is not None]
    if given:
        raise AllocatorError(f"allocate: yield_target with {', '.join(given)}; allowed: yield_target with stations, "
                             "grades, reference and the solver options (the bound takes every station's worst pose)")
    if not (isinstance(yield_target, (int, float)) and 0 < yield_target < 1):
        raise AllocatorError(f"yield_target: found {yield_target!r}; allowed: a probability strictly between 0 and 1")
    chosen = [s.name for s in machine.stations] if stations is None else [machine.station(s).name for s in stations]
    ref = yield_bound(machine, reference, radius=radius, stations=chosen, grid=grid)
    constraints: list[Constraint] = [(s, ref["per_station"][s]["pose"]) for s in chosen]
    labels = [0] * len(chosen)
    pool = SearchPool()
    rounds, exact_time = 0, 0.0
    while True:
        rounds += 1
        problem = build_problem(machine, constraints, target=yield_target, radius=radius, grades=grades, groups=labels)
        step = None if progress is None else (lambda state, k=rounds: progress({**state, "pose_round": k}))
        result = solve(problem, solver=solver, method=method, time_limit=time_limit, pool=pool, progress=step,
                       workers=workers)
        exact_time += result.solve_time_s
        got = yield_bound(machine, result.grades, radius=radius, stations=chosen, grid=grid)
        if got["bound"] >= yield_target - 1e-12 or rounds >= max_rounds:
            break
        group = max(labels) + 1
        constraints += [(s, got["per_station"][s]["pose"]) for s in chosen]
        labels += [group] * len(chosen)
    worst = min(chosen, key=lambda s: got["per_station"][s]["probability"])
    crit = synthesis.CriticalPose(worst, got["per_station"][worst]["pose"], got["per_station"][worst]["probability"],
                                  radius, result.grades, got["per_station"])
    data: dict[str, Any] = {"target": float(yield_target), "stations": chosen, **got}
    if mc_samples:
        data["monte_carlo"] = montecarlo.machine_yield(
            machine, result.grades, poses={s: got["per_station"][s]["pose"] for s in chosen}, radius=radius,
            samples=mc_samples, seed=seed)
    # The per-station optimum: every chosen station at P >= yield_target on its own.
    per_station = allocate(machine, target=yield_target, radius=radius, stations=chosen, robust=True, grades=grades,
                           reference=reference, solver=solver, time_limit=time_limit, mc_samples=0, seed=seed,
                           with_relaxation=False, max_rounds=max_rounds, grid=grid)
    ps_bound = yield_bound(machine, per_station.grades, radius=radius, stations=chosen, grid=grid)
    data["per_station_optimum"] = {"grades": per_station.grades, "cost": per_station.cost,
                                   "probability": per_station.probability, "optimal": per_station.optimal,
                                   "bound": ps_bound["bound"]}
    if mc_samples:
        data["per_station_optimum"]["monte_carlo"] = montecarlo.machine_yield(
            machine, per_station.grades, poses={s: ps_bound["per_station"][s]["pose"] for s in chosen},
            radius=radius, samples=mc_samples, seed=seed)
    data["extra_cost"] = result.cost - per_station.cost
    relaxation = None
    if with_relaxation:
        rel = relax(problem, discrete=result)
        relaxation = rel.to_dict() if hasattr(rel, "to_dict") else dict(rel.__dict__)
    return Design(result, constraints, crit, rounds, None, relaxation, time.perf_counter() - start, exact_time,
                  machine_yield=data)


def missing_cost_models(machine: Machine) -> list[str]:
    """Names of the components without a cost model (an allocation needs every one)."""
    return [c.name for c in machine.components.values() if c.cost is None]


def compare_schemes(machine: Machine, result: Design, radius: float, grid=None) -> dict[str, dict]:
    """Cost and exact P of the named schemes, each at its own critical pose over the same stations.

    With an angle limit the critical pose is that of the joint bound, which is added.
    """
    stations = sorted({s for s, _ in result.constraints})
    out = {}
    for name, grades in machine.schemes.items():
        if result.angle_limit is None:
            crit = synthesis.critical_pose(machine, name, radius=radius, stations=stations, grid=grid)
        else:
            crit = orientation.joint_critical_pose(machine, name, radius=radius, angle_limit=result.angle_limit,
                                                   stations=stations, grid=grid)
        out[name] = {"grades": dict(grades), "cost": scheme_cost(machine, grades),
                     "probability": crit.probability, "station": crit.station, "pose": crit.pose}
        if result.angle_limit is not None:
            out[name].update({"p_tilt": crit.p_tilt, "joint_bound": crit.joint_bound})
    return out
