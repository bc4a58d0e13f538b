"""Monte Carlo kernel: how many samples of an error function fall inside a radius.

For one station at a fixed pose the error is ``e = f(δ)``, a CasADi Function of
the ``n`` error parameters only. The kernel draws ``δ``, evaluates ``f`` exactly
(the nonlinear chain, in generated C) and counts ``‖e‖ ≤ r``, in chunks spread
over threads, so that neither memory nor the result depends on the number of
samples per chunk or on the thread count. The generated C runs blocks of
:attr:`MonteCarloKernel.lanes` samples per vector instruction
(:mod:`allocator.compiled.soa`); a sample's draws and ‖e‖ do not depend on the
block it falls in.

Distributions, per parameter ``k`` with ``scale[k] = s_k``:

* ``"normal"``: ``δ_k ~ N(0, s_k²)`` (``s_k`` is σ);
* ``"uniform"``: ``δ_k ~ U(−s_k, s_k)`` (``s_k`` is the half-width).

Random streams (``generator=``):

* ``"splitmix-ziggurat"`` (default): drawn inside the C loop from a
  counter-based stream keyed by ``SeedSequence(seed)``; parameter ``k`` of sample
  ``i`` is a function of (seed, i, k) only. Defined in
  :mod:`allocator.compiled.rng`, which also holds a bit-identical numpy version.
* ``"pcg64"``: numpy's ``Generator(PCG64)``; samples are cut into blocks of
  :data:`PCG64_BLOCK`, block ``b`` drawn from
  ``SeedSequence(seed).spawn(b + 1)[b]`` with ``standard_normal`` (or ``random``
  for the uniform case) into a preallocated buffer. Slower (numpy's normal
  generation costs about as much as evaluating the chain).

Quasi-Monte Carlo: :func:`sobol_chunks` yields δ chunks from a scrambled Sobol
sequence, which :meth:`MonteCarloKernel.count` consumes like any other chunks.
"""

from __future__ import annotations

import math
import os
import threading
import warnings
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import Literal

import casadi
import numpy as np

from allocator.compiled import rng
from allocator.compiled.batch import BatchFunction, check_threads, thread_pool
from allocator.errors import AllocatorError

Distribution = Literal["normal", "uniform"]
StreamName = Literal["splitmix-ziggurat", "pcg64"]

DEFAULT_CHUNK = 1 << 16
"""Samples per task; memory per thread is a few chunk × n doubles at most."""

PCG64_BLOCK = 1 << 16
"""Samples per PCG64 stream block (fixed: it defines the numbers drawn)."""

MAX_VALUES = 50_000_000
"""Largest sample count for which per-sample ‖e‖ values are returned (400 MB)."""

SOBOL_BITS = 30

_MODE_NORMAL, _MODE_UNIFORM, _MODE_RAW, _MODE_SCALE_Z, _MODE_SCALE_U = 0, 1, 2, 3, 4


@dataclass(frozen=True)
class MonteCarloResult:
    """Outcome of a Monte Carlo count.

    Attributes
    ----------
    n_samples
        Samples evaluated.
    n_within
        Samples with ``‖e‖ ≤ radius``.
    radius
        The radius, mm.
    values
        ``‖e‖`` of every sample in draw order (mm), when requested; else None.
    """

    n_samples: int
    n_within: int
    radius: float
    values: np.ndarray | None = None

    @property
    def fraction(self) -> float:
        """``n_within / n_samples``, the plain estimate of P(‖e‖ ≤ r)."""
        return self.n_within / self.n_samples if self.n_samples else math.nan


def _check_distribution(distribution: str) -> int:
    if distribution == "normal":
        return _MODE_NORMAL
    if distribution == "uniform":
        return _MODE_UNIFORM
    raise AllocatorError(f"distribution: found {distribution!r}; allowed: 'normal' or 'uniform'")


def _check_generator(generator: str) -> str:
    if generator not in ("splitmix-ziggurat", "pcg64"):
        raise AllocatorError(f"generator: found {generator!r}; allowed: 'splitmix-ziggurat' or 'pcg64'")
    return generator


def _check_radius(radius: float) -> float:
    r = float(radius)
    if not (math.isfinite(r) and r >= 0.0):
        raise AllocatorError(f"radius: found {radius!r}; allowed: a finite number >= 0 (mm)")
    return r


