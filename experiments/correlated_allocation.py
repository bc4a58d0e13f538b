"""What correlated errors and error shapes do to the least-cost design of ``shoe_last``.

For the independent model and a few ``[[correlations]]`` groups (added to the parsed
model file), ``design.allocate`` is run and the grades, cost, exact (correlated) P at the
critical pose, whether the search was exact, the status, the cost bound and the nonlinear
Monte Carlo are recorded; beside each, the independent optimum's P under the correlated
model (what ignoring the correlation would deliver). Then the report's distribution
comparison (exact P against Monte Carlo per error shape) at the primary scheme's critical
pose. Written to ``experiments/results/correlated_allocation.json``; times are wall times
of one run on a shared machine (load average recorded), no benchmark.

Usage::

    python experiments/correlated_allocation.py [--mc-samples N] [--seed S]
"""

from __future__ import annotations

import argparse
import copy
import os
import sys
import time
import tomllib
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocator import synthesis  # noqa: E402
from allocator.allocation import design  # noqa: E402
from allocator.model import builtin_models, machine_from_dict  # noqa: E402
from allocator.report.io import write_json  # noqa: E402
from allocator.report.sections import distribution_comparison  # noqa: E402

CASES = {
    "independent": [],
    "x and z rail yaw, rho = +0.8": [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": 0.8}],
    "x and z rail yaw, rho = -0.8": [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": -0.8}],
    "x rail angular errors, rho = +0.7": [{"parameters": ["a1-a2.pos.a?"], "coefficient": 0.7}],
    "x and z rails (all), rho = +0.5": [{"components": ["x guide rail", "z guide rail"], "coefficient": 0.5}],
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--mc-samples", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--target", type=float, default=0.667)
    ap.add_argument("--radius", type=float, default=0.05)
    args = ap.parse_args()
    data = tomllib.loads(builtin_models()["shoe_last"].read_text(encoding="utf-8"))
    load = [os.getloadavg()[0]]
    rows = []
    independent = None
    for label, groups in CASES.items():
        model = copy.deepcopy(data)
        if groups:
            model["correlations"] = groups
        machine = machine_from_dict(model, source=f"shoe_last + {label}")
        t0 = time.perf_counter()
        res = design.allocate(machine, target=args.target, radius=args.radius, mc_samples=args.mc_samples,
                              seed=args.seed, with_relaxation=False)
        wall = time.perf_counter() - t0
        if independent is None:
            independent = res
        stations = sorted({s for s, _ in res.constraints})
        ignored = synthesis.critical_pose(machine, independent.grades, radius=args.radius, stations=stations)
        rows.append({
            "case": label, "correlations": groups, "grades": res.grades, "cost": res.cost,
            "probability": res.probability, "exact": res.exact, "reason": res.correlations["reason"],
            "optimal": res.optimal, "status": res.allocation.status,
            "lower_bound": res.allocation.lower_bound,
            "monte_carlo": res.monte_carlo.to_dict() if res.monte_carlo else None,
            "independent_optimum_probability": ignored.probability,
            "independent_optimum_cost": independent.cost, "wall_time_s": wall,
        })
        mc = res.monte_carlo
        print(f"{label:36s} cost {res.cost:8.1f}  P {res.probability:.4f}  exact {res.exact!s:5}  "
              f"{res.allocation.status:42s} MC {mc.p if mc else float('nan'):.4f}  "
              f"independent optimum here: P {ignored.probability:.4f}  {wall:.1f} s")
        print("    grades: " + ", ".join(f"{k}={v}" for k, v in res.grades.items()))
    base = machine_from_dict(copy.deepcopy(data), source="shoe_last")
    crit = synthesis.critical_pose(base, "primary", radius=args.radius)
    shapes = distribution_comparison(base, "primary", station=crit.station, pose=crit.pose, radius=args.radius,
                                     samples=args.mc_samples, seed=args.seed)
    print(shapes.text)
    load.append(os.getloadavg()[0])
    out = Path(__file__).resolve().parent / "results" / "correlated_allocation.json"
    write_json(out, {"model": "shoe_last", "target": args.target, "radius": args.radius, "seed": args.seed,
                     "mc_samples": args.mc_samples, "load_average": load, "cases": rows,
                     "distribution_comparison": shapes.data})
    print(f"wrote {out.name}")


if __name__ == "__main__":
    main()
