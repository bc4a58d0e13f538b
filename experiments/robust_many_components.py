"""Robust all-station allocation on a 20-component variant of the shoe-last machine.

The reference model lumps the six cutter supports, the six worm sets and the six
spindle bores of the reducer housing into one component each (one grade buys all
six). Here every station gets its own ``cutter support i``, ``worm gear i`` and
``reducer housing i``, each governing only the parameters of station ``i``'s joints
(``a2-t<i>`` and ``o-b<i>``); the two guide rails stay shared: 6 × 3 + 2 = 20
components. The variant is built in memory from the parsed ``models/shoe_last.toml``
with :func:`allocator.machine_from_dict`; nothing is written.

Costs: a lumped component's cost covers its six copies (the model file says so for
the supports and worm sets), so each per-station copy costs one sixth of it. With the
same grade everywhere, the variant then has the cost, the variances and hence the
probabilities of the original: its schemes are the original schemes copied to every
station.

Then ``design.allocate(machine, target=0.667, robust=True, mc_samples=10**5)`` finds
the cheapest grades meeting the target at every station's critical pose.

Usage::

    python experiments/robust_many_components.py [--mc-samples N] [--profile]
"""

from __future__ import annotations

import argparse
import copy
import cProfile
import io
import pstats
import re
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from allocator.allocation import design  # noqa: E402
from allocator import synthesis  # noqa: E402
from allocator.errors import ModelError  # noqa: E402
from allocator.model import Machine, machine_from_dict  # noqa: E402
from allocator.model.loader import resolve_model_path  # noqa: E402
from allocator.kinematics.errormodel import error_model  # noqa: E402

PER_STATION = ("cutter support", "worm gear", "reducer housing")
"""Components of the reference model that are split into one copy per station."""

TARGET = 0.667
RADIUS = 0.05

# Cost-model keys that multiply the whole cost (C = a + b/t^k, C = a·exp(−b t), tables).
_LINEAR_COST_KEYS = {
    "reciprocal": ("a", "b"), "reciprocal_power": ("a", "b"), "spotts": ("a", "b"), "exponential": ("a",),
}

# A body-name wildcard in a parameter pattern: 'a2-t?.pos.ex', 'o-b?.mot.az', 'o-b*.pos.ax'.
_WILDCARD_BODY = re.compile(r"^(?P<parent>[A-Za-z0-9_]+)-(?P<stem>[A-Za-z_]+)[?*](?P<rest>\..+)$")


def reference_model_data(model: str | Path = "shoe_last") -> dict[str, Any]:
    """The parsed model file, by name of a built-in model or by path."""
    with open(resolve_model_path(model), "rb") as fh:
        return tomllib.load(fh)


def _scaled_cost(cost: dict[str, Any], factor: float, where: str) -> dict[str, Any]:
    out = dict(cost)
    kind = out.get("model")
    if kind == "table":
        out["costs"] = {g: factor * float(c) for g, c in out["costs"].items()}
    elif kind in _LINEAR_COST_KEYS:
        for key in _LINEAR_COST_KEYS[kind]:
            out[key] = factor * float(out[key])
    else:
        raise ModelError(where, "cost.model", kind, "table | " + " | ".join(_LINEAR_COST_KEYS))
    return out


def _station_pattern(pattern: str, body: str, where: str) -> str:
    """'a2-t?.pos.ex' → 'a2-t1.pos.ex' for the station whose tool body is t1."""
    m = _WILDCARD_BODY.match(pattern)
    if not m or not body.startswith(m["stem"]):
        raise ModelError(where, "parameters", pattern,
                         f"a pattern '<parent>-<stem>?.<slot>.<error>' whose stem matches body {body!r}")
    return f"{m['parent']}-{body}{m['rest']}"


def split_components(data: dict[str, Any], per_station: tuple[str, ...] = PER_STATION) -> dict[str, Any]:
    """A copy of a parsed model with ``per_station`` components split by station.

    Parameters
    ----------
    data
        A parsed model file (not modified).
    per_station
        Component names to split; each of their parameter patterns must have one
        body-name wildcard (``a2-t?.pos.ex``), which becomes the station's tool or part
        body (``a2-t1.pos.ex``), whichever the stem matches.

    Returns
    -------
    dict
        The new model dictionary: components ``"<name> <station>"`` in place of each
        split one (cost divided by the number of stations), schemes copied to every copy.
    """
    out = copy.deepcopy(data)
    stations = out["stations"]
    components: dict[str, Any] = {}
    copies: dict[str, list[str]] = {}
    for cname, comp in out["components"].items():
        if cname not in per_station:
            components[cname] = comp
            continue
        where = f"components.{cname!r}"
        copies[cname] = []
        for st in stations:
            bodies = (st["tool"], st["part"])
            new = copy.deepcopy(comp)
            new["description"] = f"{comp.get('description', cname)}: station {st['name']} only"
            if "cost" in comp:
                new["cost"] = _scaled_cost(comp["cost"], 1.0 / len(stations), where)
            for rule in new["governs"]:
                pats = []
                for pat in rule["parameters"]:
                    m = _WILDCARD_BODY.match(pat)
                    body = next((b for b in bodies if m and b.startswith(m["stem"])), bodies[0])
                    pats.append(_station_pattern(pat, body, where))
                rule["parameters"] = pats
            name = f"{cname} {st['name']}"
            components[name] = new
            copies[cname].append(name)
    missing = sorted(set(per_station) - set(copies))
    if missing:
        raise ModelError("<split_components>", "per_station", missing[0],
                         "names of components in the model: " + ", ".join(out["components"]))
    out["components"] = components
    for scheme in out["schemes"].values():
        for cname, names in copies.items():
            grade = scheme.pop(cname)
            for name in names:
                scheme[name] = grade
    if "calibration" in out:
        # A calibrated constant of a split component is the same on each of its copies.
        constants = []
        for c in out["calibration"].get("constants", []):
            split = next((cname for cname in copies if c.startswith(f'components."{cname}".')), None)
            if split is None:
                constants.append(c)
                continue
            rest = c[len(f'components."{split}"'):]
            constants.extend(f'components."{name}"{rest}' for name in copies[split])
        out["calibration"]["constants"] = constants
    out["machine"]["name"] = out["machine"]["name"] + ", per-station components"
    return out