def _check_count(name: str, value: int, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
        raise AllocatorError(f"{name}: found {value!r}; allowed: an integer >= {low}")
    return int(value)


def _seed_sequence(seed: int | np.random.SeedSequence) -> np.random.SeedSequence:
    if isinstance(seed, np.random.SeedSequence):
        return seed
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise AllocatorError(f"seed: found {seed!r}; allowed: a non-negative integer or a numpy SeedSequence")
    return np.random.SeedSequence(int(seed))


def _pcg64_block(sequence: np.random.SeedSequence, block: int) -> np.random.Generator:
    # Equal to sequence.spawn(block + 1)[block] of a fresh sequence, without
    # creating the children before it.
    child = np.random.SeedSequence(
        sequence.entropy, spawn_key=(*sequence.spawn_key, block), pool_size=sequence.pool_size
    )
    return np.random.Generator(np.random.PCG64(child))


class MonteCarloKernel:
    """Compiled Monte Carlo counting for one error function ``e = f(δ)``.

    Parameters
    ----------
    fun
        CasADi Function with one vector input (the ``n`` error parameters) and
        one output (the error vector, usually 3 entries, mm).
    threads
        Worker threads; default: the CPUs available. Results do not depend on it.
    cache_dir
        Compile cache directory (see :func:`allocator.compiled.codegen.cache_directory`).
    chunk_size
        Samples per task. Results do not depend on it.
    """

    def __init__(
        self,
        fun: casadi.Function,
        *,
        threads: int | None = None,
        cache_dir: str | os.PathLike[str] | None = None,
        chunk_size: int = DEFAULT_CHUNK,
    ) -> None:
        if not isinstance(fun, casadi.Function):
            raise AllocatorError(f"MonteCarloKernel: found {type(fun).__name__}; allowed: a casadi.Function")
        if (
            fun.n_in() != 1
            or fun.n_out() != 1
            or fun.size2_in(0) != 1
            or fun.numel_in(0) < 1
            or fun.numel_out(0) < 1
        ):
            raise AllocatorError(
                f"MonteCarloKernel: found {fun.name()!r} with {fun.n_in()} inputs and {fun.n_out()} outputs "
                f"(input 0 is {fun.size1_in(0) if fun.n_in() else 0}x{fun.size2_in(0) if fun.n_in() else 0}); "
                "allowed: one column-vector input delta and one output e"
            )
        self.threads = check_threads(threads)
        self.chunk_size = _check_count("chunk_size", chunk_size, 1)
        self._batch = BatchFunction(fun, threads=self.threads, cache_dir=cache_dir)
        self.name = fun.name()
        self.n_params = fun.numel_in(0)
        self.n_errors = fun.numel_out(0)
        self._local = threading.local()

    @property
    def compiled(self) -> bool:
        """True when the kernel runs in generated C."""
        return self._batch.compiled

    @property
    def lanes(self) -> int:
        """Samples per vector block of the compiled kernel; 0 for the scalar driver or the VM."""
        library = self._batch.library
        return library.lanes if library is not None else 0

    @property
    def march(self) -> str:
        """The ``-march`` flag the kernel was compiled with ('' for the compiler default or the VM)."""
        library = self._batch.library
        return library.march if library is not None else ""

    @property
    def fallback_reason(self) -> str:
        """Why the kernel is not compiled (empty when it is)."""
        return self._batch.fallback_reason

    # ------------------------------------------------------------------ checks
    def _check_scale(self, scale: np.ndarray | Iterable[float]) -> np.ndarray:
        s = np.ascontiguousarray(np.asarray(scale, dtype=np.float64))
        if s.shape != (self.n_params,) or not np.all(np.isfinite(s)) or np.any(s < 0):
            raise AllocatorError(
                f"MonteCarloKernel {self.name!r} scale: found shape {s.shape} "
                f"(min {np.min(s) if s.size else 'n/a'}); allowed: ({self.n_params},) finite values >= 0"
            )
        return s

    def _values_buffer(self, n_samples: int, return_values: bool) -> np.ndarray | None:
        if not return_values:
            return None
        if n_samples > MAX_VALUES:
            raise AllocatorError(
                f"return_values with n_samples={n_samples}; allowed: n_samples <= {MAX_VALUES} "
                "(count without values for larger runs)"
            )
        return np.empty(n_samples)

    # ------------------------------------------------------------------ draws
    def _pcg64_draws(
        self, sequence: np.random.SeedSequence, block: int, count: int, uniform: bool, out: np.ndarray
    ) -> np.ndarray:
        generator = _pcg64_block(sequence, block)
        view = out[: count * self.n_params].reshape(count, self.n_params)
        if uniform:
            generator.random(out=view)
        else:
            generator.standard_normal(out=view)
        return view

    def _thread_buffer(self) -> np.ndarray:
        buffer = getattr(self._local, "buffer", None)
        if buffer is None:
            buffer = self._local.buffer = np.empty(PCG64_BLOCK * self.n_params)
        return buffer

    def draw(
        self,
        scale: np.ndarray | Iterable[float],
        *,
        seed: int | np.random.SeedSequence,
        stop: int,
        start: int = 0,
        distribution: Distribution = "normal",
        generator: StreamName = "splitmix-ziggurat",
    ) -> np.ndarray:
        """The δ that :meth:`sample` uses for samples ``start … stop − 1``.

        Parameters
        ----------
        scale
            σ (normal) or half-width (uniform) per parameter, shape ``(n,)``.
        seed
            User seed.
        stop, start
            Sample range.
        distribution
            ``"normal"`` or ``"uniform"``.
        generator
            Random stream (see the module docstring).

        Returns
        -------
        numpy.ndarray, shape (stop − start, n)
        """
        s = self._check_scale(scale)
        mode = _check_distribution(distribution)
        _check_generator(generator)
        start = _check_count("start", start, 0)
        stop = _check_count("stop", stop, start)
        out = np.empty((stop - start, self.n_params))
        if generator == "pcg64":
            sequence = _seed_sequence(seed)
            buffer = np.empty(PCG64_BLOCK * self.n_params)
            for block in range(start // PCG64_BLOCK, -(-stop // PCG64_BLOCK)):
                b0 = block * PCG64_BLOCK
                b1 = b0 + PCG64_BLOCK
                z = self._pcg64_draws(sequence, block, min(b1, stop) - b0, mode == _MODE_UNIFORM, buffer)
                lo, hi = max(start, b0), min(stop, b1)
                part = z[lo - b0 : hi - b0]
                out[lo - start : hi - start] = s * part if mode == _MODE_NORMAL else s * (2.0 * part - 1.0)
            return out
        key = rng.stream_key(_seed_sequence(seed))
        library = self._batch.library
        if library is not None:
            library.handle.alc_draw(mode, s.ctypes.data, key, start, stop, out.ctypes.data)
            return out
        n = self.n_params
        for first in range(start, stop, self.chunk_size):
            last = min(stop, first + self.chunk_size)
            unit = (rng.standard_normals if mode == _MODE_NORMAL else rng.symmetric_uniforms)(
                key, first * n, (last - first) * n
            )
            out[first - start : last - start] = s * unit.reshape(last - first, n)
        return out

    # ------------------------------------------------------------------ counting
    def _count_vm(self, delta: np.ndarray, r2: float, values: np.ndarray | None) -> int:
        (e,) = self._batch(delta)
        s = e[:, 0] * e[:, 0]
        for k in range(1, self.n_errors):
            s = s + e[:, k] * e[:, k]
        if values is not None:
            np.sqrt(s, out=values)
        return int(np.count_nonzero(s <= r2))

    def _count_c(
        self,
        mode: int,
        src: np.ndarray | None,
        scale: np.ndarray,
        key: int,
        first: int,
        last: int,
        r2: float,
        values: np.ndarray | None,
    ) -> int:
        library = self._batch.library
        if library is None:
            raise AllocatorError("internal: compiled Monte Carlo path used without a library")
        count = library.handle.alc_mc(
            mode,
            None if src is None else src.ctypes.data,
            scale.ctypes.data,
            key,
            first,
            last,
            r2,
            None if values is None else values.ctypes.data,
        )
        if count == -1:
            raise AllocatorError(f"MonteCarloKernel {self.name!r}: out of memory for the work arrays")
        if count < 0:
            raise AllocatorError(f"MonteCarloKernel {self.name!r}: evaluation failed at sample {first - 2 - count}")
        return int(count)

    def sample(
        self,
        scale: np.ndarray | Iterable[float],
        *,
        radius: float,
        n_samples: int,
        seed: int | np.random.SeedSequence,
        distribution: Distribution = "normal",
        generator: StreamName = "splitmix-ziggurat",
        return_values: bool = False,
    ) -> MonteCarloResult:
        """Draw ``n_samples`` δ, evaluate ``f`` and count ``‖f(δ)‖ ≤ radius``.

        Parameters
        ----------
        scale
            σ (normal) or half-width (uniform) of every parameter, shape ``(n,)``.
        radius
            Radius r, mm.
        n_samples
            Number of samples N.
        seed
            User seed: the same seed gives the same count on any thread count.
        distribution
            ``"normal"`` or ``"uniform"``.
        generator
            Random stream (see the module docstring).
        return_values
            Also return ``‖e‖`` of every sample (at most :data:`MAX_VALUES`).

        Returns
        -------
        MonteCarloResult
        """
        s = self._check_scale(scale)
        mode = _check_distribution(distribution)
        _check_generator(generator)
        r = _check_radius(radius)
        n_samples = _check_count("n_samples", n_samples, 0)
        if n_samples * self.n_params > rng.MAX_SLOTS:
            raise AllocatorError(
                f"n_samples: found {n_samples}; allowed: at most {rng.MAX_SLOTS // self.n_params} "
                f"for {self.n_params} parameters"
            )
        values = self._values_buffer(n_samples, return_values)
        r2 = r * r
        uniform = mode == _MODE_UNIFORM
        sequence = _seed_sequence(seed)
        compiled = self.compiled

        if generator == "pcg64":
            size = PCG64_BLOCK

            def task(block: int) -> int:
                first = block * size
                last = min(n_samples, first + size)
                z = self._pcg64_draws(sequence, block, last - first, uniform, self._thread_buffer())
                v = None if values is None else values[first:last]
                if compiled:
                    return self._count_c(
                        _MODE_SCALE_U if uniform else _MODE_SCALE_Z, z, s, 0, first, last, r2, v
                    )
                return self._count_vm(s * (2.0 * z - 1.0) if uniform else s * z, r2, v)

        else:
            size = self.chunk_size
            key = rng.stream_key(sequence)

            def task(block: int) -> int:
                first = block * size
                last = min(n_samples, first + size)
                v = None if values is None else values[first:last]
                if compiled:
                    return self._count_c(mode, None, s, key, first, last, r2, v)
                delta = self.draw(s, seed=sequence, start=first, stop=last, distribution=distribution)
                return self._count_vm(delta, r2, v)

        blocks = range(-(-n_samples // size))
        if compiled and self.threads > 1 and len(blocks) > 1:
            total = sum(thread_pool(self.threads).map(task, blocks))
        else:
            # The VM fallback parallelises inside CasADi's map; numpy draws hold the GIL.
            total = sum(task(b) for b in blocks)
        return MonteCarloResult(n_samples=n_samples, n_within=total, radius=r, values=values)

    def count(
        self,
        deltas: np.ndarray | Iterable[np.ndarray],
        *,
        radius: float,
        return_values: bool = False,
    ) -> MonteCarloResult:
        """Count ``‖f(δ)‖ ≤ radius`` over given δ (pre-drawn, quasi-random, …).

        Parameters
        ----------
        deltas
            An array of shape ``(N, n)`` (read in place when C-contiguous
            float64), or an iterable of such arrays (e.g. :func:`sobol_chunks`),
            consumed one chunk at a time.
        radius
            Radius r, mm.
        return_values
            Also return ``‖e‖`` per sample, in order.

        Returns
        -------
        MonteCarloResult
        """
        r = _check_radius(radius)
        r2 = r * r
        chunks: Iterable[np.ndarray] = [deltas] if isinstance(deltas, np.ndarray) else deltas
        total = 0
        n_samples = 0
        pieces: list[np.ndarray] = []
        dummy_scale = np.ones(self.n_params)
        for chunk in chunks:
            d = np.ascontiguousarray(np.asarray(chunk, dtype=np.float64))
            if d.ndim != 2 or d.shape[1] != self.n_params:
                raise AllocatorError(
                    f"MonteCarloKernel {self.name!r} deltas: found a chunk of shape {d.shape}; "
                    f"allowed: (N, {self.n_params})"
                )
            m = d.shape[0]
            v = np.empty(m) if return_values else None
            if self.compiled:
                # Chunk-sized parts handed out dynamically balance threads that the
                # machine's other work slows unevenly.
                parts = [(a, min(m, a + self.chunk_size)) for a in range(0, m, self.chunk_size)] or [(0, 0)]

                def run(part: tuple[int, int], d: np.ndarray = d, v: np.ndarray | None = v) -> int:
                    a, b = part
                    return self._count_c(
                        _MODE_RAW, d[a:b], dummy_scale, 0, a, b, r2, None if v is None else v[a:b]
                    )

                if len(parts) == 1 or self.threads == 1:
                    total += sum(run(part) for part in parts)
                else:
                    total += sum(thread_pool(self.threads).map(run, parts))
            elif m:
                total += self._count_vm(d, r2, v)
            n_samples += m
            if v is not None:
                pieces.append(v)
        values = (np.concatenate(pieces) if pieces else np.empty(0)) if return_values else None
        return MonteCarloResult(n_samples=n_samples, n_within=total, radius=r, values=values)


def monte_carlo_count(
    fun: casadi.Function,
    scale: np.ndarray | Iterable[float],
    *,
    radius: float,
    n_samples: int,
    seed: int | np.random.SeedSequence,
    distribution: Distribution = "normal",
    generator: StreamName = "splitmix-ziggurat",
    threads: int | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    return_values: bool = False,
) -> MonteCarloResult:
    """One-call form of :meth:`MonteCarloKernel.sample`.

    Parameters
    ----------
    fun
        ``f(δ) -> e``.
    scale, radius, n_samples, seed, distribution, generator, return_values
        As in :meth:`MonteCarloKernel.sample`.
    threads, cache_dir
        As in :class:`MonteCarloKernel`.

    Returns
    -------
    MonteCarloResult
    """
    kernel = MonteCarloKernel(fun, threads=threads, cache_dir=cache_dir)
    return kernel.sample(
        scale,
        radius=radius,
        n_samples=n_samples,
        seed=seed,
        distribution=distribution,
        generator=generator,
        return_values=return_values,
    )


def sobol_chunks(
    scale: np.ndarray | Iterable[float],
    n_samples: int,
    *,
    seed: int | np.random.SeedSequence,
    distribution: Distribution = "normal",
    chunk_size: int = DEFAULT_CHUNK,
) -> Iterator[np.ndarray]:
    """δ chunks from a scrambled Sobol sequence (quasi-Monte Carlo).

    Each point ``u ∈ [0, 1)ⁿ`` of :class:`scipy.stats.qmc.Sobol` (scrambled, 30
    bits, seeded from ``seed``) is moved to the centre of its 2⁻³⁰ cell, which
    keeps the net's stratification and keeps ``u`` away from 0, then mapped to
    ``δ_k = scale_k · Φ⁻¹(u_k)`` (normal, :func:`scipy.special.ndtri`) or
    ``δ_k = scale_k · (2u_k − 1)`` (uniform).

    Parameters
    ----------
    scale
        σ or half-width per parameter, shape ``(n,)``.
    n_samples
        Total number of points; a power of two keeps Sobol's balance.
    seed
        User seed.
    distribution
        ``"normal"`` or ``"uniform"``.
    chunk_size
        Points per chunk (a power of two is best).

    Yields
    ------
    numpy.ndarray, shape (m, n)
        Consecutive chunks, m ≤ chunk_size, totalling ``n_samples`` rows.
    """
    from scipy.special import ndtri
    from scipy.stats import qmc

    s = np.asarray(scale, dtype=np.float64)
    if s.ndim != 1 or s.size == 0 or not np.all(np.isfinite(s)) or np.any(s < 0):
        raise AllocatorError(f"sobol scale: found shape {s.shape}; allowed: (n,) finite values >= 0, n >= 1")
    mode = _check_distribution(distribution)
    n_samples = _check_count("n_samples", n_samples, 0)
    chunk_size = _check_count("chunk_size", chunk_size, 1)
    if n_samples > 1 << SOBOL_BITS:
        raise AllocatorError(f"sobol n_samples: found {n_samples}; allowed: at most 2**{SOBOL_BITS}")
    generator = np.random.Generator(np.random.PCG64(_seed_sequence(seed)))
    try:
        engine = qmc.Sobol(s.size, scramble=True, bits=SOBOL_BITS, rng=generator)
    except TypeError:  # scipy < 1.15 names the argument seed
        engine = qmc.Sobol(s.size, scramble=True, bits=SOBOL_BITS, seed=generator)
    half_cell = 2.0 ** -(SOBOL_BITS + 1)
    done = 0
    while done < n_samples:
        m = min(chunk_size, n_samples - done)
        with warnings.catch_warnings():
            # Partial totals are not powers of two; the caller chose n_samples.
            warnings.filterwarnings("ignore", message=".*balance properties of Sobol.*")
            u = engine.random(m) + half_cell
        yield s * ndtri(u) if mode == _MODE_NORMAL else s * (2.0 * u - 1.0)
        done += m
