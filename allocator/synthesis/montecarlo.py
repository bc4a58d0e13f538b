"""Monte Carlo accuracy synthesis on the exact nonlinear chain (paper §4).

Every estimate takes a seed; the same seed gives the same numbers on any thread count.
Methods:

* ``"mc"`` — plain Monte Carlo, ``samples`` draws, Wilson 95 % interval;
* ``"qmc"`` — scrambled Sobol points mapped through the inverse normal (or uniform)
  CDF; its interval is the spread of independent scramblings;
* ``"paper"`` — the paper's procedure: 827 samples, repeated 9 times; every run and
  their mean are reported so Table 1 can be shown side by side.

``distribution="model"`` (the default) takes each component's shape from the model file
(:mod:`allocator.model.distributions`; all normal unless a component says otherwise);
``"normal"`` or ``"uniform"`` forces one shape on every parameter (uniform over the band).
When a station's parameters are correlated (``[[correlations]]``) or not all normal, the
δ are made from the kernel's own standard-normal draws (``kernel.draw`` with unit scale,
the same stream ``kernel.sample`` uses), multiplied by a factor ``L`` of the correlation
matrix (``C = L Lᵀ``, from its eigen-decomposition so a singular ``C`` is fine), mapped to
each parameter's σ and shape, and counted by ``kernel.count``. Otherwise ``kernel.sample``
draws and counts in one pass, as before. Either way the same seed gives the same numbers.
"""

from __future__ import annotations

import sys
import time
import weakref
from dataclasses import dataclass, field
from typing import Mapping

import numpy as np
from allocator import _lazy_module

stats = _lazy_module("scipy.stats")

from allocator.compiled import MonteCarloKernel, sobol_chunks
from allocator.errors import AllocatorError
from allocator.model.machine import Machine, Station
from allocator.prob import wilson_interval
from allocator.model.tolerances import resolve_grades, scales, variances
from allocator.kinematics.errormodel import error_model
from allocator.model.correlations import correlation_factor
from allocator.model.distributions import SHAPES, from_standard_normal
from allocator.synthesis.checks import check_samples, check_seed

METHODS = ("mc", "qmc", "paper")
DISTRIBUTIONS = ("model", "normal", "uniform")
DRAW_CHUNK = 1 << 16
"""Samples per transformed draw chunk (memory only: the numbers do not depend on it)."""
PAPER_SAMPLES = 827
PAPER_RUNS = 9
PROGRESS_BLOCK = 1 << 22
"""Samples between progress updates (and the unit in which long runs are split)."""


@dataclass
class MonteCarloEstimate:
    """A Monte Carlo estimate of ``P(e_v ≤ r)`` at one station and pose."""

    method: str
    p: float
    ci: tuple[float, float]
    samples: int
    hits: int
    seed: int
    distribution: str
    station: str
    pose: dict[str, float]
    radius: float
    runs: list[float] = field(default_factory=list)
    elapsed_s: float = 0.0

    def to_dict(self) -> dict:
        out = {
            "method": self.method, "p": self.p, "ci": list(self.ci), "samples": self.samples,
            "hits": self.hits, "seed": self.seed, "distribution": self.distribution,
            "station": self.station, "pose": self.pose, "radius": self.radius,
            "elapsed_s": self.elapsed_s,
        }
        if self.runs:
            out["runs"] = self.runs
        return out


# Per machine, weakly held: an id(machine) key could be reused by a later machine.
_KERNELS: "weakref.WeakKeyDictionary[Machine, dict[tuple, MonteCarloKernel]]" = weakref.WeakKeyDictionary()


def kernel_for(machine: Machine, station: str | int | Station, pose: Mapping[str, float]) -> MonteCarloKernel:
    """The compiled kernel of one station at one pose (nominal geometry folded in), cached."""
    model = error_model(machine, station)
    cache = _KERNELS.setdefault(machine, {})
    key = (model.station.name, tuple(sorted(pose.items())))
    if key not in cache:
        cache[key] = MonteCarloKernel(model.at_pose(pose))
    return cache[key]


def _scale_vector(machine: Machine, grades, parameters, distribution: str) -> np.ndarray:
    sc = scales(machine, grades, "normal" if distribution == "model" else distribution)
    return np.array([sc[p] for p in parameters])