def many_component_machine(model: str | Path = "shoe_last") -> Machine:
    """The 20-component shoe-last variant (see the module docstring), built in memory.

    Returns
    -------
    Machine
        Components ``"cutter support 1" … "cutter support 6"``, ``"worm gear 1" …``,
        ``"reducer housing 1" …``, ``"x guide rail"``, ``"z guide rail"``.
    """
    return machine_from_dict(split_components(reference_model_data(model)), source="<shoe_last, per-station components>")


def run_robust(machine: Machine, *, target: float = TARGET, mc_samples: int = 10**5, seed: int = 0) -> dict[str, Any]:
    """Robust all-station allocation on ``machine``, with its wall time and solver counts."""
    rounds: list[dict[str, Any]] = []
    inner = design.solve

    def timed_solve(problem, **kwargs):
        # design.allocate solves once per pose round and reports only the last solve.
        t0 = time.perf_counter()
        res = inner(problem, **kwargs)
        rounds.append({"seconds": time.perf_counter() - t0, "iterations": res.iterations,
                       "constraints": problem.n_constraints, "cuts": dict(res.cuts)})
        return res

    design.solve = timed_solve
    try:
        start = time.perf_counter()
        result = design.allocate(machine, target=target, radius=RADIUS, robust=True, mc_samples=mc_samples,
                                 seed=seed, with_relaxation=False)
        wall = time.perf_counter() - start
    finally:
        design.solve = inner
    mc = result.monte_carlo
    return {
        "components": len(machine.components),
        "grades": result.grades,
        "cost": result.cost,
        "worst_station": result.critical.station,
        "worst_pose": result.critical.pose,
        "probability_exact": result.probability,
        "per_station": result.critical.per_station,
        "monte_carlo": None if mc is None else {"p": mc.p, "ci": list(mc.ci), "samples": mc.samples},
        "optimal": result.optimal,
        "wall_s": wall,
        "solve_time_s": result.allocation.solve_time_s,
        "iterations": result.allocation.iterations,
        "cuts": result.allocation.cuts,
        "pose_rounds": result.pose_rounds,
        "constraints": len(result.constraints),
        "search_space": _search_space(machine),
        "rounds": rounds,
        "solve_total_s": sum(r["seconds"] for r in rounds),
    }


def _search_space(machine: Machine) -> int:
    n = 1
    for comp in machine.components.values():
        n *= len(comp.grade_values)
    return n


def print_summary(out: dict[str, Any]) -> None:
    """The result, for people."""
    print(f"components: {out['components']}, assignments: {out['search_space']:.3e}")
    for name, g in out["grades"].items():
        print(f"  {name:20s} {g}")
    print(f"cost {out['cost']:.2f}; exact P at the worst station ({out['worst_station']}, "
          + ", ".join(f"{k} = {v:.4g}" for k, v in out["worst_pose"].items()) + f"): {out['probability_exact']:.5f}")
    if out["monte_carlo"]:
        mc = out["monte_carlo"]
        print(f"Monte Carlo ({mc['samples']} samples): {mc['p']:.4f} [{mc['ci'][0]:.4f}, {mc['ci'][1]:.4f}]")
    print(f"exact solve {out['solve_time_s']:.2f} s (last round), {out['iterations']} master solves, cuts {out['cuts']}, "
          f"{out['pose_rounds']} pose round(s), {out['constraints']} constraints; allocate wall {out['wall_s']:.2f} s")
    print("per pose round: " + "; ".join(
        f"{r['constraints']} constraints, {r['iterations']} solves, {r['seconds']:.2f} s" for r in out["rounds"])
        + f"; all rounds {out['solve_total_s']:.2f} s, pose searches and the MC check the rest")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--mc-samples", type=int, default=10**5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="profile the solve with cProfile (top 25 by cumulative time)")
    args = parser.parse_args(argv)
    machine = many_component_machine()
    # The error models are built once per machine; build them outside the timed solve.
    for st in machine.stations:
        error_model(machine, st)
    ref = synthesis.critical_pose(machine, "primary", radius=RADIUS)
    print(f"primary scheme on the variant: worst station {ref.station}, P = {ref.probability:.5f}")
    if args.profile:
        prof = cProfile.Profile()
        out = prof.runcall(run_robust, machine, mc_samples=args.mc_samples, seed=args.seed)
        print_summary(out)
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(25)
        print(buf.getvalue())
    else:
        print_summary(run_robust(machine, mc_samples=args.mc_samples, seed=args.seed))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
