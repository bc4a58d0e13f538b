"""How the exact allocation scales: components × constraints, the paper case, robust and Pareto.

Every figure comes from one process; where brute force can run (the paper case), the
exact search is given as a ratio against it in the same run; elsewhere as wall time with
the certificate (``optimal``, or the lower bound and gap at the time limit). In the scaling
table "after" is ``solve``'s default (``method="auto"``: on these instances the lattice
branch and bound below 15 components, the LP branch and bound on tangent cuts from 15) and
"before" the lattice branch and bound alone (``method="lattice"``, the previous default), on
the same seeds in the same process, one instance after the other. Both sides read the
hull bounds of targets from 0.01 up from the shipped table (``allocator/data/hull_bounds.csv``);
a target below 0.01 has its table computed, and each scaling run starts without such a
computed table (a cache that the side run first would otherwise fill for the other), so
both sides pay the same per-instance set-up. A third side, "parallel", is the default with
``workers=2`` (one helper process beside the search) where it takes the tangent branch and
bound; it uses both cores of the benchmark machine, so its load average is higher.

Sections:

* ``scaling``: ``random_problem`` with monotone costs, 6–8 grades per component,
  components 5 / 10 / 20 / 30 / 40 × constraints 6 / 24: median and max time, master
  solves, nodes (boxes for the lattice search) and cuts, how many were proven optimal,
  the worst gap; the load average before each cell.
* ``paper``: the shoe-last allocation problem at the critical pose (``design.allocate``'s
  final constraint set), warm: ``solve``'s default, the persistent master, the cvxpy route
  and ``brute_force``.
* ``robust``: the all-station case on the 20-component variant
  (``experiments/robust_many_components.py``), every pose round.
* ``pareto``: the 13-target front (0.55 … 0.85) of that 20-component problem, one
  cut pool for the whole front.

The machine load (``os.getloadavg()``) is recorded before and after each section.

Usage::

    python experiments/bench_allocation_scale.py [--quick] [--sections scaling,paper,...]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

_HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE.parent))
sys.path.insert(0, str(_HERE))

import numpy as np  # noqa: E402

from allocator.allocation import brute_force, design, pareto_front  # noqa: E402
from allocator.allocation.exact import solve  # noqa: E402
from allocator.allocation.synthetic import random_problem  # noqa: E402
from allocator.errors import SolverError  # noqa: E402
from allocator.model import load_model  # noqa: E402
from allocator.report.io import write_json  # noqa: E402

DEFAULT_OUT = _HERE / "results" / "bench_allocation_scale.json"
TARGET, RADIUS = 0.667, 0.05
COMPONENTS = (5, 10, 20, 30, 40)
CONSTRAINTS = (6, 24)
# The "parallel" side: solve's default with this many processes, in the cells where it takes
# the tangent branch and bound (from 15 components; below, workers change nothing).
PARALLEL_WORKERS = 2
PARALLEL_FROM = 15


def scaling_instance(seed: int, components: int, constraints: int):
    """The benchmark's random instance: monotone costs, 6–8 grades, always reachable."""
    return random_problem(seed, n_parameters=(2 * components, 3 * components), n_components=components,
                          n_grades=(6, 8), n_constraints=constraints, monotone_costs=True,
                          infeasible_fraction=0.0)


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _run(problem, method: str, time_limit: float, cold: bool = False, workers: int = 1) -> dict[str, Any]:
    if cold:
        from allocator.allocation import hull

        hull._table.cache_clear()
    t0 = time.perf_counter()
    try:
        res = solve(problem, method=method, time_limit=time_limit, workers=workers)
    except SolverError as exc:
        # The cvxpy route stops with an error at its time limit: no incumbent, no bound.
        return {"target": problem.target, "seconds": time.perf_counter() - t0, "optimal": False, "cost": None,
                "lower_bound": None, "gap": None, "solves": None, "nodes": None, "cuts": None,
                "error": str(exc)[:120]}
    return {"target": problem.target, "seconds": time.perf_counter() - t0, "optimal": res.optimal, "cost": res.cost,
            "lower_bound": res.lower_bound, "gap": res.gap, "solves": res.iterations, "nodes": res.nodes,
            "cuts": int(sum(res.cuts.values())), "solver": res.solver}


