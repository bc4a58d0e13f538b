"""The project's speed claims, measured in one process on one machine.

Sections (all on the reference shoe-last model, ``P(e_v ≤ 0.05 mm)``):

a. Monte Carlo samples/s at station 1's critical pose of the primary scheme:
   (i) a Python loop calling ``ErrorModel.error`` per sample (few samples, scaled);
   (ii) numpy stacks of (N, 4, 4) homogeneous matrices built from the model's joints,
   checked against the exact model on the same draws; (ii_arrays) a numpy chain carrying
   the point as three (N,) arrays (no matrix stacks; one thread, draws included), also
   checked; (iii) the CasADi VM, ``Function.map`` on chunks; (iv) the compiled kernel end
   to end (``MonteCarloKernel.sample``, draws in C) on all threads, (iv_1) on one;
   (v) the kernel alone on pre-drawn δ (``MonteCarloKernel.count``). Ratios are against
   (i). (i)–(iii) draw with numpy. The issue-12 targets (≥ 3·10⁷ samples/s on 2 cores,
   ≥ 10× the three-array chain per core) and the fraction of the floating-point peak
   (:func:`peak_figures`) are computed from these rows.
b. Exact P against Monte Carlo of equal accuracy: the sample count
   ``N = 1.96² p(1 − p) / h²`` for a 95 % half-width ``h``, its kernel time (measured
   for h = 1e-3, extrapolated linearly in N for h = 1e-4) against one exact evaluation.
c. Allocation in the paper's setting: ``design.allocate`` against brute force on the
   same final problem.
d. The robust 20-component variant (``experiments/robust_many_components.py``).
e. ``allocator reproduce`` end to end.

Fast paths are timed as the best of ``--repeats`` runs (other work on the machine only
slows a run down); the slow baselines and the end-to-end runs once. The load average
before and after is recorded: compare it with the core count to judge noise.

Usage::

    python experiments/benchmark.py [--out PATH] [--quick] [--repeats N] [--threads N]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Callable, Mapping

import casadi as ca
import numpy as np

_HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(_HERE.parent))
sys.path.insert(0, str(_HERE))

from bench_mc_kernel import best_rate  # noqa: E402

from allocator import load_model, sigmas  # noqa: E402
from allocator.allocation import design
from allocator.synthesis import montecarlo
from allocator import synthesis
from allocator.allocation import brute_force  # noqa: E402
from allocator.compiled import MonteCarloKernel  # noqa: E402
from allocator.compiled.batch import default_threads  # noqa: E402
from allocator.kinematics.errormodel import ErrorModel  # noqa: E402
from allocator.errors import AllocatorError  # noqa: E402
from allocator.model.machine import Joint, Machine  # noqa: E402
from allocator.model.tolerances import variances  # noqa: E402

from allocator.prob import ball_probability  # noqa: E402
from allocator.kinematics.errormodel import error_model  # noqa: E402

RADIUS = 0.05
TARGET = 0.667
SCHEME = "primary"
Z95 = 1.959963984540054
DEFAULT_OUT = _HERE / "results" / "benchmark.json"
STACK_CHUNK = 1 << 15
"""Samples per numpy stack chunk: 32768 × 4 × 4 doubles = 4 MB per matrix stack."""
VM_CHUNK = 1 << 15


# ----------------------------------------------------------------------------- machine
def machine_info() -> dict[str, Any]:
    """CPU model, core counts and library versions of this machine."""
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu, "cores": os.cpu_count(), "threads_available": default_threads(),
        "platform": platform.platform(), "python": platform.python_version(),
        "numpy": np.__version__, "casadi": ca.__version__,
    }


def _load() -> list[float]:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


# ------------------------------------------------------------ numpy 4×4 stack baseline
def _stack(n: int) -> np.ndarray:
    return np.broadcast_to(np.eye(4), (n, 4, 4)).copy()


def _rotations(axis: int, angle: np.ndarray) -> np.ndarray:
    """Homogeneous rotations about x (0), y (1) or z (2), one per angle: (N, 4, 4)."""
    c, s = np.cos(angle), np.sin(angle)
    i, j = [(1, 2), (0, 2), (0, 1)][axis]
    out = _stack(angle.shape[0])
    out[:, i, i] = c
    out[:, j, j] = c
    # Ry has the sine signs swapped relative to Rx and Rz (right-handed about y).
    sign = -1.0 if axis == 1 else 1.0
    out[:, i, j] = -sign * s
    out[:, j, i] = sign * s
    return out


def _translations(v: np.ndarray) -> np.ndarray:
    out = _stack(v.shape[0])
    out[:, :3, 3] = v
    return out


def _axis_rotation(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    """Homogeneous rotation by ``angle`` about a unit ``axis``, via the matrix exponential of its skew."""
    k = np.array(axis, float)
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    out = np.eye(4)
    out[:3, :3] = np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)
    return out


def _error_stack(d6: np.ndarray) -> np.ndarray:
    """Exact small-error transforms Trans(ex, ey, ez)·Rx(ax)·Ry(ay)·Rz(az), (N, 4, 4)."""
    t = _translations(d6[:, :3])
    return t @ _rotations(0, d6[:, 3]) @ _rotations(1, d6[:, 4]) @ _rotations(2, d6[:, 5])


def _slot_columns(joint: Joint, slot: str, index: Mapping[str, int]) -> list[int | None]:
    present = joint.errors.get(slot, ())
    return [index[f"{joint.label}.{slot}.{c}"] if c in present else None for c in ("ex", "ey", "ez", "ax", "ay", "az")]


def _joint_stack(joint: Joint, q: Mapping[str, float], delta: np.ndarray, index: Mapping[str, int]) -> np.ndarray:
    """``T_nom · E(δ_pos) · M(q) · E(δ_mot)`` of one joint for every row of ``delta``: (N, 4, 4)."""
    n = delta.shape[0]
    rx, ry, rz = joint.rotation
    nominal = np.eye(4)
    nominal[:3, :3] = (_rotations(2, np.array([rz])) @ _rotations(1, np.array([ry])) @ _rotations(0, np.array([rx])))[0, :3, :3]
    nominal[:3, 3] = joint.translation
    if joint.type == "prismatic":
        motion = np.eye(4)
        motion[:3, 3] = np.array(joint.axis) * q[joint.variable]
    elif joint.type == "revolute":
        motion = _axis_rotation(joint.axis, q[joint.variable])
    else:
        motion = np.eye(4)
    out = np.broadcast_to(nominal, (n, 4, 4))
    for slot, after in (("pos", motion), ("mot", None)):
        cols = _slot_columns(joint, slot, index)
        if any(c is not None for c in cols):
            d6 = np.zeros((n, 6))
            for k, c in enumerate(cols):
                if c is not None:
                    d6[:, k] = delta[:, c]
            out = out @ _error_stack(d6)
        if after is not None:
            out = out @ after
    return out


def _rigid_inverse(t: np.ndarray) -> np.ndarray:
    rt = np.swapaxes(t[:, :3, :3], 1, 2)
    out = _stack(t.shape[0])
    out[:, :3, :3] = rt
    out[:, :3, 3] = -np.einsum("nij,nj->ni", rt, t[:, :3, 3])
    return out


def homogeneous_points(model: ErrorModel, pose: Mapping[str, float] | np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Tool point in the part frame, ``T_part⁻¹ · T_tool · p_t``, by batched 4×4 products.

    Parameters
    ----------
    model
        The station's error model (its machine, station and parameter order are used;
        none of its CasADi expressions).
    pose
        Model-unit mapping (mm, deg) or internal vector (mm, rad).
    delta
        Error parameters ``(N, n)`` in ``model.parameters`` order (mm, rad).

    Returns
    -------
    numpy.ndarray, shape (N, 3)
    """
    d = np.atleast_2d(np.asarray(delta, dtype=float))
    if d.ndim != 2 or d.shape[1] != len(model.parameters):
        raise AllocatorError(f"delta: found shape {np.shape(delta)}; allowed: (N, {len(model.parameters)})")
    qv = model.pose_vector(pose)
    q = dict(zip(model.variables, qv))
    index = {p: i for i, p in enumerate(model.parameters)}
    part_path, tool_path = model.machine.chain(model.station)
    n = d.shape[0]

    def chain(joints: list[Joint]) -> np.ndarray:
        t = _stack(n)
        for j in joints:
            t = t @ _joint_stack(j, q, d, index)
        return t

    tool = np.append(np.array(model.station.tool_point, float), 1.0)
    p = _rigid_inverse(chain(part_path)) @ chain(tool_path) @ tool
    return p[:, :3]


