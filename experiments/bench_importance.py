"""Rare failures P(e_v > r) on the nonlinear chain by importance sampling, against the exact first order.

For each machine (the built-in ones and vmc_3axis with correlated x-axis errors, at its
first scheme's critical pose) and each first-order failure
probability 1e-3 … 1e-9 the radius is set so that the exact first-order tail is that
value; the importance-sampling estimate on the compiled nonlinear chain is reported with
its 95 % interval, effective sample size, samples and wall time. Plain Monte Carlo would
need about 4·10¹¹ samples for the same ±10 % at 1e-9. The load average is recorded.

Usage::

    python experiments/bench_importance.py [--out PATH] [--samples N] [--seed S]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocator import load_model  # noqa: E402
from allocator.prob import ball_probability  # noqa: E402
from allocator.report.io import write_json  # noqa: E402
from allocator.synthesis import exact, importance  # noqa: E402

P_FAILS = [1e-3, 1e-5, 1e-7, 1e-9]
MACHINES: dict[str, tuple[str, list[dict]]] = {
    "shoe_last": ("shoe_last", []),
    "vmc_3axis": ("vmc_3axis", []),
    "five_axis": ("five_axis", []),
    "vmc_3axis, x axis at ρ = 0.6": ("vmc_3axis", [{"components": ["x axis"], "coefficient": 0.6}]),
}
"""Row label → (built-in model, ``[[correlations]]`` groups added to it): the built-in
machines, and vmc_3axis with every parameter of its x axis correlated pairwise by 0.6."""


def _machine(label: str):
    name, groups = MACHINES[label]
    if not groups:
        return load_model(name)
    import tomllib

    from allocator import machine_from_dict
    from allocator.model import builtin_models

    data = tomllib.loads(builtin_models()[name].read_text(encoding="utf-8"))
    data["correlations"] = groups
    return machine_from_dict(data, source=label)


_radius_for = importance.radius_for_failure


def readme_block(record: dict) -> str:
    """The README's rare-failure table, from a record of this script."""
    load = ", ".join(f"{x:g}" for x in record["load_before"])
    lines = [
        f"Recorded by `python experiments/bench_importance.py` ({record['cpus']} cores, load average before the run "
        f"{load}; `experiments/results/bench_importance.json`): P(e_v > r) on the compiled nonlinear chain at each "
        f"machine's critical pose, {record['samples']:,d} samples, seed {record['seed']}, the radius set so that the "
        "exact first-order tail takes each value:",
        "",
        "| machine | exact first order | importance sampling | 95 % interval | ± | ESS | s | plain MC samples for the same ± |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in record["rows"]:
        lines.append(
            f"| {r['machine']} | {r['p_fail_first_order']:.2e} | {r['p_fail']:.4e} | "
            f"[{r['ci_fail'][0]:.4e}, {r['ci_fail'][1]:.4e}] | {100 * r['relative_half_width']:.1f} % | "
            f"{r['ess']:,.0f} | {r['wall_s']:.2f} | {r['plain_mc_samples_for_same_half_width']:.1e} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_importance.json"))
    ap.add_argument("--samples", type=int, default=importance.DEFAULT_SAMPLES)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rows = []
    load_before = [round(x, 2) for x in os.getloadavg()]
    for name in MACHINES:
        machine = _machine(name)
        scheme = next(iter(machine.schemes))
        crit = exact.critical_pose(machine, scheme, radius=0.05)
        cov = exact.covariance(machine, scheme, station=crit.station, pose=crit.pose)
        # Warm the compiled kernel (compile cache) outside the timed runs.
        importance.simulate(machine, scheme, station=crit.station, pose=crit.pose, radius=0.05, samples=100)
        for p in P_FAILS:
            r = _radius_for(cov, p)
            t0 = time.perf_counter()
            est = importance.simulate(machine, scheme, station=crit.station, pose=crit.pose, radius=r,
                                      samples=args.samples, seed=args.seed)
            wall = time.perf_counter() - t0
            rows.append({
                "machine": name, "scheme": scheme, "station": crit.station, "pose": crit.pose, "radius": r,
                "p_fail_first_order": est.p_fail_first_order, "p_fail": est.p_fail, "ci_fail": list(est.ci_fail),
                "relative_half_width": est.relative_half_width, "ess": est.ess, "samples": est.samples,
                "failures": est.failures, "min_radius_ratio": est.min_radius_ratio, "wall_s": wall,
                "correlated": est.correlated,
                "ratio_to_first_order": est.p_fail / est.p_fail_first_order,
                "plain_mc_samples_for_same_half_width": (1.96 / est.relative_half_width) ** 2 * (1 - p) / p,
            })
            print(f"{name:10s} p1={est.p_fail_first_order:.2e} is={est.p_fail:.4e} "
                  f"[{est.ci_fail[0]:.4e}, {est.ci_fail[1]:.4e}] +-{100 * est.relative_half_width:.1f}% "
                  f"ess {est.ess:,.0f} {wall:.2f} s")
    record = {
        "what": "importance sampling of P(e_v > r) on the nonlinear chain vs the exact first-order tail",
        "seed": args.seed, "samples": args.samples, "margin": importance.DEFAULT_MARGIN,
        "platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
        "load_before": load_before, "load_after": [round(x, 2) for x in os.getloadavg()], "rows": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_json(out, record)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
