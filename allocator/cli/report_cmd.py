"""``allocator report MODEL``: the whole study of any model in one folder."""

from __future__ import annotations

import argparse
import sys

from allocator import _lazy_function

from .common import DEFAULT_RADIUS, DEFAULT_TARGET, add_model

study = _lazy_function("allocator.report.study", "study")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report", help="the whole study of a model: workspace, sensitivity, schemes, least cost, Pareto front",
        description="Workspace analysis, Eq. (6) sensitivity, the synthesis of every named scheme, the least-cost "
        "allocation and the Pareto front of MODEL; writes report.md, results.json and PNG figures into --out. "
        "A model without cost models gets every section but the allocation.",
        epilog="examples:\n  allocator report five_axis --out out/five_axis\n"
        "  allocator report my_machine.toml --target 0.9 --radius 0.02 --out study/",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_model(p)
    p.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    p.add_argument("--target", type=float, default=DEFAULT_TARGET, help=f"probability target (default {DEFAULT_TARGET})")
    p.add_argument("--radius", type=float, default=DEFAULT_RADIUS, help=f"limit on e_v, mm (default {DEFAULT_RADIUS})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--samples", type=int, default=200_000, help="Monte Carlo samples per check (default 200000; 0 skips)")
    p.set_defaults(func=run, stages_itself=True)


def run(args: argparse.Namespace) -> int:
    study(args.model, args.out, target=args.target, radius=args.radius, seed=args.seed, mc_samples=args.samples,
          log=lambda msg: print(msg, file=sys.stdout, flush=True), progress=args.progress_line)
    return 0
