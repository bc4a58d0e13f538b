"""``allocator check MODEL``: validate a model file and summarise it."""

from __future__ import annotations

import argparse

from allocator.model import correlations
from allocator.model.tolerances import tolerance_bands
from allocator.kinematics.errormodel import error_model
from .common import add_model, add_output, emit, load


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "check", help="validate a model file and print a summary",
        description="Validate a model file; print its bodies, stations, components and schemes.",
        epilog="example:\n  allocator check models/shoe_last.toml --json",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_model(p)
    add_output(p)
    p.set_defaults(func=run)


def summary(machine) -> dict:
    """A JSON-ready summary of a machine."""
    return {
        "name": machine.name,
        "source": machine.source,
        "base": machine.base,
        "variables": {
            v.name: {"kind": v.kind, "unit": v.unit, "range": [v.lower, v.upper]}
            for v in machine.variables.values()
        },
        "bodies": {j.child: {"parent": j.parent, "joint": j.type, "variable": j.variable} for j in machine.joints.values()},
        "stations": {
            s.name: {"part": s.part, "tool": s.tool, "parameters": len(error_model(machine, s).parameters)}
            for s in machine.stations
        },
        "parameters": len(machine.parameters),
        "components": {
            c.name: {"grades": list(c.grades), "parameters": len(c.parameters)} for c in machine.components.values()
        },
        "schemes": {k: dict(v) for k, v in machine.schemes.items()},
    }


def run(args: argparse.Namespace) -> int:
    machine = load(args)
    data = summary(machine)
    for name in machine.schemes:
        tolerance_bands(machine, name)  # every scheme resolves to tolerances
    # Only models that use them carry the new keys: the summary of other models is unchanged.
    for c in machine.components.values():
        if c.distribution != "normal":
            data["components"][c.name]["distribution"] = c.distribution
    if machine.correlations:
        data["correlations"] = correlations.to_dict(machine.correlations)
    lines = [
        f"{machine.name}  ({machine.source})",
        f"  base {machine.base}; {len(machine.joints)} joints; variables "
        + ", ".join(f"{v.name} [{v.lower:g}, {v.upper:g}] {v.unit}" for v in machine.variables.values()),
        f"  {len(machine.stations)} stations, {len(machine.parameters)} error parameters"
        + "".join(f"\n    station {k}: {v['part']} <- {v['tool']}, {v['parameters']} parameters" for k, v in data["stations"].items()),
        f"  {len(machine.components)} components:"
        + "".join(f"\n    {c.name}: grades {c.grades[0]}..{c.grades[1]}, {len(c.parameters)} parameters"
                  + ("" if c.distribution == "normal" else f", {c.distribution}") for c in machine.components.values()),
        *(f"  correlation {g.key}: rho = {g.coefficient:g} over {len(g.parameters)} parameters ({', '.join(g.parameters[:3])}"
          + (", ...)" if len(g.parameters) > 3 else ")") for g in machine.correlations),
        "  schemes: " + "; ".join(f"{k} ({', '.join(f'{c}={g}' for c, g in v.items())})" for k, v in machine.schemes.items()),
        "ok",
    ]
    emit(args, data, "\n".join(lines), "check")
    return 0