def _summary(runs: list[dict[str, Any]], time_limit: float) -> dict[str, Any]:
    secs = [r["seconds"] for r in runs]
    done = [r for r in runs if r["optimal"]]
    gaps = [r["gap"] for r in runs if r["gap"] is not None]
    return {
        "seeds": len(runs), "proven": len(done), "time_limit_s": time_limit,
        "median_s": statistics.median(secs), "max_s": max(secs),
        "median_solves": statistics.median([r["solves"] for r in runs if r["solves"] is not None] or [0]),
        "median_nodes": statistics.median([r["nodes"] for r in runs if r["nodes"] is not None] or [0]),
        "median_cuts": statistics.median([r["cuts"] for r in runs if r["cuts"] is not None] or [0]),
        "worst_gap": max(gaps) if gaps else None,
        "solver": statistics.mode([r.get("solver") for r in runs]),
        "runs": runs,
    }


def bench_scaling(quick: bool, time_limit: float, before_limit: float) -> dict[str, Any]:
    """The scaling table: after (``solve``'s default) and before (lattice search alone), same seeds."""
    out: dict[str, Any] = {"after": {}, "before": {}, "parallel": {}, "after_method": "auto",
                           "before_method": "lattice", "parallel_workers": PARALLEL_WORKERS}
    for n_comp in COMPONENTS:
        for m in CONSTRAINTS:
            seeds = 3 if quick else (20 if (n_comp, m) == (20, 6) else 10)
            key = f"{n_comp}x{m}"
            sides = [("before", "lattice", before_limit, 1), ("after", "auto", time_limit, 1)]
            if n_comp >= PARALLEL_FROM:
                sides.append(("parallel", "auto", time_limit, PARALLEL_WORKERS))
            for side, method, limit, workers in sides:
                load = _load()
                runs = [_run(scaling_instance(s, n_comp, m), method, limit, cold=True, workers=workers)
                        for s in range(seeds)]
                out[side][key] = {**_summary(runs, limit), "load_before": load}
                row = out[side][key]
                print(f"{side:6s} {key:6s} median {row['median_s']:6.2f} s  max {row['max_s']:6.2f} s  proven "
                      f"{row['proven']}/{row['seeds']}  solves {row['median_solves']}  nodes {row['median_nodes']}  "
                      f"worst gap {row['worst_gap']}  {row['solver']}  load {load[0]}", flush=True)
    return out


def _paper_problem():
    machine = load_model("shoe_last")
    res = design.allocate(machine, target=TARGET, radius=RADIUS, mc_samples=0, with_relaxation=False)
    return design.build_problem(machine, res.constraints, target=TARGET, radius=RADIUS)


def bench_paper(repeats: int = 5) -> dict[str, Any]:
    """The paper case, warm: persistent search, cvxpy route and brute force, same process."""
    problem = _paper_problem()
    solve(problem)  # warm-up: imports, the shipped hull table, HiGHS start-up

    def best_of(fn) -> tuple[float, Any]:
        times, res = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            res = fn()
            times.append(time.perf_counter() - t0)
        return min(times), res

    t_new, r_new = best_of(lambda: solve(problem))
    t_master, r_master = best_of(lambda: solve(problem, method="highspy"))
    t_old, r_old = best_of(lambda: solve(problem, method="cvxpy"))
    t_bf, r_bf = best_of(lambda: brute_force(problem))
    return {
        "components": problem.n_components, "assignments": problem.n_assignments,
        "constraints": problem.n_constraints, "cost": r_new.cost, "optimal": r_new.optimal,
        "same_cost_as_brute_force": abs(r_new.cost - r_bf.cost) <= 1e-9 * max(1.0, abs(r_bf.cost)),
        "seconds": t_new, "solver": r_new.solver, "solves": r_new.iterations, "nodes": r_new.nodes,
        "cuts": r_new.cuts,
        "master_seconds": t_master, "master_solves": r_master.iterations,
        "ratio_master_over_search": t_master / t_new,
        "cvxpy_route_seconds": t_old, "cvxpy_route_solves": r_old.iterations,
        "brute_force_seconds": t_bf,
        "ratio_brute_over_search": t_bf / t_new, "ratio_cvxpy_over_search": t_old / t_new,
        "timing": f"best of {repeats}, after one warm-up solve",
    }


