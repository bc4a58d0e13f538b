"""The ``allocator`` command line. Each sub-command lives in its own module and only
composes library calls; bad input ends with one line on stderr and exit code 2, an
interrupt (Ctrl-C, SIGTERM) with one line and 130 / 143, and output folders are written
whole or not at all."""

from __future__ import annotations

# The interrupt handlers go in before anything heavy is imported, so that Ctrl-C while the
# numerical libraries load ends in one line as well.
from . import interrupts  # noqa: I001

import argparse
import contextlib
import signal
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
    from .parser import Parser, add_common_flags

    parser = Parser(
        prog="allocator",
        description="Geometric error models, accuracy synthesis and least-cost precision-grade allocation for machine tools.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in (check_cmd, analysis_cmd, simulate_cmd, certify_cmd, allocation_cmd, sweep_cmd, report_cmd,
                   reproduce_cmd):
        module.register(sub)
    add_common_flags(list(sub.choices.values()))
    return parser


def parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse ``argv``; arguments left over are reported by the sub-command they were given to."""
    args, extra = parser.parse_known_args(argv)
    if extra:
        sub = next((a for a in parser._actions if isinstance(a, argparse._SubParsersAction)), None)
        owner = sub.choices.get(getattr(args, "command", None)) if sub else None
        (owner or parser).error(f"unrecognized arguments: {' '.join(extra)}")
    return args


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``allocator`` console script; returns the exit code."""
    try:
        return _main(argv)
    finally:
        interrupts.finished()


def _main(argv: list[str] | None) -> int:
    with interrupts.handled():
        try:
            parser = build_parser()
            try:
                args = parse(parser, argv)
            except SystemExit as exc:  # --help and --version end here
                return int(exc.code or 0) if not isinstance(exc.code, str) else 2
            if not getattr(args, "func", None):
                parser.print_help()
                return 2
            from .common import run_command

            with warnings.catch_warnings(), _named_stdout():
                warnings.simplefilter("default")
                # Unclosed-file notes left by an interrupted import are for developers.
                warnings.simplefilter("ignore", ResourceWarning)
                code = int(run_command(args) or 0)
            signum = interrupts.pending()
            if signum is not None:
                # A signal whose exception something caught on its way (cvxpy's solver probe
                # takes an interrupted import for a missing solver and carries on): the run
                # did not go as asked, so it ends as interrupted all the same.
                return _signalled(signum)
            return code
        except Exception as exc:
            signum = interrupts.pending()
            if signum is not None:  # the signal's exception, turned into this one on its way up
                return _signalled(signum)
            if isinstance(exc, AllocatorError):
                print(f"allocator: error: {_one_line(str(exc))}", file=sys.stderr)
                return 2
            if isinstance(exc, OSError):
                where = f"{exc.filename}: " if exc.filename else ""
                print(f"allocator: error: {where}{exc.strerror or exc}", file=sys.stderr)
                return 2
            raise
        except KeyboardInterrupt:
            return _signalled(signal.SIGINT)
        except interrupts.Terminated:
            return _signalled(signal.SIGTERM)
    return 2  # pragma: no cover - every path above returns


def _signalled(signum: int) -> int:
    """The one line and exit code of a command ended by Ctrl-C (130) or SIGTERM (143)."""
    interrupted = signum == signal.SIGINT
    print(f"allocator: {'interrupted' if interrupted else 'terminated'}", file=sys.stderr)
    return interrupts.leave(130 if interrupted else 143)


class _NamedStream:
    """A text stream whose write errors name it (``<stdout>: No space left on device``)."""

    def __init__(self, inner, name: str) -> None:
        self._inner, self._name = inner, name

    def _named(self, exc: OSError) -> OSError:
        return OSError(exc.errno, exc.strerror or str(exc), self._name)

    def write(self, text: str) -> int:
        try:
            return self._inner.write(text)
        except OSError as exc:
            raise self._named(exc) from None

    def flush(self) -> None:
        try:
            self._inner.flush()
        except OSError as exc:
            raise self._named(exc) from None

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


@contextlib.contextmanager
def _named_stdout():
    """Results go to stdout; when it cannot take them (a full disk, a closed pipe) the one
    error line says so instead of a bare 'No space left on device'. Flushed inside, so
    that the error is raised here and not at interpreter exit."""
    inner = sys.stdout
    sys.stdout = _NamedStream(inner, "<stdout>")
    try:
        yield
        sys.stdout.flush()
    finally:
        sys.stdout = inner


def _one_line(text: str) -> str:
    return " ".join(text.split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
