"""Task functions for Dask workers, and the client-side plans that map them.

A task takes a :class:`MachineSpec` (the model file's text), never a compiled object:
a worker rebuilds the machine once per process and keeps it, with its compiled kernels
(whose shared libraries come from the on-disk compile cache), for the next tasks. Every
task is a pure function of its arguments, so a task retried after its worker died
returns what the first attempt would have.
"""

from __future__ import annotations

import hashlib
import time
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from allocator.errors import AllocatorError, InfeasibleError
from allocator.model.machine import Machine
from allocator.prob import wilson_interval
from allocator.synthesis.checks import check_samples, check_seed

__all__ = ["DRAW_PIECE", "MachineSpec", "mc_chunk", "pareto_front", "pareto_target", "plan_chunks", "simulate_mc"]

DRAW_PIECE = 1 << 16
"""Samples drawn and counted at once inside a sub-block task (bounds worker memory)."""

DEFAULT_TASK_SAMPLES = 1 << 20
"""Samples per Monte Carlo task unless told otherwise."""


@dataclass(frozen=True)
class MachineSpec:
    """What a worker needs to rebuild a machine: the model file's text and its name."""

    text: str
    source: str

    @classmethod
    def of(cls, machine: Machine) -> "MachineSpec":
        """The spec of a machine loaded from a file (built-in or a path)."""
        path = Path(machine.source)
        try:
            return cls(path.read_text(encoding="utf-8"), machine.source)
        except OSError:
            raise AllocatorError(
                f"{machine.source}: a cluster run needs the machine's model file; allowed: a machine loaded "
                "with load_model from a readable file"
            ) from None

    @property
    def digest(self) -> str:
        """SHA-256 of the text: a changed file is a different machine."""
        return hashlib.sha256(self.text.encode()).hexdigest()

    def machine(self) -> Machine:
        """The machine, rebuilt once per process and kept."""
        key = (self.source, self.digest)
        if key not in _MACHINES:
            from allocator.model.loader import machine_from_dict

            _MACHINES[key] = machine_from_dict(tomllib.loads(self.text), source=self.source)
        return _MACHINES[key]


_MACHINES: dict[tuple[str, str], Machine] = {}


