"""The ``allocator`` command line. Each sub-command lives in its own module and only
composes library calls; bad input ends with one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import sys
import warnings

from ..errors import AllocatorError

EPILOG = """examples:
  allocator reproduce --out out/            the paper end to end on the built-in model
  allocator check shoe_last
  allocator analyze shoe_last --station 1 --pose z=350,x=-150,c=198 --json
  allocator sensitivity shoe_last --out out/
  allocator simulate shoe_last --scheme way2 --method all
  allocator allocate shoe_last --target 0.667 --radius 0.05
  allocator certify shoe_last --scheme primary --target 0.6
  allocator sweep shoe_last --targets 0.6:0.9:7 --radii 0.04,0.05,0.06 --out out/sweep
  allocator report vmc_3axis --out out/vmc    the whole study of any model
"""


def build_parser() -> argparse.ArgumentParser:
    from . import (allocation_cmd, analysis_cmd, certify_cmd, check_cmd, report_cmd, reproduce_cmd, simulate_cmd,
                   sweep_cmd)

    parser = argparse.ArgumentParser(
        prog="allocator",
        description="Geometric error models, accuracy synthesis and least-cost precision-grade allocation for machine tools.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in (check_cmd, analysis_cmd, simulate_cmd, certify_cmd, allocation_cmd, sweep_cmd, report_cmd,
                   reproduce_cmd):
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``allocator`` console script."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            return int(args.func(args) or 0)
    except AllocatorError as exc:
        print(f"allocator: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"allocator: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("allocator: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
