"""``allocator simulate MODEL``: the probability that e_v stays within r, exactly and by Monte Carlo."""

from __future__ import annotations

import argparse
import sys

from allocator import _lazy_module
from ..errors import AllocatorError
from allocator.model.tolerances import variances
from .common import (
    DEFAULT_MARGIN, DEFAULT_RADIUS,
    add_angle_limit, add_grid, add_scheduler, add_model, add_output, add_scheme, add_station_pose, angle_limit_from_args, emit,
    grades_from_args, load, machine_pose, parse_grid,
)

montecarlo = _lazy_module("allocator.synthesis.montecarlo")
synthesis = _lazy_module("allocator.synthesis")
importance = _lazy_module("allocator.synthesis.importance")
orientation = _lazy_module("allocator.synthesis.orientation")

METHODS = ("exact", "mc", "paper", "qmc", "is", "all")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate", help="probability that the volumetric error stays within a radius",
        description="Exact first-order probability and Monte Carlo on the exact nonlinear chain, at the "
        "statistically critical pose unless --station/--pose are given.",
        epilog='examples:\n  allocator simulate shoe_last --scheme way2 --method all\n'
        '  allocator simulate shoe_last --grade "x guide rail=3" --station 1 --pose z=350,x=-150,c=198 --json',
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_model(p)
    add_scheme(p)
    add_station_pose(p)
    add_grid(p, "starting design of the critical-pose search (without --pose)")
    p.add_argument("--radius", type=float, default=DEFAULT_RADIUS, help="limit on e_v, mm (default 0.05)")
    p.add_argument("--samples", type=int, default=1_000_000, help="Monte Carlo samples (default 10^6)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--method", choices=METHODS, default="exact",
                   help="exact | mc | paper (827 x 9) | qmc | is (importance sampling of rare failures "
                   "P(e_v > r)) | all (mc, paper, qmc)")
    p.add_argument("--margin", type=float, default=None,
                   help="--method is: truncation margin below the first-order failure radius (default 0.02)")
    add_scheduler(p, "--method mc: sample chunks as tasks")
    p.add_argument("--distribution", choices=("model", "normal", "uniform"), default="model",
                   help="parameter distribution: each component's from the model file (default; sigma = t/6), "
                        "normal with sigma = t/6 for all, or uniform over the band for all")
    add_angle_limit(p)
    add_output(p)
    p.set_defaults(func=run)


def _sigma_rule(args: argparse.Namespace) -> str:
    # Every model-file shape has the grade's sigma = t/6; only "uniform" forces the band.
    return "uniform" if args.distribution == "uniform" else "normal"


def where(machine, grades, args: argparse.Namespace) -> tuple[str, dict[str, float]]:
    """Station and pose from --station/--pose, else the critical pose of these grades."""
    if args.pose:
        pose = machine_pose(machine, args.pose)
        return machine.station(args.station or 1).name, pose
    stations = [machine.station(args.station).name] if args.station else None
    crit = synthesis.critical_pose(machine, grades, radius=args.radius, stations=stations,
                                   grid=parse_grid(getattr(args, "grid", None), machine))
    return crit.station, crit.pose