@dataclass(frozen=True)
class Transform:
    """Standard-normal draws → correlated, shaped δ for one list of parameters.

    ``None`` from :func:`transform_for` means the kernel's own draws are already right.
    """

    sigma: np.ndarray
    shapes: tuple[str, ...]
    factor: np.ndarray | None
    """``L`` with ``C = L Lᵀ`` (None: independent)."""

    def __call__(self, z: np.ndarray) -> np.ndarray:
        if self.factor is not None:
            z = z @ self.factor.T
        return np.ascontiguousarray(from_standard_normal(z, self.sigma, self.shapes))


def transform_for(machine: Machine, grades, parameters, distribution: str = "model",
                  shape: str | None = None) -> Transform | None:
    """The draw transform of ``parameters`` under the model's correlations and shapes.

    ``shape`` (with ``distribution="model"``) gives every component that shape instead of
    its own, with the same σ: the what-if of the report's distribution comparison.
    """
    if distribution not in DISTRIBUTIONS:
        raise AllocatorError(f"distribution {distribution!r}; allowed: {', '.join(DISTRIBUTIONS)}")
    if shape is not None and (shape not in SHAPES or distribution != "model"):
        raise AllocatorError(f"shape {shape!r} with distribution {distribution!r}; allowed: one of "
                             f"{', '.join(SHAPES)} with distribution 'model'")
    assignment = resolve_grades(machine, grades)
    owner = machine.governing_component
    if shape is not None:
        shapes = (shape,) * len(parameters)
    elif distribution == "model":
        shapes = tuple(machine.components[owner[p]].distribution for p in parameters)
    else:
        shapes = (distribution,) * len(parameters)
    factor = correlation_factor(machine, parameters)
    if factor is None and all(sh == "normal" for sh in shapes):
        return None
    if factor is None and distribution == "uniform":
        return None  # the kernel's own uniform draws over the band
    # σ is the grade's (t/6) for every model shape; the forced uniform keeps its band.
    var = variances(machine, assignment, "uniform" if distribution == "uniform" else "normal")
    return Transform(np.sqrt(np.array([var[p] for p in parameters])), shapes, factor)


def _kernel_distribution(distribution: str) -> str:
    return "uniform" if distribution == "uniform" else "normal"


def _draws(kernel: MonteCarloKernel, tr: Transform, seed, stop: int):
    """Transformed δ chunks of samples 0 … stop − 1 of the kernel's normal stream."""
    ones = np.ones(kernel.n_params)
    for a in range(0, stop, DRAW_CHUNK):
        b = min(stop, a + DRAW_CHUNK)
        yield tr(kernel.draw(ones, seed=seed, start=a, stop=b, distribution="normal"))


def _progress(done: int, total: int, start: float) -> None:
    frac = done / total
    bar = "#" * int(30 * frac)
    rate = done / max(time.perf_counter() - start, 1e-9)
    sys.stderr.write(f"\r  monte carlo [{bar:<30}] {done:>12,d}/{total:,d}  {rate / 1e6:6.2f} M/s")
    if done >= total:
        sys.stderr.write("\n")
    sys.stderr.flush()


