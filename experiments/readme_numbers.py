"""The README's result tables and performance figures, written from the committed records.

Every number the README states about results or speed sits between a pair of markers
``<!-- numbers:NAME -->`` … ``<!-- /numbers:NAME -->`` and is rendered here from a record
under ``experiments/results/``: ``reproduce.json`` (the summary of an ``allocator
reproduce`` run) and the benchmark records (``benchmark.json``,
``bench_allocation_scale.json``). ``tests/test_readme_numbers.py`` fails when the
README and this rendering disagree, and when the reproduce record disagrees with what the
code computes now.

Usage::

    python experiments/readme_numbers.py record      # run reproduce and the five_axis example, save their records
    python experiments/readme_numbers.py write       # rewrite the README's marked blocks from the records
    python experiments/readme_numbers.py check       # exit 1 when the README disagrees with the records
"""

from __future__ import annotations

import json
import re
import sys
import tempfile
from pathlib import Path
from typing import Any, Callable

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results"
README = ROOT / "README.md"
REPRODUCE_RECORD = RESULTS / "reproduce.json"
FIVE_AXIS_RECORD = RESULTS / "five_axis_example.json"
FIVE_AXIS_EXAMPLE = {"station": "spindle", "pose": {"x": 150.0, "y": -100.0, "z": -380.0, "a": -60.0, "c": 135.0},
                     "target": 0.9, "radius": 0.025, "mc_samples": 1_000_000, "seed": 0}

LABELS = {"primary": "primary", "way1": "Way 1", "way2": "Way 2", "way2_with_way1": "Way 2 with Way 1"}
ORDER = ("cutter support", "x guide rail", "z guide rail", "worm gear", "reducer housing")


def _load(name: str) -> dict[str, Any]:
    return json.loads((RESULTS / name).read_text(encoding="utf-8"))


def summarise(results: dict[str, Any]) -> dict[str, Any]:
    """The numbers of a reproduce ``results.json`` that the README states."""
    rows = {}
    for name, r in results["table1"].items():
        rows[name] = {
            "grades": r["grades"], "paper": r["paper"], "procedure_mean": r["procedure"]["p"],
            "procedure_seed": r["procedure"]["seed"], "exact": r["exact"], "cost": r["cost"],
            "mc": {k: r["monte_carlo"][k] for k in ("p", "ci", "samples", "seed")},
        }
    best = results["allocation"]["paper_setting"]
    mc = best["monte_carlo"]
    return {
        "seed": results["seed"], "radius": results["radius"], "target": results["target"],
        "critical_pose": {"station": results["critical_pose"]["station"], "pose": results["critical_pose"]["pose"]},
        "rows": rows,
        "optimum": {"grades": best["grades"], "cost": best["cost"], "probability": best["probability"],
                    "critical": {"station": best["critical"]["station"], "pose": best["critical"]["pose"]},
                    "mc": {k: mc[k] for k in ("p", "ci", "samples", "seed")}},
        "elapsed_s": results["elapsed_s"],
    }


def five_axis_example() -> dict[str, Any]:
    """The README's worked five_axis allocation at one explicit pose, as data."""
    import math

    import allocator
    from allocator import synthesis
    from allocator.allocation import design

    ex = FIVE_AXIS_EXAMPLE
    machine = allocator.load_model("five_axis")
    res = design.allocate(machine, target=ex["target"], radius=ex["radius"], stations=[ex["station"]],
                          poses=[ex["pose"]], mc_samples=ex["mc_samples"], seed=ex["seed"], with_relaxation=False)
    schemes = {n: {"cost": design.scheme_cost(machine, g),
                   "probability": synthesis.probability(machine, n, station=ex["station"], pose=ex["pose"],
                                                        radius=ex["radius"])}
               for n, g in machine.schemes.items()}
    return {**ex, "grades": res.grades, "cost": res.cost, "probability": res.probability, "optimal": res.optimal,
            "assignments": math.prod(len(c.grade_values) for c in machine.components.values()),
            "components": len(machine.components), "grades_per_component": sorted({len(c.grade_values) for c in
                                                                                 machine.components.values()}),
            "master_solves": res.allocation.iterations, "exact_time_s": res.exact_time_s,
            "mc": {k: res.monte_carlo.to_dict()[k] for k in ("p", "ci", "samples", "seed")}, "schemes": schemes}


