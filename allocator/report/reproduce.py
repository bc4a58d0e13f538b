"""``allocator reproduce``: the paper's §3 and §4 end to end on the reference machine, then
the optimal allocation the paper did not search for. Writes report.md, results.json and
the figures into one folder; every file is written atomically."""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import numpy as np

from allocator.allocation import design
from allocator.report import figures
from allocator.synthesis import montecarlo
from allocator import synthesis
from ..allocation import pareto_front
from allocator.report.figures_allocation import pareto_figure
from allocator.report.io import StagedFolder, write_json, write_text
from ..errors import AllocatorError
from ..model import load_model
from ..model.loader import display_source
from ..model.machine import Machine
from . import paper
from .sections import (distribution_comparison, distribution_markdown, grade_cost_table, machine_yield_section,
                       rare_failure_markdown, rare_failures,
                       orientation_analysis, sensitivity_analysis, workspace_analysis)

SCHEMES = ("primary", "way1", "way2", "way2_with_way1")


def _pose(p: dict[str, float]) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in p.items())


def _grades(g: dict[str, int]) -> str:
    return ", ".join(f"{k}={v}" for k, v in g.items())


_CUT_NAMES = {"hull": "hull", "no_good": "no-good", "initial": "initial", "lazy": "lazy", "cover": "cover"}


def _cuts_text(cuts: Any) -> str:
    """``{'hull': 1, 'no_good': 9}`` → ``10 cuts (1 hull, 9 no-good)``: prose, not Python text."""
    if not isinstance(cuts, dict):
        return f"{cuts} cuts"
    parts = [f"{n} {_CUT_NAMES.get(k, k.replace('_', '-'))}" for k, n in cuts.items() if n]
    return f"{sum(cuts.values())} cuts" + (f" ({', '.join(parts)})" if parts else "")


def _paper_label(label: str) -> tuple[frozenset[str], str] | None:
    """The paper's sensitivity label, e.g. ``t1a2y`` → ({t1, a2}, y): two bodies and an axis."""
    m = re.fullmatch(r"([a-z]\d*)([a-z]\d*)([xyz])", label)
    return (frozenset(m.group(1, 2)), m.group(3)) if m else None


def _matches(label: str, parameter: str, kind: str) -> bool:
    """Whether the model's parameter is the paper's ``label`` (same joint, same axis, same kind)."""
    parsed = _paper_label(label)
    if parsed is None or "." not in parameter:
        return False
    bodies, axis = parsed
    joint, _, name = parameter.partition(".")
    return frozenset(joint.split("-")) == bodies and name.endswith(("e" if kind == "linear" else "a") + axis)


def _ranking_finding(claim: str, labels: list[str], values: dict[str, float], kind: str) -> tuple[str, str, str]:
    """Paper's largest sensitivities against the model's: which of the paper's are among the model's top ones."""
    ranked = [p for p, _ in sorted(values.items(), key=lambda kv: -abs(kv[1]))]
    top = ranked[:3]
    found, missing = [], []
    for label in labels:
        rank = next((i + 1 for i, p in enumerate(ranked) if _matches(label, p, kind)), None)
        (found if rank is not None and rank <= len(top) else missing).append((label, rank))
    if not missing:
        verdict = "reproduced"
    elif not found:
        verdict = "not reproduced"
    else:
        verdict = f"partly: {len(found)} of {len(labels)} among the model's top {len(top)}"
    if missing:
        verdict += "; " + ", ".join(f"{lab} is rank {r}" if r else f"{lab} has no counterpart" for lab, r in missing)
    return claim, ", ".join(top), verdict


def table1(machine: Machine, *, pose_station: str, pose: dict, radius: float, seed: int, mc_samples: int) -> dict[str, Any]:
    """Table 1 side by side: paper | paper's procedure | exact | large MC, at one pose."""
    rows: dict[str, Any] = {}
    for i, name in enumerate(s for s in SCHEMES if s in machine.schemes):
        proc = montecarlo.simulate(machine, name, station=pose_station, pose=pose, radius=radius,
                                   seed=seed + i, method="paper")
        big = montecarlo.simulate(machine, name, station=pose_station, pose=pose, radius=radius,
                                  seed=seed + 100 + i, samples=mc_samples, method="mc")
        exact = synthesis.probability(machine, name, station=pose_station, pose=pose, radius=radius)
        own = synthesis.critical_pose(machine, name, radius=radius)
        rows[name] = {
            "grades": dict(machine.schemes[name]),
            "paper": paper.TABLE1_MEAN.get(name),
            "paper_runs": paper.TABLE1_RUNS.get(name),
            "procedure": proc.to_dict(),
            "exact": exact,
            "monte_carlo": big.to_dict(),
            "own_critical": own.to_dict(),
            "cost": design.scheme_cost(machine, machine.schemes[name]),
        }
    return rows


