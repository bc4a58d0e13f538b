"""``allocator allocate`` and ``allocator pareto``: least-cost grades, proven optimal."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from allocator import _lazy_function, _lazy_module
from ..errors import AllocatorError
from .parser import parse_float, parse_int
from .common import (
    DEFAULT_RADIUS, DEFAULT_TARGET,
    add_angle_limit, add_grid, add_model, add_scheduler, add_output, angle_limit_from_args, emit, load, machine_pose,
    parse_grid, parse_pose,
)

# The searches, figures and synthesis load on first use, so that the parser (built for
# every command, `allocator check` included) stays light.
design = _lazy_module("allocator.allocation.design")
figures_allocation = _lazy_module("allocator.report.figures_allocation")
synthesis = _lazy_module("allocator.synthesis")
orientation = _lazy_module("allocator.synthesis.orientation")
best_probability_within_budget = _lazy_function("allocator.allocation", "best_probability_within_budget")
pareto_front = _lazy_function("allocator.allocation", "pareto_front")
# `solve`'s methods (allocator.allocation.exact.METHODS, which imports cvxpy: the parser
# stays light with its own copy; a test holds the two equal).
SEARCH_METHODS = ("auto", "highspy", "solutions", "lattice", "tangent", "cvxpy")
MAX_WORKERS = 64
"""``allocator.allocation.exact.MAX_WORKERS``, copied for the same reason."""


def _add_common(p: argparse.ArgumentParser) -> None:
    add_model(p)
    p.add_argument("--radius", type=float, default=DEFAULT_RADIUS, help="limit on e_v, mm (default 0.05)")
    p.add_argument("--station", action="append", metavar="N",
                   help="constrain this station (repeatable; default: the critical station of --reference)")
    p.add_argument("--pose", action="append", metavar="V=VAL,...",
                   help="constrain this pose at every chosen station (repeatable; default: critical poses, grown until the result's own critical pose passes)")
    p.add_argument("--robust", action="store_true", help="constrain every station")
    p.add_argument("--reference", metavar="SCHEME", help="scheme whose critical pose seeds the pose set (default: the first)")
    p.add_argument("--solver", choices=("HIGHS", "SCIPY"), default="HIGHS", help="MILP solver (default HIGHS; SCIPY is the fallback)")
    p.add_argument("--time-limit", type=float, default=60.0, help="seconds per exact search (default 60); at the limit the best grades found are reported with a lower bound and the gap")
    add_grid(p, "starting design of every critical-pose search")
    add_angle_limit(p)
    add_output(p)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "allocate", help="the cheapest grades meeting a probability target, with a certificate",
        description="Exact least-cost grade allocation: MILP master (HiGHS) with exact-probability cuts; the result "
        "is checked by Monte Carlo on the nonlinear model and compared with the model's named schemes.",
        epilog="examples:\n  allocator allocate shoe_last --target 0.667 --radius 0.05\n"
        "  allocator allocate shoe_last --target 0.667 --robust --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    # No default in the parser: --target given beside --yield-target must be told apart from
    # the default, which run_allocate fills in (DEFAULT_TARGET).
    p.add_argument("--target", type=float, default=None, help=f"required P(e_v <= r) (default {DEFAULT_TARGET})")
    p.add_argument("--samples", type=int, default=1_000_000, help="Monte Carlo samples for the check (0: skip)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--certify", action="store_true",
                   help="grow the constraint poses until a workspace certificate proves the target (see `allocator certify`)")
    p.add_argument("--yield-target", type=float, metavar="P",
                   help="instead of --target per station: least-cost grades whose machine-yield bound, the product of "
                   "every chosen station's P at its worst pose (Gaussian correlation inequality), is >= P")
    p.add_argument("--method", choices=SEARCH_METHODS, default="auto",
                   help="exact search (default auto: the persistent HiGHS master, whose cuts carry over between pose "
                   "rounds; tangent or lattice: the branch and bound searches, each round afresh, which prove large "
                   "problems sooner where every component acts on most constraints)")
    p.add_argument("--workers", type=int, default=1, metavar="N",
                   help="processes for the tangent branch and bound (default 1; N - 1 forked helpers expand boxes "
                   "beside the search; the result does not depend on timing except at the time limit)")
    _add_common(p)
    p.set_defaults(func=run_allocate)

    q = sub.add_parser(
        "pareto", help="least cost against the probability target",
        description="One exact allocation per target: the least-cost front, with the named schemes for comparison.",
        epilog="example:\n  allocator pareto shoe_last --targets 0.5:0.9:9 --out out/pareto",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    q.add_argument("--targets", default="0.55:0.85:13", metavar="LO:HI:N", help="targets, LO:HI:N or a comma list")
    q.add_argument("--budgets", metavar="B1,B2,...", help="also the best probability reachable within each cost budget")
    _add_common(q)
    add_scheduler(q, "one target per task")
    q.set_defaults(func=run_pareto)


def _count(n: int, noun: str) -> str:
    """``1 pose``, ``2 poses``."""
    return f"{n} {noun}" + ("" if n == 1 else "s")


def _check_inputs(machine, args: argparse.Namespace) -> None:
    """Names in --pose and --reference exist: checked before any search starts."""
    from allocator.model.tolerances import resolve_grades

    for text in args.pose or []:
        machine_pose(machine, text)
    if args.reference:
        resolve_grades(machine, args.reference)


def _poses(args: argparse.Namespace) -> list[dict[str, float]] | None:
    if not args.pose:
        return None
    poses = [parse_pose(p) for p in args.pose]
    for i, pose in enumerate(poses):
        if pose in poses[:i]:
            raise AllocatorError(f"--pose: found {args.pose[i]!r} twice; allowed: each pose once")
    return poses


def _stations(machine, args: argparse.Namespace) -> list[str] | None:
    """The stations of --station (names), each once; None without the option."""
    if not args.station:
        return None
    if args.robust:
        raise AllocatorError("--robust with --station; allowed: one of them (--robust constrains every station)")
    names = [machine.station(s).name for s in args.station]
    for i, name in enumerate(names):
        if name in names[:i]:
            first = args.station[names.index(name)]
            twice = f"{first!r} and {args.station[i]!r}" if first != args.station[i] else f"{first!r} twice"
            raise AllocatorError(f"--station: found {twice}, both station {name!r}; allowed: each station once")
    return names


def _cuts_text(cuts: dict) -> str:
    """``10 cuts (1 hull, 9 no-good)`` for a result's cut counts."""
    total = sum(int(v) for v in cuts.values())
    parts = ", ".join(f"{int(v)} {k.replace('_', '-')}" for k, v in cuts.items() if v)
    return _count(total, "cut") + (f" ({parts})" if parts else "")


