"""Closing numbers of the workspace certificate and the machine-yield design (issue 10, items 1-2).

* the certificate (:func:`allocator.certify`) of every built-in model's first scheme at
  r = 0.05 mm, gap 1e-3, at most 200 000 boxes, with no target (a bound of the minimum
  over the workspace: bound, smallest P, gap, boxes, seconds);
* the certificate of ``shoe_last``'s least-cost design for P >= 0.667 (``allocate`` with
  ``certify=True``);
* the least-cost grades of ``shoe_last`` for a machine-yield bound >= 0.667 against the
  per-station optimum (every station P >= 0.667): grades, cost, bound, Monte Carlo yield.

Usage::

    python experiments/certificate_yield.py        # writes experiments/results/certificate_yield.json

Times depend on the machine and its load; the load average is recorded with them.
"""

from __future__ import annotations

import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RECORD = ROOT / "experiments" / "results" / "certificate_yield.json"
sys.path.insert(0, str(ROOT))

SETTINGS = {"radius": 0.05, "target": 0.667, "gap": 1e-3, "max_boxes": 200_000, "yield_target": 0.667,
            "mc_samples": 1_000_000, "seed": 0}


def main() -> int:
    import allocator
    from allocator.allocation import design

    s = SETTINGS
    out: dict = {"settings": s, "load_average_start": list(os.getloadavg()), "python": platform.python_version(),
                 "certificates": {}}
    for name in ("shoe_last", "vmc_3axis", "five_axis"):
        machine = allocator.load_model(name)
        scheme = next(iter(machine.schemes))
        c = allocator.certify(machine, scheme, radius=s["radius"], target=0.0, gap=s["gap"],
                              max_boxes=s["max_boxes"])
        out["certificates"][name] = {"scheme": scheme, **{k: v for k, v in c.to_dict().items() if k != "per_station"}}
        print(f"{name}: {c.status}, bound {c.lower_bound:.5f}, smallest P {c.worst_probability:.5f}, gap {c.gap:.2e}, "
              f"{c.boxes} boxes, {c.seconds:.1f} s", flush=True)
    machine = allocator.load_model("shoe_last")
    best = design.allocate(machine, target=s["target"], radius=s["radius"], certify=True, mc_samples=0,
                           with_relaxation=False)
    c = best.certificate
    out["optimum_certificate"] = {"grades": best.grades, "cost": best.cost, "rounds": best.pose_rounds,
                                  **{k: v for k, v in c.to_dict().items() if k not in ("per_station", "grades")}}
    print(f"optimum {best.grades}: {c.status}, bound {c.lower_bound:.5f}, {c.boxes} boxes, {c.seconds:.1f} s",
          flush=True)
    t0 = time.perf_counter()
    res = design.allocate(machine, yield_target=s["yield_target"], radius=s["radius"], mc_samples=s["mc_samples"],
                          seed=s["seed"], with_relaxation=False)
    y = res.machine_yield
    out["yield_design"] = {
        "grades": res.grades, "cost": res.cost, "optimal": res.optimal, "bound": y["bound"],
        "per_station": y["per_station"], "monte_carlo": y["monte_carlo"], "rounds": res.pose_rounds,
        "per_station_optimum": y["per_station_optimum"], "extra_cost": y["extra_cost"],
        "seconds": time.perf_counter() - t0,
    }
    print(f"yield design {res.grades} cost {res.cost:.1f} bound {y['bound']:.4f} MC {y['monte_carlo']['p']:.4f}; "
          f"per-station optimum cost {y['per_station_optimum']['cost']:.1f} bound {y['per_station_optimum']['bound']:.4f} "
          f"MC {y['per_station_optimum']['monte_carlo']['p']:.4f}", flush=True)
    out["load_average_end"] = list(os.getloadavg())
    RECORD.write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    print(f"wrote {RECORD.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
