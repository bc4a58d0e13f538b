"""Shared pieces of the command-line interface: argument parsing helpers and output."""

from __future__ import annotations

import argparse
import contextlib
import io
import math
import sys
from pathlib import Path
from typing import Any, Mapping

from ..errors import AllocatorError, did_you_mean
from allocator.report.io import StagedFolder, to_json, write_json
from ..model import Machine, load_model
from .parser import parse_float, parse_int

# Option defaults, written here so that building the parser imports no library stage
# (tests/test_startup.py checks that they equal the library's own constants).
DEFAULT_RADIUS = 0.05
"""mm: ``allocator.synthesis.exact.DEFAULT_RADIUS``."""
DEFAULT_TARGET = 0.667
"""``allocator.report.study.DEFAULT_TARGET``."""
DEFAULT_MARGIN = 0.02
"""``allocator.synthesis.importance.DEFAULT_MARGIN``."""
ANGLE_LIMIT_FLOOR = 1e-12
"""rad: ``allocator.synthesis.orientation.ANGLE_LIMIT_FLOOR``."""


class UsageError(AllocatorError):
    """A command-line value that cannot be parsed."""


POSE_LIMIT = 1e6
"""Largest magnitude of a pose value (model units: mm or deg)."""


def parse_pose(text: str) -> dict[str, float]:
    """``"z=350,x=-150,c=198"`` → ``{"z": 350.0, "x": -150.0, "c": 198.0}`` (model units).

    Each name once, each value a finite number within ±1e6.
    """
    allowed = ("allowed: comma-separated NAME=VALUE pairs, each name once, finite values in model units, "
               "e.g. z=350,x=-150,c=198")
    pose: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        name = name.strip()
        try:
            if not sep or not name:
                raise ValueError
            number = parse_float(value)
        except (ValueError, OverflowError):
            raise UsageError(f"--pose: found {part!r}; {allowed}") from None
        if abs(number) > POSE_LIMIT:
            raise UsageError(f"--pose: found {part!r}; {allowed}, within ±{POSE_LIMIT:g}")
        if name in pose:
            raise UsageError(f"--pose: found {name!r} twice ({text!r}); {allowed}")
        pose[name] = number
    if not pose:
        raise UsageError(f"--pose: found {text!r}; {allowed}")
    return pose


def machine_pose(machine: Machine, text: str) -> dict[str, float]:
    """``--pose`` text → a pose of ``machine``, every variable named once; errors name --pose."""
    pose = parse_pose(text)
    try:
        machine.pose_vector(pose)
    except AllocatorError as exc:
        raise UsageError(f"--pose {text!r}: {exc}") from None
    return pose


def parse_grades(items: list[str] | None) -> dict[str, int]:
    """Repeated ``--grade "x guide rail=3"`` options → ``{"x guide rail": 3}``."""
    out: dict[str, int] = {}
    for item in items or []:
        name, sep, value = item.rpartition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            if name.strip() in out:
                raise ValueError
            out[name.strip()] = parse_int(value)
        except (ValueError, OverflowError):
            raise UsageError(
                f"--grade: found {item!r}; allowed: COMPONENT=GRADE with an integer grade, each component once, "
                "e.g. --grade \"x guide rail=3\""
            ) from None
    return out


GRID_LIMIT = 10_000
"""Most points per variable of a --grid (a tensor grid beyond this would not finish)."""
GRID_POSE_LIMIT = 2_000_000
"""Most poses of a --grid in all, the product of its counts: ``allocator.analysis.designs.MAX_POSES``."""