def _table1_markdown(rows: dict[str, Any], target: float) -> str:
    n = next(iter(rows.values()))["monte_carlo"]["samples"] if rows else 0
    proc = next(iter(rows.values()))["procedure"] if rows else {"samples": 0, "runs": [0]}
    runs = len(proc["runs"])
    head = (f"| scheme | paper | paper's procedure ({proc['samples'] // max(runs, 1)} × {runs}): mean | runs | "
            "exact (first order) | "
            f"{n:,d}-sample MC [95 % CI] | meets {target:g} |\n|---|---|---|---|---|---|---|\n")
    body = []
    for name, r in rows.items():
        mc = r["monte_carlo"]
        runs = " ".join(f"{x:.3f}" for x in r["procedure"]["runs"])
        pv = "—" if r["paper"] is None else f"{r['paper']:.4f}"
        body.append(
            f"| {name} | {pv} | {r['procedure']['p']:.4f} | {runs} | {r['exact']:.4f} | "
            f"{mc['p']:.4f} [{mc['ci'][0]:.4f}, {mc['ci'][1]:.4f}] | {'yes' if r['exact'] >= target else 'no'} |"
        )
    paper_runs = "\n".join(
        f"Paper's runs, {k}: " + " ".join(f"{x:.4f}" for x in v) for k, v in paper.TABLE1_RUNS.items()
    )
    return head + "\n".join(body) + "\n\n" + paper_runs + "\n"


FIG3B_ANGLES = (126.0, 144.0)
"""The paper's Fig. 3(b): part angles (deg) of the maximal x and y angular errors."""


def _fig3b_finding(orient: dict) -> tuple[str, str, str]:
    """The paper's Fig. 3(b) statement against the model's orientation sweep."""
    sw = orient["orientation_sweep"]
    mx = sw["maxima"]
    ax, ay = mx["x"]["at_max"], mx["y"]["at_max"]
    # A rigid rotation about the table axis turns ε_x into ε_y a quarter turn later, so the
    # maxima of the two components lie 90° apart whatever the error values are.
    gap = abs((ay - ax + 180.0) % 360.0 - 180.0)
    near = all(abs((a - b + 180.0) % 360.0 - 180.0) <= 5.0 for a, b in zip((ax, ay), FIG3B_ANGLES))
    model = (f"max ε_x at {sw['variable']} = {ax:.0f}°, max ε_y at {ay:.0f}° ({gap:.0f}° apart); "
             f"{mx['x']['max_rad'] * 1e6:.1f} / {mx['y']['max_rad'] * 1e6:.1f} µrad")
    verdict = "reproduced" if near else (
        "not reproduced (phase set by unpublished signs; the model's maxima are a quarter turn apart, "
        f"the paper's {abs(FIG3B_ANGLES[1] - FIG3B_ANGLES[0]):g}°)" if abs(gap - 90.0) < 5.0 else "not reproduced")
    return (f"Fig. 3(b): x and y angle errors maximal at part angles {FIG3B_ANGLES[0]:g}° and {FIG3B_ANGLES[1]:g}°",
            model, verdict)