def run_allocate(args: argparse.Namespace) -> int:
    machine = load(args)
    grid = parse_grid(args.grid, machine)
    theta = angle_limit_from_args(args)
    poses = _poses(args)
    stations = _stations(machine, args)
    _check_inputs(machine, args)
    if not 1 <= args.workers <= MAX_WORKERS:
        raise AllocatorError(f"--workers: found {args.workers}; allowed: a whole number of processes from 1 to {MAX_WORKERS}")
    # Only the tangent search has helpers; the default (the persistent master, whose cuts
    # carry over between pose rounds) would take the processes and not use them.
    if args.workers > 1 and args.method != "tangent":
        raise AllocatorError(f"--workers {args.workers} with --method {args.method}; allowed: --workers above 1 with "
                             "--method tangent (the helpers expand the tangent search's boxes)")
    if args.yield_target is not None:
        if args.target is not None:
            raise AllocatorError(f"--target {args.target:.10g} with --yield-target {args.yield_target:.10g}; allowed: one "
                                 "of them (--target per station, --yield-target for the product over stations)")
        return _run_yield(args, machine, grid, theta)
    if args.target is None:
        args.target = DEFAULT_TARGET
    args.progress_line("exact least-cost search")
    res = design.allocate(
        machine, target=args.target, radius=args.radius, stations=stations, poses=poses,
        robust=args.robust, reference=args.reference, solver=args.solver, method=args.method,
        time_limit=args.time_limit, mc_samples=args.samples, seed=args.seed, grid=grid, angle_limit=theta,
        progress=args.progress_line.search("allocate"), certify=args.certify, workers=args.workers,
    )
    res.comparisons = design.compare_schemes(machine, res, args.radius, grid)
    data = res.to_dict()
    a = res.allocation
    data.update({"lower_bound": data["allocation"]["lower_bound"], "gap": data["allocation"]["gap"],
                 "search": data["allocation"]["search"]})
    rel = res.relaxation or {}
    what = (f"P(e_v <= {args.radius:g} mm)" if theta is None else
            f"P(e_v <= {args.radius:g} mm) * P(deviation <= {theta * 1e6:g} urad)")
    lines = [
        f"least-cost grades for {what} >= {args.target:.10g}"
        f" ({'every station' if args.robust else 'stations ' + ', '.join(sorted({s for s, _ in res.constraints}))}):",
        "  " + ", ".join(f"{c}={g}" for c, g in res.grades.items()),
        f"  cost {res.cost:.1f}   exact P {res.probability:.4f} at station {res.critical.station} "
        + ", ".join(f"{k}={v:.4g}" for k, v in res.critical.pose.items()),
        f"  optimal: {res.optimal} ({a.status}; lower bound {a.lower_bound:.6g}, gap {a.gap:.2%}; {a.solver}, {_count(a.iterations, 'solve')}, {_count(a.nodes, 'node')}, {_cuts_text(a.cuts)}, "
        f"{_count(len(res.constraints), 'pose')}, {res.exact_time_s:.2f} s exact search over "
        f"{_count(res.pose_rounds, 'pose round')}, {res.solve_time_s:.2f} s in all)",
    ]
    if theta is not None:
        lines.append(f"  P_tilt {res.p_tilt:.4f}, joint bound P * P_tilt {res.joint_bound:.4f} at that pose")
    if not res.exact:
        lines.append(f"  correlated errors: the monotone search is not exact here ({res.correlations['reason']}); "
                     "the design is verified feasible on the correlated P")
    if res.monte_carlo:
        mc = res.monte_carlo
        lines.append(f"  Monte Carlo (nonlinear, {mc.samples:,d} samples, seed {mc.seed}): P {mc.p:.4f} "
                     f"[{mc.ci[0]:.4f}, {mc.ci[1]:.4f}]")
    if res.joint_monte_carlo:
        jm = res.joint_monte_carlo
        lines.append(f"  joint Monte Carlo (nonlinear, {jm.samples:,d} samples, seed {jm.seed}): P(e_v <= r and deviation <= theta) {jm.p:.4f} "
                     f"[{jm.ci[0]:.4f}, {jm.ci[1]:.4f}]")
    if res.certificate:
        c = res.certificate
        lines.append(f"  workspace certificate: {c.status}, P >= {c.lower_bound:.4f} on every pose of the chosen "
                     f"station(s) ({c.boxes} boxes, {c.seconds:.2f} s)")
    if rel:
        lines.append(f"  continuous relaxation: lower bound {rel.get('lower_bound', float('nan')):.1f}, "
                     f"continuous optimum {rel.get('continuous_cost', float('nan')):.1f}")
    lines.append("  named schemes (cost, exact P at their own critical pose"
                 + (", joint bound):" if theta is not None else "):"))
    for name, c in res.comparisons.items():
        bound = c["probability"] if theta is None else c["joint_bound"]
        meets = bound >= args.target
        # A cheaper scheme that fails the target is no saving: say what it lacks instead.
        verdict = (f"meets; optimum saves {c['cost'] - res.cost:+.1f}" if meets else
                   f"fails the target (costs {c['cost'] - res.cost:+.1f} against the optimum)")
        lines.append(f"    {name:16s} cost {c['cost']:8.1f}  P {c['probability']:.4f}  "
                     + ("" if theta is None else f"bound {c['joint_bound']:.4f}  ") + verdict)
    emit(args, data, "\n".join(lines), "allocate")
    return 0


