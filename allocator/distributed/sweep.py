"""Design studies: the least cost over a grid of targets × radii × cost assumptions.

Each grid point is one exact allocation (:func:`allocator.allocation.design.allocate`),
one task. A cost assumption scales the cost models of some components (``"spindle=2"``:
the spindle's cost doubled), which moves the optimum when components trade against each
other. The result is a table (CSV and JSON) and a figure of least cost against the
target, one line per radius and cost assumption, with the named schemes as points.
"""

from __future__ import annotations

import csv
import io
import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

from allocator.allocation.costs import CostModel
from allocator.distributed.tasks import MachineSpec
from allocator.errors import AllocatorError, InfeasibleError
from allocator.model.machine import Machine

__all__ = [
    "BASELINE", "CostVariant", "ScaledCost", "SweepResult", "parse_cost_scale", "scaled_machine", "sweep",
    "sweep_figure", "write_sweep",
]


@dataclass(frozen=True)
class CostVariant:
    """A cost assumption: cost multipliers of some components (the rest unchanged)."""

    factors: tuple[tuple[str, float], ...] = ()

    @property
    def label(self) -> str:
        """``"baseline"`` or ``"spindle=2;x axis=0.5"``."""
        return ";".join(f"{c}={f:g}" for c, f in self.factors) or "baseline"


BASELINE = CostVariant()


# A cost assumption scales a component's costs by a factor in this range: beyond it a cost
# of 1e4 had become inf (1e308) and failed only after the first allocations had run.
_FACTOR_MIN, _FACTOR_MAX = 1e-6, 1e6


def parse_cost_scale(text: str, machine: Machine) -> CostVariant:
    """``"COMPONENT=FACTOR[;COMPONENT=FACTOR…]"`` → a :class:`CostVariant` (names checked)."""
    allowed = (f"allowed: COMPONENT=FACTOR pairs separated by ';' with a factor within [{_FACTOR_MIN:g}, "
               f"{_FACTOR_MAX:g}], components: " + ", ".join(machine.components))
    factors: dict[str, float] = {}
    for part in filter(None, (p.strip() for p in str(text).split(";"))):
        name, sep, value = part.rpartition("=")
        name = name.strip()
        try:
            if not sep or not name:
                raise ValueError
            factor = float(value)
        except ValueError:
            raise AllocatorError(f"--cost-scale: found {part!r}; {allowed}") from None
        if name not in machine.components:
            raise AllocatorError(f"--cost-scale: unknown component {name!r}; {allowed}")
        if not _FACTOR_MIN <= factor <= _FACTOR_MAX:  # NaN fails too
            raise AllocatorError(f"--cost-scale: {name} = {value!r}; {allowed}")
        if name in factors:
            raise AllocatorError(f"--cost-scale: found {name!r} twice in {text!r}; {allowed}, each component once")
        factors[name] = factor
    if not factors:
        raise AllocatorError(f"--cost-scale: found {text!r}; {allowed}")
    return CostVariant(tuple(factors.items()))


@dataclass(frozen=True)
class ScaledCost(CostModel):
    """A component's cost model times a factor."""

    base: CostModel
    factor: float

    def cost(self, grade: int, tolerance_um: float | None = None) -> float:
        """``factor`` times the base model's cost."""
        return self.factor * self.base.cost(grade, tolerance_um)

    def to_dict(self) -> dict[str, Any]:
        """The base model's dictionary with the factor (for records; not a model-file entry)."""
        return {"model": "scaled", "factor": self.factor, "base": self.base.to_dict()}