def parse_grid(text: str | None, machine: Machine) -> int | dict[str, int] | None:
    """``--grid 8`` (every variable) or ``--grid x=8,y=6,c=24`` (every variable named) → counts.

    ``None`` (option not given) stays ``None``: the command's default design.
    """
    if text is None:
        return None
    names = list(machine.variable_names)
    allowed = f"allowed: one integer >= 2 for every variable, or NAME=N for each of {', '.join(names)}"
    text = text.strip()
    if "=" not in text:
        try:
            n = parse_int(text)
        except (ValueError, OverflowError):
            raise UsageError(f"--grid: found {text!r}; {allowed}") from None
        if not 2 <= n <= GRID_LIMIT:
            raise UsageError(f"--grid: found {n}; {allowed}, at most {GRID_LIMIT}")
        _check_grid_total(text, {name: n for name in names})
        return n
    counts: dict[str, int] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        name = name.strip()
        try:
            if not sep or name in counts:
                raise ValueError
            counts[name] = parse_int(value)
        except (ValueError, OverflowError):
            raise UsageError(f"--grid: found {part!r}; {allowed}") from None
        if name not in names:
            raise UsageError(f"--grid: found unknown variable {name!r}; {allowed}" + did_you_mean(name, names))
        if not 2 <= counts[name] <= GRID_LIMIT:
            raise UsageError(f"--grid: found {name} = {counts[name]}; {allowed}, at most {GRID_LIMIT}")
    missing = [n for n in names if n not in counts]
    if missing:
        raise UsageError(f"--grid: no count for {', '.join(missing)}; {allowed}")
    _check_grid_total(text, counts)
    return counts


def _check_grid_total(text: str, counts: Mapping[str, int]) -> None:
    # Each count may be fine and their product still too many poses to hold in memory
    # (10000 on three variables is 10^12 poses), so the total is refused before any is made.
    total = math.prod(counts.values())
    if total > GRID_POSE_LIMIT:
        raise UsageError(
            f"--grid: found {text!r}, {' x '.join(map(str, counts.values()))} = {total} poses; allowed: at most "
            f"{GRID_POSE_LIMIT} poses in all (the product of the counts over {', '.join(counts)})"
        )


def load(args: argparse.Namespace) -> Machine:
    """The machine named by the MODEL argument (a path or a built-in model name)."""
    return load_model(args.model)


def grades_from_args(machine: Machine, args: argparse.Namespace) -> str | dict[str, int]:
    """The scheme named by ``--scheme`` (default: the model's first) plus ``--grade`` overrides."""
    from allocator.model.tolerances import resolve_grades

    scheme = getattr(args, "scheme", None) or next(iter(machine.schemes))
    overrides = parse_grades(getattr(args, "grade", None))
    base = resolve_grades(machine, scheme)
    if not overrides:
        return base
    try:
        return resolve_grades(machine, scheme, overrides)
    except AllocatorError as exc:  # the scheme itself resolved: an override is at fault
        raise UsageError(f"--grade: {exc}") from None


def emit(args: argparse.Namespace, data: Mapping[str, Any], text: str, name: str) -> None:
    """Print JSON (``--json``) or text, and write ``<out>/<name>.json`` when ``--out`` is set.

    Under :func:`run_command` ``args.out`` is the staging folder and stdout is held until
    the folder is in place (paths then name the final folder).
    """
    body = to_json(data) if getattr(args, "json", False) else text.rstrip("\n") + "\n"
    if getattr(args, "out", None):
        write_json(Path(args.out) / f"{name}.json", data)
    sys.stdout.write(body)


def run_command(args: argparse.Namespace) -> int:
    """Run ``args.func`` with an output folder that is written whole or not at all.

    A command with ``--out`` writes into a staging folder (``args.out`` points there while
    it runs) and its stdout is held; when it returns, the folder is moved into place and
    the output printed, with the staging folder's path replaced by ``--out``. When it
    fails or is interrupted, the staging folder goes, the old ``--out`` stays as it was and
    nothing is printed but the one error line. Commands that stage their own folder (``report``, ``reproduce``) set
    ``stages_itself``. ``args.progress_line`` is the command's :class:`Progress`.
    """
    from .progress import Progress

    args.progress_line = Progress.from_args(args)
    out = getattr(args, "out", None)
    if out is None or getattr(args, "stages_itself", False):
        if out is not None:
            check_out(out)
        return int(args.func(args) or 0)
    check_out(out)
    held = io.StringIO()
    with StagedFolder(out, last=f"{args.command}.json") as stage:
        args.out = str(stage)
        with contextlib.redirect_stdout(held):
            rc = int(args.func(args) or 0)
    args.out = out
    sys.stdout.write(held.getvalue().replace(str(stage), str(out)))
    return rc


