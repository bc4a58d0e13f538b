"""``allocator analyze`` and ``allocator sensitivity``: the paper's §3 on any machine."""

from __future__ import annotations

import argparse
from pathlib import Path

from allocator import _lazy_function, _lazy_module

from .common import (
    add_grid, add_model, add_output, add_scheme, add_station_pose, emit, grades_from_args, load, machine_pose, parse_grid,
)

workspace = _lazy_module("allocator.analysis.workspace")
orientation_analysis = _lazy_function("allocator.report.sections", "orientation_analysis")
pose_analysis = _lazy_function("allocator.report.sections", "pose_analysis")
sensitivity_analysis = _lazy_function("allocator.report.sections", "sensitivity_analysis")
workspace_analysis = _lazy_function("allocator.report.sections", "workspace_analysis")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "analyze", help="volumetric error at a pose, or maps and the max-error pose over the workspace",
        description="With --pose: the error, e_v and the Jacobian (keyed by parameter) at that pose. "
        "Without: the max-error pose over stations x the workspace, the station comparison and the sweeps "
        "(figures with --out). Errors are for the model's [budget] error vector.",
        epilog="examples:\n  allocator analyze shoe_last --station 1 --pose z=350,x=-150,c=198 --json\n"
        "  allocator analyze shoe_last --out out/analysis",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_model(p)
    add_station_pose(p)
    add_grid(p, "starting design of the max-error search and the station comparison")
    add_output(p)
    p.set_defaults(func=run_analyze)

    s = sub.add_parser(
        "sensitivity", help="Eq. (6) sensitivities, local sensitivities and variance contributions",
        description="Workspace-averaged sensitivities (paper Eq. 6: tensor Gauss-Legendre while cheap, scrambled "
        "Sobol points with a standard error beyond), their convergence, the local "
        "sensitivities at the max-error pose (or --pose) and each parameter's share of E|e|^2 for a scheme.",
        epilog="example:\n  allocator sensitivity shoe_last --scheme primary --out out/sensitivity",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_model(s)
    add_station_pose(s)
    add_scheme(s)
    add_grid(s, "Gauss-Legendre nodes of Eq. (6) (a tensor rule)")
    add_output(s)
    s.set_defaults(func=run_sensitivity)


def run_analyze(args: argparse.Namespace) -> int:
    machine = load(args)
    out = Path(args.out) if args.out else None
    grid = parse_grid(args.grid, machine)
    if args.pose:
        pose = machine_pose(machine, args.pose)
        section = pose_analysis(machine, machine.station(args.station or 1).name, pose)
        emit(args, section.data, section.text, "analyze_pose")
        return 0
    stations = [machine.station(args.station).name] if args.station else None
    args.progress_line("max-error pose over stations x workspace, station comparison, sweeps")
    section = workspace_analysis(machine, out, stations=stations, grid=grid)
    # Fig. 3(b): the tool frame's angular error through the max-error pose of the workspace.
    mp = section.data["max_pose"]
    args.progress_line("orientation sweep")
    orient = orientation_analysis(machine, out, station=mp["station"], fixed=mp["pose"])
    section.data.update(orient.data)
    section.figures.update(orient.figures)
    text = section.text + "\n" + orient.text
    emit(args, section.data, text + "".join(f"\n  wrote {p}" for p in section.figures.values()), "analyze")
    return 0


def run_sensitivity(args: argparse.Namespace) -> int:
    machine = load(args)
    out = Path(args.out) if args.out else None
    grid = parse_grid(args.grid, machine)
    if args.pose:
        pose = machine_pose(machine, args.pose)
        station = machine.station(args.station or 1).name
    else:
        stations = [machine.station(args.station).name] if args.station else None
        args.progress_line("max-error pose over stations x workspace")
        best = workspace.max_error_pose(machine, stations=stations)
        station, pose = best.station, best.pose
    grades = grades_from_args(machine, args)
    args.progress_line("Eq. (6) sensitivities over the workspace")
    section = sensitivity_analysis(machine, station, pose, grades, out, grid=grid)
    emit(args, section.data, section.text + "".join(f"\n  wrote {p}" for p in section.figures.values()), "sensitivity")
    return 0