def _findings(ws: dict, sens: dict, rows: dict, orient: dict | None = None) -> list[tuple[str, str, str]]:
    """Paper claim | this model | verdict, computed from the results."""
    mp = ws["max_pose"]
    largest = ws["stations"]["largest_station"]
    diff = ws["stations"]["first_minus_last_mm"]
    zvar = next((v for v in mp["pose"] if v == "z"), None)
    out = [
        ("max-error chain is chain 1", f"station {mp['station']}", "reproduced" if mp["station"] == "1" else "not reproduced"),
        ("chain 1 has the largest errors (Fig. 5)", f"largest e_v on station {largest}", "reproduced" if largest == "1" else "not reproduced"),
        ("max at the top of z", f"z = {mp['pose'].get('z', float('nan')):.1f} mm" if zvar else "n/a",
         "reproduced" if zvar and mp["pose"]["z"] >= 349.9 else "not reproduced"),
        (f"max at part angle {paper.MAX_ERROR['c_deg']:g}°", f"c = {mp['pose'].get('c', float('nan')):.1f}°", "not reproduced (phase set by unpublished signs)"),
        ("station 1 − station 6, difference of the largest magnitudes of e_x / e_y / e_z over the workspace: "
         + " / ".join(f"{paper.STATION_DIFFERENCE_MM[c]:.4f}" for c in "xyz") + " mm",
         " / ".join(f"{diff[c]:.4f}" for c in "xyz") + " mm",
         ("sign reproduced (station 1 larger), sizes not: the model's six stations are mirror-symmetric"
          if all(diff[c] > 0 for c in "xyz") else "not reproduced")),
        _ranking_finding(f"linear sensitivities {', '.join(paper.LINEAR_TOP)} largest", paper.LINEAR_TOP,
                         sens["workspace"]["linear_mm_per_mm"], "linear"),
        _ranking_finding(f"angular sensitivities {', '.join(paper.ANGULAR_TOP)} largest", paper.ANGULAR_TOP,
                         sens["workspace"]["angular_mm_per_rad"], "angular"),
    ]
    if orient is not None and orient.get("orientation_sweep", {}).get("unit") == "deg":
        out.insert(4, _fig3b_finding(orient))
    if "way1" in rows and "way2" in rows:
        w1, w2 = rows["way1"]["exact"], rows["way2"]["exact"]
        out.append((f"Way 1 = {paper.TABLE1_MEAN['way1']:.4f} < {paper.TARGET:g} (fails)", f"{w1:.4f}", "reproduced" if w1 < paper.TARGET else "not reproduced"))
        out.append((f"Way 2 = {paper.TABLE1_MEAN['way2']:.4f} ≥ {paper.TARGET:g} (meets)", f"{w2:.4f}", "reproduced" if w2 >= paper.TARGET else "not reproduced"))
    return out


FIG78_SAMPLES = 100_000
"""Monte Carlo draws behind Figs. 7 and 8."""


def seeds_used(seed: int, schemes: list[str]) -> dict[str, Any]:
    """Every seed of a reproduce run, by what it drives (the README states the same ones)."""
    return {
        "table1_procedure": {n: seed + i for i, n in enumerate(schemes)},
        "table1_monte_carlo": {n: seed + 100 + i for i, n in enumerate(schemes)},
        "figures_7_8": seed,
        "optimum_monte_carlo": seed,
        "robust_monte_carlo": seed + 1,
        "machine_yield": seed,
    }


def _pose_units(machine: Machine, pose: dict[str, float]) -> str:
    return ", ".join(f"{k} = {v:.4g} {machine.variables[k].unit}" for k, v in pose.items())


def sampling_figures(machine: Machine, crit, *, radius: float, seed: int, fig_dir: Path,
                     samples: int = FIG78_SAMPLES) -> dict[str, str]:
    """Figs. 7 and 8: Monte Carlo draws of the primary scheme at its critical pose.

    Fig. 7 shows the six parameters with the largest shares of E‖e‖² there (the paper
    shows a few parameters without saying why; these are the ones that matter most).
    """
    from allocator.analysis import sensitivity

    deltas, ev = montecarlo.sample_errors(machine, "primary", station=crit.station, pose=crit.pose,
                                          samples=samples, seed=seed)
    contrib = sensitivity.variance_contributions(machine, crit.station, crit.pose, "primary")
    pick = [p for p, _ in contrib.ranking(None) if p in deltas][:6]
    where = f"scheme primary, station {crit.station}, critical pose {_pose_units(machine, crit.pose)}"
    fig7 = figures.histogram_parameters(
        {p: deltas[p] for p in pick}, fig_dir / "fig7_parameter_samples.png",
        title=f"Fig. 7: {samples:,d} Monte Carlo draws (seed {seed}) of the six error parameters with the "
              f"largest shares of E‖e‖² there; {where}")
    fig8 = figures.histogram_volumetric(
        ev, radius, fig_dir / "fig8_volumetric_samples.png",
        title=f"Fig. 8: $e_v$ of the same {samples:,d} draws (seed {seed}), nonlinear chain; {where}")
    return {"fig7_parameters": str(fig7), "fig8_volumetric": str(fig8)}