def bench_robust() -> dict[str, Any]:
    """Robust all-station allocation on the 20-component shoe-last variant."""
    from allocator.kinematics.errormodel import error_model
    from robust_many_components import many_component_machine, run_robust

    machine = many_component_machine()
    for st in machine.stations:
        error_model(machine, st)
    out = run_robust(machine, mc_samples=0)
    out.pop("per_station", None)
    return out


def bench_pareto(time_limit: float) -> dict[str, Any]:
    """The 13-target front of the 20-component robust problem, one cut pool."""
    from robust_many_components import many_component_machine

    machine = many_component_machine()
    res = design.allocate(machine, target=TARGET, radius=RADIUS, robust=True, mc_samples=0, with_relaxation=False)
    problem = design.build_problem(machine, res.constraints, target=TARGET, radius=RADIUS)
    targets = list(np.linspace(0.55, 0.85, 13))
    t0 = time.perf_counter()
    front = pareto_front(problem, targets, time_limit=time_limit)
    wall = time.perf_counter() - t0
    return {
        "components": problem.n_components, "constraints": problem.n_constraints, "targets": len(targets),
        "seconds": wall, "all_optimal": all(p.result is None or p.result.optimal for p in front),
        "solves": sum(p.result.iterations for p in front if p.result is not None),
        "points": [{"target": p.target, "cost": None if p.result is None else p.result.cost,
                    "solves": None if p.result is None else p.result.iterations,
                    "seconds": None if p.result is None else p.result.solve_time_s} for p in front],
    }