def scaled_machine(machine: Machine, variant: CostVariant) -> Machine:
    """``machine`` with the cost models of ``variant``'s components scaled (a new Machine)."""
    if not variant.factors:
        return machine
    factors = dict(variant.factors)
    components = {}
    for name, comp in machine.components.items():
        if name in factors:
            if comp.cost is None:
                raise AllocatorError(f"--cost-scale: component {name!r} has no cost model to scale; allowed: "
                                     "components with a cost model")
            comp = replace(comp, cost=ScaledCost(comp.cost, factors[name]))
        components[name] = comp
    return Machine(
        name=machine.name, base=machine.base, variables=machine.variables, joints=machine.joints,
        stations=machine.stations, components=components, schemes=machine.schemes, budget=machine.budget,
        calibration=machine.calibration, description=machine.description, source=machine.source,
    )


def allocation_task(spec: MachineSpec, target: float, radius: float, variant: CostVariant,
                    options: Mapping[str, Any]) -> dict[str, Any]:
    """One grid point: the least-cost allocation, as a table row (a task)."""
    from allocator.allocation import design

    machine = scaled_machine(spec.machine(), variant)
    row: dict[str, Any] = {"target": float(target), "radius": float(radius), "cost_scale": variant.label}
    try:
        res = design.allocate(machine, target=target, radius=radius, mc_samples=0, with_relaxation=False,
                              **dict(options))
    except InfeasibleError as exc:
        return row | {"feasible": False, "cost": None, "probability": None, "optimal": None, "station": None,
                      "pose": None, "grades": None, "pose_rounds": None, "solve_time_s": None, "note": str(exc),
                      "constraints": []}
    return row | {
        "feasible": True, "cost": float(res.cost), "probability": float(res.probability),
        "optimal": bool(res.optimal), "station": res.critical.station, "pose": dict(res.critical.pose),
        "grades": dict(res.grades), "pose_rounds": int(res.pose_rounds), "solve_time_s": float(res.solve_time_s),
        "note": "",
        # The final pose set: the optimum is proven for it (and holds at the critical pose).
        "constraints": [{"station": st, "pose": dict(p)} for st, p in res.constraints],
    }


@dataclass
class SweepResult:
    """Rows of the grid (targets fastest, then radii, then cost assumptions) and the schemes."""

    rows: list[dict[str, Any]]
    schemes: dict[str, dict[str, Any]] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready data."""
        return {"rows": self.rows, "schemes": self.schemes, "info": self.info}


def sweep(
    machine: Machine,
    targets: Sequence[float],
    radii: Sequence[float],
    *,
    cost_scales: Sequence[CostVariant] = (),
    schemes: Sequence[str] | None = None,
    client: Any = None,
    robust: bool = False,
    solver: str = "HIGHS",
    time_limit: float = 60.0,
    progress: bool = True,
) -> SweepResult:
    """The least-cost allocation at every (target, radius, cost assumption), one task each.

    Parameters
    ----------
    machine
        A machine loaded from a model file (workers receive the file's text).
    targets, radii
        Probability targets in (0, 1) and limits on e_v (mm).
    cost_scales
        Cost assumptions besides the baseline (which always comes first).
    schemes
        Named schemes listed for comparison (cost under each assumption, exact P at their
        own critical pose for each radius); default: all of the model's schemes.
    client
        A ``distributed.Client``, or None to run the same tasks in-process.
    robust, solver, time_limit
        As for :func:`allocator.allocation.design.allocate`.
    progress
        Progress lines on stderr.
    """
    from allocator import synthesis
    from allocator.allocation import design
    from allocator.distributed.cluster import run_tasks
    from allocator.distributed.tasks import _where, _workers

    ts = [float(t) for t in targets]
    rs = [float(r) for r in radii]
    if not ts or not all(0.0 < t < 1.0 for t in ts):
        raise AllocatorError(f"--targets: found {ts}; allowed: probabilities strictly between 0 and 1")
    if not rs or not all(math.isfinite(r) and r > 0 for r in rs):
        raise AllocatorError(f"--radii: found {rs}; allowed: positive lengths in mm")
    missing = design.missing_cost_models(machine)
    if missing:
        raise AllocatorError(f"{machine.source}: components without a cost model: {', '.join(missing)}; allowed: "
                             "every component with a cost model for a sweep")
    variants = [BASELINE] + [v for v in cost_scales if v != BASELINE]
    names = list(machine.schemes) if schemes is None else list(schemes)
    for name in names:
        if name not in machine.schemes:
            raise AllocatorError(f"--schemes: unknown scheme {name!r}; allowed: {', '.join(machine.schemes)}")
    start = time.perf_counter()
    spec = MachineSpec.of(machine)
    options = {"robust": bool(robust), "solver": solver, "time_limit": float(time_limit)}
    calls = [(spec, t, r, v, options) for v in variants for r in rs for t in ts]
    rows = run_tasks(client, allocation_task, calls, label="sweep allocations", progress=progress)
    table = {}
    for name in names:
        grades = dict(machine.schemes[name])
        table[name] = {
            "grades": grades,
            "cost": {v.label: design.scheme_cost(scaled_machine(machine, v), grades) for v in variants},
            "probability": {f"{r:g}": synthesis.critical_pose(machine, name, radius=r).probability
                            for r in rs},
        }
    info = {"scheduler": _where(client), "workers": _workers(client), "tasks": len(calls),
            "wall_s": time.perf_counter() - start, "targets": ts, "radii": rs,
            "cost_scales": [v.label for v in variants]}
    return SweepResult(rows, table, info)


COLUMNS = ("target", "radius", "cost_scale", "feasible", "cost", "probability", "optimal", "station", "pose",
           "grades", "pose_rounds", "solve_time_s", "note")


def sweep_csv(result: SweepResult) -> str:
    """The table as CSV text (pose and grades as ``name=value`` lists)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for row in result.rows:
        out = []
        for col in COLUMNS:
            value = row.get(col)
            if isinstance(value, Mapping):
                value = ";".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in value.items())
            out.append("" if value is None else value)
        writer.writerow(out)
    return buf.getvalue()