# ---------------------------------------------------------------------------- Monte Carlo
def plan_chunks(samples: int, task_samples: int) -> list[tuple[int, int, int, int]]:
    """``(block, block length, start, stop)`` tasks covering ``samples`` draws of :func:`montecarlo.simulate`.

    The single-process run counts blocks of ``PROGRESS_BLOCK`` samples, block ``b`` from
    child ``b`` of the seed; a task is a sample range inside one block, so the tasks'
    counts add up to the single-process count whatever ``task_samples`` is.
    """
    from allocator.synthesis.montecarlo import PROGRESS_BLOCK

    if isinstance(task_samples, bool) or not isinstance(task_samples, (int, np.integer)) or task_samples < 1:
        raise AllocatorError(f"task samples: found {task_samples!r}; allowed: a positive integer")
    plan = []
    for b in range(-(-int(samples) // PROGRESS_BLOCK)):
        m = min(PROGRESS_BLOCK, int(samples) - b * PROGRESS_BLOCK)
        plan += [(b, m, a, min(m, a + int(task_samples))) for a in range(0, m, int(task_samples))]
    return plan


def mc_chunk(
    spec: MachineSpec, grades: Mapping[str, int], station: str, pose: Mapping[str, float], radius: float,
    distribution: str, seed: int, block: int, block_len: int, start: int, stop: int,
) -> int:
    """Samples ``start … stop − 1`` of block ``block`` (``block_len`` long) within ``radius``: one task."""
    from allocator.kinematics.errormodel import error_model
    from allocator.synthesis.montecarlo import _kernel_distribution, _scale_vector, kernel_for, transform_for

    machine = spec.machine()
    model = error_model(machine, station)
    kernel = kernel_for(machine, model.station, dict(pose))
    scale = _scale_vector(machine, dict(grades), model.parameters, distribution)
    # Correlations and non-normal shapes: the same transform of the kernel's standard
    # normal stream as the single-process run applies.
    tr = transform_for(machine, dict(grades), model.parameters, distribution)
    kdist = _kernel_distribution(distribution)
    root = np.random.SeedSequence(int(seed))
    # Child ``block`` of the seed, as SeedSequence(seed).spawn(...)[block] makes it.
    child = np.random.SeedSequence(root.entropy, spawn_key=(*root.spawn_key, int(block)), pool_size=root.pool_size)
    if tr is None and start == 0 and stop == block_len:
        # A whole block: the kernel draws inside its C loop, as the single-process run does.
        return int(kernel.sample(scale, radius=radius, n_samples=int(block_len), seed=child,
                                 distribution=kdist).n_within)
    hits = 0
    ones = np.ones(kernel.n_params)
    for a in range(int(start), int(stop), DRAW_PIECE):
        b = min(int(stop), a + DRAW_PIECE)
        if tr is None:
            delta = kernel.draw(scale, seed=child, start=a, stop=b, distribution=kdist)
        else:
            delta = tr(kernel.draw(ones, seed=child, start=a, stop=b, distribution="normal"))
        hits += kernel.count(delta, radius=radius).n_within
    return int(hits)


def simulate_mc(
    machine: Machine,
    grades: str | Mapping[str, int],
    *,
    station: str | int,
    pose: Mapping[str, float],
    radius: float = 0.05,
    samples: int = 1_000_000,
    seed: int = 0,
    distribution: str = "model",
    client: Any = None,
    task_samples: int = DEFAULT_TASK_SAMPLES,
    progress: bool = True,
    on_result=None,
):
    """Plain Monte Carlo as in :func:`allocator.synthesis.montecarlo.simulate`, in tasks.

    Each task draws its sample range from the kernel's counter-based stream
    (``draw(start, stop)``), so the count equals the single-process count for the same
    seed on any number of workers, any ``task_samples``, and after retries.

    Parameters
    ----------
    machine, grades, station, pose, radius, samples, seed, distribution
        As in :func:`allocator.synthesis.montecarlo.simulate` (method ``"mc"``).
    client
        A ``distributed.Client``, or None to run the same tasks in-process.
    task_samples
        Samples per task.
    progress, on_result
        As in :func:`allocator.distributed.cluster.run_tasks`.

    Returns
    -------
    (MonteCarloEstimate, dict)
        The estimate and the run's figures: tasks, workers, wall time.
    """
    from allocator.distributed.cluster import run_tasks
    from allocator.kinematics.errormodel import error_model
    from allocator.model.tolerances import resolve_grades
    from allocator.synthesis.montecarlo import MonteCarloEstimate

    check_seed(seed)
    check_samples(samples)
    start = time.perf_counter()
    assignment = resolve_grades(machine, grades)
    st = error_model(machine, station).station.name
    pose_out = {k: float(v) for k, v in pose.items()}
    spec = MachineSpec.of(machine)
    plan = plan_chunks(int(samples), task_samples)
    calls = [(spec, dict(assignment), st, pose_out, float(radius), distribution, int(seed), *task)
             for task in plan]
    counts = run_tasks(client, mc_chunk, calls, label="monte carlo tasks", progress=progress, on_result=on_result)
    hits = int(sum(counts))
    lo, hi = wilson_interval(hits, int(samples))
    elapsed = time.perf_counter() - start
    est = MonteCarloEstimate("mc", hits / int(samples), (float(lo), float(hi)), int(samples), hits, int(seed),
                             distribution, st, pose_out, float(radius), elapsed_s=elapsed)
    info = {"scheduler": _where(client), "workers": _workers(client), "tasks": len(plan),
            "task_samples": int(task_samples), "wall_s": elapsed}
    return est, info


def _where(client: Any) -> str:
    return "in-process" if client is None else str(client.scheduler.address)


def _workers(client: Any) -> int:
    if client is None:
        return 1
    return len(client.scheduler_info()["workers"])


# ---------------------------------------------------------------------------- Pareto front
def pareto_target(
    spec: MachineSpec, constraints: Sequence[tuple[str, dict]], target: float, radius: float,
    angle_limit: float | None, solver: str, time_limit: float,
):
    """The least-cost point at one target (a task): a :class:`ParetoPoint`."""
    from allocator.allocation import design
    from allocator.allocation.exact import solve
    from allocator.allocation.pareto import ParetoPoint

    problem = design.build_problem(spec.machine(), [(s, dict(p)) for s, p in constraints], target=target,
                                   radius=radius, angle_limit=angle_limit)
    p_max = float(problem.min_probability(problem.tightest()))
    if target > p_max:
        return ParetoPoint(float(target), False, None, best_probability=p_max)
    try:
        return ParetoPoint(float(target), True, solve(problem, solver=solver, time_limit=time_limit))
    except InfeasibleError:
        return ParetoPoint(float(target), False, None, best_probability=p_max)


def pareto_front(
    machine: Machine,
    constraints: Sequence[tuple[str, Mapping[str, float]]],
    targets: Sequence[float],
    *,
    radius: float,
    angle_limit: float | None = None,
    solver: str = "HIGHS",
    time_limit: float = 60.0,
    client: Any = None,
    progress: bool = True,
):
    """One exact allocation per target, one task each (ascending targets).

    The costs equal :func:`allocator.allocation.pareto_front`'s (each is the proven
    optimum of its target); among assignments of equal cost the grades may differ.
    """
    from allocator.distributed.cluster import run_tasks

    ts = sorted({float(t) for t in targets})
    if not ts or not all(0.0 < t < 1.0 for t in ts):
        raise AllocatorError(f"targets: found {list(targets)}; allowed: probabilities strictly between 0 and 1")
    spec = MachineSpec.of(machine)
    cons = [(str(s), {k: float(v) for k, v in p.items()}) for s, p in constraints]
    calls = [(spec, cons, t, float(radius), angle_limit, solver, float(time_limit)) for t in ts]
    return run_tasks(client, pareto_target, calls, label="pareto targets", progress=progress)


def certify_station(spec: MachineSpec, grades: Mapping[str, int], station: str, radius: float, target: float,
                    gap: float, max_boxes: int) -> dict:
    """One station's workspace certificate (:func:`allocator.synthesis.certificate.certify`): one task."""
    from allocator.synthesis.certificate import certify

    return certify(spec.machine(), dict(grades), radius=radius, target=target, stations=[station], gap=gap,
                   max_boxes=max_boxes).to_dict()


def certify_stations(
    machine: Machine,
    grades: str | Mapping[str, int],
    *,
    radius: float,
    target: float,
    stations: Sequence[str | int] | None = None,
    gap: float = 1e-3,
    max_boxes: int = 200_000,
    client: Any = None,
    progress: bool = True,
):
    """The workspace certificate with one task per station, joined into one certificate.

    Each station runs its own branch and bound (its own ``gap`` and ``max_boxes``), so the
    boxes differ from the single-heap :func:`~allocator.synthesis.certificate.certify`;
    the joined bound is still proven: every pose of every station has ``P ≥ min_i
    lower_bound_i``, and the smallest P found is the least of the stations'.

    Returns
    -------
    (Certificate, dict)
        The joined certificate and the run's figures: tasks, workers, wall time.
    """
    from allocator.distributed.cluster import run_tasks
    from allocator.model.tolerances import resolve_grades
    from allocator.synthesis.certificate import Certificate

    start = time.perf_counter()
    assignment = resolve_grades(machine, grades)
    names = [machine.station(s).name for s in (stations if stations is not None else machine.stations)]
    if not names:
        raise AllocatorError("certify: stations = []; allowed: at least one station")
    spec = MachineSpec.of(machine)
    calls = [(spec, dict(assignment), name, float(radius), float(target), float(gap), int(max_boxes))
             for name in names]
    parts = run_tasks(client, certify_station, calls, label="certificate stations", progress=progress)
    low = min(parts, key=lambda c: c["lower_bound"])
    worst = min(parts, key=lambda c: c["worst_probability"])
    statuses = {c["status"] for c in parts}
    status = "refuted" if "refuted" in statuses else "certified" if statuses == {"certified"} else "undecided"
    cert = Certificate(
        certified=status == "certified", status=status, lower_bound=float(low["lower_bound"]),
        worst_station=worst["worst_station"], worst_pose=dict(worst["worst_pose"]),
        worst_probability=float(worst["worst_probability"]), boxes=int(sum(c["boxes"] for c in parts)),
        gap=float(worst["worst_probability"] - low["lower_bound"]), gap_requested=float(gap), target=float(target),
        radius=float(radius), grades=dict(assignment), seconds=time.perf_counter() - start,
        per_station={name: c["per_station"][name] for name, c in zip(names, parts)},
        correlated=any(c["correlated"] for c in parts),
    )
    info = {"scheduler": _where(client), "workers": _workers(client), "tasks": len(calls),
            "wall_s": cert.seconds}
    return cert, info