def _gap(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


_SEARCH = {"lattice-bb": "the lattice search", "tangent-bb": "the LP branch and bound on tangent cuts",
           "HIGHS-persistent": "the persistent master"}
_SEARCH_SHORT = {"lattice-bb": "lattice", "tangent-bb": "tangent", "HIGHS-persistent": "master"}


def _span(values: list[float]) -> str:
    lo, hi = f"{min(values):.1f}", f"{max(values):.1f}"
    return lo if lo == hi else f"{lo}–{hi}"


def _solves(row: dict[str, Any]) -> str:
    return f"{row['median_solves']:g}" if row["median_solves"] else "–"


def readme_block(record: dict[str, Any]) -> str:
    """The README's allocation performance text, every number from ``record``."""
    paper, robust, pareto = record["paper"], record["robust"], record["pareto"]
    after, before = record["scaling"]["after"], record["scaling"]["before"]
    parallel = record["scaling"].get("parallel", {})
    workers = record["scaling"].get("parallel_workers", PARALLEL_WORKERS)
    limit = next(iter(after.values()))["time_limit_s"]
    b_limit = next(iter(before.values()))["time_limit_s"]
    loads = [row["load_before"][0] for row in list(after.values()) + list(before.values())]
    par_loads = [row["load_before"][0] for row in parallel.values()]
    assignments = f"{paper['assignments']:,d}".replace(",", " ")
    prose = (
        "Exact allocation scaling (`python experiments/bench_allocation_scale.py`, one benchmark process, load "
        f"average {_span(loads)} during the table on 2 cores; "
        "`experiments/results/bench_allocation_scale.json`). The paper case is proven optimal in "
        f"{paper['seconds'] * 1000:.0f} ms warm by `solve`'s default ({_SEARCH[paper['solver']]}, {paper['nodes']} boxes), "
        f"{paper['ratio_brute_over_search']:.1f}× faster than brute force over its "
        f"{assignments} assignments in the same run "
        f"({paper['brute_force_seconds'] * 1000:.0f} ms), {paper['ratio_master_over_search']:.1f}× faster than the "
        f"persistent master ({paper['master_seconds'] * 1000:.0f} ms) and {paper['ratio_cvxpy_over_search']:.1f}× "
        f"faster than the cvxpy route ({paper['cvxpy_route_seconds'] * 1000:.0f} ms). The robust all-station "
        f"case with 20 per-station components (persistent master, cuts carried over the pose rounds; "
        f"load average {robust['load_before'][0]:.1f}) takes "
        f"{robust['solve_total_s']:.1f} s of exact search over its "
        f"{robust['pose_rounds']} pose rounds; the 13-target Pareto front of that problem "
        f"{pareto['seconds']:.1f} s with one cut pool ({pareto['solves']} master solves, "
        f"{'all' if pareto['all_optimal'] else 'not all'} proven optimal)."
    )
    table_note = (
        f"`random_problem`, monotone costs, 6–8 grades per component; time limit {limit:g} s per instance; "
        f"after: `solve`'s default, before: the lattice search alone ({b_limit:g} s), same seeds; "
        f"{workers} processes: the default with `workers={workers}` where it takes the tangent search "
        f"(both cores; load average {_span(par_loads) if par_loads else '–'} before those runs). Boxes, LP "
        "solves (the tangent search's box LPs, the lattice search's hull-cut LP) and cut rows are medians:"
    )
    lines = textwrap.wrap(prose, width=90) + [""] + textwrap.wrap(table_note, width=90) + [
        "",
        "| components | constraints | after: search | median s | max s | proven | boxes | LP solves | cuts | "
        "worst gap |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key, row in after.items():
        n_comp, m = key.split("x")
        lines.append(f"| {n_comp} | {m} | {_SEARCH_SHORT[row['solver']]} | {row['median_s']:.2f} | {row['max_s']:.2f} | "
                     f"{row['proven']}/{row['seeds']} | {row['median_nodes']:g} | {_solves(row)} | "
                     f"{row['median_cuts']:g} | {_gap(row['worst_gap'])} |")
    lines += [
        "",
        f"The same instances with {workers} processes, and before:",
        "",
        f"| components | constraints | {workers} processes: median s | max s | proven | worst gap | "
        "before: median s | max s | proven | worst gap |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for key in after:
        n_comp, m = key.split("x")
        cells = []
        for side in (parallel.get(key), before.get(key)):
            cells.append(f"{side['median_s']:.2f} | {side['max_s']:.2f} | {side['proven']}/{side['seeds']} | "
                         f"{_gap(side['worst_gap'])}" if side else "– | – | – | –")
        lines.append(f"| {n_comp} | {m} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="3 seeds per cell")
    parser.add_argument("--sections", default="paper,robust,pareto,scaling")
    parser.add_argument("--time-limit", type=float, default=10.0, help="per instance, after (s)")
    parser.add_argument("--before-limit", type=float, default=10.0, help="per instance, persistent master (s)")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--readme", action="store_true", help="print the README text of the record and stop")
    args = parser.parse_args(argv)
    if args.readme:
        sys.stdout.write(readme_block(json.loads(args.out.read_text())))
        return 0
    record: dict[str, Any] = {}
    if args.out.exists():
        # Sections not rerun keep their last record.
        record = json.loads(args.out.read_text())
    record["machine"] = {"python": platform.python_version(), "numpy": np.__version__,
                         "cpus": os.cpu_count(), "platform": platform.platform()}
    for name in args.sections.split(","):
        load_before = _load()
        t0 = time.perf_counter()
        if name == "scaling":
            data = bench_scaling(args.quick, args.time_limit, args.before_limit)
        elif name == "paper":
            data = bench_paper()
        elif name == "robust":
            data = bench_robust()
        elif name == "pareto":
            data = bench_pareto(args.time_limit)
        else:
            parser.error(f"unknown section {name!r}")
        data["load_before"], data["load_after"] = load_before, _load()
        data["section_wall_s"] = time.perf_counter() - t0
        record[name] = data
        if name != "scaling":
            print(name, json.dumps({k: v for k, v in data.items() if k not in ("points", "rounds", "grades")},
                                   default=str), flush=True)
        write_json(args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
