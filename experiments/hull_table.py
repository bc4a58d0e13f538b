"""Write the shipped hull-cut bounds, ``allocator/data/hull_bounds.csv``.

One row per grid target 0.010, 0.011, …, 0.999 (:data:`allocator.allocation.hull.GRID`):
the certified ``h(w)`` of every weight in :data:`allocator.allocation.hull.WEIGHTS` at
radius 1 (:func:`allocator.allocation.hull.weight_bounds`). The searches read a row
instead of computing it per solve; ``tests/test_allocation_search.py`` recomputes some
rows and checks every row against boundary points.

Usage::

    python experiments/hull_table.py [--out PATH]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocator.allocation import hull  # noqa: E402
from allocator.report.io import write_text  # noqa: E402

DEFAULT_OUT = Path(__file__).resolve().parents[1] / "allocator" / "data" / "hull_bounds.csv"


def grid() -> list[float]:
    """The shipped grid targets."""
    return [k / 1000 for k in range(10, 1000)]


def table_text() -> str:
    """The CSV text: ``target`` then one column per weight, full precision."""
    lines = [hull._header()]
    for t in grid():
        bound = hull.weight_bounds(t, 1.0)[1]
        lines.append(f"{t:.3f}," + ",".join(repr(float(b)) for b in bound))
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    write_text(args.out, table_text())
    print(f"wrote {args.out} ({len(grid())} targets, {time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