def sweep_figure(result: SweepResult, path: str | Path) -> Path:
    """Least cost at each grid target: one line per radius and cost assumption."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from allocator.report.io import save_figure

    radii = sorted({row["radius"] for row in result.rows})
    variants = list(dict.fromkeys(row["cost_scale"] for row in result.rows))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ["-", "--", ":", "-."]
    fig, ax = plt.subplots(figsize=(7.5, 4.8))
    for i, r in enumerate(radii):
        for j, v in enumerate(variants):
            pts = sorted((row["target"], row["cost"]) for row in result.rows
                         if row["radius"] == r and row["cost_scale"] == v and row["feasible"])
            if pts:
                t, c = zip(*pts)
                ax.plot(t, c, color=colours[i % len(colours)], ls=styles[j % len(styles)],
                        marker="o", ms=3, label=f"r = {r:g} mm" + ("" if v == "baseline" else f", {v}"))
    for k, (name, s) in enumerate(result.schemes.items()):
        for i, r in enumerate(radii):
            p = s["probability"].get(f"{r:g}")
            if p is not None:
                ax.plot(p, s["cost"]["baseline"], marker="sD^v<>"[k % 6], ls="none", color=colours[i % len(colours)],
                        ms=7, mfc="none", label=name if i == 0 else None)
    ax.set_xlabel("probability target P(e_v <= r)")
    ax.set_ylabel("least cost (model units)")
    ax.set_title("Least cost over the design grid (schemes: baseline cost, P at each radius)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = save_figure(fig, path, dpi=120)
    plt.close(fig)
    return out


def write_sweep(result: SweepResult, out: str | Path) -> list[Path]:
    """``sweep.csv``, ``sweep.json`` and ``sweep.png`` in ``out``, each written atomically."""
    from allocator.report.io import write_json, write_text

    out = Path(out)
    return [write_text(out / "sweep.csv", sweep_csv(result)), write_json(out / "sweep.json", result.to_dict()),
            sweep_figure(result, out / "sweep.png")]