def homogeneous_errors(model: ErrorModel, pose: Mapping[str, float] | np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Volumetric errors ``p_b(q, δ) − p_b(q, 0)`` by batched 4×4 products, shape (N, 3).

    The numpy baseline of the benchmark: the same chain as :class:`ErrorModel`, written
    independently with homogeneous matrices (vectorised over samples).
    """
    d = np.atleast_2d(np.asarray(delta, dtype=float))
    return homogeneous_points(model, pose, d) - homogeneous_points(model, pose, np.zeros((1, d.shape[1])))[0]


def _best_rate_and_cpu(run: Callable[[], int], n: int, repeats: int) -> tuple[float, float, int, float]:
    """Best samples/s over ``repeats`` runs, its time, its count, and the least process CPU time of a run."""
    best_t, best_cpu, count = float("inf"), float("inf"), 0
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        count = run()
        best_t = min(best_t, time.perf_counter() - t0)
        best_cpu = min(best_cpu, time.process_time() - c0)
    return n / best_t, best_t, count, best_cpu


# ------------------------------------------------- numpy three-array chain baseline
def _rotate(axis: int, angle: np.ndarray, p: tuple[np.ndarray, ...]) -> tuple[np.ndarray, ...]:
    """``R_axis(angle) · p`` for per-sample angles, the point as three (N,) arrays (signs as in :func:`_rotations`)."""
    c, s = np.cos(angle), np.sin(angle)
    x, y, z = p
    if axis == 0:
        return x, c * y - s * z, s * y + c * z
    if axis == 1:
        return c * x + s * z, y, c * z - s * x
    return c * x - s * y, s * x + c * y, z


def _affine(t: np.ndarray, p: tuple[np.ndarray, ...], inverse: bool = False) -> tuple[np.ndarray, ...]:
    """``T · p`` (or ``T⁻¹ · p``) for one constant rigid 4×4 ``T``."""
    r, v = t[:3, :3], t[:3, 3]
    if inverse:
        q = [p[i] - v[i] for i in range(3)]
        return tuple(r[0, i] * q[0] + r[1, i] * q[1] + r[2, i] * q[2] for i in range(3))
    return tuple(r[i, 0] * p[0] + r[i, 1] * p[1] + r[i, 2] * p[2] + v[i] for i in range(3))


def _small_error(cols: list[int | None], delta: np.ndarray, p: tuple[np.ndarray, ...], inverse: bool) -> tuple[np.ndarray, ...]:
    """``E(δ) · p`` with ``E = Trans(ex, ey, ez)·Rx(ax)·Ry(ay)·Rz(az)`` (or its inverse); absent entries skipped."""
    if not inverse:
        for axis in (2, 1, 0):
            if cols[3 + axis] is not None:
                p = _rotate(axis, delta[:, cols[3 + axis]], p)
        return tuple(p[i] + delta[:, cols[i]] if cols[i] is not None else p[i] for i in range(3))
    p = tuple(p[i] - delta[:, cols[i]] if cols[i] is not None else p[i] for i in range(3))
    for axis in (0, 1, 2):
        if cols[3 + axis] is not None:
            p = _rotate(axis, -delta[:, cols[3 + axis]], p)
    return p


def _joint_constants(joint: Joint, q: Mapping[str, float]) -> tuple[np.ndarray, np.ndarray]:
    rx, ry, rz = joint.rotation
    nominal = np.eye(4)
    nominal[:3, :3] = (_rotations(2, np.array([rz])) @ _rotations(1, np.array([ry])) @ _rotations(0, np.array([rx])))[0, :3, :3]
    nominal[:3, 3] = joint.translation
    motion = np.eye(4)
    if joint.type == "prismatic":
        motion[:3, 3] = np.array(joint.axis) * q[joint.variable]
    elif joint.type == "revolute":
        motion = _axis_rotation(joint.axis, q[joint.variable])
    return nominal, motion


def array_points(model: ErrorModel, pose: Mapping[str, float] | np.ndarray, delta: np.ndarray) -> np.ndarray:
    """Tool point in the part frame with the point carried as three (N,) arrays, shape (N, 3).

    The second numpy baseline: no (N, 4, 4) stacks; every joint's
    ``T_nom · E(δ_pos) · M(q) · E(δ_mot)`` is applied to the point directly (tool side),
    or its inverse (part side), with per-sample sines and cosines of the error angles.
    """
    d = np.atleast_2d(np.asarray(delta, dtype=float))
    q = dict(zip(model.variables, model.pose_vector(pose)))
    index = {p: i for i, p in enumerate(model.parameters)}
    part_path, tool_path = model.machine.chain(model.station)
    n = d.shape[0]
    p = tuple(np.full(n, float(c)) for c in model.station.tool_point)
    for joint in reversed(tool_path):
        nominal, motion = _joint_constants(joint, q)
        p = _small_error(_slot_columns(joint, "mot", index), d, p, False)
        p = _affine(motion, p)
        p = _small_error(_slot_columns(joint, "pos", index), d, p, False)
        p = _affine(nominal, p)
    for joint in part_path:
        nominal, motion = _joint_constants(joint, q)
        p = _affine(nominal, p, inverse=True)
        p = _small_error(_slot_columns(joint, "pos", index), d, p, True)
        p = _affine(motion, p, inverse=True)
        p = _small_error(_slot_columns(joint, "mot", index), d, p, True)
    return np.stack(p, axis=1)


def peak_figures(kernel: Any, fun: ca.Function, rate: float, threads: int) -> dict[str, Any]:
    """Fraction of the floating-point peak the end-to-end kernel reaches, and how each figure was got.

    flops per sample: the chain's additions, subtractions and multiplications counted from
    the SX instruction list (:func:`allocator.compiled.soa.operation_counts`, plus the
    2m − 1 of ‖e‖²), and with the 8 (sin) / 7 (cos) flops of the small-angle
    polynomials. GHz: the ``cpu MHz`` line of /proc/cpuinfo (nominal; turbo not known
    here). Flops per cycle per core: doubles per vector of the built instruction level
    × 2 vector FMA pipes × 2 (an FMA is two flops), the conventional peak; the kernel
    is compiled with ``-ffp-contract=off`` (no fused products, to match the VM bit for
    bit), so its own ceiling is half of that.
    """
    from allocator.compiled import soa

    ops = soa.operation_counts(fun)
    ghz = None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("cpu MHz"):
                ghz = float(line.split(":", 1)[1]) / 1000.0
                break
    except (OSError, ValueError):
        pass
    width = {"-march=x86-64-v4": 8, "-march=x86-64-v3": 4}.get(kernel.march, 2)
    flops_per_cycle = width * 2 * 2
    with_poly = ops["flops"] + 8 * ops["sin"] + 7 * ops["cos"]
    out: dict[str, Any] = {
        "flops_per_sample_chain": ops["flops"], "flops_per_sample_with_sincos": with_poly,
        "sin": ops["sin"], "cos": ops["cos"], "march": kernel.march, "lanes": kernel.lanes,
        "ghz_nominal": ghz, "cores": threads, "flops_per_cycle_per_core": flops_per_cycle,
        "method": ("flops/sample from the SX instruction list; GHz from /proc/cpuinfo 'cpu MHz'; "
                   "flops/cycle = doubles per vector x 2 FMA pipes x 2"),
    }
    if ghz:
        peak = threads * ghz * 1e9 * flops_per_cycle
        out["peak_flops"] = peak
        out["fraction_of_peak_chain"] = ops["flops"] * rate / peak
        out["fraction_of_peak_with_sincos"] = with_poly * rate / peak
    return out


# ------------------------------------------------------------------------ a. Monte Carlo
def bench_monte_carlo(machine: Machine, sizes: Mapping[str, int], *, threads: int, repeats: int, seed: int = 0) -> dict[str, Any]:
    """Samples/s of the five Monte Carlo paths at the primary scheme's critical pose of station 1."""
    crit = synthesis.critical_pose(machine, SCHEME, radius=RADIUS, stations=["1"])
    pose = crit.pose
    model = error_model(machine, "1")
    sig = sigmas(machine, SCHEME)
    scale = np.array([sig[p] for p in model.parameters])
    n_par = len(model.parameters)
    r2 = RADIUS * RADIUS
    rng = np.random.default_rng(seed)

    # Agreement of the numpy stacks with the exact model on the same draws.
    check = scale * np.random.default_rng(seed + 1).standard_normal((sizes["check"], n_par))
    exact = model.errors(np.broadcast_to(model.pose_vector(pose), (len(check), len(model.variables))), check)
    stacked = homogeneous_errors(model, pose, check)
    max_diff = float(np.max(np.abs(stacked - exact)))
    arrays = array_points(model, pose, check) - array_points(model, pose, np.zeros((1, n_par)))[0]
    max_diff_arrays = float(np.max(np.abs(arrays - exact)))
    kernel = montecarlo.kernel_for(machine, "1", pose)
    at_pose_vals = kernel.count(check, radius=RADIUS, return_values=True).values
    max_diff_kernel = float(np.max(np.abs(at_pose_vals - np.linalg.norm(exact, axis=1))))

    def naive() -> int:
        hits = 0
        for _ in range(sizes["i"]):
            e = model.error(pose, scale * rng.standard_normal(n_par))
            hits += int(e @ e <= r2)
        return hits

    def numpy_stack() -> int:
        hits, n = 0, sizes["ii"]
        for first in range(0, n, STACK_CHUNK):
            m = min(STACK_CHUNK, n - first)
            e = homogeneous_errors(model, pose, scale * rng.standard_normal((m, n_par)))
            hits += int(np.count_nonzero(np.einsum("ij,ij->i", e, e) <= r2))
        return hits

    zero_point = array_points(model, pose, np.zeros((1, n_par)))[0]

    def numpy_arrays() -> int:
        hits, n = 0, sizes["ii_arrays"]
        for first in range(0, n, STACK_CHUNK):
            m = min(STACK_CHUNK, n - first)
            e = array_points(model, pose, scale * rng.standard_normal((m, n_par))) - zero_point
            hits += int(np.count_nonzero(np.einsum("ij,ij->i", e, e) <= r2))
        return hits

    fun = model.at_pose(pose)
    maps: dict[int, ca.Function] = {}

    def vm_map() -> int:
        hits, n = 0, sizes["iii"]
        for first in range(0, n, VM_CHUNK):
            m = min(VM_CHUNK, n - first)
            f = maps.get(m) or maps.setdefault(m, fun.map(m, "thread", threads))
            e = np.asarray(f(ca.DM((scale * rng.standard_normal((m, n_par))).T)).full())
            hits += int(np.count_nonzero(np.einsum("ij,ij->j", e, e) <= r2))
        return hits

    def compiled_end_to_end() -> int:
        return kernel.sample(scale, radius=RADIUS, n_samples=sizes["iv"], seed=seed + 2).n_within

    one_thread = MonteCarloKernel(fun, threads=1)

    def compiled_one_thread() -> int:
        return one_thread.sample(scale, radius=RADIUS, n_samples=sizes["iv_1"], seed=seed + 2).n_within

    predrawn = kernel.draw(scale, seed=seed + 3, stop=sizes["v"])

    def kernel_alone() -> int:
        return kernel.count(predrawn, radius=RADIUS).n_within

    paths = [
        ("i", "Python loop, ErrorModel.error per sample", naive, 1),
        ("ii", f"numpy (N,4,4) stacks, {STACK_CHUNK}-sample chunks", numpy_stack, 1),
        ("ii_arrays", f"numpy chain, point as three (N,) arrays, {STACK_CHUNK}-sample chunks, one thread",
         numpy_arrays, min(repeats, 2)),
        ("iii", f"CasADi VM, Function.map on {VM_CHUNK}-sample chunks", vm_map, min(repeats, 2)),
        ("iv", "compiled kernel end to end (sample, draws in C)", compiled_end_to_end, repeats),
        ("iv_1", "compiled kernel end to end, one thread", compiled_one_thread, repeats),
        ("v", "compiled kernel alone, pre-drawn delta (count)", kernel_alone, repeats),
    ]
    rows = []
    for key, label, run, reps in paths:
        print(f"  {key} ...", file=sys.stderr, flush=True)
        rate, seconds, count, cpu_seconds = _best_rate_and_cpu(run, sizes[key], reps)
        rows.append({"path": key, "label": label, "n_samples": sizes[key], "seconds": seconds,
                     "samples_per_s": rate, "cpu_seconds": cpu_seconds,
                     "samples_per_cpu_s": sizes[key] / cpu_seconds if cpu_seconds > 0 else None,
                     "fraction_within": count / sizes[key], "runs": reps})
    base = rows[0]["samples_per_s"]
    for row in rows:
        row["ratio_vs_i"] = row["samples_per_s"] / base
    by = {r["path"]: r["samples_per_s"] for r in rows}
    cpu = {r["path"]: r["samples_per_cpu_s"] for r in rows}
    targets = {
        # Per CPU-second of this process: what each path does with a core it has to itself
        # (a loaded machine lengthens wall time, much less the CPU time of the work).
        "per_cpu_s_kernel": cpu["iv"], "per_cpu_s_numpy_arrays": cpu["ii_arrays"],
        "per_cpu_s_ratio": cpu["iv"] / cpu["ii_arrays"],
        "projected_rate_all_cores": cpu["iv"] * threads,
        "rate_all_cores": by["iv"], "target_rate": 3e7,
        "per_core_vs_numpy_arrays": by["iv"] / threads / by["ii_arrays"],
        "one_thread_vs_numpy_arrays": by["iv_1"] / by["ii_arrays"],
        "per_core_vs_numpy_stacks": by["iv"] / threads / by["ii"], "target_per_core_ratio": 10.0,
        "thread_scaling": by["iv"] / by["iv_1"],
    }
    return {
        "station": "1", "pose": pose, "scheme": SCHEME, "radius_mm": RADIUS, "parameters": n_par,
        "exact_p": crit.probability, "threads": threads, "compiled": kernel.compiled,
        "stack_check": {"samples": sizes["check"], "max_abs_diff_mm": max_diff,
                        "arrays_max_abs_diff_mm": max_diff_arrays,
                        "kernel_max_abs_diff_ev_mm": max_diff_kernel},
        "kernel": {"lanes": kernel.lanes, "march": kernel.march},
        "paths": rows, "targets": targets, "peak": peak_figures(kernel, fun, by["iv"], threads),
    }


# --------------------------------------------------------------- b. exact P vs Monte Carlo
def _best_per_call(func: Callable[[], object], number: int, repeats: int) -> float:
    def run() -> int:
        for _ in range(number):
            func()
        return 0

    return best_rate(run, number, repeats)[1] / number


def mc_samples_for(p: float, half_width: float) -> int:
    """Samples for a 95 % normal-approximation half-width ``h``: ``N = 1.96² p(1 − p) / h²``."""
    return int(math.ceil(Z95 * Z95 * p * (1.0 - p) / (half_width * half_width)))


def bench_exact_vs_mc(machine: Machine, pose: Mapping[str, float], *, repeats: int, batch: int, seed: int = 0) -> dict[str, Any]:
    """Time of one exact evaluation against Monte Carlo runs of the same accuracy."""
    model = error_model(machine, "1")
    cov = synthesis.covariance(machine, SCHEME, station="1", pose=pose)
    p = float(ball_probability(cov, RADIUS))
    t_single = _best_per_call(lambda: ball_probability(cov, RADIUS), 2000, repeats)
    t_full = _best_per_call(lambda: synthesis.probability(machine, SCHEME, station="1", pose=pose, radius=RADIUS), 200, repeats)

    # A realistic batch: Σ at random poses over station 1's workspace.
    bounds = machine.bounds_internal()
    poses = np.random.default_rng(seed).uniform(bounds[:, 0], bounds[:, 1], (batch, len(bounds)))
    var_by_name = variances(machine, SCHEME)
    var = np.array([var_by_name[q] for q in model.parameters])
    jac = model.jacobians(poses)
    covs = np.einsum("nik,k,njk->nij", jac, var, jac)
    t_batch = best_rate(lambda: int(np.asarray(ball_probability(covs, RADIUS)).size), batch, repeats)[1] / batch

    kernel = montecarlo.kernel_for(machine, "1", pose)
    sig = sigmas(machine, SCHEME)
    scale = np.array([sig[q] for q in model.parameters])
    rows = []
    n1 = mc_samples_for(p, 1e-3)
    _, t1, hits = best_rate(lambda: kernel.sample(scale, radius=RADIUS, n_samples=n1, seed=seed + 5).n_within, n1, repeats)
    for h in (1e-3, 1e-4):
        n = mc_samples_for(p, h)
        t = t1 if h == 1e-3 else t1 * n / n1
        rows.append({"half_width": h, "mc_samples": n, "mc_seconds": t, "measured": h == 1e-3,
                     "ratio_vs_exact_single": t / t_single, "ratio_vs_exact_with_jacobian": t / t_full})
    return {
        "p_exact": p, "mc_estimate_at_1e-3": hits / n1,
        "exact_single_s": t_single, "exact_single_with_jacobian_s": t_full,
        "exact_batch_per_item_s": t_batch, "batch": batch, "rows": rows,
        "note": "MC time for h = 1e-4 extrapolated linearly in N from the measured h = 1e-3 run",
    }


# ----------------------------------------------------------------------- c. allocation
def bench_allocation(machine: Machine) -> dict[str, Any]:
    """design.allocate (paper setting) against brute force on the same final problem."""
    t0 = time.perf_counter()
    res = design.allocate(machine, target=TARGET, radius=RADIUS, mc_samples=0, with_relaxation=False)
    wall = time.perf_counter() - t0
    problem = design.build_problem(machine, res.constraints, target=TARGET, radius=RADIUS)
    t0 = time.perf_counter()
    bf = brute_force(problem)
    t_bf = time.perf_counter() - t0
    if bf is None:
        raise AllocatorError("brute force found no assignment meeting the target where allocate found one")
    same_cost = abs(bf.cost - res.cost) <= 1e-9 * max(1.0, abs(res.cost))
    return {
        "grades": res.grades, "cost": res.cost, "probability": res.probability,
        "allocate_wall_s": wall, "solve_time_s": res.allocation.solve_time_s,
        "iterations": res.allocation.iterations, "cuts": res.allocation.cuts, "pose_rounds": res.pose_rounds,
        "brute_force": {"grades": bf.grades, "cost": bf.cost, "seconds": t_bf, "assignments": problem.n_assignments,
                        "same_cost": same_cost, "same_grades": bf.grades == res.grades},
        "ratio_brute_over_solve": t_bf / res.allocation.solve_time_s,
    }


# ------------------------------------------------------------ d. robust many components
def bench_robust(mc_samples: int) -> dict[str, Any]:
    """The robust all-station solve on the 20-component variant."""
    from robust_many_components import many_component_machine, run_robust

    machine = many_component_machine()
    for st in machine.stations:
        error_model(machine, st)
    return run_robust(machine, mc_samples=mc_samples)


# ------------------------------------------------------------------------ e. reproduce
def bench_reproduce(mc_samples: int) -> dict[str, Any]:
    """Wall time of ``reproduce`` into a temporary folder."""
    from allocator.report.reproduce import reproduce

    with tempfile.TemporaryDirectory(prefix="allocator-bench-") as tmp:
        t0 = time.perf_counter()
        reproduce(tmp, mc_samples=mc_samples, log=lambda *a, **k: None)
        wall = time.perf_counter() - t0
    return {"mc_samples": mc_samples, "wall_s": wall}


# --------------------------------------------------------------------------- printing
def _fmt_s(t: float) -> str:
    if t < 1e-3:
        return f"{t * 1e6:.2f} µs"
    if t < 1.0:
        return f"{t * 1e3:.2f} ms"
    return f"{t:.2f} s"


def render(report: dict[str, Any]) -> str:
    """The benchmark as a plain-text table."""
    m = report["machine"]
    out = [
        f"machine: {m['cpu']}, {m['cores']} cores ({m['threads_available']} available), python {m['python']}, "
        f"numpy {m['numpy']}, casadi {m['casadi']}",
        f"load average before {report['load_before']}, after {report['load_after']}; mode: {report['mode']}",
        f"timing: {report['timing']}",
        "",
    ]
    a = report.get("monte_carlo")
    if a:
        pose = ", ".join(f"{k} = {v:.4g}" for k, v in a["pose"].items())
        out += [
            f"a. Monte Carlo, station 1 at its critical pose ({pose}), {a['parameters']} parameters, "
            f"scheme {a['scheme']}, r = {a['radius_mm']} mm, exact P = {a['exact_p']:.5f}, threads {a['threads']}, "
            f"compiled {a['compiled']}",
            f"   numpy 4x4 stacks vs ErrorModel.errors on {a['stack_check']['samples']} draws: max |diff| = "
            f"{a['stack_check']['max_abs_diff_mm']:.2e} mm; three arrays: {a['stack_check']['arrays_max_abs_diff_mm']:.2e} mm; "
            "kernel e_v vs exact: "
            f"{a['stack_check']['kernel_max_abs_diff_ev_mm']:.2e} mm",
            f"   {'path':9} {'samples/s':>12} {'x (i)':>9} {'N':>10} {'seconds':>9} {'P est.':>8}  description",
        ]
        for r in a["paths"]:
            out.append(f"   {r['path']:9} {r['samples_per_s']:12.4g} {r['ratio_vs_i']:9.1f} {r['n_samples']:10d} "
                       f"{r['seconds']:9.3f} {r['fraction_within']:8.4f}  {r['label']}")
        t, pk = a["targets"], a["peak"]
        out.append(f"   kernel: {a['kernel']['lanes']} lanes, {a['kernel']['march'] or 'default -march'}; "
                   f"all cores {t['rate_all_cores']:.3g}/s (target {t['target_rate']:.0e}); per core / numpy arrays "
                   f"{t['per_core_vs_numpy_arrays']:.1f}x (target {t['target_per_core_ratio']:.0f}x); one thread / "
                   f"numpy arrays {t['one_thread_vs_numpy_arrays']:.1f}x; per core / 4x4 stacks "
                   f"{t['per_core_vs_numpy_stacks']:.1f}x; {a['threads']} threads / one {t['thread_scaling']:.2f}x")
        out.append(f"   per CPU-second: kernel {t['per_cpu_s_kernel']:.3g}, numpy arrays {t['per_cpu_s_numpy_arrays']:.3g} "
                   f"({t['per_cpu_s_ratio']:.1f}x); projected on {a['threads']} idle cores {t['projected_rate_all_cores']:.3g}/s")
        if "peak_flops" in pk:
            out.append(f"   peak: {pk['flops_per_sample_chain']} flops/sample (chain; {pk['flops_per_sample_with_sincos']} "
                       f"with the sin/cos polynomials) x rate / ({pk['cores']} cores x {pk['ghz_nominal']:.2f} GHz x "
                       f"{pk['flops_per_cycle_per_core']} flops/cycle) = {100 * pk['fraction_of_peak_chain']:.1f} % "
                       f"({100 * pk['fraction_of_peak_with_sincos']:.1f} %)")
        out.append("")
    b = report.get("exact_vs_mc")
    if b:
        out += [
            f"b. exact P = {b['p_exact']:.6f} vs Monte Carlo of equal accuracy (N = 1.96² p(1-p)/h²)",
            f"   exact, ball_probability single:             {_fmt_s(b['exact_single_s'])}",
            f"   exact, with Jacobian + Σ (synthesis.probability): {_fmt_s(b['exact_single_with_jacobian_s'])}",
            f"   exact, ball_probability batch {b['batch']}, per item: {_fmt_s(b['exact_batch_per_item_s'])}",
            f"   {'h':>7} {'MC N':>12} {'MC time':>10} {'x exact':>11} {'x exact+J':>11}",
        ]
        for r in b["rows"]:
            mark = "" if r["measured"] else "  (extrapolated linearly in N)"
            out.append(f"   {r['half_width']:7.0e} {r['mc_samples']:12d} {_fmt_s(r['mc_seconds']):>10} "
                       f"{r['ratio_vs_exact_single']:11.3g} {r['ratio_vs_exact_with_jacobian']:11.3g}{mark}")
        out.append(f"   MC estimate of the h = 1e-3 run: {b['mc_estimate_at_1e-3']:.5f}")
        out.append("")
    c = report.get("allocation")
    if c:
        bf = c["brute_force"]
        out += [
            "c. allocation, paper setting (critical station of the primary scheme, mc_samples=0, no relaxation)",
            f"   allocate: wall {_fmt_s(c['allocate_wall_s'])}, exact solve {_fmt_s(c['solve_time_s'])}, "
            f"{c['iterations']} master solves, cuts {c['cuts']}, {c['pose_rounds']} pose round(s)",
            f"   grades {c['grades']}, cost {c['cost']:.3f}, P {c['probability']:.5f}",
            f"   brute force: {bf['assignments']} assignments in {_fmt_s(bf['seconds'])}; cost {bf['cost']:.3f} "
            f"(same cost: {bf['same_cost']}, same grades: {bf['same_grades']}"
            + ("" if bf["same_grades"] else f", brute force chose {bf['grades']}") + ")",
            f"   brute force time / exact solve time: {c['ratio_brute_over_solve']:.3g}",
            "",
        ]
    d = report.get("robust")
    if d:
        out += [
            f"d. robust all-station allocation, {d['components']} per-station components "
            f"({d['search_space']:.2e} assignments), target {TARGET}",
            f"   allocate wall {_fmt_s(d['wall_s'])}; exact solve (last pose round) {_fmt_s(d['solve_time_s'])}, "
            f"{d['iterations']} master solves, cuts {d['cuts']}; {d['pose_rounds']} pose round(s), "
            f"{d['constraints']} constraints",
            f"   cost {d['cost']:.3f}, exact P at the worst station ({d['worst_station']}) {d['probability_exact']:.5f}"
            + (f", MC {d['monte_carlo']['p']:.4f} [{d['monte_carlo']['ci'][0]:.4f}, {d['monte_carlo']['ci'][1]:.4f}]"
               f" ({d['monte_carlo']['samples']} samples)" if d["monte_carlo"] else ""),
        ]
        if d.get("rounds"):
            out.append("   per pose round: " + "; ".join(
                f"{r['constraints']} constraints, {r['iterations']} solves, {r['seconds']:.2f} s" for r in d["rounds"])
                + f"; all rounds {d['solve_total_s']:.2f} s")
        out.append("")
    e = report.get("reproduce")
    if e:
        out += [f"e. reproduce(tmpdir, mc_samples={e['mc_samples']}): wall {_fmt_s(e['wall_s'])}", ""]
    return "\n".join(out)


# ------------------------------------------------------------------------------ main
SIZES_FULL = {"check": 20_000, "i": 2_000, "ii": 500_000, "ii_arrays": 2_000_000, "iii": 500_000,
              "iv": 40_000_000, "iv_1": 20_000_000, "v": 4_000_000}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(DEFAULT_OUT), help=f"JSON output (default {DEFAULT_OUT})")
    parser.add_argument("--quick", action="store_true", help="smoke mode: small sample counts, short runs")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--threads", type=int, default=default_threads())
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if args.repeats < 1:
        parser.error(f"--repeats: found {args.repeats}; allowed: an integer >= 1")
    quick = args.quick
    sizes = {k: max(200, v // 50) for k, v in SIZES_FULL.items()} if quick else dict(SIZES_FULL)
    repeats = 1 if quick else args.repeats

    report: dict[str, Any] = {
        "benchmark": "benchmark", "mode": "quick" if quick else "full", "machine": machine_info(),
        "load_before": _load(), "timing": (f"best of {repeats} runs for a (iv), a (v) and b; best of {min(repeats, 2)} for a (iii); "
                   "one run for a (i), a (ii) and sections c-e"),
    }
    machine = load_model("shoe_last")
    for st in machine.stations:
        error_model(machine, st)

    def section(name: str, label: str, run: Callable[[], dict[str, Any]]) -> None:
        print(f"[{label}] ...", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        report[name] = run()
        report[name]["section_wall_s"] = time.perf_counter() - t0

    section("monte_carlo", "a. Monte Carlo paths",
            lambda: bench_monte_carlo(machine, sizes, threads=args.threads, repeats=repeats, seed=args.seed))
    pose = report["monte_carlo"]["pose"]
    section("exact_vs_mc", "b. exact vs Monte Carlo",
            lambda: bench_exact_vs_mc(machine, pose, repeats=repeats, batch=1000 if quick else 10_000, seed=args.seed))
    section("allocation", "c. allocation vs brute force", lambda: bench_allocation(machine))
    section("robust", "d. robust 20-component allocation", lambda: bench_robust(10**4 if quick else 10**5))
    section("reproduce", "e. reproduce", lambda: bench_reproduce(10**4 if quick else 10**6))
    report["load_after"] = _load()

    text = render(report)
    print(text)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, default=float) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
