"""The persistent-HiGHS search with and without cutting every stored solution, on the scaling instances.

``method="highspy"`` cuts each master optimum only; ``method="solutions"`` also checks every
integer-feasible point HiGHS stores on its way to that optimum (MIP solution callback)
and cuts the failing ones. Both run on the same instances of
``experiments/bench_allocation_scale.py`` in one process, alternating which goes first
per seed; the machine load (``os.getloadavg()``) is recorded before and after.

Usage::

    python experiments/bench_allocation_solutions.py [--seeds 4] [--time-limit 10] [--cells 10x6,20x6,20x24,40x24]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

_HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE.parent))
sys.path.insert(0, str(_HERE))

from allocator.allocation.exact import solve  # noqa: E402
from allocator.report.io import write_json  # noqa: E402
from bench_allocation_scale import scaling_instance  # noqa: E402

DEFAULT_OUT = _HERE / "results" / "bench_allocation_solutions.json"
METHODS = ("highspy", "solutions")


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def run_cell(components: int, constraints: int, seeds: int, time_limit: float) -> dict[str, Any]:
    runs: dict[str, list[dict[str, Any]]] = {m: [] for m in METHODS}
    for seed in range(seeds):
        problem = scaling_instance(seed, components, constraints)
        for method in (METHODS if seed % 2 == 0 else METHODS[::-1]):
            t0 = time.perf_counter()
            res = solve(problem, method=method, time_limit=time_limit)
            runs[method].append({"seed": seed, "time_s": time.perf_counter() - t0, "optimal": bool(res.optimal),
                                 "cost": res.cost, "lower_bound": res.lower_bound, "gap": res.gap,
                                 "master_solves": res.iterations, "cuts": int(sum(res.cuts.values()))})
    cell: dict[str, Any] = {"components": components, "constraints": constraints, "time_limit_s": time_limit}
    for method, rows in runs.items():
        cell[method] = {"median_s": statistics.median(r["time_s"] for r in rows),
                        "proven": sum(r["optimal"] for r in rows), "seeds": len(rows),
                        "median_gap": statistics.median(r["gap"] for r in rows),
                        "median_solves": statistics.median(r["master_solves"] for r in rows),
                        "runs": rows}
    return cell


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--time-limit", type=float, default=10.0)
    parser.add_argument("--cells", default="10x6,20x6,20x24,40x24")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args(argv)
    cells = [tuple(int(v) for v in c.split("x")) for c in args.cells.split(",")]
    record: dict[str, Any] = {"load_before": _load(), "cells": []}
    for n_comp, m in cells:
        cell = run_cell(n_comp, m, args.seeds, args.time_limit)
        record["cells"].append(cell)
        a, b = cell["highspy"], cell["solutions"]
        print(f"{n_comp:>3} × {m:<3} highspy median {a['median_s']:6.2f} s proven {a['proven']}/{a['seeds']} "
              f"gap {a['median_gap']:.4f} | solutions median {b['median_s']:6.2f} s proven {b['proven']}/{b['seeds']} "
              f"gap {b['median_gap']:.4f}", flush=True)
    record["load_after"] = _load()
    write_json(args.out, record)
    print(f"load {record['load_before']} -> {record['load_after']}; wrote {args.out.name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