def simulate(
    machine: Machine,
    grades: str | Mapping[str, int],
    *,
    station: str | int | Station,
    pose: Mapping[str, float],
    radius: float = 0.05,
    samples: int = 1_000_000,
    seed: int = 0,
    method: str = "mc",
    distribution: str = "model",
    progress: bool | None = None,
    shape: str | None = None,
) -> MonteCarloEstimate:
    """Estimate ``P(e_v ≤ radius)`` by sampling the exact nonlinear error model.

    Parameters
    ----------
    machine, grades
        The machine and a scheme name or component → grade mapping.
    station, pose
        Where; a pose maps variable names to model units (mm, degrees).
    radius
        Limit on e_v, mm.
    samples
        Number of draws (``"paper"`` ignores it: 827 × 9).
    seed
        Seed of every random stream; the same seed gives the same numbers.
    method
        ``"mc"``, ``"qmc"`` or ``"paper"``.
    distribution
        ``"model"`` (each component's shape from the model file, σ = t/6), ``"normal"``
        (σ = t/6 for all) or ``"uniform"`` (over the band, for all).
    progress
        Show a progress bar on stderr; default: for runs above ~4 million samples when
        stderr is a terminal.
    shape
        With ``distribution="model"``: give every component this shape
        (:data:`allocator.model.distributions.SHAPES`) with its grade's σ, instead of its own.
    """
    if method not in METHODS:
        raise AllocatorError(f"method {method!r}; allowed: {', '.join(METHODS)}")
    check_seed(seed)
    if method != "paper" and (isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1):
        raise AllocatorError(f"samples: found {samples!r}; allowed: a positive integer")
    assignment = resolve_grades(machine, grades)
    model = error_model(machine, station)
    kernel = kernel_for(machine, model.station, pose)
    scale = _scale_vector(machine, assignment, model.parameters, distribution)
    tr = transform_for(machine, assignment, model.parameters, distribution, shape)
    kdist = _kernel_distribution(distribution)
    start = time.perf_counter()
    pose_out = {k: float(v) for k, v in pose.items()}
    common = dict(seed=int(seed), distribution=distribution if shape is None else shape, station=model.station.name, pose=pose_out, radius=radius)

    if method == "paper":
        runs = []
        for child in np.random.SeedSequence(int(seed)).spawn(PAPER_RUNS):
            if tr is None:
                res = kernel.sample(scale, radius=radius, n_samples=PAPER_SAMPLES, seed=child, distribution=kdist)
            else:
                res = kernel.count(_draws(kernel, tr, child, PAPER_SAMPLES), radius=radius)
            runs.append(res.n_within / PAPER_SAMPLES)
        hits = int(round(sum(runs) * PAPER_SAMPLES))
        n = PAPER_SAMPLES * PAPER_RUNS
        mean = float(np.mean(runs))
        # The interval of the mean of 9 runs: the pooled 7443 draws.
        lo, hi = wilson_interval(hits, n)
        return MonteCarloEstimate("paper", mean, (float(lo), float(hi)), n, hits, runs=runs,
                                  elapsed_s=time.perf_counter() - start, **common)

    show = progress if progress is not None else (samples > PROGRESS_BLOCK and sys.stderr.isatty())
    if method == "qmc":
        # Independent scramblings give an honest interval (Owen scrambling is unbiased).
        reps = 8
        per = max(1, int(samples) // reps)
        fractions = []
        for rep, child in enumerate(np.random.SeedSequence(int(seed)).spawn(reps)):
            if tr is None:
                chunks = sobol_chunks(scale, per, seed=child, distribution=kdist)
            else:
                chunks = map(tr, sobol_chunks(np.ones(len(scale)), per, seed=child, distribution="normal"))
            res = kernel.count(chunks, radius=radius)
            fractions.append(res.n_within / res.n_samples)
            if show:
                _progress((rep + 1) * per, reps * per, start)
        mean = float(np.mean(fractions))
        half = float(stats.t.ppf(0.975, reps - 1) * np.std(fractions, ddof=1) / np.sqrt(reps))
        n = per * reps
        return MonteCarloEstimate("qmc", mean, (max(0.0, mean - half), min(1.0, mean + half)), n,
                                  int(round(mean * n)), elapsed_s=time.perf_counter() - start, **common)

    total = int(samples)
    # Always in blocks, each with its own child stream, whether progress is shown or not:
    # the numbers depend only on (seed, samples), never on where stderr goes.
    hits, done = 0, 0
    children = np.random.SeedSequence(int(seed)).spawn(-(-total // PROGRESS_BLOCK))
    for child in children:
        m = min(PROGRESS_BLOCK, total - done)
        if tr is None:
            hits += kernel.sample(scale, radius=radius, n_samples=m, seed=child, distribution=kdist).n_within
        else:
            hits += kernel.count(_draws(kernel, tr, child, m), radius=radius).n_within
        done += m
        if show:
            _progress(done, total, start)
    lo, hi = wilson_interval(hits, total)
    return MonteCarloEstimate("mc", hits / total, (float(lo), float(hi)), total, int(hits),
                              elapsed_s=time.perf_counter() - start, **common)


def sample_errors(
    machine: Machine,
    grades: str | Mapping[str, int],
    *,
    station: str | int | Station,
    pose: Mapping[str, float],
    samples: int,
    seed: int = 0,
    distribution: str = "model",
) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """Draws of every error parameter and the resulting e_v (for the paper's Figs. 7–8).

    Returns
    -------
    (deltas, ev)
        ``deltas`` keyed by parameter name (mm / rad), ``ev`` the volumetric errors (mm).
    """
    assignment = resolve_grades(machine, grades)
    model = error_model(machine, station)
    kernel = kernel_for(machine, model.station, pose)
    scale = _scale_vector(machine, assignment, model.parameters, distribution)
    tr = transform_for(machine, assignment, model.parameters, distribution)
    if tr is None:
        delta = kernel.draw(scale, seed=int(seed), stop=int(samples), distribution=_kernel_distribution(distribution))
    else:
        delta = np.concatenate(list(_draws(kernel, tr, int(seed), int(samples))) or [np.empty((0, len(scale)))])
    res = kernel.count(delta, radius=1.0, return_values=True)
    return {p: delta[:, i] for i, p in enumerate(model.parameters)}, np.asarray(res.values)


def machine_yield(
    machine: Machine,
    grades: str | Mapping[str, int],
    *,
    pose: Mapping[str, float] | None = None,
    poses: Mapping[str, Mapping[str, float]] | None = None,
    stations: "list[str | int] | None" = None,
    radius: float = 0.05,
    samples: int = 200_000,
    seed: int = 0,
    distribution: str = "model",
    chunk: int = 1 << 15,
) -> dict:
    """P(every chosen station within r at once), by Monte Carlo on the nonlinear chains.

    All stations share one draw of the machine's error parameters (the shared slides
    move every station together), so this is the yield of the whole machine, not a
    product of per-station probabilities.

    Parameters
    ----------
    pose
        One pose (model units) for every station, or
    poses
        a pose per station name (each station at its own pose, still one shared draw);
        exactly one of the two.
    stations
        Stations counted (default: every station, or the keys of ``poses``).
    samples, seed
        Draws and seed; the same seed gives the same numbers.

    Returns
    -------
    dict
        ``p``, ``ci`` (Wilson 95 %), ``ci999`` (Wilson 99.9 %), ``samples``, ``seed``, the
        pose(s) and the per-station fractions of the same draws.
    """
    if (pose is None) == (poses is None):
        raise AllocatorError("machine_yield: give exactly one of pose (every station) or poses (one per station)")
    check_samples(samples)
    assignment = resolve_grades(machine, grades)
    sc = scales(machine, assignment, "normal" if distribution == "model" else distribution)
    params = [p for p in machine.parameters if p in sc]
    scale = np.array([sc[p] for p in params])
    # Correlations and per-component shapes act on the same shared draw.
    tr = transform_for(machine, assignment, params, distribution)
    col = {p: i for i, p in enumerate(params)}
    if stations is not None:
        names = [machine.station(s).name for s in stations]
    elif poses is not None:
        names = [machine.station(s).name for s in poses]
    else:
        names = [s.name for s in machine.stations]
    if poses is not None:
        by_name = {machine.station(s).name: dict(p) for s, p in poses.items()}
        missing = [s for s in names if s not in by_name]
        if missing:
            raise AllocatorError(f"machine_yield: no pose for station(s) {', '.join(missing)}; allowed: one per station")
        where = {s: by_name[s] for s in names}
    else:
        where = {s: dict(pose) for s in names}
    kernels = {s: kernel_for(machine, s, where[s]) for s in names}
    cols = {s: np.array([col[p] for p in error_model(machine, s).parameters]) for s in names}
    gen = np.random.Generator(np.random.PCG64(np.random.SeedSequence(int(seed))))
    all_in, per = 0, {s: 0 for s in names}
    done = 0
    while done < samples:
        m = min(chunk, samples - done)
        if tr is not None:
            d = tr(gen.standard_normal((m, len(params))))
        elif distribution != "uniform":
            d = gen.standard_normal((m, len(params))) * scale
        else:
            d = gen.uniform(-1.0, 1.0, (m, len(params))) * scale
        ok = np.ones(m, dtype=bool)
        for s in names:
            ev = kernels[s].count(np.ascontiguousarray(d[:, cols[s]]), radius=radius, return_values=True).values
            inside = ev <= radius
            per[s] += int(inside.sum())
            ok &= inside
        all_in += int(ok.sum())
        done += m
    lo, hi = wilson_interval(all_in, samples)
    lo3, hi3 = wilson_interval(all_in, samples, confidence=0.999)
    out = {"p": all_in / samples, "ci": [float(lo), float(hi)], "ci999": [float(lo3), float(hi3)],
           "samples": int(samples), "seed": int(seed), "per_station": {s: v / samples for s, v in per.items()}}
    if pose is not None:
        out["pose"] = dict(pose)
    else:
        out["poses"] = where
    return out