def run(args: argparse.Namespace) -> int:
    machine = load(args)
    grades = grades_from_args(machine, args)
    if args.samples < 1:
        raise AllocatorError(f"--samples: found {args.samples}; allowed: a positive integer")
    # Options the chosen method would not read are refused rather than dropped.
    if args.margin is not None and args.method != "is":
        raise AllocatorError(f"--margin with --method {args.method}; allowed: --margin with --method is "
                             "(the importance sampling's truncation margin)")
    if args.pose and getattr(args, "grid", None):
        raise AllocatorError("--grid with --pose; allowed: one of them (--grid designs the critical-pose search "
                             "that --pose replaces)")
    theta = angle_limit_from_args(args)
    if not args.pose:
        args.progress_line("critical pose")
    station, pose = where(machine, grades, args)
    exact = synthesis.probability(machine, grades, station=station, pose=pose, radius=args.radius,
                                  distribution=args.distribution)
    data: dict = {
        "model": machine.source, "grades": grades, "radius": args.radius, "distribution": args.distribution,
        "station": station, "pose": pose, "exact": exact,
        # Standard deviation of each parameter under the chosen distribution (mm / rad).
        "sigma": {k: v ** 0.5 for k, v in variances(machine, grades, _sigma_rule(args)).items()},
    }
    lines = [
        f"grades: {', '.join(f'{k}={v}' for k, v in grades.items())}",
        f"station {station} at " + ", ".join(f"{k}={v:g}" for k, v in pose.items()) + f"; radius {args.radius:g} mm",
        f"  exact (first order{', Gaussian approximation' if args.distribution == 'uniform' else ''}): P = {exact:.6f}",
    ]
    methods = ("mc", "paper", "qmc") if args.method == "all" else (() if args.method == "exact" else (args.method,))
    scheduler = getattr(args, "scheduler", None)
    if scheduler is not None:
        from allocator.distributed.cluster import check_scheduler

        check_scheduler(scheduler)
    if scheduler is not None and "mc" not in methods:
        sys.stderr.write("allocator: --scheduler applies to --method mc; running in-process\n")
    for method in methods:
        args.progress_line(f"{method}: {args.samples:,d} samples")
        if method == "is":
            lines += _importance(machine, grades, station, pose, args, data)
            continue
        if method == "mc" and scheduler is not None:
            from allocator import distributed

            with distributed.connect(scheduler) as client:
                est, info = distributed.simulate_mc(machine, grades, station=station, pose=pose, radius=args.radius,
                                                    samples=args.samples, seed=args.seed,
                                                    distribution=args.distribution, client=client,
                                                    progress=args.progress_line.enabled)
            data["cluster"] = info
        else:
            est = montecarlo.simulate(machine, grades, station=station, pose=pose, radius=args.radius,
                                      samples=args.samples, seed=args.seed, method=method,
                                      distribution=args.distribution)
        data[method] = est.to_dict()
        lines.append(
            f"  {method:5s} ({est.samples:,d} samples, seed {est.seed}): P = {est.p:.4f}  "
            f"95% CI [{est.ci[0]:.4f}, {est.ci[1]:.4f}]  {est.elapsed_s:.2f} s"
            + (f"\n        runs: {' '.join(f'{r:.4f}' for r in est.runs)}" if est.runs else "")
        )
    if len(methods) == 1:
        # Flat keys for the single-method case: p, ci, samples, seed.
        only = data[methods[0]]
        data.update({k: only[k] for k in ("p", "ci", "samples", "seed", "p_fail", "ci_fail", "ess") if k in only})
    if theta is not None:
        lines += _orientation(machine, grades, station, pose, theta, bool(methods), args, data)
    emit(args, data, "\n".join(lines), "simulate")
    return 0


def _importance(machine, grades, station, pose, args, data) -> list[str]:
    """``--method is``: P(e_v > r) by importance sampling on the nonlinear chain."""
    est = importance.simulate(machine, grades, station=station, pose=pose, radius=args.radius, samples=args.samples,
                              seed=args.seed, margin=DEFAULT_MARGIN if args.margin is None else args.margin,
                              distribution=args.distribution)
    data["is"] = est.to_dict()
    return [
        f"  is    ({est.samples:,d} samples, seed {est.seed}): P(e_v > r) = {est.p_fail:.4e}  95% CI "
        f"[{est.ci_fail[0]:.4e}, {est.ci_fail[1]:.4e}]  ESS {est.ess:,.0f}  {est.elapsed_s:.2f} s",
        f"        exact first order: P(e_v > r) = {est.p_fail_first_order:.4e}; P = 1 - p_fail = {est.p:.10f}",
    ]


def _orientation(machine, grades, station, pose, theta, with_mc, args, data) -> list[str]:
    """``--angle-limit``: P_tilt, the correlation bound and (with Monte Carlo) the joint MC, at the same pose."""
    b = orientation.joint_bound(machine, grades, station=station, pose=pose, radius=args.radius, angle_limit=theta,
                                distribution=_sigma_rule(args))
    data.update({"angle_limit": theta, "p_tilt": b["p_tilt"], "p_joint_bound": b["p_joint_bound"]})
    lines = [f"  tool-axis deviation <= {theta * 1e6:g} urad: exact first order P_tilt = {b['p_tilt']:.6f}; "
             f"joint bound P * P_tilt = {b['p_joint_bound']:.6f} (Gaussian correlation inequality)"]
    if with_mc:
        est = orientation.joint_monte_carlo(machine, grades, station=station, pose=pose, radius=args.radius,
                                            angle_limit=theta, samples=args.samples, seed=args.seed,
                                            distribution=args.distribution)
        data["p_joint_mc"] = est.p
        data["p_joint_mc_ci"] = list(est.ci)
        data["joint_mc"] = est.to_dict()
        lines.append(f"  joint mc ({est.samples:,d} samples, seed {est.seed}): P(e_v <= r and deviation <= theta) = "
                     f"{est.p:.4f}  95% CI [{est.ci[0]:.4f}, {est.ci[1]:.4f}]  {est.elapsed_s:.2f} s")
    return lines
