"""Start-up time of ``allocator check shoe_last`` as a ratio to ``python -c "import numpy"``.

Both are run as fresh processes with the same interpreter, alternating, ``--repeats`` times;
each keeps its best (fastest) wall time, since other work on the machine only ever slows a run
down. The ratio of the two bests is the figure of merit (target: at most 3). The load average
before and after is recorded because two cores are shared.

Usage::

    python experiments/bench_startup.py [--out PATH] [--repeats N]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results" / "bench_startup.json"

COMMANDS = {
    "python -c 'import numpy'": [sys.executable, "-c", "import numpy"],
    "python -c 'import allocator'": [sys.executable, "-c", "import allocator"],
    "allocator check shoe_last": [sys.executable, "-m", "allocator", "check", "shoe_last"],
}
BASELINE = "python -c 'import numpy'"
TARGET = "allocator check shoe_last"


def _wall(cmd: list[str]) -> float:
    start = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, cwd=ROOT)
    return time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--before", type=Path, default=None,
                    help="a record of the same benchmark on an earlier commit, kept in this one as 'before'")
    ap.add_argument("--commit", default=None, help="the commit measured, stored in the record")
    args = ap.parse_args(argv)

    load_before = os.getloadavg()
    for cmd in COMMANDS.values():  # warm the file cache and the byte-code cache once
        _wall(cmd)
    times: dict[str, list[float]] = {name: [] for name in COMMANDS}
    for _ in range(args.repeats):
        for name, cmd in COMMANDS.items():
            times[name].append(_wall(cmd))
    load_after = os.getloadavg()

    best = {name: min(t) for name, t in times.items()}
    record = {
        "benchmark": "start-up wall time, best of N fresh processes",
        "repeats": args.repeats,
        "best_s": {name: round(t, 4) for name, t in best.items()},
        "median_s": {name: round(sorted(t)[len(t) // 2], 4) for name, t in times.items()},
        "ratio_check_to_numpy": round(best[TARGET] / best[BASELINE], 3),
        "ratio_import_to_numpy": round(best["python -c 'import allocator'"] / best[BASELINE], 3),
        "target_ratio": 3.0,
        "load_average_before": [round(x, 2) for x in load_before],
        "load_average_after": [round(x, 2) for x in load_after],
        "commit": args.commit,
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }
    if args.before is not None:
        earlier = json.loads(args.before.read_text(encoding="utf-8"))
        record["before"] = {k: earlier[k] for k in ("commit", "best_s", "ratio_check_to_numpy", "load_average_before")}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    tmp = args.out.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, args.out)
    for name in COMMANDS:
        print(f"{name:32s} best {best[name]:.3f} s  median {record['median_s'][name]:.3f} s")
    print(f"ratio check / numpy = {record['ratio_check_to_numpy']:.2f} (target <= 3); "
          f"load {record['load_average_before']} -> {record['load_average_after']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
