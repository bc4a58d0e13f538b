"""What limits the exact allocation: how far each relaxation sits below the optimum, and why.

Measurements on the scaling benchmark's instances (``bench_allocation_scale.py``):

* ``root``: on the 10-component × 6-constraint seeds, where every instance is proven, the
  root LP bound with hull rows only, and with hull and converged tangent rows, as a gap
  below the proven optimum.
* ``curvature``: on the 40 × 24 instance of seed 0, the converged root LP; the MILP over the
  root's rows (HiGHS, the rows frozen); whether that MILP's optimum passes, and its P. A MILP
  optimum that meets every root row and still fails shows that the gap is curvature of the
  feasible set (rows are needed near each candidate), not integrality.
* ``long_run``: the tangent branch and bound on that instance for a longer limit: the bound
  at the end, boxes and gap.
* ``mixing``: on the 20 × 6 instance of seed 0, the converged root LP against the proven
  optimum, and how its one-hot weights mix grades: components with weight on two grades
  or more apart skip the grades between (their cost is not convex in the log-variance).
* ``rounds``: the tangent branch and bound on 20 × 6 seeds with 2 separation rounds per box
  (the search's) and with 25 (each box's rows near convergence): boxes against seconds.
* ``incumbent``: the tangent branch and bound on the hardest 20 × 6 seeds started from its
  own first incumbent and from the proven optimum: if the boxes barely fall, the bound, not
  the incumbent, is what a proof waits for.
* ``disjunction``: on the hardest 20 × 6 seed, the converged root LP against the best bound
  one component's disjunction gives (every grade of that component fixed in turn, each box
  LP converged, the least of them): how much of the gap a single branching level can close.
* ``convexity``: random covariance pairs on the boundary ``P = p`` and points between them;
  the worst ``P − p`` there per target. Where it is negative the set ``{Σ : P ≥ p}`` is not
  convex, so rows linear in the variances cannot be tangent planes of it: the hull rows
  must hold for the rank-one extremes as well.
* ``targets``: every 40 × 24 seed at the benchmark's limit (10 s): its target, gap and
  converged root, how many components the root mixes, and random neighbourhoods of the
  incumbent (every grade combination of 4 components) searched for a cheaper passing
  assignment: where none is found, the gap is the bound's.
* ``outer``: outer approximation on the 40 × 24 instance of seed 0: the MILP over the
  root's rows, solved again after each optimum's own tangent rows are added; each MILP
  bound is valid, set against the branch and bound's (``long_run``).
* ``time_to_proof``: every 40 × 24 seed with the benchmark's search and a long limit
  (240 s): how far the benchmark's 10 s is from a proof where one comes, and the gaps
  where none does.

Usage::

    python experiments/allocation_limits.py [--long-limit 60] [--out experiments/results/allocation_limits.json]
    python experiments/allocation_limits.py --only targets,outer   # update those in the record
    python experiments/allocation_limits.py --only time_to_proof   # about 40 min
"""

from __future__ import annotations

import argparse
import os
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

from allocator.allocation import branching  # noqa: E402
from allocator.allocation.exact import solve  # noqa: E402
from allocator.allocation.search import _repair  # noqa: E402
from allocator.report.io import write_json  # noqa: E402
from bench_allocation_scale import scaling_instance  # noqa: E402

DEFAULT_OUT = _HERE / "results" / "allocation_limits.json"
# Separation rounds for a converged root (the bound moves by < 1e-5 relative after ~160
# on these instances); the search itself stops its root earlier.
_CONVERGED = 200


def _root_bound(problem, incumbent: np.ndarray, tangent: bool) -> float:
    # Hull rows only: no tangent rows at the incumbent, and none separated.
    lp = branching._CutLP(problem, incumbent, tangent_rows=tangent)
    out = lp.bound(problem.tightest(), np.array(problem.n_grades) - 1, rounds=_CONVERGED if tangent else 0)
    return out[0]