def _run_yield(args: argparse.Namespace, machine, grid, theta) -> int:
    """``allocate --yield-target P``: the machine-yield design beside the per-station optimum."""
    if not 0 < args.yield_target < 1:
        raise AllocatorError(f"--yield-target: found {args.yield_target}; allowed: a probability strictly between 0 and 1")
    for flag, given in (("--pose", args.pose), ("--angle-limit", theta), ("--certify", args.certify or None),
                        ("--robust", args.robust or None)):
        if given is not None:
            raise AllocatorError(f"--yield-target with {flag}; allowed: --yield-target with --station, --reference "
                                 "and the solver options")
    res = design.allocate(
        machine, yield_target=args.yield_target, radius=args.radius,
        stations=_stations(machine, args),
        reference=args.reference, solver=args.solver, method=args.method, time_limit=args.time_limit,
        mc_samples=args.samples, seed=args.seed, grid=grid, progress=args.progress_line.search("allocate --yield-target"),
        workers=args.workers,
    )
    y = res.machine_yield
    ps = y["per_station_optimum"]
    data = res.to_dict()

    def mc_text(mc: dict | None) -> str:
        return "" if not mc else f"; Monte Carlo yield {mc['p']:.4f} [{mc['ci'][0]:.4f}, {mc['ci'][1]:.4f}]"

    lines = [
        f"least-cost grades for the machine-yield bound prod_i P(e_v,i <= {args.radius:g} mm) >= {args.yield_target:g} "
        f"(stations {', '.join(y['stations'])}, each at its worst pose):",
        "  " + ", ".join(f"{c}={g}" for c, g in res.grades.items()),
        f"  cost {res.cost:.1f}   bound {y['bound']:.4f}{mc_text(y.get('monte_carlo'))}",
        "  per station: " + ", ".join(f"{s} {v['probability']:.4f}" for s, v in y["per_station"].items()),
        f"  optimal: {res.optimal} ({res.pose_rounds} round(s), {res.exact_time_s:.2f} s exact search, "
        f"{res.solve_time_s:.2f} s in all)",
        f"  per-station optimum (every station P >= {args.yield_target:g}): cost {ps['cost']:.1f}, bound "
        f"{ps['bound']:.4f}{mc_text(ps.get('monte_carlo'))}",
        "    " + ", ".join(f"{c}={g}" for c, g in ps["grades"].items()),
        f"  extra cost of the machine-yield guarantee: {y['extra_cost']:+.1f}",
    ]
    emit(args, data, "\n".join(lines), "allocate")
    return 0


