"""The analysis sections shared by ``allocator analyze``, ``sensitivity`` and ``reproduce``."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from allocator.report import figures
from allocator.analysis import sensitivity
from allocator.analysis import orientation
from allocator.analysis import workspace
from ..model.machine import Machine
from allocator.model.tolerances import budget_vector
from allocator.kinematics.errormodel import error_model
from allocator.kinematics.transforms import is_angular


@dataclass
class Section:
    """Data, figures and Markdown of one report section."""

    data: dict[str, Any]
    text: str
    figures: dict[str, str] = field(default_factory=dict)


def _fmt_pose(pose: Mapping[str, float]) -> str:
    return ", ".join(f"{k} = {v:.4g}" for k, v in pose.items())


def scheme_label(machine: Machine, scheme: str | Mapping[str, int]) -> str:
    """How a text or a figure names a grade assignment: its scheme name, else what differs from one.

    The CLI resolves ``--scheme`` plus ``--grade`` into a full mapping; a mapping equal to a
    named scheme is that scheme, any other is named by its differences from the closest one.
    """
    if isinstance(scheme, str):
        return scheme
    grades = dict(scheme)
    for name, named in machine.schemes.items():
        if dict(named) == grades:
            return name
    if not machine.schemes:
        return "grades " + ", ".join(f"{k}={v}" for k, v in grades.items())
    base, named = min(machine.schemes.items(),
                      key=lambda kv: sum(kv[1].get(k) != v for k, v in grades.items()))
    diff = [f"{k}={v}" for k, v in grades.items() if named.get(k) != v]
    return f"{base} with " + ", ".join(diff)


def largest_jacobian_entries(jacobian: Mapping[str, Sequence[float]], top: int = 5) -> dict[str, list[tuple[str, str, float]]]:
    """The ``top`` largest |∂e_i/∂δ_k| among linear and among angular parameters.

    The two kinds are ranked apart because their units differ (mm/mm against mm/rad).
    Each entry is (parameter, component x|y|z, value).
    """
    out: dict[str, list[tuple[str, str, float]]] = {"linear": [], "angular": []}
    for name, column in jacobian.items():
        for axis, value in zip("xyz", column):
            out["angular" if is_angular(name) else "linear"].append((name, axis, float(value)))
    return {kind: sorted(rows, key=lambda r: -abs(r[2]))[:top] for kind, rows in out.items()}


def grade_cost_table(machine: Machine) -> list[str]:
    """Markdown: the cost of every component at every grade of its range (the model file's cost model)."""
    from allocator.allocation.design import component_cost

    grades = sorted({g for c in machine.components.values() for g in c.grade_values})
    lines = ["| component | " + " | ".join(f"grade {g}" for g in grades) + " |",
             "|---|" + "---|" * len(grades)]
    for comp in machine.components.values():
        cells = [f"{component_cost(comp, g, machine.source):.1f}" if g in comp.grade_values else "—" for g in grades]
        lines.append(f"| {comp.name} | " + " | ".join(cells) + " |")
    return lines


def pose_analysis(machine: Machine, station: str, pose: Mapping[str, float]) -> Section:
    """Error, e_v and the Jacobian (keyed by parameter) at one pose, for the budget vector."""
    model = error_model(machine, station)
    delta = budget_vector(machine)
    err = model.error(pose, delta)
    data = {
        "station": model.station.name,
        "pose": dict(pose),
        "budget": {"scheme": machine.budget.scheme, "fraction": machine.budget.fraction},
        "error": {"x": float(err[0]), "y": float(err[1]), "z": float(err[2])},
        "volumetric_error": float((err @ err) ** 0.5),
        "first_order_error": dict(zip("xyz", (model.jacobian(pose) @ model.delta_vector(delta)).tolist())),
        "jacobian": model.jacobian_by_name(pose),
    }
    # Orientation of the tool frame, exact at the budget vector like `error` (rad, part frame).
    eps = model.orientation_error(pose, delta)
    dev = model.tool_axis_deviation(pose, delta)
    data["orientation_error"] = eps.tolist()
    data["orientation_jacobian"] = model.orientation_jacobian_by_name(pose)
    data["tool_axis_deviation"] = float(dev)
    text = (
        f"station {data['station']} at {_fmt_pose(pose)} (budget: scheme {machine.budget.scheme}, "
        f"{machine.budget.fraction:g} x half band)\n"
        f"  e = ({err[0]:+.5f}, {err[1]:+.5f}, {err[2]:+.5f}) mm   e_v = {data['volumetric_error']:.5f} mm\n"
        f"  orientation error = ({eps[0] * 1e6:+.3f}, {eps[1] * 1e6:+.3f}, {eps[2] * 1e6:+.3f}) urad   "
        f"tool-axis deviation = {dev * 1e6:.3f} urad"
    )
    largest = largest_jacobian_entries(data["jacobian"])
    for kind, unit in (("linear", "mm/mm"), ("angular", "mm/rad")):
        if largest[kind]:
            text += (f"\n  largest Jacobian entries, {kind} parameters ({unit}): "
                     + ", ".join(f"de_{a}/d[{p}] {v:+.4g}" for p, a, v in largest[kind]))
    return Section(data, text)


def orientation_analysis(
    machine: Machine, out: Path | None, *, station: str | None = None, fixed: Mapping[str, float] | None = None,
    variable: str | None = None,
) -> Section:
    """Angular error of the tool frame along one variable (the paper's Fig. 3(b)), budget vector.

    ``station`` defaults to the first; ``fixed`` holds the other variables (default: that
    station's max-error pose); ``variable`` defaults to the last angle variable, else the first.
    """
    st = machine.station(station if station is not None else 1).name
    sw = orientation.orientation_sweep(machine, st, variable, fixed=fixed)
    figs: dict[str, str] = {}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        figs["fig3b_orientation"] = str(figures.fig3b_orientation(sw, out / f"fig3b_orientation_vs_{sw.variable}.png",
                                                                   units=units(machine)))
    mx = sw.maxima()
    u = sw.unit
    text = "\n".join([
        f"orientation error along {sw.variable}, station {sw.station} ({_fmt_pose(sw.fixed)}):",
        f"  max eps_x {mx['x']['max_rad'] * 1e6:.2f} urad at {sw.variable} = {mx['x']['at_max']:.4g} {u}; "
        f"max eps_y {mx['y']['max_rad'] * 1e6:.2f} urad at {mx['y']['at_max']:.4g} {u}; "
        f"eps_z {mx['z']['min_rad'] * 1e6:.2f}..{mx['z']['max_rad'] * 1e6:.2f} urad",
        (f"  tool-axis deviation {mx['tilt']['max_rad'] * 1e6:.2f} urad, constant along {sw.variable}"
         if mx["tilt"]["constant"] else
         f"  max tool-axis deviation {mx['tilt']['max_rad'] * 1e6:.2f} urad at {mx['tilt']['at_max']:.4g} {u}"),
    ])
    return Section({"orientation_sweep": sw.to_dict()}, text, figs)


def units(machine: Machine) -> dict[str, str]:
    """Unit label of every joint variable, for figure titles."""
    return {v: machine.variables[v].unit for v in machine.variable_names}


def map_variables(machine: Machine, station: str) -> tuple[tuple[str, str] | None, dict[str, Any]]:
    """The two most influential variables for the error map (:func:`workspace.influence`).

    The pair is drawn with an angle on the rows when it holds one (as the paper's maps),
    else in machine order. One variable: no map (its sweep is the whole workspace).
    """
    names = list(machine.variable_names)
    if len(names) < 2:
        return None, {"variables": None, "reason": "one joint variable: its sweep covers the whole workspace"}
    infl = workspace.influence(machine, station)
    pair = sorted(infl.order[:2], key=names.index)
    angles = [v for v in pair if machine.variables[v].kind == "angle"]
    if len(angles) == 1:
        pair = [angles[0]] + [v for v in pair if v != angles[0]]
    return (pair[0], pair[1]), {"variables": list(pair), "chosen_by": infl.to_dict()}


def workspace_analysis(
    machine: Machine, out: Path | None, *, stations: list[str] | None = None, grid: Any = None,
) -> Section:
    """Max-error pose, station comparison, sweeps (Figs. 3–5) and an error map, for any number of variables.

    ``grid`` overrides the default point designs of the max-error search and the station
    comparison (see :func:`workspace.max_error_pose`). Each variable is swept with the others
    held at the max-error pose; the map is drawn over the two most influential variables.
    """
    best = workspace.max_error_pose(machine, stations=stations, grid=grid)
    comparison = workspace.compare_stations(machine, stations=stations, grid=grid)
    st = best.station
    angle = next((v for v in machine.variable_names if machine.variables[v].kind == "angle"), None)
    lengths = [v for v in machine.variable_names if machine.variables[v].kind == "length"]
    sweeps = {v: workspace.sweep(machine, st, v, fixed=best.pose) for v in machine.variable_names}
    pair, map_info = map_variables(machine, st)
    data: dict[str, Any] = {
        "budget": {"scheme": machine.budget.scheme, "fraction": machine.budget.fraction},
        "max_pose": best.to_dict(),
        "stations": comparison.to_dict(),
        "sweeps": {v: s.to_dict() for v, s in sweeps.items()},
        "error_map": map_info,
    }
    figs: dict[str, str] = {}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        u = units(machine)
        if angle:
            figs["fig3_angle"] = str(figures.fig3(sweeps[angle], out / "fig3_error_vs_angle.png", units=u,
                                                  peak=(best.pose[angle], best.value)))
        if len(lengths) >= 2:
            figs["fig4_lengths"] = str(figures.fig4(sweeps[lengths[0]], sweeps[lengths[1]],
                                                    out / "fig4_error_vs_slides.png", units=u))
        figs["fig5_stations"] = str(figures.fig5(comparison, out / "fig5_stations.png", include_ev=True))
        if pair is not None:
            a, b = pair
            emap = workspace.error_map(machine, st, a, b, fixed=best.pose)
            map_info["max_e_v_mm"] = float(emap.ev.max())
            # The map's fixed variables are the max-error pose's, so that pose lies on the map.
            figs["error_map"] = str(figures.error_map_figure(emap, out / f"error_map_{a}_{b}.png", units=u,
                                                             peak=(best.pose, best.value)))
    largest = comparison.largest if hasattr(comparison, "largest") else None
    lines = [
        f"max-error pose: station {best.station} at {_fmt_pose(best.pose)}: e_v = {best.value:.5f} mm "
        f"(grid best {best.grid_best['value']:.5f} mm at station {best.grid_best['station']})",
        "per-station maxima (mm):  " + "  ".join(
            f"{s}: {m['v']:.4f}" for s, m in comparison.maxima.items()
        ),
    ]
    if largest is not None:
        lines.append(f"largest chain: {largest}")
    if best.design is not None and best.design.kind != "tensor":
        lines.append(f"search design: {best.design.text()} + box corners per station; "
                     f"comparison: {comparison.design_text}")
    if pair is not None:
        lines.append(f"error map over {pair[0]} and {pair[1]} (largest mean squared de_v/du over the workspace)")
    return Section(data, "\n".join(lines), figs)


def sensitivity_analysis(
    machine: Machine, station: str, pose: Mapping[str, float], scheme: str | Mapping[str, int],
    out: Path | None, *, top: int = 8, grid: Any = None,
) -> Section:
    """Eq. (6) with its convergence, local sensitivities at ``pose``, variance contributions.

    ``grid`` (Gauss–Legendre nodes per variable) overrides the default rule, which is a
    tensor rule while it is cheap and scrambled Sobol points beyond.
    """
    sens = sensitivity.workspace_sensitivity(machine, station, nodes=grid)
    conv = sensitivity.convergence(machine, station, nodes=grid)
    local = sensitivity.local_sensitivity(machine, station, pose)
    contrib = sensitivity.variance_contributions(machine, station, pose, scheme)
    label = scheme_label(machine, scheme)
    data = {
        "station": station, "pose": dict(pose),
        "workspace": sens.to_dict(), "convergence": conv.to_dict(),
        "local": local.to_dict(), "variance_contributions": contrib.to_dict(), "scheme": label,
    }
    figs: dict[str, str] = {}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        figs["fig6_sensitivity"] = str(figures.fig6(sens, out / "fig6_sensitivity.png"))
        figs["variance"] = str(figures.variance_figure(contrib, out / "variance_contributions.png",
                                                       scheme=label, units=units(machine)))
        figs["convergence"] = str(figures.convergence_figure(conv, out / "sensitivity_convergence.png"))
    lin = sens.ranking(top=3, kind="linear")
    ang = sens.ranking(top=3, kind="angular")
    rule = ("Gauss-Legendre nodes " + " x ".join(f"{k}:{v}" for k, v in sens.nodes.items())
            if sens.nodes else sens.rule_text)
    lines = [
        f"Eq. (6) sensitivities, station {station}, {rule}",
        "  linear (mm/mm):  " + ", ".join(f"{p} {v:+.3f}" for p, v in lin),
        "  angular (mm/rad): " + ", ".join(f"{p} {v:+.1f}" for p, v in ang),
        f"  convergence (max |change| between node levels): "
        + ", ".join(f"{c:.2g}" for c in conv.max_abs_change)
        + ("" if conv.max_standard_error is None else
           "; max standard error per level: " + ", ".join(f"{e:.2g}" for e in conv.max_standard_error)),
        f"variance contributions at {_fmt_pose(pose)} (scheme {label}):",
        "  " + ", ".join(f"{c} {v:.1f}%" for c, v in sorted(contrib.by_component.items(), key=lambda kv: -kv[1])),
        "  top parameters: " + ", ".join(f"{p} {v:.1f}%" for p, v in contrib.ranking(top)),
    ]
    return Section(data, "\n".join(lines), figs)


def distribution_comparison(
    machine: Machine,
    grades: str | Mapping[str, int],
    *,
    station: str,
    pose: Mapping[str, float],
    radius: float,
    samples: int = 200_000,
    seed: int = 0,
) -> Section:
    """First-order exact P against Monte Carlo for each error shape (what the Gaussian costs).

    Every shape has the grade's σ, so the exact P (which sees only the covariance) is one
    number; Monte Carlo, on the nonlinear chain, is run with every component normal,
    uniform and truncated normal, and with the model file's own choice.
    """
    from allocator import synthesis
    from allocator.model.distributions import SHAPES
    from allocator.synthesis import montecarlo

    exact = synthesis.probability(machine, grades, station=station, pose=pose, radius=radius)
    own = {c.name: c.distribution for c in machine.components.values()}
    rows: dict[str, dict[str, Any]] = {}
    for label, shape in [*((s, s) for s in SHAPES), ("model file", None)]:
        est = montecarlo.simulate(machine, grades, station=station, pose=pose, radius=radius, samples=samples,
                                  seed=seed, shape=shape)
        rows[label] = {"exact": exact, "monte_carlo": est.p, "ci": list(est.ci), "samples": est.samples,
                       "difference": est.p - exact}
    data = {"station": station, "pose": dict(pose), "radius": radius, "seed": seed, "components": own,
            "correlated": bool(machine.correlations), "rows": rows}
    lines = [f"first-order exact P against Monte Carlo by error shape (station {station} at {_fmt_pose(pose)}, "
             f"r = {radius:g} mm; every shape with the grade's sigma = t/6, so the exact P is one number)",
             "  | shape | exact P | Monte Carlo P (95 % interval) | MC - exact |",
             "  |---|---|---|---|"]
    for label, r in rows.items():
        lines.append(f"  | {label} | {r['exact']:.4f} | {r['monte_carlo']:.4f} [{r['ci'][0]:.4f}, {r['ci'][1]:.4f}] "
                     f"| {r['difference']:+.4f} |")
    lines.append("  model file shapes: " + ", ".join(f"{c}: {d}" for c, d in own.items()))
    return Section(data, "\n".join(lines))


def distribution_markdown(data: Mapping[str, Any]) -> list[str]:
    """The report's lines for :func:`distribution_comparison` data (a paragraph and a table)."""
    rows = data["rows"]
    exact = next(iter(rows.values()))["exact"]
    samples = next(iter(rows.values()))["samples"]
    lines = [
        f"Every error shape has the grade's σ = t/6, so the first-order exact P sees one covariance and is one "
        f"number, {exact:.4f} (station {data['station']}, {_fmt_pose(data['pose'])}, r = {data['radius']:g} mm). "
        f"Monte Carlo on the nonlinear chain ({samples:,d} draws, seed {data['seed']}) with every component normal, "
        f"uniform, truncated normal, and with the model file's own shapes shows what the Gaussian assumption costs:",
        "",
        "| shape | exact P (Gaussian, first order) | Monte Carlo P [95 % CI] | Monte Carlo − exact |",
        "|---|---|---|---|",
    ]
    for label, r in rows.items():
        lines.append(f"| {label} | {r['exact']:.4f} | {r['monte_carlo']:.4f} [{r['ci'][0]:.4f}, {r['ci'][1]:.4f}] | "
                     f"{r['difference']:+.4f} |")
    return lines


def rare_failures(
    machine: Machine,
    grades: str | Mapping[str, int],
    *,
    station: str,
    pose: Mapping[str, float],
    p_fails: Sequence[float] = (1e-3, 1e-6, 1e-9),
    samples: int = 20_000,
    seed: int = 0,
) -> dict[str, Any] | None:
    """Importance sampling on the nonlinear chain against the exact first-order failure probability.

    For each level the radius is set so that the first-order ``P(e_v > r)`` takes it; None
    when some of the model's errors are not normal (the estimator needs normal errors,
    independent or correlated).
    """
    from allocator.errors import AllocatorError
    from allocator.model.tolerances import resolve_grades
    from allocator.synthesis import exact, importance

    assignment = resolve_grades(machine, grades)
    try:
        importance.normal_factor(machine, assignment, error_model(machine, station).parameters, "model")
    except AllocatorError:
        return None
    cov = exact.covariance(machine, assignment, station=station, pose=pose)
    rows = []
    for p in p_fails:
        r = importance.radius_for_failure(cov, p)
        est = importance.simulate(machine, assignment, station=station, pose=pose, radius=r, samples=samples,
                                  seed=seed)
        rows.append({"radius": r, "p_fail_first_order": est.p_fail_first_order, "p_fail": est.p_fail,
                     "ci_fail": list(est.ci_fail), "ess": est.ess, "samples": est.samples})
    return {"station": station, "pose": dict(pose), "seed": seed, "samples": samples, "rows": rows}


def rare_failure_markdown(data: Mapping[str, Any]) -> list[str]:
    """The report's lines for :func:`rare_failures` data."""
    lines = [
        f"Rare failures at station {data['station']}, {_fmt_pose(data['pose'])}: for each level the radius is set "
        f"so that the exact first-order P(e_v > r) takes it, and importance sampling on the nonlinear chain "
        f"({data['samples']:,d} samples, seed {data['seed']}) estimates the same tail; plain Monte Carlo would need "
        f"about 400 / P_fail samples for ±10 % at 95 %.",
        "",
        "| r (mm) | exact first-order P(e_v > r) | importance sampling [95 % CI] | effective samples |",
        "|---|---|---|---|",
    ]
    for r in data["rows"]:
        lines.append(f"| {r['radius']:.4f} | {r['p_fail_first_order']:.3e} | {r['p_fail']:.3e} "
                     f"[{r['ci_fail'][0]:.3e}, {r['ci_fail'][1]:.3e}] | {r['ess']:,.0f} |")
    return lines


YIELD_SENTENCE = (
    "A buyer of the machine should look at the machine yield: one machine carries one draw of "
    "the errors, and it is accepted only if every station is within r at once. A buyer of its "
    "parts should look at the per-station P: it is the share of the parts from that station "
    "that are within r."
)


def machine_yield_section(
    machine: Machine, grades: Any, *, radius: float, stations: list[str] | None = None, samples: int = 200_000,
    seed: int = 0, grid: Any = None,
) -> Section:
    """Per-station P and the whole-machine yield side by side (bound Π P_i and Monte Carlo).

    Each station sits at its own worst pose; the bound is the Gaussian-correlation product
    (:func:`allocator.allocation.design.yield_bound`), the Monte Carlo draws one error vector
    per machine for all stations (:func:`allocator.synthesis.montecarlo.machine_yield`).
    """
    from allocator.allocation.design import yield_bound
    from allocator.synthesis import montecarlo

    bound = yield_bound(machine, grades, radius=radius, stations=stations, grid=grid)
    mc = montecarlo.machine_yield(machine, grades, poses={s: v["pose"] for s, v in bound["per_station"].items()},
                                  radius=radius, samples=samples, seed=seed) if samples else None
    rows = [f"| {s} | {_fmt_pose(v['pose'])} | {v['probability']:.4f} | "
            f"{'' if mc is None else format(mc['per_station'][s], '.4f')} |" for s, v in bound["per_station"].items()]
    mc_text = "" if mc is None else (f"; Monte Carlo on the nonlinear chains ({mc['samples']:,d} machines, seed "
                                     f"{mc['seed']}): {mc['p']:.4f} [{mc['ci'][0]:.4f}, {mc['ci'][1]:.4f}]")
    text = "\n".join([
        f"Per-station P and machine yield, r = {radius:g} mm, each station at its worst pose:",
        "",
        "| station | worst pose | exact P | Monte Carlo P |",
        "|---|---|---|---|",
        *rows,
        "",
        f"Machine yield (every station within r at once): lower bound prod P_i = {bound['bound']:.4f} "
        f"(Gaussian correlation inequality){mc_text}.",
        "",
        YIELD_SENTENCE,
    ])
    return Section({"radius": radius, **bound, "monte_carlo": mc, "sentence": YIELD_SENTENCE}, text)
