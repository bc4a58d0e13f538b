"""Shared pieces of the command-line interface: argument parsing helpers and output."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any, Mapping

from ..errors import AllocatorError
from allocator.report.io import to_json, write_json
from ..model import Machine, load_model


class UsageError(AllocatorError):
    """A command-line value that cannot be parsed."""


def parse_pose(text: str) -> dict[str, float]:
    """``"z=350,x=-150,c=198"`` → ``{"z": 350.0, "x": -150.0, "c": 198.0}`` (model units)."""
    pose: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = part.partition("=")
        try:
            if not sep:
                raise ValueError
            pose[name.strip()] = float(value)
        except ValueError:
            raise UsageError(
                f"--pose: found {part!r}; allowed: comma-separated NAME=VALUE pairs in model units, e.g. z=350,x=-150,c=198"
            ) from None
    return pose


def parse_grades(items: list[str] | None) -> dict[str, int]:
    """Repeated ``--grade "x guide rail=3"`` options → ``{"x guide rail": 3}``."""
    out: dict[str, int] = {}
    for item in items or []:
        name, sep, value = item.rpartition("=")
        try:
            if not sep or not name.strip():
                raise ValueError
            out[name.strip()] = int(value)
        except ValueError:
            raise UsageError(
                f"--grade: found {item!r}; allowed: COMPONENT=GRADE with an integer grade, e.g. --grade \"x guide rail=3\""
            ) from None
    return out


def load(args: argparse.Namespace) -> Machine:
    """The machine named by the MODEL argument (a path or a built-in model name)."""
    return load_model(args.model)


def grades_from_args(machine: Machine, args: argparse.Namespace) -> str | dict[str, int]:
    """The scheme named by ``--scheme`` (default: the model's first) plus ``--grade`` overrides."""
    from allocator.model.tolerances import resolve_grades

    scheme = getattr(args, "scheme", None) or next(iter(machine.schemes))
    overrides = parse_grades(getattr(args, "grade", None))
    return resolve_grades(machine, scheme, overrides)


def emit(args: argparse.Namespace, data: Mapping[str, Any], text: str, name: str) -> None:
    """Print JSON (``--json``) or text, and write ``<out>/<name>.json`` when ``--out`` is set."""
    if getattr(args, "out", None):
        write_json(Path(args.out) / f"{name}.json", data)
    if getattr(args, "json", False):
        sys.stdout.write(to_json(data))
    else:
        sys.stdout.write(text.rstrip("\n") + "\n")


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