MAX_TARGETS = 1000
"""Most targets of one --targets (each is an exact search)."""

TARGET_CEILING = 1.0 - 1e-9
"""Targets at or above this cannot be told from 1 at the probabilities' accuracy."""


def _targets(text: str) -> list[float]:
    allowed = (f"LO:HI:N with 0 < LO <= HI < {TARGET_CEILING} and 1 <= N <= {MAX_TARGETS}, "
               "or a comma-separated list of probabilities, e.g. 0.5:0.9:9 or 0.6,0.7")
    try:
        if ":" in text:
            lo, hi, n = text.split(":")
            lo_, hi_, n_ = parse_float(lo), parse_float(hi), parse_int(n)
            if not (1 <= n_ <= MAX_TARGETS and lo_ <= hi_):
                raise ValueError
            values = [float(v) for v in np.linspace(lo_, hi_, n_)]
        else:
            values = [parse_float(t) for t in text.split(",")]
    except (ValueError, OverflowError):
        raise AllocatorError(f"--targets: found {text!r}; allowed: {allowed}") from None
    if not values or len(values) > MAX_TARGETS or not all(0 < t < TARGET_CEILING for t in values):
        raise AllocatorError(f"--targets: found {text!r}; allowed: {allowed}")
    return values


def _budgets(text: str) -> list[float]:
    try:
        budgets = [parse_float(b) for b in text.split(",")]
    except (ValueError, OverflowError):
        budgets = []
    if not budgets or not all(0 <= b <= 1e15 for b in budgets):
        raise AllocatorError(f"--budgets: found {text!r}; allowed: a comma-separated list of finite costs >= 0, "
                             "e.g. 5000,8000")
    return budgets