def check_out(out: str) -> None:
    """``--out`` names a folder: not empty, not an existing file."""
    if not str(out).strip():
        raise UsageError("--out: found an empty path; allowed: an output folder to create or to update")
    if Path(out).exists() and not Path(out).is_dir():
        raise UsageError(f"--out: output folder {out!r} is an existing file; allowed: a folder to create or to update")


def add_model(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", metavar="MODEL", help="model file (TOML) or a built-in model name: shoe_last, vmc_3axis, five_axis")


def add_output(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print machine-readable JSON on stdout")
    p.add_argument("--out", metavar="DIR", help="also write JSON (and figures) into DIR")


def add_scheme(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheme", metavar="NAME", help="named scheme from the model file (default: the first)")
    p.add_argument(
        "--grade", action="append", metavar="COMPONENT=GRADE",
        help='override one component\'s grade, e.g. --grade "x guide rail=3" (repeatable)',
    )


def add_station_pose(p: argparse.ArgumentParser) -> None:
    p.add_argument("--station", metavar="N", help="station name or 1-based index")
    p.add_argument("--pose", metavar="V=VAL,...", help="joint values in model units, e.g. z=350,x=-150,c=198")


def add_grid(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument(
        "--grid", metavar="N|V=N,...",
        help=f"{what}: N points for every variable, or V=N for each variable, e.g. --grid 8 or "
        "--grid x=8,y=6,c=24 (default: a tensor grid under a fixed point budget, scrambled Sobol points "
        "when no tensor grid fits)",
    )
# Units of --angle-limit, as "units per rad" (dividing keeps 20urad exactly 2e-05 rad). A
# bare number is refused: µrad, arcsec and deg differ by orders of magnitude and a silent
# default unit would be a trap.
ANGLE_UNITS = {
    "rad": 1.0, "mrad": 1e3, "urad": 1e6, "µrad": 1e6,
    "deg": 180.0 / math.pi, "arcmin": 10800.0 / math.pi, "arcsec": 648000.0 / math.pi,
}


def parse_angle(text: str, option: str = "--angle-limit") -> float:
    """``"20urad"``, ``"0.02mrad"``, ``"5arcsec"``, ``"0.001deg"``, ``"1e-5rad"`` → rad (positive)."""
    raw = text.strip()
    for unit in sorted(ANGLE_UNITS, key=len, reverse=True):
        if raw.endswith(unit):
            number = raw[: -len(unit)].strip()
            try:
                value = parse_float(number) / ANGLE_UNITS[unit]
            except (ValueError, OverflowError):
                break
            if ANGLE_LIMIT_FLOOR <= value <= math.pi:
                return value
            break
    raise UsageError(
        f"{option}: found {text!r}; allowed: an angle from {ANGLE_LIMIT_FLOOR:g} rad up to pi rad with its unit, "
        "e.g. 20urad, 0.02mrad, 5arcsec, "
        "0.001deg or 1e-5rad (units: " + ", ".join(ANGLE_UNITS) + ")"
    )


def add_angle_limit(p: argparse.ArgumentParser) -> None:
    p.add_argument("--angle-limit", metavar="ANGLE", type=str, default=None,
                   help="also limit the tool-axis deviation, with a unit: 20urad, 0.02mrad, 5arcsec, 0.001deg, 1e-5rad")


def angle_limit_from_args(args: argparse.Namespace) -> float | None:
    """``--angle-limit`` in rad, or None when not given."""
    text = getattr(args, "angle_limit", None)
    return None if text is None else parse_angle(text)


def add_scheduler(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--scheduler", metavar="local|tcp://HOST:PORT", default=None,
                   help=f"run on Dask ({what}): 'local' starts a 2-worker cluster, tcp://HOST:PORT joins a running "
                   "scheduler; without Dask installed the command runs in-process (default: in-process)")