def reproduce(
    out: str | Path,
    *,
    model: str | Path = "shoe_last",
    radius: float = paper.RADIUS_MM,
    target: float = paper.TARGET,
    seed: int = 0,
    mc_samples: int = 1_000_000,
    log=print,
    progress: Any = None,
) -> dict[str, Any]:
    """Run the paper end to end and write ``report.md``, ``results.json`` and figures into ``out``.

    The folder is built in a staging folder beside ``out`` and moved into place when
    complete (:class:`~allocator.report.io.StagedFolder`): a failed or interrupted run
    leaves an earlier ``out`` as it was. ``progress`` (optional, e.g.
    ``allocator.cli.progress.Progress``) is called with a line before each long step; its
    ``search(what)`` gives the exact searches' callback.
    """
    t0 = time.perf_counter()
    if mc_samples < 1:
        raise AllocatorError(f"samples: found {mc_samples}; allowed: at least 1 (Table 1 compares with large "
                             "Monte Carlo runs)")
    machine = load_model(model)
    missing = [s for s in ("primary", "way1", "way2") if s not in machine.schemes]
    if missing:
        raise AllocatorError(
            f"{display_source(machine.source)}: schemes: found {sorted(machine.schemes)}; allowed: a model with the paper's schemes "
            f"primary, way1 and way2 (reproduce compares with the paper); for the study of any model use "
            f"`allocator report MODEL`"
        )
    say = progress if progress is not None else (lambda message: None)
    search = getattr(progress, "search", lambda what: None)
    with StagedFolder(out) as stage:
        results = _run(machine, stage, radius=radius, target=target, seed=seed, mc_samples=mc_samples, log=log,
                       say=say, search=search, t0=t0)
    log(f"wrote {Path(out) / 'report.md'} and {Path(out) / 'results.json'} ({results['elapsed_s']:.1f} s)")
    return results


