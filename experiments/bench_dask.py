"""Runs on Dask: the local cluster against one process, with the same numbers.

1. ``simulate`` (plain Monte Carlo, shoe_last at its critical pose): one process vs the
   2-worker LocalCluster (``--task-samples`` per task); counts must be equal.
2. The same run with one worker killed (SIGKILL) after the first finished task; the
   count must still be equal.
3. ``sweep`` of shoe_last over targets 0.6:0.9:7 × radii 0.04, 0.05, 0.06 (21
   allocations): in-process vs the cluster; the rows must be equal.

Wall times include the cluster's own overheads (workers build their error models and
load the compiled kernels on their first task), not its start-up. The machine's load
average is recorded: on a shared 2-core machine the ratios move with it.

Usage::

    python experiments/bench_dask.py [--out PATH] [--samples N] [--quick]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import platform
import signal
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocator import load_model  # noqa: E402
from allocator import distributed  # noqa: E402
from allocator.distributed import sweep  # noqa: E402
from allocator.synthesis import exact, montecarlo  # noqa: E402


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def readme_block(record: dict) -> str:
    """The README's Dask figures, from a record of this script."""
    sim, kill, sw = record["simulate"], record["killed_worker"], record["sweep"]
    load = ", ".join(f"{x:g}" for x in record["load_before"])

    def same(flag: bool) -> str:
        return "equal" if flag else "NOT equal"

    return "\n".join([
        f"Recorded by `python experiments/bench_dask.py` ({record['cpus']} cores, load average before the run {load}; "
        "`experiments/results/bench_dask.json`), a LocalCluster of 2 worker processes with 1 thread each "
        f"(start-up {record['cluster_start_s']:.1f} s):",
        "",
        "| run | workers | tasks | wall s, one process | wall s, cluster | result |",
        "|---|---|---|---|---|---|",
        f"| `simulate` shoe_last, {sim['samples']:,d} samples | {sim['workers']} | {sim['tasks']} | "
        f"{sim['wall_single_s']:.1f} (2 threads) | {sim['wall_cluster_s']:.1f} | count {same(sim['equal'])} "
        f"({sim['hits_cluster']:,d}) |",
        f"| the same with seed 2, one worker killed (SIGKILL) after the first finished task | {sim['workers']} | {kill['tasks']} | – | "
        f"{kill['wall_cluster_s']:.1f} | count {same(kill['equal'])} ({kill['hits_cluster']:,d}) |",
        f"| `sweep` shoe_last, {sw['tasks']} allocations | {sw['workers']} | {sw['tasks']} | "
        f"{sw['wall_in_process_s']:.1f} | {sw['wall_cluster_s']:.1f} | rows {same(sw['equal'])} |",
    ])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "bench_dask.json"))
    ap.add_argument("--samples", type=int, default=20_000_000)
    ap.add_argument("--task-samples", type=int, default=1 << 20)
    ap.add_argument("--quick", action="store_true", help="2·10⁶ samples and a 2 × 2 sweep")
    args = ap.parse_args(argv)
    samples = 2_000_000 if args.quick else args.samples
    targets = [0.6, 0.8] if args.quick else list(np.linspace(0.6, 0.9, 7))
    radii = [0.04, 0.05] if args.quick else [0.04, 0.05, 0.06]
    from distributed import Client, LocalCluster

    record: dict = {"platform": platform.platform(), "python": platform.python_version(), "cpus": os.cpu_count(),
                    "load_before": _load()}
    machine = load_model("shoe_last")
    crit = exact.critical_pose(machine, "way2", radius=0.05)
    kw = dict(station=crit.station, pose=crit.pose, radius=0.05, samples=samples, seed=1)
    montecarlo.simulate(machine, "way2", **{**kw, "samples": 1000})  # compile cache warm
    t0 = time.perf_counter()
    single = montecarlo.simulate(machine, "way2", **kw)
    t_single = time.perf_counter() - t0
    t0 = time.perf_counter()
    rows_local = sweep.sweep(machine, targets, radii, progress=False)
    t_sweep_local = time.perf_counter() - t0

    t0 = time.perf_counter()
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR)
    client = Client(cluster)
    t_start = time.perf_counter() - t0
    try:
        est, info = distributed.simulate_mc(machine, "way2", client=client, task_samples=args.task_samples,
                                            progress=False, **kw)
        pids = client.run(os.getpid)
        killed: list[int] = []

        def kill_one(done: int, total: int) -> None:
            if done == 1:
                pid = sorted(pids.values())[0]
                os.kill(pid, signal.SIGKILL)
                killed.append(pid)

        est_k, info_k = distributed.simulate_mc(machine, "way2", client=client, task_samples=args.task_samples,
                                                progress=False, on_result=kill_one, **{**kw, "seed": 2})
        single_k = montecarlo.simulate(machine, "way2", **{**kw, "seed": 2})
        client.wait_for_workers(2, timeout=120)
        t0 = time.perf_counter()
        rows_remote = sweep.sweep(machine, targets, radii, client=client, progress=False)
        t_sweep_remote = time.perf_counter() - t0
    finally:
        client.close()
        cluster.close()

    def strip(rows):
        return [{k: v for k, v in r.items() if k != "solve_time_s"} for r in rows]

    record.update({
        "cluster_start_s": t_start,
        "simulate": {"samples": samples, "tasks": info["tasks"], "workers": info["workers"],
                     "hits_single": single.hits, "hits_cluster": est.hits, "equal": single.hits == est.hits,
                     "wall_single_s": t_single, "wall_cluster_s": info["wall_s"]},
        "killed_worker": {"killed_pid_after_first_task": killed[0] if killed else None, "tasks": info_k["tasks"],
                          "hits_single": single_k.hits, "hits_cluster": est_k.hits,
                          "equal": single_k.hits == est_k.hits, "wall_cluster_s": info_k["wall_s"]},
        "sweep": {"tasks": rows_remote.info["tasks"], "workers": rows_remote.info["workers"],
                  "equal": strip(rows_remote.rows) == strip(rows_local.rows),
                  "wall_in_process_s": t_sweep_local, "wall_cluster_s": t_sweep_remote},
        "load_after": _load(),
    })
    print(json.dumps({k: v for k, v in record.items() if k not in ("platform",)}, indent=1))
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(record, indent=2) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
