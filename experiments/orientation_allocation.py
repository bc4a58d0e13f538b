"""Least-cost allocation with and without a limit on the tool-axis deviation.

For each built-in model with cost models and each angle limit θ (none, then the given
ones), ``design.allocate(machine, target, radius, angle_limit=θ)`` is run and the grades,
cost, exact P(e_v ≤ r), P_tilt, the joint bound P·P_tilt (Gaussian correlation
inequality), the nonlinear Monte Carlo of P and of the joint probability, pose rounds and
times are recorded in ``experiments/results/orientation_allocation.json``. Times are wall
times of one run on a shared machine (the load average is recorded with them); they are
no benchmark.

Usage::

    python experiments/orientation_allocation.py [--model shoe_last] [--angles 200,150] [--mc-samples N]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocator import load_model  # noqa: E402
from allocator.allocation import design  # noqa: E402
from allocator.report.io import write_json  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", default="shoe_last")
    ap.add_argument("--angles", default="200,150", help="angle limits in µrad, comma-separated")
    ap.add_argument("--target", type=float, default=0.667)
    ap.add_argument("--radius", type=float, default=0.05)
    ap.add_argument("--mc-samples", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    machine = load_model(args.model)
    rows = []
    for theta in [None] + [float(a) * 1e-6 for a in args.angles.split(",")]:
        t0 = time.perf_counter()
        res = design.allocate(machine, target=args.target, radius=args.radius, angle_limit=theta,
                              mc_samples=args.mc_samples, seed=args.seed)
        wall = time.perf_counter() - t0
        jm = res.joint_monte_carlo
        rows.append({
            "angle_limit_urad": None if theta is None else theta * 1e6, "grades": res.grades, "cost": res.cost,
            "p_position": res.probability, "p_tilt": res.p_tilt, "joint_bound": res.joint_bound,
            "mc_position": res.monte_carlo.to_dict() if res.monte_carlo else None,
            "mc_joint": jm.to_dict() if jm else None, "critical": res.critical.to_dict(),
            "pose_rounds": res.pose_rounds, "exact_time_s": res.exact_time_s, "wall_time_s": wall,
        })
        line = (f"θ = {'none' if theta is None else f'{theta * 1e6:g} µrad':>9}: cost {res.cost:8.1f}  "
                f"P {res.probability:.4f}")
        if theta is not None:
            line += f"  P_tilt {res.p_tilt:.4f}  bound {res.joint_bound:.4f}"
            if jm:
                line += f"  joint MC {jm.p:.4f} [{jm.ci[0]:.4f}, {jm.ci[1]:.4f}]"
        print(line + f"  {wall:.1f} s  " + ", ".join(f"{c}={g}" for c, g in res.grades.items()))
    out = Path(__file__).resolve().parent / "results" / "orientation_allocation.json"
    write_json(out, {"model": args.model, "target": args.target, "radius": args.radius, "seed": args.seed,
                     "mc_samples": args.mc_samples, "load_average": list(os.getloadavg()), "rows": rows})
    print(f"wrote {out.name}")


if __name__ == "__main__":
    main()