def least_cost_ties(summary: dict[str, Any]) -> list[dict[str, int]]:
    """Every assignment at the least cost that meets the target, by brute force over the grade ranges.

    The constraints are the optimum's critical poses, as in the exact search; the list is
    in enumeration order, so the same code gives the same list.
    """
    import allocator
    from allocator.allocation import design
    from allocator.allocation.bruteforce import all_optima

    machine = allocator.load_model("shoe_last")
    best = design.allocate(machine, target=summary["target"], radius=summary["radius"], mc_samples=0,
                           with_relaxation=False)
    problem = design.build_problem(machine, best.constraints, target=summary["target"], radius=summary["radius"])
    return [dict(t) for t in all_optima(problem)]


def record() -> list[Path]:
    """Run ``allocator reproduce`` and the five_axis example; save their summaries."""
    from allocator.report.reproduce import reproduce

    with tempfile.TemporaryDirectory() as tmp:
        results = reproduce(tmp, log=lambda m: None)
    summary = summarise(results)
    summary["optimum"]["ties"] = least_cost_ties(summary)
    REPRODUCE_RECORD.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    FIVE_AXIS_RECORD.write_text(json.dumps(five_axis_example(), indent=2) + "\n", encoding="utf-8")
    return [REPRODUCE_RECORD, FIVE_AXIS_RECORD]


def _g(grades: dict[str, int]) -> str:
    return ", ".join(str(grades[c]) for c in ORDER)


def _ci(mc: dict[str, Any]) -> str:
    return f"{mc['p']:.4f} [{mc['ci'][0]:.4f}, {mc['ci'][1]:.4f}]"


def _sci(x: float, digits: int = 2) -> str:
    mant, exp = f"{x:.{digits - 1}e}".split("e")
    return f"{mant}·10{''.join('⁰¹²³⁴⁵⁶⁷⁸⁹'[int(d)] if d.isdigit() else '⁻' for d in str(int(exp)))}"