def measure_root(seeds: int = 10) -> dict[str, Any]:
    rows = []
    for seed in range(seeds):
        problem = scaling_instance(seed, 10, 6)
        best = solve(problem, method="lattice", time_limit=120.0)
        start = _repair(problem, problem.indices_of(best.grades))
        hull = _root_bound(problem, start, tangent=False)
        both = _root_bound(problem, start, tangent=True)
        rows.append({"seed": seed, "optimum": best.cost, "optimal": best.optimal,
                     "hull_gap": (best.cost - hull) / best.cost, "tangent_hull_gap": (best.cost - both) / best.cost})
    hull_gaps = [r["hull_gap"] for r in rows]
    both_gaps = [r["tangent_hull_gap"] for r in rows]
    return {"instances": "10 components x 6 constraints", "rows": rows,
            "hull_gap_range": [min(hull_gaps), max(hull_gaps)], "hull_gap_median": statistics.median(hull_gaps),
            "tangent_hull_gap_range": [min(both_gaps), max(both_gaps)],
            "tangent_hull_gap_median": statistics.median(both_gaps)}


def _root_milp(problem) -> tuple[Any, float, np.ndarray]:
    """The LP of the tangent search started from the repaired cheapest grades (returned
    too), its root converged and its one-hot columns made integer (a MILP over the root's
    rows), and that root's bound."""
    import highspy

    incumbent = _repair(problem, problem.cheapest())
    lp = branching._CutLP(problem, incumbent)
    root, _, _ = lp.bound(problem.tightest(), np.array(problem.n_grades) - 1, rounds=_CONVERGED)
    lp.h.changeColsIntegrality(lp.n, lp.cols, np.array([highspy.HighsVarType.kInteger] * lp.n))
    return lp, root, incumbent


