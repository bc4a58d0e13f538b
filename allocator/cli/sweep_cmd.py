"""``allocator sweep MODEL``: least cost over a grid of targets, radii and cost assumptions."""

from __future__ import annotations

import argparse

from .common import add_model, add_scheduler, emit, load


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "sweep", help="least cost over a grid of targets x radii x cost assumptions",
        description="One exact allocation per grid point (a Dask task with --scheduler); writes a table "
        "(sweep.csv, sweep.json) and a figure of least cost against the target (sweep.png) with --out.",
        epilog="examples:\n  allocator sweep shoe_last --targets 0.6:0.9:7 --radii 0.04,0.05,0.06 --out out/sweep\n"
        '  allocator sweep vmc_3axis --targets 0.6,0.8 --radii 0.05 --cost-scale "z axis=2" --scheduler local',
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_model(p)
    p.add_argument("--targets", default="0.6:0.9:7", metavar="LO:HI:N", help="targets, LO:HI:N or a comma list")
    p.add_argument("--radii", default="0.05", metavar="R1,R2,...", help="limits on e_v, mm (default 0.05)")
    p.add_argument("--cost-scale", action="append", metavar="COMPONENT=FACTOR[;...]",
                   help='a cost assumption besides the baseline, e.g. "spindle=2;x axis=0.5" (repeatable)')
    p.add_argument("--schemes", metavar="NAME,...", help="named schemes shown for comparison (default: all)")
    p.add_argument("--robust", action="store_true", help="constrain every station")
    p.add_argument("--solver", choices=("HIGHS", "SCIPY"), default="HIGHS", help="MILP solver (default HIGHS)")
    p.add_argument("--time-limit", type=float, default=60.0, help="seconds per exact search (default 60)")
    add_scheduler(p, "one allocation per task")
    p.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")
    p.add_argument("--out", metavar="DIR", help="write sweep.csv, sweep.json and sweep.png into DIR")
    p.set_defaults(func=run)


def _radii(text: str) -> list[float]:
    from ..errors import AllocatorError
    from .parser import bounds_text, in_bounds, parse_float

    allowed = f"allowed: a comma-separated list of lengths in mm, each {bounds_text('--radius')} (as --radius)"
    values = []
    for item in (t.strip() for t in text.split(",")):
        if not item:
            continue
        try:
            r = parse_float(item)
        except ValueError:
            raise AllocatorError(f"--radii: found {item}; {allowed}") from None
        if not in_bounds("--radius", r):
            raise AllocatorError(f"--radii: found {r:g}; {allowed}")
        values.append(r)
    if not values:
        raise AllocatorError(f"--radii: found {text!r}; {allowed}")
    return values


def run(args: argparse.Namespace) -> int:
    from allocator import distributed
    from allocator.distributed import sweep

    from .allocation_cmd import _targets

    machine = load(args)
    targets = _targets(args.targets)
    radii = _radii(args.radii)
    variants = [sweep.parse_cost_scale(text, machine) for text in args.cost_scale or []]
    schemes = [s.strip() for s in args.schemes.split(",") if s.strip()] if args.schemes else None
    with distributed.connect(args.scheduler) as client:
        result = sweep.sweep(machine, targets, radii, cost_scales=variants, schemes=schemes, client=client,
                             robust=args.robust, solver=args.solver, time_limit=args.time_limit,
                             progress=args.progress_line.enabled)
    info = result.info
    lines = [f"least cost over {len(targets)} targets x {len(radii)} radii x {len(info['cost_scales'])} cost "
             f"assumption(s): {info['tasks']} allocations, {info['workers']} worker(s) ({info['scheduler']}), "
             f"{info['wall_s']:.1f} s"]
    for row in result.rows:
        head = f"  p* {row['target']:.4f}  r {row['radius']:g}  {row['cost_scale']:14s}"
        if row["feasible"]:
            lines.append(f"{head} cost {row['cost']:9.1f}  P {row['probability']:.4f}  "
                         + ", ".join(f"{c}={g}" for c, g in row["grades"].items()))
        else:
            lines.append(f"{head} unreachable")
    for name, s in result.schemes.items():
        lines.append(f"  scheme {name}: cost " + ", ".join(f"{v:.1f} ({k})" for k, v in s["cost"].items())
                     + "; P " + ", ".join(f"{p:.4f} (r {r})" for r, p in s["probability"].items()))
    if args.out:
        for path in sweep.write_sweep(result, args.out):
            lines.append(f"  wrote {path}")
    # --out already wrote sweep.json; emit only prints.
    emit(argparse.Namespace(json=args.json, out=None), result.to_dict(), "\n".join(lines), "sweep")
    return 0