def block_table1() -> str:
    rec = json.loads(REPRODUCE_RECORD.read_text(encoding="utf-8"))
    rows, best = rec["rows"], rec["optimum"]
    crit = rec["critical_pose"]
    pose = ", ".join(f"{k} = {v:.4g}" for k, v in crit["pose"].items())
    n = next(iter(rows.values()))["mc"]["samples"]
    lines = [
        f"P(e_v ≤ {rec['radius']:g} mm) at the statistically critical pose of the primary scheme (station "
        f"{crit['station']}, {pose}). Seeds: the paper's procedure uses seed {rec['seed']} + row index, the "
        f"{n:,d}-sample Monte Carlo seed {rec['seed']} + 100 + row index; the optimum's Monte Carlo runs at its own "
        f"critical pose with seed {best['mc']['seed']}.",
        "",
        "| scheme | grades (cutter support, x rail, z rail, worm gear, reducer housing) | paper | paper's procedure, "
        f"827 × 9 (mean) | exact, first order | {_sci(n, 1)}-sample MC [95 % CI] | cost |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in rows.items():
        paper = "—" if r["paper"] is None else (f"≈ {r['paper']:.2f}" if name == "primary" else f"{r['paper']:.4f}")
        exact = f"{r['exact']:.4f}" + (" (calibrated)" if name == "primary" else "")
        lines.append(f"| {LABELS.get(name, name)} | {_g(r['grades'])} | {paper} | {r['procedure_mean']:.4f} | {exact} | "
                     f"{_ci(r['mc'])} | {r['cost']:.0f} |")
    lines.append(f"| **least cost** | **{_g(best['grades'])}** | — | — | **{best['probability']:.4f}** | "
                 f"{_ci(best['mc'])} | **{best['cost']:.0f}** |")
    ties = best.get("ties") or [best["grades"]]
    way2 = rows["way2"]
    saving = 100.0 * (1.0 - best["cost"] / way2["cost"])
    below = "below even the failing primary scheme" if best["cost"] < rows["primary"]["cost"] else "above the primary scheme"
    lines += [
        "",
        f"Way 1 {'meets' if rows['way1']['exact'] >= rec['target'] else 'fails'} and Way 2 "
        f"{'meets' if way2['exact'] >= rec['target'] else 'fails'} the paper's requirement P ≥ {rec['target']:g}, as in "
        f"the paper. The optimum meets it at {saving:.0f} % less than Way 2 and {below}, under the model file's "
        "stated cost assumption (a reciprocal cost–tolerance model in relative units: the paper gives no costs).",
    ]
    if len(ties) > 1:
        lines += ["", f"{len(ties)} assignments tie at this least cost (brute force over the grade ranges, at the "
                  f"optimum's critical poses): " + "; ".join(_g(t) for t in ties) + ". The search returns one of them."]
    return "\n".join(lines)


def _readme_example_machine():
    """The README's complete example model file, loaded as a user would load it."""
    import allocator

    text = README.read_text(encoding="utf-8")
    start = text.index("### A complete example")
    begin = text.index("```toml\n", start) + len("```toml\n")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "xy_stage.toml"
        path.write_text(text[begin:text.index("```", begin)], encoding="utf-8")
        return allocator.load_model(path)


def block_sigma_example() -> str:
    """The worked grade → band → σ example, computed from the README's own example file."""
    from allocator.model.standards import tolerance_um
    from allocator.model.tolerances import sigmas, tolerance_bands

    machine = _readme_example_machine()
    scheme = next(iter(machine.schemes))
    comp = machine.components["x guide"]
    grade = machine.schemes[scheme]["x guide"]
    lin, ang = comp.governs[0], comp.governs[1]
    bands, sig = tolerance_bands(machine, scheme), sigmas(machine, scheme)
    t_lin, t_ang = tolerance_um(lin.table, lin.size, grade), tolerance_um(ang.table, ang.size, grade)
    p_lin, p_ang = "bed-xslide.mot.ex", "bed-xslide.mot.ax"
    return (
        f"For example, in the file at the end of this section, under the scheme `{scheme}` (x guide at grade "
        f"{grade}): `{lin.table}` at L = {lin.size:g} mm, grade {grade}, gives t = {t_lin:g} µm, so `{p_lin}` has a "
        f"band of {bands[p_lin]:g} mm and σ = {sig[p_lin]:g} mm; `{ang.table}` at L = {ang.size:g} mm, grade {grade}, "
        f"gives t = {t_ang:g} µm, over the span of {ang.span:g} mm a band of {_sci(bands[p_ang])} rad, so `{p_ang}` "
        f"has σ = {_sci(sig[p_ang])} rad."
    )


def block_five_axis() -> str:
    rec = json.loads(FIVE_AXIS_RECORD.read_text(encoding="utf-8"))
    pose = rec["pose"]
    g = rec["grades"]
    sch = rec["schemes"]
    def thousands(x: float) -> str:
        return f"{x:,.0f}".replace(",", " ")

    scheme_text = " and ".join(
        f"`{n}` (cost {thousands(s['cost'])}) {'reaches only' if s['probability'] < rec['target'] else 'reaches'} "
        f"P = {s['probability']:.3f}" for n, s in sch.items())
    grades = ", ".join(f"{c} {v}" for c, v in g.items())
    mc = rec["mc"]
    n_grades = "/".join(str(k) for k in rec["grades_per_component"])
    lines = [
        f"With five variables a pose names all five. At the pose "
        + ", ".join(f"{k} = {v:g}" for k, v in pose.items())
        + f" (mm, degrees), for P(e_v ≤ {rec['radius']:g} mm) ≥ {rec['target']:g}:",
        "",
        "```bash",
        f"allocator allocate five_axis --station {rec['station']} --pose "
        + ",".join(f"{k}={v:g}" for k, v in pose.items())
        + f" --target {rec['target']:g} --radius {rec['radius']:g}",
        "```",
        "",
        f"the scheme {scheme_text}; the least-cost grades ({grades}) cost {thousands(rec['cost'])}"
        + f", with P = {rec['probability']:.4f} ({_sci(mc['samples'], 1)}-sample Monte Carlo, seed {mc['seed']}: "
        f"{_ci(mc)}), {'proven optimal' if rec['optimal'] else 'not proven optimal'} over the "
        f"{_sci(rec['assignments'])} assignments of the file's grade ranges ({rec['components']} components, "
        f"{n_grades} grades each; {rec['master_solves']} master solves, {rec['exact_time_s']:.1f} s of exact search). "
        "The schemes are compared at this one pose; over the whole workspace both fall lower (`allocator allocate` "
        "also prints each scheme at its own critical pose).",
    ]
    return "\n".join(lines)


def block_performance_mc() -> str:
    b = _load("benchmark.json")
    mc = b["monte_carlo"]
    load = ", ".join(f"{x:g}" for x in b["load_before"])
    names = {"i": "naive Python loop, one `ErrorModel.error` call per sample",
             "ii": "numpy (N, 4, 4) homogeneous-matrix stacks", "iii": "CasADi VM, `Function.map` on chunks",
             "ii_arrays": "numpy chain, the point as three (N,) arrays (one thread)",
             "iv": "compiled kernel, end to end (draws in C)", "iv_1": "compiled kernel, end to end, one thread",
             "v": "compiled kernel alone, pre-drawn δ"}
    lines = [
        f"Recorded by `python experiments/benchmark.py` ({b['machine']['cores']}-core {b['machine']['cpu']}, Python "
        f"{b['machine']['python']}, numpy {b['machine']['numpy']}, CasADi {b['machine']['casadi']}; load average "
        f"before the run {load}). Monte Carlo on the exact nonlinear chain, station {mc['station']} of the shoe-last "
        f"machine ({mc['parameters']} parameters) at its critical pose, {mc['threads']} threads:",
        "",
        "| path | samples/s | × naive loop |",
        "|---|---|---|",
    ]
    for p in mc["paths"]:
        lines.append(f"| {names.get(p['path'], p['label'])} | {_sci(p['samples_per_s'])} | {p['ratio_vs_i']:.0f} |")
    t, pk, kern = mc.get("targets"), mc.get("peak", {}), mc.get("kernel", {})
    if t:
        lines += [
            "",
            f"The kernel evaluates {kern['lanes']} samples per vector instruction (built with "
            f"`{kern['march'] or 'the compiler default'}`). Per core it runs "
            f"{t['per_core_vs_numpy_arrays']:.1f}× the three-array numpy chain and "
            f"{t['per_core_vs_numpy_stacks']:.0f}× the 4×4 stacks (one thread: {t['one_thread_vs_numpy_arrays']:.1f}× "
            f"the numpy chain; {mc['threads']} threads: {t['thread_scaling']:.2f}× one thread).",
        ]
        if "per_cpu_s_kernel" in t:
            lines[-1] += (
                f" Per CPU-second of the process, which a loaded machine stretches far less than wall time, the "
                f"kernel runs {_sci(t['per_cpu_s_kernel'])} samples and the numpy chain {_sci(t['per_cpu_s_numpy_arrays'])} "
                f"({t['per_cpu_s_ratio']:.1f}×); on {mc['threads']} idle cores that projects to "
                f"{_sci(t['projected_rate_all_cores'])} samples/s (issue-12 targets: {_sci(t['target_rate'], 1)} samples/s "
                f"and {t['target_per_core_ratio']:.0f}× per core)."
            )
        if "peak_flops" in pk:
            lines[-1] += (
                f" At {pk['flops_per_sample_chain']} flops per sample of the chain ({pk['flops_per_sample_with_sincos']} "
                f"with the small-angle sin/cos polynomials) it reaches {100 * pk['fraction_of_peak_chain']:.1f} % "
                f"({100 * pk['fraction_of_peak_with_sincos']:.1f} %) of the {pk['cores']} cores' peak "
                f"({pk['ghz_nominal']:.1f} GHz × {pk['flops_per_cycle_per_core']} flops per cycle)"
            )
            if "projected_rate_all_cores" in t:
                lines[-1] += (f", {100 * pk['flops_per_sample_chain'] * t['projected_rate_all_cores'] / pk['peak_flops']:.1f} % "
                              "at the projected rate")
            lines[-1] += "."
    ex = b["exact_vs_mc"]
    row = ex["rows"][0]
    lines += [
        "",
        f"Exact probability: `ball_probability` {ex['exact_single_s'] * 1e6:.0f} µs for one Σ "
        f"({ex['exact_single_with_jacobian_s'] * 1e6:.0f} µs including the Jacobian and Σ), "
        f"{ex['exact_batch_per_item_s'] * 1e6:.1f} µs per item in batches of {ex['batch']:,d}. A Monte Carlo "
        f"estimate of the same P to a 95 % half-width of {row['half_width']:g} needs {_sci(row['mc_samples'], 1)} "
        f"samples ({row['mc_seconds'] * 1e3:.0f} ms compiled): the exact value is ~{row['ratio_vs_exact_single']:.0f} "
        "times faster.",
    ]
    return "\n".join(lines)


def block_performance_startup() -> str:
    b = _load("bench_startup.json")
    best = b["best_s"]
    check, numpy_s = best["allocator check shoe_last"], best["python -c 'import numpy'"]
    load = ", ".join(f"{x:g}" for x in b["load_average_before"])
    text = (
        f"Start-up (`python experiments/bench_startup.py`, best of {b['repeats']} fresh processes, load average "
        f"{load} at the start): `allocator check shoe_last` takes {check:.2f} s, "
        f"{b['ratio_check_to_numpy']:.1f}× `python -c 'import numpy'` ({numpy_s:.2f} s); cvxpy, scipy.stats, "
        "scipy.optimize and matplotlib are imported on first use."
    )
    if "before" in b:
        text += (f" Before the deferred imports (commit {b['before']['commit']}) the ratio was "
                 f"{b['before']['ratio_check_to_numpy']:.1f}×.")
    return text


def block_performance_allocation() -> str:
    sys.path.insert(0, str(ROOT / "experiments"))
    import bench_allocation_scale

    return bench_allocation_scale.readme_block(_load("bench_allocation_scale.json"))


def block_allocation_limits() -> str:
    sys.path.insert(0, str(ROOT / "experiments"))
    import allocation_limits

    return allocation_limits.readme_block(_load("allocation_limits.json"))


def block_rare_failures() -> str:
    sys.path.insert(0, str(ROOT / "experiments"))
    import bench_importance

    return bench_importance.readme_block(_load("bench_importance.json"))


def block_dask() -> str:
    sys.path.insert(0, str(ROOT / "experiments"))
    import bench_dask

    return bench_dask.readme_block(_load("bench_dask.json"))
def block_certificate_yield() -> str:
    """The workspace certificates and the machine-yield design (experiments/certificate_yield.py)."""
    b = _load("certificate_yield.json")
    st = b["settings"]
    load = ", ".join(f"{x:.1f}" for x in b["load_average_start"])
    lines = [
        f"Certificates at r = {st['radius']:g} mm, gap {st['gap']:g}, at most {st['max_boxes']:,d} boxes (load average "
        f"at the start {load}; times depend on it):",
        "",
        "| model | scheme | proven min P ≥ | smallest P found | gap | boxes | time |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, c in b["certificates"].items():
        lines.append(f"| `{name}` | {c['scheme']} | {c['lower_bound']:.4f} | {c['worst_probability']:.4f} | "
                     f"{c['gap']:.1e}{' (budget reached first)' if c['gap'] > c['gap_requested'] else ''} | "
                     f"{c['boxes']:,d} | {c['seconds']:.1f} s |")
    o = b["optimum_certificate"]
    lines += [
        "",
        f"The least-cost design of `shoe_last` for P ≥ {st['target']:g} ({_g(o['grades'])}, cost {o['cost']:.1f}) "
        f"is certified over the workspace of its constrained station: P ≥ {o['lower_bound']:.4f} "
        f"({o['boxes']:,d} boxes, {o['seconds']:.1f} s).",
        "",
        f"Machine yield ≥ {st['yield_target']:g} on `shoe_last` (all six stations, each at its worst pose; Monte Carlo "
        f"{b['yield_design']['monte_carlo']['samples']:,d} machines, seed {b['yield_design']['monte_carlo']['seed']}):",
        "",
        "| design | grades (cutter support, x guide rail, z guide rail, worm gear, reducer housing) | cost "
        "| bound Π P_i | Monte Carlo yield |",
        "|---|---|---|---|---|",
    ]
    y, ps = b["yield_design"], b["yield_design"]["per_station_optimum"]
    for label, d in (("least cost, yield bound ≥ target", y), ("per-station optimum, every P_i ≥ target", ps)):
        lines.append(f"| {label} | {_g(d['grades'])} | {d['cost']:.1f} | {d['bound']:.4f} | {_ci(d['monte_carlo'])} |")
    lines += ["", f"The machine-yield guarantee costs {y['extra_cost']:+.1f} over the per-station optimum."]
    return "\n".join(lines)


BLOCKS: dict[str, Callable[[], str]] = {
    "table1": block_table1,
    "sigma-example": block_sigma_example,
    "five-axis-example": block_five_axis,
    "performance-mc": block_performance_mc,
    "performance-startup": block_performance_startup,
    "performance-allocation": block_performance_allocation,
    "allocation-limits": block_allocation_limits,
    "rare-failures": block_rare_failures,
    "dask": block_dask,
    "certificate-yield": block_certificate_yield,
}


def _pattern(name: str) -> re.Pattern[str]:
    return re.compile(rf"(<!-- numbers:{re.escape(name)} -->\n)(.*?)(<!-- /numbers:{re.escape(name)} -->)", re.S)


def render(text: str) -> str:
    """``text`` with every marked block rendered anew; a missing marker is an error."""
    for name, make in BLOCKS.items():
        pat = _pattern(name)
        if not pat.search(text):
            raise SystemExit(f"README.md: no block <!-- numbers:{name} --> … <!-- /numbers:{name} -->")
        body = make().rstrip("\n") + "\n"
        text = pat.sub(lambda m: m.group(1) + body + m.group(3), text)
    return text


def main(argv: list[str]) -> int:
    cmd = argv[0] if argv else "check"
    if cmd == "record":
        print(f"wrote {record()}")
        return 0
    text = README.read_text(encoding="utf-8")
    new = render(text)
    if cmd == "write":
        README.write_text(new, encoding="utf-8")
        print("README.md blocks rewritten" if new != text else "README.md already up to date")
        return 0
    if cmd == "check":
        if new != text:
            print("README.md disagrees with the records: run python experiments/readme_numbers.py write")
            return 1
        print("README.md agrees with the records")
        return 0
    print(f"unknown command {cmd!r}; allowed: record, write, check", file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