def _mixed(problem, x: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """The components whose LP weights ``x`` use two grades or more, with the grade indices used."""
    used = ((j, np.flatnonzero(x[problem.offsets[j]:problem.offsets[j + 1]] > 1e-6)) for j in range(problem.n_components))
    return [(j, u) for j, u in used if len(u) > 1]


def measure_curvature(seed: int = 0, milp_limit: float = 120.0) -> dict[str, Any]:
    problem = scaling_instance(seed, 40, 24)
    lp, root, incumbent = _root_milp(problem)
    h = lp.h
    h.setOptionValue("time_limit", milp_limit)
    t0 = time.perf_counter()
    h.run()
    milp_s = time.perf_counter() - t0
    status = h.getModelStatus()
    x = np.asarray(h.getSolution().col_value)
    point = np.array([int(np.argmax(x[problem.offsets[j]:problem.offsets[j + 1]])) for j in range(problem.n_components)])
    value = float(h.getInfo().objective_function_value)
    return {"instance": f"40 components x 24 constraints, seed {seed}", "target": problem.target,
            "incumbent_cost": float(problem.cost(incumbent)), "root_bound": root, "root_rows": lp.rows,
            "milp_status": str(status).split(".")[-1], "milp_seconds": milp_s, "milp_bound": value,
            "milp_point_probability": float(problem.min_probability(point)),
            "milp_point_passes": bool(problem.min_probability(point) >= problem.target)}


def measure_long_run(seed: int = 0, limit: float = 60.0) -> dict[str, Any]:
    problem = scaling_instance(seed, 40, 24)
    res = solve(problem, method="tangent", time_limit=limit)
    return {"instance": f"40 components x 24 constraints, seed {seed}", "time_limit_s": limit,
            "seconds": res.solve_time_s, "cost": res.cost, "lower_bound": res.lower_bound, "gap": res.gap,
            "boxes": res.nodes, "optimal": res.optimal}


def measure_mixing(seed: int = 0) -> dict[str, Any]:
    problem = scaling_instance(seed, 20, 6)
    best = solve(problem, method="tangent", time_limit=300.0)
    start = _repair(problem, problem.indices_of(best.grades))
    lp = branching._CutLP(problem, start)
    root, x, _ = lp.bound(problem.tightest(), np.array(problem.n_grades) - 1, rounds=_CONVERGED)
    mixes = [{"component": problem.components[j], "weights": {int(g): float(x[problem.offsets[j] + g]) for g in used},
              "span": int(used[-1] - used[0])} for j, used in _mixed(problem, x)]
    return {"instance": f"20 components x 6 constraints, seed {seed}", "seed": seed,
            "components": problem.n_components, "optimum": best.cost, "optimal": best.optimal,
            "root_bound": root, "root_gap": (best.cost - root) / best.cost, "fractional": len(mixes),
            "skipping": sum(1 for m in mixes if m["span"] >= 2), "mixes": mixes}


def measure_rounds(seeds: tuple[int, ...] = (0, 2), rounds: tuple[int, ...] = (2, 25)) -> dict[str, Any]:
    rows = []
    kept = branching._NODE_ROUNDS
    try:
        for k in rounds:
            branching._NODE_ROUNDS = k
            for seed in seeds:
                res = solve(scaling_instance(seed, 20, 6), method="tangent", time_limit=300.0)
                rows.append({"seed": seed, "rounds": k, "boxes": res.nodes, "seconds": res.solve_time_s,
                             "optimal": res.optimal, "lp_solves": res.iterations})
    finally:
        branching._NODE_ROUNDS = kept
    return {"instances": "20 components x 6 constraints", "search_rounds": kept, "rows": rows}


def measure_incumbent(seeds: tuple[int, ...] = (6, 7, 12)) -> dict[str, Any]:
    rows = []
    own = branching._repair
    for seed in seeds:
        problem = scaling_instance(seed, 20, 6)
        first = solve(problem, method="tangent", time_limit=300.0)
        optimum = problem.indices_of(first.grades)
        calls = []

        def start_at_optimum(prob, point):
            # The search's first repair gives its first incumbent (and the hull rows' basis).
            calls.append(1)
            return optimum.copy() if len(calls) == 1 else own(prob, point)

        branching._repair = start_at_optimum
        try:
            again = solve(problem, method="tangent", time_limit=300.0)
        finally:
            branching._repair = own
        rows.append({"seed": seed, "optimal": first.optimal and again.optimal, "same_cost": again.cost == first.cost,
                     "boxes": first.nodes, "seconds": first.solve_time_s,
                     "boxes_from_optimum": again.nodes, "seconds_from_optimum": again.solve_time_s})
    return {"instances": "20 components x 6 constraints", "rows": rows}


def measure_disjunction(seed: int = 7, rounds: int = _CONVERGED) -> dict[str, Any]:
    problem = scaling_instance(seed, 20, 6)
    best = solve(problem, method="tangent", time_limit=300.0)
    lp = branching._CutLP(problem, _repair(problem, problem.cheapest()))
    lo0, hi0 = problem.tightest(), np.array(problem.n_grades) - 1
    root = lp.bound(lo0, hi0, rounds=_CONVERGED)[0]
    per_component = {}
    for j in range(problem.n_components):
        least = np.inf
        for g in range(problem.n_grades[j]):
            lo, hi = lo0.copy(), hi0.copy()
            lo[j] = hi[j] = g
            if not problem.meets_target(lo[None, :])[0]:
                continue  # the box's tightest point fails: no point of it passes
            out = lp.bound(lo, hi, rounds=rounds)
            if out is not None:
                least = min(least, out[0])
        # The root's bound holds in every box too (a box's rows may stop short of it).
        per_component[problem.components[j]] = float(max(least, root))
    name = max(per_component, key=per_component.get)
    return {"instance": f"20 components x 6 constraints, seed {seed}", "seed": seed, "optimum": best.cost,
            "optimal": best.optimal, "root_bound": root, "best_component": name,
            "disjunctive_bound": per_component[name], "per_component": per_component,
            "closed": (per_component[name] - root) / (best.cost - root)}


def measure_targets(seeds: int = 10, limit: float = 10.0, neighbourhoods: int = 1000, size: int = 4) -> dict[str, Any]:
    """Per 40 x 24 seed: the target, the benchmark's result at ``limit``, the converged root
    and how it mixes grades, and a large-neighbourhood check of the incumbent."""
    rows = []
    for seed in range(seeds):
        problem = scaling_instance(seed, 40, 24)
        res = solve(problem, time_limit=limit)
        incumbent = problem.indices_of(res.grades)
        lp = branching._CutLP(problem, incumbent)
        root, x, _ = lp.bound(problem.tightest(), np.array(problem.n_grades) - 1, rounds=_CONVERGED)
        spans = [(int(used[-1] - used[0]), int(used[0])) for _, used in _mixed(problem, x)]
        # Every grade combination of `size` random components, the others at the incumbent's
        # grades: the cheapest passing one, if any is cheaper than the incumbent.
        rng = np.random.default_rng(seed)
        n_grades = np.array(problem.n_grades)
        best, best_cost, checked = incumbent.copy(), float(res.cost), 0
        for _ in range(neighbourhoods):
            chosen = rng.choice(problem.n_components, size, replace=False)
            grid = np.indices(tuple(n_grades[chosen])).reshape(size, -1).T
            points = np.repeat(best[None, :], len(grid), axis=0)
            points[:, chosen] = grid
            cost = problem.cost(points)
            cheaper = np.flatnonzero(cost < best_cost - 1e-9)
            checked += len(cheaper)
            if len(cheaper):
                points = points[cheaper[np.argsort(cost[cheaper], kind="stable")]]
                ok = problem.meets_target(points)
                if ok.any():
                    best = points[int(np.argmax(ok))].copy()
                    best_cost = float(problem.cost(best))
        rows.append({"seed": seed, "target": problem.target, "cost": res.cost, "lower_bound": res.lower_bound,
                     "gap": res.gap, "optimal": res.optimal, "boxes": res.nodes, "root_bound": root,
                     "root_gap": (res.cost - root) / res.cost, "fractional": len(spans),
                     "skipping": sum(1 for s_, _ in spans if s_ >= 2),
                     "skipping_from_tightest": sum(1 for s_, first in spans if s_ >= 2 and first == 0),
                     "neighbourhood_cost": best_cost,
                     "neighbourhood_points": checked})
    return {"instances": "40 components x 24 constraints", "time_limit_s": limit,
            "neighbourhoods": neighbourhoods, "neighbourhood_size": size, "rows": rows}


def measure_outer(seed: int = 0, limit: float = 45.0) -> dict[str, Any]:
    """Outer approximation on the 40 x 24 instance: the MILP over the converged root's rows,
    solved again after each optimum's own tangent rows (at its boundary point towards the
    tightest grades) are added, until ``limit``; every MILP bound is a valid lower bound."""
    import highspy

    problem = scaling_instance(seed, 40, 24)
    start = time.perf_counter()
    lp, root, _ = _root_milp(problem)
    h, tc = lp.h, lp.tangent
    tight = tc.onehot(problem.tightest())
    phi_tight = float((tc.log_values(tight) - tc.log_target).min())
    bounds, passed = [], False
    while time.perf_counter() - start < limit:
        h.setOptionValue("time_limit", max(0.1, limit - (time.perf_counter() - start)))
        h.run()
        if h.getModelStatus() != highspy.HighsModelStatus.kOptimal:
            break
        x = np.round(np.asarray(h.getSolution().col_value)[:lp.n])
        bounds.append(float(h.getInfo().objective_function_value))
        if tc.meets(x[None, :])[0]:
            passed = True
            break
        for a, b in lp._boundary_cuts(x, tight, phi_tight) + tc.cuts(x, tolerance=1e-7):
            lp._add(a, b, "tangent")
    return {"instance": f"40 components x 24 constraints, seed {seed}", "time_limit_s": limit,
            "seconds": time.perf_counter() - start, "root_bound": root, "milp_bounds": bounds,
            "milps": len(bounds), "passed": passed}


def measure_time_to_proof(seeds: int = 10, limit: float = 240.0) -> dict[str, Any]:
    """Every 40 x 24 seed with the benchmark's search (``auto``, one process) and a long time
    limit: which are proven and when, and the gap of the others at the end."""
    load_before = [round(x, 2) for x in os.getloadavg()]
    rows = []
    for seed in range(seeds):
        problem = scaling_instance(seed, 40, 24)
        start = time.perf_counter()
        res = solve(problem, time_limit=limit)
        rows.append({"seed": seed, "target": problem.target, "seconds": time.perf_counter() - start,
                     "optimal": res.optimal, "gap": res.gap, "cost": res.cost, "lower_bound": res.lower_bound,
                     "boxes": res.nodes})
        print("time_to_proof", rows[-1], flush=True)
    return {"instances": "40 components x 24 constraints", "time_limit_s": limit, "load_before": load_before,
            "load_after": [round(x, 2) for x in os.getloadavg()], "rows": rows}


def measure_convexity(targets: tuple[float, ...] = (0.3, 0.5, 0.7, 0.8, 0.9, 0.95, 0.99), pairs: int = 200,
                      seed: int = 0) -> dict[str, Any]:
    from scipy.optimize import brentq

    from allocator.prob import ball_probability

    rng = np.random.default_rng(seed)

    def draw(kind: str) -> np.ndarray:
        if kind == "rank one":
            u = rng.normal(size=3)
            return np.outer(u, u) + 1e-9 * np.eye(3)
        a = rng.normal(size=(3, 3))
        if kind == "anisotropic":
            a = a @ np.diag(rng.uniform(0.01, 1.0, 3) ** 2)
        return a @ a.T

    def on_boundary(cov: np.ndarray, p: float) -> np.ndarray:
        k = brentq(lambda a: float(ball_probability(np.exp(a) * cov, 1.0)) - p, -60.0, 60.0, xtol=1e-13)
        return np.exp(k) * cov

    rows = []
    for p in targets:
        worst = np.inf
        for kind in ("rank one", "anisotropic", "full"):
            for _ in range(pairs):
                a, b = on_boundary(draw(kind), p), on_boundary(draw(kind), p)
                mids = np.array([w * a + (1 - w) * b for w in (0.25, 0.5, 0.75)])
                worst = min(worst, float(np.min(ball_probability(mids, 1.0))) - p)
        rows.append({"target": p, "worst_excess": worst})
    return {"pairs_per_kind": pairs, "kinds": ["rank one", "anisotropic", "full"], "seed": seed, "rows": rows}


def _count(n: int) -> str:
    """A whole number with thin groups that a line break cannot split."""
    return f"{n:,d}".replace(",", "\u00a0")


def readme_block(record: dict[str, Any]) -> str:
    """The README's paragraph on what limits the exact allocation, every number from ``record``."""
    r, c, long = record["root"], record["curvature"], record["long_run"]
    lo, hi = r["hull_gap_range"]
    t_lo, t_hi = r["tangent_hull_gap_range"]
    best = min(c["incumbent_cost"], long["cost"])  # the best assignment either run found
    root_gap = (best - c["root_bound"]) / best
    closed = (c["milp_bound"] - c["root_bound"]) / best
    end_gap = long["gap"]
    boxes = _count(long["boxes"])
    # Instances whose root moves by more than a tenth of a point with the tangent rows.
    improved = sum(1 for row in r["rows"] if row["hull_gap"] - row["tangent_hull_gap"] > 1e-3)  # no line break inside the number
    text = (
        "What limits it now (`python experiments/allocation_limits.py`, "
        "`experiments/results/allocation_limits.json`, load average "
        f"{record['load_before'][0]:.1f}). The hull rows are linear in the variances and must admit "
        f"rank-one covariances, so on their own they sit {lo:.1%}–{hi:.1%} below the optimum at the root "
        f"of the 10-component × 6-constraint instances (median {r['hull_gap_median']:.1%}); with the "
        f"converged tangent rows the root is {t_lo:.1%}–{t_hi:.1%} below (median "
        f"{r['tangent_hull_gap_median']:.1%}), {improved} of {len(r['rows'])} instances closer. The tangent rows are exact where they touch, and the LP with them "
        "is the convex relaxation in log-variances: converged at the root of the 40 × 24 instance of "
        f"seed 0 it is {root_gap:.1%} below the best assignment found, and the MILP over the root's "
        f"{c['root_rows']} rows closes only {closed * 100:.1f} points of that. The rest is curvature, "
        "not integrality: that MILP's optimum meets every root row yet has "
        f"P = {c['milp_point_probability']:.3f} against a target of {c['target']:.3f}. Rounding 40 "
        "components off the continuous optimum, some up and some down, cancels to first order and "
        "loses to second order, so a proof needs tangent rows near each candidate region, which the "
        f"branch and bound places one box at a time: on that instance {boxes} boxes in "
        f"{long['seconds']:.0f} s leave the bound {end_gap:.1%} below the incumbent. On 10 components "
        "the lattice search's cheap boxes prove faster, and `auto` keeps it there; on the robust "
        "shoe-last problem, where each component acts on one station's constraints, the persistent "
        "master's per-constraint rows bound best, and `auto` keeps the master there (and wherever a "
        "cut pool is passed)."
    )
    if "mixing" in record and "rounds" in record:
        mx, rd = record["mixing"], record["rounds"]
        wide = max(mx["mixes"], key=lambda m: m["span"])
        (g_lo, w_lo), (g_hi, w_hi) = min(wide["weights"].items()), max(wide["weights"].items())
        by = {(row["seed"], row["rounds"]): row for row in rd["rows"]}
        seeds = sorted({row["seed"] for row in rd["rows"]})
        few, many = rd["search_rounds"], max(row["rounds"] for row in rd["rows"])

        def pair(key: str, k: int, fmt: str) -> str:
            return " and ".join(format(by[(s_, k)][key], fmt).replace(",", "\u00a0") for s_ in seeds)

        text += (
            " On 20 components the one-hot relaxation itself is weak: at the root of the 20 × 6 instance of seed "
            f"{mx['seed']} the converged LP sits {mx['root_gap']:.1%} below the "
            f"optimum, with {mx['fractional']} of {mx['components']} components fractional and {mx['skipping']} of them mixing "
            f"grades two or more apart ({wide['component']}: {w_lo:.2f} of grade index {g_lo} and "
            f"{w_hi:.2f} of {g_hi}): the cost ladders are not convex in the log-variance, so the one-hot "
            "relaxation skips grades, and branching has to undo that component by component. Converging every box's rows "
            f"({many} separation rounds per box instead of {few}) cuts the boxes of seeds "
            f"{' and '.join(map(str, seeds))} from {pair('boxes', few, ',d')} to {pair('boxes', many, ',d')}, "
            + (f"but takes {pair('seconds', many, '.0f')} s against {pair('seconds', few, '.0f')} s: each box "
               "costs its separation rounds more than the boxes they save."
               if all(by[(s_, many)]["seconds"] > by[(s_, few)]["seconds"] for s_ in seeds) else
               f"in {pair('seconds', many, '.0f')} s against {pair('seconds', few, '.0f')} s: the rounds "
               "a box needs differ from box to box, and a fixed count is a compromise.")
        )
    if all(key in record for key in ("incumbent", "disjunction", "convexity")):
        inc, dj, cv = record["incumbent"], record["disjunction"], record["convexity"]

        hard = max(inc["rows"], key=lambda row: row["boxes"])
        others = ", ".join(f"{row['seed']}: {_count(row['boxes_from_optimum'])} against {_count(row['boxes'])}"
                           for row in inc["rows"] if row is not hard)
        failing = [row for row in cv["rows"] if row["worst_excess"] < 0]
        holding = [row["target"] for row in cv["rows"] if row["worst_excess"] >= 0]
        text += (
            f" Nor is it the incumbent: started from the proven optimum, the hardest 20 × 6 seed ({hard['seed']}) "
            f"still takes {_count(hard['boxes_from_optimum'])} boxes against {_count(hard['boxes'])} from its own "
            f"start (seeds {others}). One component's disjunction does little: fixing each grade of "
            f"{dj['best_component']} in turn (each box converged) lifts seed {dj['seed']}'s root from "
            f"{dj['root_bound']:.2f} to {dj['disjunctive_bound']:.2f}, {dj['closed']:.0%} of the way to the "
            f"optimum {dj['optimum']:.2f}, and no other component does more: the gap is spread over many "
            "components, and the tree must be deep. Rows linear in the variances would price a mixture of "
            "grades by its mean variance, but as tangent planes they need the set of covariances with P ≥ p "
            "to be convex"
        )
        if failing:
            worst = max(failing, key=lambda row: row["target"])
            text += (
                f", and it is not: between random boundary pairs ({_count(len(cv['kinds']) * cv['pairs_per_kind'])} "
                f"per target) P falls {-worst['worst_excess']:.3f} below p = {worst['target']:g}"
                + (f" (none below from p = {min(t for t in holding if t > worst['target']):g} up)"
                   if any(t > worst["target"] for t in holding) else "")
                + "; valid rows linear in the variances, the hull rows, must therefore hold at the rank-one "
                "extremes as well, which keeps them weak."
            )
        else:
            text += "."
    if "targets" in record:
        text += _targets_text(record["targets"])
    if "outer" in record:
        text += _outer_text(record["outer"], long, record.get("targets"))
    if "time_to_proof" in record:
        text += _time_to_proof_text(record["time_to_proof"], record.get("targets"))
    return "\n".join(textwrap.wrap(text, width=90)) + "\n"


def _span(values: list[float], fmt: str = ".1%") -> str:
    """``lo–hi`` of the values as printed, or one value where both print alike."""
    lo, hi = format(min(values), fmt), format(max(values), fmt)
    return lo if lo == hi else f"{lo}–{hi}"


def _targets_text(tg: dict[str, Any]) -> str:
    """The README's sentences on the 40 x 24 seeds by target (``measure_targets``)."""
    rows = tg["rows"]
    low = [row for row in rows if row["target"] < 0.6]
    high = [row for row in rows if row["target"] >= 0.9]
    text = f" On 40 × 24 the gap follows the target. At {tg['time_limit_s']:g} s"
    if low and high:
        text += (
            f", the {len(low)} seeds with p below 0.6 are {_span([r['gap'] for r in low])} from a proof, with their "
            f"converged roots {_span([r['root_gap'] for r in low])} below the incumbent; the {len(high)} with p of "
            f"0.9 and above {_span([r['gap'] for r in high])}, roots {_span([r['root_gap'] for r in high])}."
        )
    else:
        text += f" the gaps are {_span([r['gap'] for r in rows])}, the roots {_span([r['root_gap'] for r in rows])} below."
    lowest = min(rows, key=lambda row: row["target"])
    if low and high:
        text += (
            f" The roots of the low targets mix more grades: {_span([r['skipping'] for r in low], 'd')} of their "
            f"components mix grades two or more apart, against {_span([r['skipping'] for r in high], 'd')} at p ≥ 0.9."
        )
    text += (
        f" At p = {lowest['target']:.2f} (seed {lowest['seed']}) {lowest['fractional']} components are fractional, "
        f"{lowest['skipping']} skip grades, and {lowest['skipping_from_tightest']} of those mix their tightest "
        "grade with a looser one two or more grades away."
    )
    better = [row for row in rows if row["neighbourhood_cost"] < row["cost"]]
    text += (
        f" The incumbents are not what is missing: {_count(tg['neighbourhoods'])} random neighbourhoods of "
        f"{tg['neighbourhood_size']} components per seed (every combination of their grades, "
        f"{_count(sum(row['neighbourhood_points'] for row in rows))} cheaper assignments checked in all) "
    )
    if not better:
        text += "find no cheaper passing assignment."
    else:
        most = max((row["cost"] - row["neighbourhood_cost"]) / row["cost"] for row in better)
        text += (f"find a cheaper passing one on {len(better)} of {len(rows)} seeds, by at most {most:.2%}, "
                 f"where those seeds' gaps are {_span([r['gap'] for r in better])}.")
    return text


def _outer_text(oa: dict[str, Any], long: dict[str, Any], targets: dict[str, Any] | None) -> str:
    """The README's sentence on outer approximation (``measure_outer``) against the branch and
    bound on the same instance: at the benchmark's limit (``measure_targets``) where recorded,
    else after ``long_run``'s."""
    if not oa["milp_bounds"]:
        return ""
    cost = long["cost"]
    gap = (cost - oa["milp_bounds"][-1]) / cost
    tree_gap, tree_s = long["gap"], long["seconds"]
    label = oa["instance"].split(", ")[-1]  # "seed k"
    same = [row for row in (targets or {}).get("rows", []) if f"seed {row['seed']}" == label]
    if same:
        # Against the same best assignment, so that the two gaps compare bounds only.
        tree_gap, tree_s = (cost - same[0]["lower_bound"]) / cost, targets["time_limit_s"]
    verdict = "falls short of the tree" if gap > tree_gap else "does better than the tree"
    return (
        f" Outer approximation, the MILP over the root's rows solved again with each optimum's own tangent rows, "
        f"{verdict}: on {label} it makes {oa['milps']} MILP solves in {oa['seconds']:.0f} s "
        f"and ends {gap:.1%} below the best assignment found, the branch and bound {tree_gap:.1%} below after "
        f"{tree_s:.0f} s: each MILP starts its own tree again, and the rows at one optimum move its bound little."
    )


def _time_to_proof_text(tp: dict[str, Any], targets: dict[str, Any] | None) -> str:
    """The README's sentences on how long a proof of 40 x 24 takes (``measure_time_to_proof``)."""
    rows, limit = tp["rows"], tp["time_limit_s"]
    bench = (targets or {}).get("time_limit_s", 10.0)
    done = sorted((row for row in rows if row["optimal"]), key=lambda row: row["seconds"])
    rest = [row for row in rows if not row["optimal"]]
    text = f" Given {limit:g} s instead of {bench:g} s, "
    if not done:
        text += f"no seed of 40 × 24 is proven; the gaps end at {_span([r['gap'] for r in rows])}."
        return text
    each = ", ".join(f"seed {r['seed']} (p = {r['target']:.2f}) in {r['seconds']:.0f} s" for r in done)
    text += (f"{len(done)} of {len(rows)} seeds of 40 × 24 are proven: {each}; even the quickest needs "
             f"{done[0]['seconds'] / bench:.0f} times the benchmark's limit.")
    if rest:
        text += (f" The other {len(rest)} end {_span([r['gap'] for r in rest])} from a proof, so the median time "
                 f"to a proof is beyond {limit:g} s." if 2 * len(done) <= len(rows) else
                 f" The other {len(rest)} end {_span([r['gap'] for r in rest])} from a proof.")
    return text


_MEASUREMENTS = {"incumbent": measure_incumbent, "disjunction": measure_disjunction, "convexity": measure_convexity,
                 "targets": measure_targets, "outer": measure_outer, "time_to_proof": measure_time_to_proof}
"""The measurements ``--only`` can run again (the others need the whole run)."""


def main(argv: list[str] | None = None) -> int:
    import json

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--long-limit", type=float, default=60.0)
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    parser.add_argument("--readme", action="store_true", help="print the README text of the record and stop")
    parser.add_argument("--only", help="comma list of measurements to run again, the rest kept from --out")
    args = parser.parse_args(argv)
    if args.readme:
        sys.stdout.write(readme_block(json.loads(args.out.read_text())))
        return 0
    if args.only:
        # Update the named measurements in the record as it stands; the others stay.
        record = json.loads(args.out.read_text())
        for name in args.only.split(","):
            if name not in _MEASUREMENTS:
                parser.error(f"--only: found {name!r}; allowed: {', '.join(_MEASUREMENTS)}")
        for name in args.only.split(","):
            record[name] = _MEASUREMENTS[name]()
            print(name, record[name], flush=True)
        write_json(args.out, record)
        return 0
    record: dict[str, Any] = {"load_before": [round(x, 2) for x in os.getloadavg()]}
    record["root"] = measure_root()
    print("root", {k: v for k, v in record["root"].items() if k != "rows"}, flush=True)
    record["curvature"] = measure_curvature()
    print("curvature", record["curvature"], flush=True)
    record["long_run"] = measure_long_run(limit=args.long_limit)
    print("long_run", record["long_run"], flush=True)
    record["mixing"] = measure_mixing()
    print("mixing", {k: v for k, v in record["mixing"].items() if k != "mixes"}, flush=True)
    record["rounds"] = measure_rounds()
    print("rounds", record["rounds"], flush=True)
    for name in ("incumbent", "disjunction", "convexity", "targets", "outer", "time_to_proof"):
        record[name] = _MEASUREMENTS[name]()
        print(name, record[name], flush=True)
    record["load_after"] = [round(x, 2) for x in os.getloadavg()]
    write_json(args.out, record)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