def _front(args, machine, problem, constraints, targets, theta):
    """The front in-process (one shared cut pool), or one target per Dask task with --scheduler."""
    if args.scheduler is not None:
        from allocator import distributed

        with distributed.connect(args.scheduler) as client:
            if client is not None:
                return distributed.pareto_front(machine, constraints, targets, radius=args.radius, angle_limit=theta,
                                                solver=args.solver, time_limit=args.time_limit, client=client,
                                                progress=args.progress_line.enabled)
    return pareto_front(problem, targets, solver=args.solver, time_limit=args.time_limit, progress=args.progress_line.search("pareto"))


def run_pareto(args: argparse.Namespace) -> int:
    if args.scheduler is not None:
        from allocator.distributed.cluster import check_scheduler

        check_scheduler(args.scheduler)  # before any work: a typo is one line, at once
    targets = _targets(args.targets)
    budgets = _budgets(args.budgets) if args.budgets else []
    machine = load(args)
    grid = parse_grid(args.grid, machine)
    theta = angle_limit_from_args(args)

    def critical(grades, stations_=None):
        if theta is None:
            return synthesis.critical_pose(machine, grades, radius=args.radius, stations=stations_, grid=grid)
        return orientation.joint_critical_pose(machine, grades, radius=args.radius, angle_limit=theta,
                                               stations=stations_, grid=grid)

    stations = _stations(machine, args)
    if args.robust:
        stations = [s.name for s in machine.stations]
    reference = args.reference or next(iter(machine.schemes))
    poses = _poses(args)
    _check_inputs(machine, args)
    if stations is None:
        stations = [critical(reference).station]
    if poses is None:
        crit = critical(reference, stations)
        constraints = [(s, crit.per_station[s]["pose"]) for s in stations]
    else:
        constraints = [(machine.station(s).name, p) for s in stations for p in poses]
    problem = design.build_problem(machine, constraints, target=targets[0], radius=args.radius, angle_limit=theta)
    args.progress_line(f"Pareto front, {len(targets)} target(s)")
    front = _front(args, machine, problem, constraints, targets, theta)
    schemes = {}
    for name, grades in machine.schemes.items():
        if theta is None:
            probs = [synthesis.probability(machine, name, station=s, pose=p, radius=args.radius) for s, p in constraints]
        else:
            probs = [orientation.joint_bound(machine, name, station=s, pose=p, radius=args.radius,
                                             angle_limit=theta)["p_joint_bound"] for s, p in constraints]
        schemes[name] = {"cost": design.scheme_cost(machine, grades), "probability": min(probs)}
    data = {"radius": args.radius, "constraints": [{"station": s, "pose": p} for s, p in constraints],
            "front": [pt.to_dict() for pt in front], "schemes": schemes}
    what = f"P(e_v <= {args.radius:g} mm)"
    if theta is not None:
        data["angle_limit"] = theta
        what += f" * P(deviation <= {theta * 1e6:g} urad), the joint bound"
    lines = [f"least cost against target ({what}, {len(constraints)} constraint pose(s)):"]
    for pt in front:
        if pt.feasible:
            lines.append(f"  p* {pt.target:.4f}: cost {pt.cost:8.1f}  P {pt.result.probability:.4f}  "
                         + ", ".join(f"{c}={g}" for c, g in pt.result.grades.items()))
        else:
            lines.append(f"  p* {pt.target:.4f}: unreachable (best {pt.best_probability:.4f})")
    if budgets:
        data["budgets"] = []
        for b in budgets:
            try:
                res = best_probability_within_budget(problem, b, solver=args.solver, time_limit=args.time_limit)
            except AllocatorError as exc:
                data["budgets"].append({"budget": b, "error": str(exc)})
                lines.append(f"  budget {b:8.1f}: {exc}")
                continue
            data["budgets"].append(res.to_dict())
            lines.append(f"  budget {b:8.1f}: best P {res.probability:.4f} at cost {res.result.cost:.1f}  "
                         + ", ".join(f"{c}={g}" for c, g in res.result.grades.items()))
    if args.out:
        path = figures_allocation.pareto_figure(front, schemes, Path(args.out) / "pareto.png", radius=args.radius)
        lines.append(f"  wrote {path}")
    emit(args, data, "\n".join(lines), "pareto")
    return 0
