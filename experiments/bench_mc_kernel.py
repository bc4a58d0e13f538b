"""Samples per second of the Monte Carlo paths for one 24-parameter station chain.

Paths, all counting ‖e(δ)‖ ≤ r for δ ~ N(0, diag σ²) at one fixed pose:

(a) a Python loop calling the CasADi Function once per sample (fewer samples);
(b) the CasADi VM, ``Function.map(chunk, 'thread', threads)`` on numpy draws;
(c) the compiled kernel with numpy PCG64 draws (``generator='pcg64'``);
(c') the compiled kernel drawing inside C (default ``'splitmix-ziggurat'``);
(d) the compiled kernel alone on pre-drawn δ.

Every rate is the best of ``--repeats`` runs (other work on the machine only
ever slows a run down). Ratios are against (a), measured in the same process.

Usage::

    python experiments/bench_mc_kernel.py [--out PATH] [--threads N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Callable

import casadi as ca
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocator.compiled import MonteCarloKernel  # noqa: E402
from allocator.compiled.batch import default_threads  # noqa: E402

OFFSETS = [(120.0, -40.0, 300.0), (0.0, 250.0, 80.0), (-60.0, 10.0, 150.0), (35.0, 0.0, -220.0)]
TOOL = (5.0, -12.0, 90.0)
POSE = (120.0, -75.0, 0.7)  # q_z mm, q_x mm, q_c rad
SCALE = np.tile([2e-3, 2e-3, 2e-3, 1e-5, 1e-5, 1e-5], 4)  # σ: mm for offsets, rad for angles
RADIUS = 0.008  # mm; puts P(e_v ≤ r) near one half


def _htm(rotation: ca.SX | None = None, translation=(0, 0, 0)) -> ca.SX:
    t = ca.SX.eye(4)
    if rotation is not None:
        t[0:3, 0:3] = rotation
    t[0:3, 3] = ca.vertcat(*translation)
    return t


def _rot(axis: int, a: ca.SX) -> ca.SX:
    c, s = ca.cos(a), ca.sin(a)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    r = ca.SX.eye(3)
    r[i, i], r[j, j] = c, c
    r[i, j], r[j, i] = (s, -s) if axis == 1 else (-s, s)
    return _htm(r)


def _error(d: ca.SX) -> ca.SX:
    """Exact small-error transform Trans(ex, ey, ez)·Rx·Ry·Rz."""
    return _htm(None, (d[0], d[1], d[2])) @ _rot(0, d[3]) @ _rot(1, d[4]) @ _rot(2, d[5])


def station_function() -> ca.Function:
    """e(δ) of a z slide, an x slide and a rotary table, 4 error slots × 6 = 24 parameters."""
    q = ca.DM(POSE)
    d = ca.SX.sym("d", 24)

    def point(delta):
        t = _htm(None, OFFSETS[0]) @ _error(delta[0:6]) @ _htm(None, (0, 0, q[0])) @ _error(delta[6:12])
        t = t @ _htm(None, OFFSETS[1]) @ _error(delta[12:18]) @ _htm(None, (q[1], 0, 0)) @ _rot(2, q[2])
        t = t @ _error(delta[18:24]) @ _htm(None, OFFSETS[2]) @ _htm(None, OFFSETS[3])
        return (t @ ca.vertcat(*TOOL, 1))[0:3]

    return ca.Function("station", [d], [point(d) - point(ca.DM.zeros(24))], ["d"], ["e"])


def best_rate(run: Callable[[], int], n: int, repeats: int) -> tuple[float, float, int]:
    """Best samples/s over ``repeats`` runs, the best time, and the count of that run."""
    best_t, count = float("inf"), 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        count = run()
        best_t = min(best_t, time.perf_counter() - t0)
    return n / best_t, best_t, count


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "bench_mc_kernel.json"))
    parser.add_argument("--threads", type=int, default=default_threads())
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smaller sample counts (about 10x)")
    args = parser.parse_args(argv)
    div = 10 if args.quick else 1
    load_before = [round(x, 2) for x in os.getloadavg()]
    threads = args.threads
    fun = station_function()
    rng = np.random.default_rng(0)

    sizes = {"a": 20_000 // div, "b": 1_000_000 // div, "c": 10_000_000 // div, "c_prime": 20_000_000 // div,
             "d": 2_000_000 // div}
    rows = []

    def naive() -> int:
        hits = 0
        for _ in range(sizes["a"]):
            e = np.array(fun(SCALE * rng.standard_normal(24)))
            hits += int(np.linalg.norm(e) <= RADIUS)
        return hits

    chunk = 65536
    mapped = {chunk: fun.map(chunk, "thread", threads)}

    def vm_map() -> int:
        hits = 0
        n = sizes["b"]
        for first in range(0, n, chunk):
            m = min(chunk, n - first)
            f = mapped.get(m) or mapped.setdefault(m, fun.map(m, "thread", threads))
            delta = SCALE * rng.standard_normal((m, 24))
            e = np.asarray(f(ca.DM(delta.T)).full())
            hits += int(np.count_nonzero(np.einsum("ij,ij->j", e, e) <= RADIUS * RADIUS))
        return hits

    kernel = MonteCarloKernel(fun, threads=threads)
    if not kernel.compiled:
        print(f"warning: compiled kernel unavailable ({kernel.fallback_reason}); (c), (c'), (d) use the VM")

    def compiled_numpy_draws() -> int:
        return kernel.sample(SCALE, radius=RADIUS, n_samples=sizes["c"], seed=1, generator="pcg64").n_within

    def compiled_c_draws() -> int:
        return kernel.sample(SCALE, radius=RADIUS, n_samples=sizes["c_prime"], seed=1).n_within

    delta = SCALE * np.random.default_rng(2).standard_normal((sizes["d"], 24))

    def kernel_alone() -> int:
        return kernel.count(delta, radius=RADIUS).n_within

    paths = [
        ("a", "naive Python loop, one Function call per sample", naive, 1),
        ("b", f"CasADi VM map on {chunk}-sample chunks, numpy draws", vm_map, 1),
        ("c", "compiled kernel, numpy PCG64 draws", compiled_numpy_draws, args.repeats),
        ("c_prime", "compiled kernel, draws in C (splitmix-ziggurat)", compiled_c_draws, args.repeats),
        ("d", "compiled kernel alone, pre-drawn delta", kernel_alone, args.repeats),
    ]
    for key, label, run, repeats in paths:
        rate, seconds, count = best_rate(run, sizes[key], repeats)
        rows.append({"path": key, "label": label, "n_samples": sizes[key], "seconds": seconds,
                     "samples_per_s": rate, "fraction_within": count / sizes[key]})
    base = rows[0]["samples_per_s"]
    for row in rows:
        row["ratio_vs_a"] = row["samples_per_s"] / base

    print(f"station chain: 24 parameters, pose {POSE}, r = {RADIUS} mm, threads = {threads}, "
          f"compiled = {kernel.compiled} ({kernel.lanes} lanes, {kernel.march or 'default -march'}), "
          f"load average before {load_before}")
    print(f"{'path':8} {'samples/s':>12} {'x (a)':>9} {'N':>10} {'P est.':>8}  description")
    for row in rows:
        print(f"{row['path']:8} {row['samples_per_s']:12.4g} {row['ratio_vs_a']:9.1f} {row['n_samples']:10d} "
              f"{row['fraction_within']:8.4f}  {row['label']}")

    report = {
        "benchmark": "bench_mc_kernel",
        "load_before": load_before, "load_after": [round(x, 2) for x in os.getloadavg()],
        "kernel": {"lanes": kernel.lanes, "march": kernel.march},
        "machine": {"platform": platform.platform(), "python": platform.python_version(),
                    "cpus": os.cpu_count(), "threads": threads, "casadi": ca.__version__, "numpy": np.__version__},
        "compiled": kernel.compiled,
        "timing": f"best of {args.repeats} runs for c, c_prime, d; one run for a and b",
        "radius_mm": RADIUS,
        "results": rows,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
