"""``allocator reproduce``: the main job — the paper end to end, then the optimum."""

from __future__ import annotations

import argparse
import sys

from allocator import _lazy_function

reproduce = _lazy_function("allocator.report.reproduce", "reproduce")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "reproduce", help="the paper's analyses and Table 1 side by side, then the least-cost grades",
        description="Runs the paper's sections 3 and 4 on the reference shoe-last machine (or MODEL) and the exact "
        "least-cost allocation; writes report.md, results.json and PNG figures into --out.",
        epilog="example:\n  allocator reproduce --out out/",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--model", default="shoe_last", help="model file or built-in name (default shoe_last)")
    p.add_argument("--out", default="out", metavar="DIR", help="output folder (default: out)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--samples", type=int, default=1_000_000, help="large Monte Carlo runs (default 10^6)")
    p.set_defaults(func=run, stages_itself=True)


def run(args: argparse.Namespace) -> int:
    reproduce(args.out, model=args.model, seed=args.seed, mc_samples=args.samples,
              log=lambda msg: print(msg, file=sys.stdout, flush=True), progress=args.progress_line)
    return 0
