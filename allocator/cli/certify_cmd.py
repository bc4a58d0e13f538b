"""``allocator certify MODEL``: prove P(e_v <= r) >= target over the whole workspace, or find where it fails."""

from __future__ import annotations

import argparse

from allocator import _lazy_function
from ..errors import AllocatorError
from .common import DEFAULT_RADIUS, add_model, add_scheduler, add_output, add_scheme, emit, grades_from_args, load

certify = _lazy_function("allocator.synthesis.certificate", "certify")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "certify", help="prove the probability target over the whole continuous workspace",
        description="Branch and bound over boxes of the joint variables with a rigorous lower bound of the exact "
        "first-order P on each box (interval bounds of the Jacobian, a Loewner upper bound of the covariance and "
        "Anderson's inequality). Ends with a certificate (min P >= lower bound, with the achieved gap) or the "
        "worst pose found, where P < target.",
        epilog="examples:\n  allocator certify shoe_last --scheme primary --target 0.6\n"
        '  allocator certify vmc_3axis --grade "x axis=4" --gap 1e-4 --json',
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_model(p)
    add_scheme(p)
    p.add_argument("--radius", type=float, default=DEFAULT_RADIUS, help="limit on e_v, mm (default 0.05)")
    p.add_argument("--target", type=float, default=0.667, help="probability to certify (default 0.667)")
    p.add_argument("--station", action="append", metavar="N", help="station to cover (repeatable; default: all)")
    p.add_argument("--gap", type=float, default=1e-3,
                   help="stop when the bound is within this of the smallest P found (absolute; default 1e-3)")
    p.add_argument("--max-boxes", type=int, default=200_000, help="budget of boxes (default 200000)")
    add_scheduler(p, "one station per task")
    add_output(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    machine = load(args)
    if not 0 <= args.target <= 1:
        raise AllocatorError(f"--target: found {args.target}; allowed: a probability in [0, 1]")
    grades = grades_from_args(machine, args)
    if args.scheduler is None:
        cert = certify(machine, grades, radius=args.radius, target=args.target, stations=args.station, gap=args.gap,
                       max_boxes=args.max_boxes)
        cluster = None
    else:
        from allocator import distributed

        with distributed.connect(args.scheduler) as client:
            cert, cluster = distributed.certify_stations(machine, grades, radius=args.radius, target=args.target,
                                                         stations=args.station, gap=args.gap,
                                                         max_boxes=args.max_boxes, client=client,
                                                         progress=args.progress_line.enabled)
    pose = ", ".join(f"{k}={v:.6g}" for k, v in cert.worst_pose.items())
    head = {
        "certified": f"certified: P(e_v <= {args.radius:g} mm) >= {cert.lower_bound:.6f} >= target {args.target:g} "
                     "over the whole workspace",
        "refuted": f"refuted: P = {cert.worst_probability:.6f} < target {args.target:g} at station "
                   f"{cert.worst_station}, {pose}",
        "undecided": f"undecided after {cert.boxes} boxes: {cert.lower_bound:.6f} <= min P <= "
                     f"{cert.worst_probability:.6f}, target {args.target:g}",
    }[cert.status]
    lines = [
        head,
        f"  smallest P found {cert.worst_probability:.6f} (station {cert.worst_station}, {pose}); gap "
        f"{cert.gap:.2e} (asked {cert.gap_requested:g}); {cert.boxes} boxes, {cert.seconds:.2f} s",
        "  grades: " + ", ".join(f"{c}={g}" for c, g in cert.grades.items()),
    ]
    for name, row in cert.per_station.items():
        lines.append(f"  station {name:12s} bound {row['lower_bound']:.6f}  smallest P {row['worst_probability']:.6f}"
                     f"  {row['boxes']} boxes")
    if cluster is not None:
        lines.append(f"  {cluster['tasks']} station tasks on {cluster['scheduler']} ({cluster['workers']} workers), "
                     f"{cluster['wall_s']:.2f} s")
    emit(args, cert.to_dict() | ({} if cluster is None else {"cluster": cluster}), "\n".join(lines), "certify")
    return 0