def _run(machine: Machine, out: Path, *, radius: float, target: float, seed: int, mc_samples: int, log, say,
         search, t0: float) -> dict[str, Any]:
    """The steps of :func:`reproduce`, writing into the staging folder ``out``."""
    fig_dir = out / "figures"
    results: dict[str, Any] = {"model": machine.source, "radius": radius, "target": target, "seed": seed}

    log("workspace analysis (paper §3.1) ...")
    say("workspace analysis")
    ws = workspace_analysis(machine, fig_dir)
    mp = ws.data["max_pose"]
    log("  " + ws.text.replace("\n", "\n  "))
    orient = orientation_analysis(machine, fig_dir, station=mp["station"], fixed=mp["pose"])
    log("  " + orient.text.replace("\n", "\n  "))
    log("sensitivity (paper §3.2) ...")
    say("sensitivity")
    sens = sensitivity_analysis(machine, mp["station"], mp["pose"], "primary", fig_dir)
    log("  " + sens.text.replace("\n", "\n  "))
    results["workspace"], results["sensitivity"] = ws.data, sens.data
    results["orientation"] = orient.data
    results["sensitivity_text"] = sens.text

    log("accuracy synthesis (paper §4) ...")
    say(f"critical pose, then Table 1: the paper's procedure and {mc_samples:,d}-sample Monte Carlo per scheme")
    crit = synthesis.critical_pose(machine, "primary", radius=radius)
    results["critical_pose"] = crit.to_dict()
    rows = table1(machine, pose_station=crit.station, pose=crit.pose, radius=radius, seed=seed, mc_samples=mc_samples)
    results["table1"] = rows
    figs = dict(ws.figures, **orient.figures, **sens.figures)
    figs.update(sampling_figures(machine, crit, radius=radius, seed=seed, fig_dir=fig_dir))
    results["seeds"] = seeds_used(seed, list(rows))
    for name, r in rows.items():
        log(f"  {name:16s} exact {r['exact']:.4f}   paper's procedure {r['procedure']['p']:.4f}   "
            f"MC {r['monte_carlo']['p']:.4f}   paper {r['paper'] if r['paper'] is not None else '—'}")

    log("least-cost allocation ...")
    say("least-cost allocation at the paper's setting")
    best = design.allocate(machine, target=target, radius=radius, mc_samples=mc_samples, seed=seed,
                           progress=search("allocation"))
    say("robust allocation, every station")
    robust = design.allocate(machine, target=target, radius=radius, robust=True, mc_samples=mc_samples, seed=seed + 1,
                             progress=search("robust allocation"))
    say("whole-machine yield (Monte Carlo)")
    yield_mc = montecarlo.machine_yield(machine, robust.grades, pose=robust.critical.pose, radius=radius,
                                        samples=200_000, seed=seed)
    yield_sec = machine_yield_section(machine, robust.grades, radius=radius,
                                      samples=min(mc_samples, 200_000), seed=seed)
    # The optimum's grades drawn with each error shape, against the one Gaussian exact P.
    shapes = (distribution_comparison(machine, best.grades, station=best.critical.station, pose=best.critical.pose,
                                      radius=radius, samples=min(mc_samples, 200_000), seed=seed).data
              if mc_samples else None)
    rare = (rare_failures(machine, best.grades, station=best.critical.station, pose=best.critical.pose, seed=seed)
            if mc_samples else None)
    problem = design.build_problem(machine, best.constraints, target=target, radius=radius)
    targets = list(np.round(np.linspace(0.55, 0.85, 13), 4))
    say(f"Pareto front, {len(targets)} targets")
    front = pareto_front(problem, targets, progress=search("pareto"))
    scheme_points = {n: {"cost": r["cost"], "probability": synthesis.probability(
        machine, n, station=best.critical.station, pose=best.critical.pose, radius=radius)} for n, r in rows.items()}
    figs["pareto"] = str(pareto_figure(front, scheme_points, fig_dir / "pareto.png", radius=radius, target=target,
                                       optimum=(best.probability, best.cost)))
    results["allocation"] = {
        "paper_setting": best.to_dict(), "robust_all_stations": robust.to_dict(),
        "robust_machine_yield": yield_mc, "machine_yield": yield_sec.data, "machine_yield_text": yield_sec.text,
        "pareto": [p.to_dict() for p in front], "schemes": scheme_points, "distributions": shapes,
        "rare_failures": rare,
    }
    log(f"  optimum {_grades(best.grades)}: cost {best.cost:.1f}, P {best.probability:.4f}"
        f" ({'proven optimal' if best.optimal else 'not proven optimal'})")
    log(f"  robust  {_grades(robust.grades)}: cost {robust.cost:.1f}, worst-station P {robust.probability:.4f}")

    findings = _findings(ws.data, sens.data, rows, orient.data)
    results["findings"] = [dict(claim=c, model=m, verdict=v) for c, m, v in findings]
    results["figures"] = {k: str(Path(v).relative_to(out)) for k, v in figs.items()}
    results["elapsed_s"] = time.perf_counter() - t0
    write_json(out / "results.json", results)
    write_text(out / "report.md", render(machine, results, rows, findings, best, robust, yield_mc))
    return results


def _seeds_text(seeds: dict[str, Any], n_mc: int) -> str:
    proc, mc = seeds["table1_procedure"], seeds["table1_monte_carlo"]
    span = lambda d: (f"{min(d.values())}–{max(d.values())}" if len(d) > 1 else f"{next(iter(d.values()))}")  # noqa: E731
    return (f"Seeds: the paper's procedure in Table 1 uses seeds {span(proc)} (one per row, in table order), the "
            f"{n_mc:,d}-sample Monte Carlo seeds {span(mc)}; Figs. 7–8 seed {seeds['figures_7_8']}; the optimum's "
            f"Monte Carlo seed {seeds['optimum_monte_carlo']}, the robust design's {seeds['robust_monte_carlo']}, "
            f"the machine yield's {seeds['machine_yield']}. The README's Table 1 states the same seeds.")


def _yield_text(yield_mc: dict[str, Any], target: float) -> str:
    """The whole-machine yield and what it means beside the per-station probabilities."""
    per = yield_mc.get("per_station", {})
    independent = float(np.prod(list(per.values()))) if per else float("nan")
    n = len(per)
    return (
        f"Whole-machine yield: {yield_mc['p']:.4f} [{yield_mc['ci'][0]:.4f}, {yield_mc['ci'][1]:.4f}] "
        f"({yield_mc['samples']:,d} Monte Carlo draws, seed {yield_mc['seed']}, every station at "
        f"{_pose(yield_mc['pose'])}): the share of machines built to these grades on which all {n} stations are "
        f"within r at once. "
        + ("Each station alone meets the target " if per and min(per.values()) >= target else
           "Station by station ")
        + f"(per-station shares {', '.join(f'{v:.3f}' for v in per.values())}), but a machine passes only if all of "
        f"them do. The stations share the slides, so their errors are correlated: the yield is "
        f"{'above' if yield_mc['p'] > independent else 'not above'} the {independent:.4f} that independent "
        f"stations would give, and below any single station's share. A yield "
        f"target would need its own (much tighter) allocation; the report's target is per station, as in the paper."
    )


