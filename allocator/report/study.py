"""``allocator report``: the whole study of any machine model in one folder.

Workspace analysis, the orientation of the tool frame, sensitivity, the synthesis of every named scheme, the least-cost
allocation with the named schemes beside it, and the Pareto front; ``report.md``,
``results.json`` and the figures. A model without cost models gets every section but the
allocation, and the report says why. The folder is built aside and moved into place when
complete, so a failed or interrupted run leaves an earlier report untouched.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import numpy as np

from allocator import synthesis
from allocator.allocation import design, pareto_front
from allocator.errors import AllocatorError, InfeasibleError
from allocator.model import load_model
from allocator.model.machine import Machine
from allocator.report.figures_allocation import pareto_figure
from allocator.report.io import StagedFolder, write_json, write_text
from allocator.report.sections import (distribution_comparison, distribution_markdown, grade_cost_table,
                                       rare_failure_markdown, rare_failures,
                                       orientation_analysis, sensitivity_analysis, workspace_analysis)
from allocator.synthesis import montecarlo

DEFAULT_TARGET = 0.667
DEFAULT_RADIUS = 0.05


def _pose(p: dict[str, float]) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in p.items())


def _grades(g: dict[str, int]) -> str:
    return ", ".join(f"{k}={v}" for k, v in g.items())


def pareto_targets(target: float, n: int = 13) -> list[float]:
    """``n`` targets spread around ``target``, inside (0, 1)."""
    lo = max(0.05, target - 0.15)
    hi = min(0.995, target + 0.15)
    return [float(t) for t in np.round(np.linspace(lo, hi, n), 4)]


def scheme_synthesis(machine: Machine, *, radius: float, seed: int, mc_samples: int) -> dict[str, dict[str, Any]]:
    """Every named scheme at its own critical pose: exact P, Monte Carlo P, cost when known."""
    priced = not design.missing_cost_models(machine)
    rows: dict[str, dict[str, Any]] = {}
    for i, (name, grades) in enumerate(machine.schemes.items()):
        crit = synthesis.critical_pose(machine, name, radius=radius)
        row: dict[str, Any] = {"grades": dict(grades), "critical": crit.to_dict(), "exact": crit.probability,
                               "cost": design.scheme_cost(machine, grades) if priced else None}
        if mc_samples:
            row["monte_carlo"] = montecarlo.simulate(machine, name, station=crit.station, pose=crit.pose,
                                                     radius=radius, samples=mc_samples, seed=seed + i).to_dict()
        rows[name] = row
    return rows


def _allocation(machine: Machine, fig_dir: Path, *, target: float, radius: float, seed: int,
                mc_samples: int, progress: Any = None) -> tuple[dict[str, Any], dict[str, str]]:
    search = getattr(progress, "search", lambda what: None)
    missing = design.missing_cost_models(machine)
    if missing:
        return {"skipped": f"components {', '.join(missing)} have no cost model: add cost = {{ model = ... }} "
                           "to each component's table to get the least-cost allocation"}, {}
    try:
        best = design.allocate(machine, target=target, radius=radius, mc_samples=mc_samples, seed=seed,
                               progress=search("allocation"))
    except InfeasibleError as exc:
        return {"skipped": f"the target is unreachable: {exc}"}, {}
    best.comparisons = design.compare_schemes(machine, best, radius)
    problem = design.build_problem(machine, best.constraints, target=target, radius=radius)
    targets = pareto_targets(target)
    if progress is not None:
        progress(f"Pareto front, {len(targets)} targets")
    front = pareto_front(problem, targets, progress=search("pareto"))
    schemes = {n: {"cost": c["cost"], "probability": c["probability"]} for n, c in best.comparisons.items()}
    figs = {"pareto": str(pareto_figure(front, schemes, fig_dir / "pareto.png", radius=radius, target=target,
                                        optimum=(best.probability, best.cost)))}
    return {"design": best.to_dict(), "pareto": [p.to_dict() for p in front]}, figs


def study(
    model: str | Path,
    out: str | Path,
    *,
    target: float = DEFAULT_TARGET,
    radius: float = DEFAULT_RADIUS,
    seed: int = 0,
    mc_samples: int = 200_000,
    log: Callable[[str], Any] = print,
    progress: Any = None,
) -> dict[str, Any]:
    """Run the whole study of ``model`` and write ``report.md``, ``results.json`` and figures into ``out``.

    Parameters
    ----------
    model
        A built-in model name or a model file.
    out
        Output folder; its previous report stays whole until the new one is complete.
    target, radius
        Probability target and limit on e_v (mm) of the synthesis and the allocation.
    seed, mc_samples
        Monte Carlo seed and sample count (0 skips Monte Carlo).
    progress
        Optional progress sink (``allocator.cli.progress.Progress``): called with a line
        before each long step; its ``search(what)`` gives the exact searches' callback.

    Returns
    -------
    dict
        The content of ``results.json``.
    """
    if not 0 < target < 1:
        raise AllocatorError(f"target: found {target}; allowed: a probability strictly between 0 and 1")
    if not (np.isfinite(radius) and radius > 0):
        raise AllocatorError(f"radius: found {radius}; allowed: a finite limit > 0 mm")
    t0 = time.perf_counter()
    machine = load_model(model)
    results: dict[str, Any] = {"model": machine.source, "name": machine.name, "radius": radius,
                               "target": target, "seed": seed, "mc_samples": mc_samples}
    say = progress if progress is not None else (lambda message: None)
    with StagedFolder(out) as stage:
        fig_dir = stage / "figures"
        log("workspace analysis ...")
        say("workspace analysis")
        ws = workspace_analysis(machine, fig_dir)
        log("  " + ws.text.replace("\n", "\n  "))
        mp = ws.data["max_pose"]
        log("orientation of the tool frame ...")
        orient = orientation_analysis(machine, fig_dir, station=mp["station"], fixed=mp["pose"])
        log("  " + orient.text.replace("\n", "\n  "))
        log("sensitivity ...")
        say("sensitivity")
        sens = sensitivity_analysis(machine, mp["station"], mp["pose"], machine.budget.scheme, fig_dir)
        log("  " + sens.text.replace("\n", "\n  "))
        log("synthesis of every scheme ...")
        say(f"critical pose and Monte Carlo of {len(machine.schemes)} scheme(s)")
        schemes = scheme_synthesis(machine, radius=radius, seed=seed, mc_samples=mc_samples)
        for name, row in schemes.items():
            log(f"  {name:16s} exact P {row['exact']:.4f} at station {row['critical']['station']}")
        shapes = None
        if mc_samples and schemes:
            # At the budget scheme's critical pose (else the first scheme's): the same grades
            # drawn with each error shape, against the one Gaussian exact P.
            name = machine.budget.scheme if machine.budget.scheme in schemes else next(iter(schemes))
            crit = schemes[name]["critical"]
            shapes = distribution_comparison(machine, name, station=crit["station"], pose=crit["pose"],
                                             radius=radius, samples=min(mc_samples, 200_000), seed=seed).data
            shapes["scheme"] = name
            rare = rare_failures(machine, name, station=crit["station"], pose=crit["pose"], seed=seed)
            if rare is not None:
                rare["scheme"] = name
            shapes["rare_failures"] = rare
        log("least-cost allocation ...")
        say("least-cost allocation")
        allocation, alloc_figs = _allocation(machine, fig_dir, target=target, radius=radius, seed=seed,
                                             mc_samples=mc_samples, progress=progress)
        log("  " + (allocation.get("skipped") or
                    f"optimum {_grades(allocation['design']['grades'])} cost {allocation['design']['cost']:.1f}"))
        figs = {**ws.figures, **orient.figures, **sens.figures, **alloc_figs}
        results.update(workspace=ws.data, workspace_text=ws.text, orientation=orient.data,
                       orientation_text=orient.text, sensitivity=sens.data,
                       sensitivity_text=sens.text, schemes=schemes, distributions=shapes,
                       allocation=allocation,
                       figures={k: str(Path(v).relative_to(stage)) for k, v in figs.items()})
        results["elapsed_s"] = time.perf_counter() - t0
        write_json(stage / "results.json", results)
        write_text(stage / "report.md", render(machine, results))
    log(f"wrote {Path(out) / 'report.md'} and {Path(out) / 'results.json'} ({results['elapsed_s']:.1f} s)")
    return results


def render(machine: Machine, results: dict[str, Any]) -> str:
    """The Markdown report of :func:`study`."""
    f = results["figures"]
    mp = results["workspace"]["max_pose"]
    target, radius = results["target"], results["radius"]
    variables = ", ".join(f"{v.name} [{v.lower:g}, {v.upper:g}] {v.unit}" for v in machine.variables.values())
    lines = [
        f"# {machine.name}: accuracy study",
        "",
        f"Model `{Path(machine.source).name}`: {len(machine.stations)} station(s), {len(machine.variables)} "
        f"variable(s) ({variables}), {len(machine.parameters)} error parameters, {len(machine.components)} "
        f"components, schemes {', '.join(machine.schemes)}. Limit r = {radius:g} mm, target P ≥ {target:g}, "
        f"Run time {results['elapsed_s']:.1f} s.",
        "",
        (f"Seeds: the Monte Carlo of the i-th scheme (in the order below, from 0) uses seed {results['seed']} + i, "
         f"the optimum's seed {results['seed']}; {results['mc_samples']:,d} samples each."
         if results.get("mc_samples") else "Monte Carlo skipped (0 samples)."),
        "",
        "## 1. Error over the workspace",
        "",
        f"Deterministic error vector: scheme `{machine.budget.scheme}`, every parameter at "
        f"{machine.budget.fraction:g} × its half band, signs from the model file. Max-error pose: station "
        f"{mp['station']}, {_pose(mp['pose'])}: e_v = {mp['value']:.4f} mm.",
        "",
        "```",
        results["workspace_text"],
        "```",
        *[f"![{k}]({v})" for k, v in f.items()
          if not k.startswith(("fig3b", "fig6", "variance", "convergence", "pareto"))],
        "",
        "## 2. Orientation of the tool frame",
        "",
        "The exact orientation error ε = log(R_act R_nomᵀ)^∨ of the tool frame seen from the part, and the "
        "tool-axis deviation (the angle between actual and nominal tool axis), along one variable through the "
        "max-error pose, at the same error vector.",
        "",
        "```",
        results["orientation_text"],
        "```",
        *[f"![{k}]({v})" for k, v in f.items() if k.startswith("fig3b")],
        "",
        "## 3. Sensitivity (Eq. 6) and variance contributions",
        "",
        "```",
        results["sensitivity_text"],
        "```",
        *[f"![{k}]({v})" for k, v in f.items() if k.startswith(("fig6", "variance", "convergence"))],
        "",
        "## 4. Synthesis of the named schemes",
        "",
        "Each scheme at its own statistically critical pose (the pose of least P over every station).",
        "",
        "| scheme | grades | cost | station | pose | exact P | Monte Carlo P [95 % CI] | meets target |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for name, r in results["schemes"].items():
        mc = r.get("monte_carlo")
        mc_text = f"{mc['p']:.4f} [{mc['ci'][0]:.4f}, {mc['ci'][1]:.4f}]" if mc else "—"
        cost = f"{r['cost']:.1f}" if r["cost"] is not None else "—"
        lines.append(f"| {name} | {_grades(r['grades'])} | {cost} | {r['critical']['station']} | "
                     f"{_pose(r['critical']['pose'])} | {r['exact']:.4f} | {mc_text} | "
                     f"{'yes' if r['exact'] >= target else 'no'} |")
    if results.get("distributions"):
        lines += ["", f"### What the Gaussian assumption costs (scheme {results['distributions']['scheme']})", "",
                  *distribution_markdown(results["distributions"])]
        if results["distributions"].get("rare_failures"):
            lines += ["", f"### Rare failures (scheme {results['distributions']['scheme']})", "",
                      *rare_failure_markdown(results["distributions"]["rare_failures"])]
    lines += ["", "## 5. Least-cost grades", ""]
    alloc = results["allocation"]
    if "skipped" in alloc:
        lines.append(f"Not computed: {alloc['skipped']}.")
    else:
        d = alloc["design"]
        mc = d.get("monte_carlo")
        a = d["allocation"]
        lines += [
            f"Least cost for P(e_v ≤ {radius:g} mm) ≥ {target:g}: **{_grades(d['grades'])}**, cost **{d['cost']:.1f}**, "
            f"exact P {d['probability']:.4f} at its own critical pose (station {d['critical']['station']}, "
            f"{_pose(d['critical']['pose'])})"
            + (f"; Monte Carlo {mc['p']:.4f} [{mc['ci'][0]:.4f}, {mc['ci'][1]:.4f}]" if mc else "") + ".",
            (f"Proven optimal ({a['iterations']} master solves, {d['exact_time_s']:.2f} s of exact search over "
             f"{d['pose_rounds']} pose round(s))." if d["optimal"] else
             f"Not proven optimal: the search stopped at its time limit with the best grades found, a certified "
             f"lower bound {a.get('lower_bound', float('nan')):.1f} and a gap of {100 * (a.get('gap') or 0):.1f} %."),
            "",
            "Cost of each component at each grade (the model file's cost models):",
            "",
            *grade_cost_table(machine),
            "",
            "| scheme | cost | P at its critical pose | meets target | optimum saves |",
            "|---|---|---|---|---|",
            *[f"| {n} | {c['cost']:.1f} | {c['probability']:.4f} | {'yes' if c['probability'] >= target else 'no'} | "
              f"{c['cost'] - d['cost']:+.1f} |" for n, c in d["comparisons"].items()],
            "",
            "Least cost against the target (the constraint poses of the optimum):",
            "",
            "| target | least cost | P | proven | grades |",
            "|---|---|---|---|---|",
        ]
        for p in alloc["pareto"]:
            if p["feasible"]:
                res = p["result"]
                proven = "yes" if res.get("optimal") else f"no (gap {100 * (res.get('gap') or 0):.1f} %)"
                lines.append(f"| {p['target']:.4f} | {p['cost']:.1f} | {p['probability']:.4f} | {proven} | "
                             f"{_grades(p['grades'])} |")
            else:
                lines.append(f"| {p['target']:.4f} | unreachable | — | — | — |")
        if "pareto" in f:
            lines += ["", f"![pareto]({f['pareto']})"]
    return "\n".join(lines) + "\n"