def render(machine, results, rows, findings, best, robust, yield_mc) -> str:
    """The Markdown report."""
    f = results["figures"]
    crit = results["critical_pose"]
    mp = results["workspace"]["max_pose"]
    cal = machine.calibration
    n_mc = next(iter(rows.values()))["monte_carlo"]["samples"]
    opt_rows = []
    for name, r in rows.items():
        mc = r["monte_carlo"]
        opt_rows.append(f"| {name} | {_grades(r['grades'])} | {r['cost']:.1f} | "
                        f"{r['exact']:.4f} | {mc['p']:.4f} | {'yes' if r['exact'] >= results['target'] else 'no'} |")
    bmc = best.monte_carlo
    if bmc:
        opt_rows.append(f"| **optimum** | {_grades(best.grades)} | **{best.cost:.1f}** | "
                        f"{best.probability:.4f} | {bmc.p:.4f} | yes |")
    rel = best.relaxation or {}
    angle = next((v for v in mp["pose"] if machine.variables[v].kind == "angle"), None)
    own = {n: r["own_critical"] for n, r in rows.items()}
    same_grades = dict(robust.grades) == dict(best.grades)
    lines = [
        f"# {machine.name}: the paper reproduced, then optimised",
        "",
        f"Model: `{Path(machine.source).name}`. Limit r = {results['radius']} mm, target P ≥ {results['target']}. "
        f"Run time {results['elapsed_s']:.1f} s.",
        "",
        _seeds_text(results["seeds"], n_mc),
        "",
        "The reference machine is a reconstruction: the paper gives topology, ranges and grades but no dimensions "
        "or tolerance values. Every dimension in the model file carries its reason.",
        f"Calibrated constant(s): {', '.join(cal.constants) or 'none'} — target: {cal.target or '—'}; method: {cal.method or '—'}.",
        "Everything else below is a prediction.",
        "",
        "## 1. Error distribution over the workspace (paper §3.1)",
        "",
        f"Deterministic error vector: scheme `{machine.budget.scheme}`, every parameter at "
        f"{machine.budget.fraction:g} × its half band (3σ), signs from the model file.",
        f"Max-error pose: station {mp['station']}, {_pose(mp['pose'])}: e_v = {mp['value']:.4f} mm "
        f"(paper: chain {paper.MAX_ERROR['station']}, z at the {paper.MAX_ERROR['z'].replace(' of travel', '')}, "
        f"c = {paper.MAX_ERROR['c_deg']:g}°, {paper.MAX_ERROR['value_mm']:g} mm under its own, unpublished, error values).",
        "It is the largest e_v of a grid of poses, refined by a local optimiser; Fig. 3 and the error map mark this "
        "refined pose, while their curves and cells are drawn on coarser grids, so the largest value drawn can sit "
        "a grid step away from it.",
        "",
        f"![Fig. 3]({f.get('fig3_angle', '')})",
        f"![Fig. 3(b)]({f.get('fig3b_orientation', '')})",
        f"![Fig. 4]({f.get('fig4_lengths', '')})",
        f"![Fig. 5]({f.get('fig5_stations', '')})",
        f"![error map]({f.get('error_map', '')})",
        "",
        "## 2. Sensitivity (paper §3.2, Eq. 6)",
        "",
        "```",
        results["sensitivity_text"],
        "```",
        f"![Fig. 6]({f.get('fig6_sensitivity', '')})",
        f"![variance contributions]({f.get('variance', '')})",
        f"![convergence]({f.get('convergence', '')})",
        "",
        "## 3. The paper's findings, checked",
        "",
        "| paper | this model | verdict |",
        "|---|---|---|",
        *[f"| {c} | {m} | {v} |" for c, m, v in findings],
        "",
        "Sensitivity labels: the paper's `t1a2y` is the y offset between bodies t1 and a2, the model's "
        "`a2-t1.pos.ey`; a rank is the place among all parameters of that kind, by |S_k|.",
        "",
        "## 4. Accuracy synthesis: Table 1 side by side (paper §4)",
        "",
        f"All schemes at the statistically critical pose of the primary scheme: station {crit['station']}, "
        f"{_pose(crit['pose'])}.",
        "",
        "The statistically critical pose is the pose of the lowest P(e_v ≤ r) for the random errors of a scheme; "
        f"it is not the max-error pose of §1 ({angle} = {mp['pose'][angle]:.4g}), which is the largest e_v of one "
        "deterministic error vector with signed values. P depends only on the covariance, which has no signs. "
        "Each grade assignment has its own critical pose: "
        + "; ".join(f"{n}: station {o['station']}, {_pose(o['pose'])}" for n, o in own.items())
        + (f"; the optimum of §5: station {best.critical.station}, {_pose(best.critical.pose)}." if angle else "."),
        "",
        _table1_markdown(rows, results["target"]),
        f"![Fig. 7]({f['fig7_parameters']})",
        f"![Fig. 8]({f['fig8_volumetric']})",
        "",
        "## 5. Least-cost grades (what the paper did by hand)",
        "",
        "Costs are the model file's stated assumption (reciprocal cost–tolerance model, relative units). "
        "Cost of each component at each grade:",
        "",
        *grade_cost_table(machine),
        "",
        f"| scheme | grades | cost | exact P | MC P ({n_mc:,d}) | meets target |",
        "|---|---|---|---|---|---|",
        *opt_rows,
        "",
        f"The optimum is {'proven least-cost' if best.optimal else 'the best found (not proven optimal)'}: "
        f"{best.allocation.iterations} solves ({best.allocation.solver}), {_cuts_text(best.allocation.cuts)}, "
        f"{best.exact_time_s:.2f} s of exact search; its own critical pose is station {best.critical.station}, "
        f"{_pose(best.critical.pose)}."
        + (f" Monte Carlo on the nonlinear model: {bmc.p:.4f} [{bmc.ci[0]:.4f}, {bmc.ci[1]:.4f}]." if bmc else ""),
        "",
        f"Continuous relaxation (Clarabel), with grades allowed to vary continuously between catalogue grades: "
        f"no design at all, discrete or continuous, meets the target below {rel.get('lower_bound', float('nan')):.1f} "
        f"(a certified lower bound); the best continuous design found costs "
        f"{rel.get('continuous_cost', float('nan')):.1f}, so restricting to catalogue grades costs "
        f"{(rel.get('cost_lost_to_discrete') or float('nan')):.1f}. The bound lies "
        f"{(rel.get('gap_to_lower_bound') or float('nan')):.1f} below the optimum because it uses only a necessary "
        f"condition for P ≥ target; the optimum's optimality is proven by the exact search, not by this bound.",
        "",
        f"Robust design, every station at its own critical pose: {_grades(robust.grades)}, cost {robust.cost:.1f}, "
        f"worst-station P {robust.probability:.4f}."
        + (f" It ties the plain optimum (same grades, same cost): the optimum's worst station is station "
           f"{best.critical.station}, and with these grades every other station already meets the target, so "
           f"asking for all stations costs nothing more." if same_grades else
           f" It differs from the plain optimum and costs {robust.cost - best.cost:+.1f} more: some station other "
           f"than {best.critical.station} needs tighter grades."),
        "",
        _yield_text(yield_mc, results["target"]),
        "",
        results["allocation"].get("machine_yield_text", ""),
        "",
        *((["### What the Gaussian assumption costs (the optimum's grades)", "",
            *distribution_markdown(results["allocation"]["distributions"]), ""])
          if results["allocation"].get("distributions") else []),
        *((["### Rare failures: importance sampling against the exact first order (the optimum's grades)", "",
            *rare_failure_markdown(results["allocation"]["rare_failures"]), ""])
          if results["allocation"].get("rare_failures") else []),
        f"![Pareto]({f['pareto']})",
        "",
        "The Pareto figure: the least cost for each probability target (staircase), the named schemes, the target "
        f"P ≥ {results['target']} (dotted) and the optimum (star).",
        "",
    ]
    return "\n".join(lines)
