"""C code generation, compilation, caching and loading of CasADi Functions.

A :class:`casadi.Function` is rebuilt with dense inputs and outputs under the C
name :data:`C_NAME`, turned into C by :class:`casadi.CodeGenerator`, and extended
by drivers that loop over items in C:

``int alc_batch(const double** in, const long long* in_stride, double** out,
long long first, long long last)``
    Item ``i`` reads input ``j`` at ``in[j] + i·in_stride[j]`` (``in_stride[j]``
    is the input's number of entries, or 0 to broadcast one value to every
    item) and writes output ``k`` at ``out[k] + i·nnz_k``. In numpy terms:
    items are rows of C-contiguous ``(N, nnz)`` arrays and every row is the
    column-major flattening of that item's matrix (CasADi's own order).
    Returns 0, or ``1 + i`` for the first item whose evaluation failed, or −1
    when no work memory could be allocated.

``long long alc_mc(...)`` and ``int alc_draw(...)``
    The Monte Carlo kernel (only for one vector input and one output, see
    :mod:`allocator.compiled.mc_kernel`). For SX functions (or MX ones that
    expand) it is written from the instruction list over lane blocks of samples
    (:mod:`allocator.compiled.soa`); otherwise it calls CasADi's C once per sample.

The shared library is compiled with ``-O3 -fPIC -shared -fvisibility=hidden
-ffp-contract=off -fno-math-errno`` (no ``-ffast-math``: the results match the
CasADi virtual machine to rounding, and ``-fno-math-errno`` changes no value;
hidden visibility lets the CasADi entry point be inlined into the drivers,
which alone are exported), plus the ``-march`` level this CPU supports
(:func:`target_flags`; dropped again if the compiler refuses it), and cached in
:func:`cache_directory` under a name keyed by the SHA-256 of the source, the
compiler command, its version and the flags. It is written to a temporary
file and moved into place with :func:`os.replace`, so a concurrent process sees
either no library or a whole one.

Without a working compiler :func:`load_library` returns ``None`` and the
callers use the CasADi virtual machine; :func:`warn_fallback` then warns once
per process, naming the reason and the fix.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import sys
import sysconfig
import tempfile
import threading
import warnings
from dataclasses import dataclass
from pathlib import Path

import casadi

from allocator.compiled import rng, soa
from allocator.errors import AllocatorError

C_NAME = "alc_f"
"""C name of the generated function; every exported symbol starts with ``alc_``."""

CFLAGS: tuple[str, ...] = (
    "-O3",
    "-fPIC",
    "-shared",
    "-fvisibility=hidden",
    "-ffp-contract=off",
    "-fno-math-errno",
)
"""Compiler flags. ``-ffp-contract=off`` keeps a·b+c from fusing, as the VM does not."""

LDLIBS: tuple[str, ...] = ("-lm",)

MARCH_LEVELS = ("x86-64-v2", "x86-64-v3", "x86-64-v4", "native")
"""Values ``$ALLOCATOR_MARCH`` may take besides ``none``."""

_CPU_V2 = frozenset({"cx16", "lahf_lm", "popcnt", "pni", "sse4_1", "sse4_2", "ssse3"})
_CPU_V3 = _CPU_V2 | {"avx", "avx2", "bmi1", "bmi2", "f16c", "fma", "abm", "movbe", "xsave"}
_CPU_V4 = _CPU_V3 | {"avx512f", "avx512bw", "avx512cd", "avx512dq", "avx512vl"}

COMPILE_TIMEOUT_S = 600.0


class CompilerFallbackWarning(RuntimeWarning):
    """Compiled evaluation is unavailable; the slower CasADi virtual machine is used."""


@dataclass(frozen=True)
class CompiledLibrary:
    """A loaded shared library generated from one CasADi Function.

    Attributes
    ----------
    path
        The cached ``.so`` file.
    handle
        The :class:`ctypes.CDLL` it was loaded as.
    n_in, n_out
        Number of inputs and outputs of the function.
    nnz_in, nnz_out
        Entries per item of every (dense) input and output.
    has_mc
        Whether the Monte Carlo symbols ``alc_mc`` and ``alc_draw`` exist.
    lanes
        Samples per vector block of ``alc_mc`` (see :mod:`allocator.compiled.soa`),
        or 0 for the scalar driver (one sample at a time through CasADi's C).
    march
        The ``-march`` flag the library was built with (empty: the compiler's default).
    """

    path: Path
    handle: ctypes.CDLL
    n_in: int
    n_out: int
    nnz_in: tuple[int, ...]
    nnz_out: tuple[int, ...]
    has_mc: bool
    lanes: int = 0
    march: str = ""


_compile_count = 0
_fallback_warned = False
_lock = threading.Lock()
_loaded: dict[Path, ctypes.CDLL] = {}
_failed: dict[Path, str] = {}  # a broken compiler is not retried for the same source in this process
_compiler_ids: dict[tuple[str, ...], str] = {}
_built_march: dict[Path, str] = {}  # libraries whose compiler refused the -march flag


def compile_count() -> int:
    """Number of compiler runs in this process (cache hits do not count).

    Returns
    -------
    int
        Count of successful and failed invocations of the C compiler.
    """
    return _compile_count


def cache_directory(cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """Directory holding compiled libraries.

    Parameters
    ----------
    cache_dir
        Explicit directory; wins over everything else.

    Returns
    -------
    pathlib.Path
        ``cache_dir``, else ``$ALLOCATOR_CACHE_DIR``, else
        ``$XDG_CACHE_HOME/allocator``, else ``~/.cache/allocator``.
    """
    if cache_dir is not None:
        return Path(cache_dir)
    env = os.environ.get("ALLOCATOR_CACHE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        return Path(xdg) / "allocator"
    return Path.home() / ".cache" / "allocator"


def find_compiler() -> tuple[list[str] | None, str]:
    """Locate the C compiler.

    ``$CC`` is obeyed strictly when set (a missing program means no compiler);
    otherwise the compiler Python was built with, then ``cc``, ``gcc``, ``clang``.

    Returns
    -------
    command : list of str or None
        The compiler command split into words, or ``None``.
    reason : str
        Why none was found (empty when one was).
    """
    env = os.environ.get("CC")
    if env is not None:
        words = shlex.split(env)
        if not words or shutil.which(words[0]) is None:
            return None, f"no C compiler: CC={env!r} is not an executable program on PATH"
        return words, ""
    candidates: list[list[str]] = []
    configured = sysconfig.get_config_var("CC")
    if configured:
        candidates.append(shlex.split(configured))
    candidates += [["cc"], ["gcc"], ["clang"]]
    for words in candidates:
        if words and shutil.which(words[0]) is not None:
            return words, ""
    return None, "no C compiler: CC is unset and none of cc, gcc, clang is on PATH"


def _cpu_flags() -> frozenset[str]:
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace").splitlines():
            if line.startswith("flags"):
                return frozenset(line.split(":", 1)[1].split())
    except OSError:
        pass
    return frozenset()


def target_flags() -> tuple[str, ...]:
    """Instruction-set flag for this CPU: ``-march=x86-64-v4`` (AVX-512), ``-v3`` (AVX2, FMA), ``-v2``, or none.

    Detected at run time from ``/proc/cpuinfo`` (x86-64 Linux), so a library is
    never built for instructions the machine lacks; the flag is part of the cache
    key, so a cache shared between machines keeps one library per level.
    ``$ALLOCATOR_MARCH`` overrides: ``none`` or one of :data:`MARCH_LEVELS`.
    Results do not depend on the level (``-ffp-contract=off`` keeps FMA
    hardware from fusing products and sums).

    Returns
    -------
    tuple of str
        Zero or one compiler flag.
    """
    env = os.environ.get("ALLOCATOR_MARCH")
    if env is not None:
        if env in ("", "none"):
            return ()
        if env not in MARCH_LEVELS:
            raise AllocatorError(
                f"ALLOCATOR_MARCH: found {env!r}; allowed: 'none' or one of {', '.join(MARCH_LEVELS)}"
            )
        return (f"-march={env}",)
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return ()
    flags = _cpu_flags()
    if _CPU_V4 <= flags:
        return ("-march=x86-64-v4",)
    if _CPU_V3 <= flags:
        return ("-march=x86-64-v3",)
    if _CPU_V2 <= flags:
        return ("-march=x86-64-v2",)
    return ()


def _compiler_id(command: list[str]) -> str:
    key = tuple(command)
    if key not in _compiler_ids:
        try:
            done = subprocess.run(
                [*command, "--version"], capture_output=True, text=True, timeout=60, check=False
            )
            first = (done.stdout or done.stderr).strip().splitlines()
            version = first[0] if first else ""
        except (OSError, subprocess.SubprocessError):
            version = ""
        _compiler_ids[key] = f"{shutil.which(command[0])}|{version}"
    return _compiler_ids[key]


def dense_wrapper(fun: casadi.Function) -> casadi.Function:
    """Rebuild ``fun`` as :data:`C_NAME` with dense inputs and outputs.

    Sparse inputs take their structural entries from the dense argument (CasADi
    projects); sparse outputs are densified with explicit zeros. SX functions
    are re-expanded in SX, so the generated code stays one flat function.

    Parameters
    ----------
    fun
        Any CasADi Function.

    Returns
    -------
    casadi.Function
        Function with the same inputs and outputs, all dense.
    """
    if not isinstance(fun, casadi.Function):
        raise AllocatorError(f"compiled evaluation: found {type(fun).__name__}; allowed: a casadi.Function")
    sym = casadi.SX if fun.is_a("SXFunction") else casadi.MX
    inputs = [sym.sym(fun.name_in(i), fun.size1_in(i), fun.size2_in(i)) for i in range(fun.n_in())]
    outputs = [casadi.densify(o) for o in fun.call(inputs)]
    return casadi.Function(C_NAME, inputs, outputs, list(fun.name_in()), list(fun.name_out()))


_WORK_STACK_LIMIT = 1 << 15
"""Work arrays up to this many entries live on the stack (known sizes let the
compiler fold CasADi's null-pointer checks on inputs); larger ones are malloc'd."""


def _work_code(wrapped: casadi.Function) -> str:
    """C declarations of arg, res, iw, w and the text that frees them."""
    sz_arg = max(1, wrapped.sz_arg(), wrapped.n_in())
    sz_res = max(1, wrapped.sz_res(), wrapped.n_out())
    sz_iw = wrapped.sz_iw() + 1
    sz_w = wrapped.sz_w() + 1
    head = f"""  const casadi_real* arg[{sz_arg}];
  casadi_real* res[{sz_res}];
"""
    if sz_iw + sz_w <= _WORK_STACK_LIMIT:
        return head + f"""  casadi_int iw[{sz_iw}];
  casadi_real w[{sz_w}];
#define ALC_WORK_ALLOC()
#define ALC_WORK_FREE()
"""
    return head + f"""  casadi_int* iw;
  casadi_real* w;
#define ALC_WORK_ALLOC() \\
  iw = (casadi_int*)malloc(sizeof(casadi_int) * {sz_iw}); \\
  w = (casadi_real*)malloc(sizeof(casadi_real) * {sz_w}); \\
  if (!iw || !w) {{ free(iw); free(w); return -1; }}
#define ALC_WORK_FREE() free(iw); free(w);
"""


_PRELUDE = """
#include <stdlib.h>
#include <stdint.h>
/* Built with -fvisibility=hidden so that calls to the CasADi entry point can be
   inlined; only the drivers are exported. */
#if defined(__GNUC__) || defined(__clang__)
#define ALC_EXPORT __attribute__((visibility("default")))
#else
#define ALC_EXPORT
#endif
"""


def _batch_driver(wrapped: casadi.Function) -> str:
    return f"""
/* Batch driver: items along the leading axis of C-contiguous numpy arrays. */
ALC_EXPORT int alc_batch(const double** in, const long long* in_stride, double** out,
                         long long first, long long last) {{
{_work_code(wrapped)}
  long long i;
  int j, mem, flag = 0;
  ALC_WORK_ALLOC()
  mem = {C_NAME}_checkout();
  for (i = first; i < last; ++i) {{
    for (j = 0; j < {wrapped.n_in()}; ++j) arg[j] = in[j] + i * in_stride[j];
    for (j = 0; j < {wrapped.n_out()}; ++j) res[j] = out[j] + i * alc_nnz_out[j];
    if ({C_NAME}(arg, res, iw, w, mem)) {{ flag = (int)(1 + i); break; }}
  }}
  {C_NAME}_release(mem);
  ALC_WORK_FREE()
  return flag;
}}
#undef ALC_WORK_ALLOC
#undef ALC_WORK_FREE
"""


def _mc_driver(wrapped: casadi.Function) -> str:
    n_params, n_err = wrapped.nnz_in(0), wrapped.nnz_out(0)
    lanes = soa.lane_program(wrapped)
    if lanes is not None:
        return "".join([
            "\n/* Monte Carlo driver over blocks of ALC_L samples (see allocator/compiled/soa.py). */\n",
            f"#include <math.h>\n#define ALC_NP {n_params}\n#define ALC_NE {n_err}\n",
            rng.c_source(), soa.prelude(n_params), lanes, soa.driver(),
        ])
    return f"""
/* Monte Carlo driver: one sample per iteration, draws fused in, nothing buffered.
   mode 0: delta = scale * normal(slot)      mode 1: delta = scale * (2u - 1)
   mode 2: delta = src row (raw)             mode 3: delta = scale * src row
   mode 4: delta = scale * (2 * src row - 1)
   Sample i (global index) uses slots i*n .. i*n+n-1 of the stream of `key`.
   src, when used, points at the row of sample `first`. Returns the count of
   |e|^2 <= r2, -1 when out of memory, or -2 - k when sample first + k failed. */
#define ALC_NP {n_params}
#define ALC_NE {n_err}
{rng.c_source()}
ALC_EXPORT long long alc_mc(int mode, const double* src, const double* scale, uint64_t key,
                            long long first, long long last, double r2, double* ev) {{
{_work_code(wrapped)}
  long long i, count = 0;
  int k, mem;
  double d[ALC_NP], e[ALC_NE];
  ALC_WORK_ALLOC()
  mem = {C_NAME}_checkout();
  arg[0] = d;
  res[0] = e;
  for (i = first; i < last; ++i) {{
    const double* row = src ? src + (i - first) * ALC_NP : 0;
    uint64_t slot = (uint64_t)i * ALC_NP;
    double s = 0.0;
    switch (mode) {{
      case 0: for (k = 0; k < ALC_NP; ++k) d[k] = scale[k] * alc_rng_normal(key, slot + (uint64_t)k); break;
      case 1: for (k = 0; k < ALC_NP; ++k) d[k] = scale[k] * alc_rng_uniform(key, slot + (uint64_t)k); break;
      case 2: for (k = 0; k < ALC_NP; ++k) d[k] = row[k]; break;
      case 3: for (k = 0; k < ALC_NP; ++k) d[k] = scale[k] * row[k]; break;
      default: for (k = 0; k < ALC_NP; ++k) d[k] = scale[k] * (2.0 * row[k] - 1.0); break;
    }}
    if ({C_NAME}(arg, res, iw, w, mem)) {{ count = -2 - (i - first); break; }}
    for (k = 0; k < ALC_NE; ++k) s += e[k] * e[k];
    count += (s <= r2);
    if (ev) ev[i - first] = sqrt(s);
  }}
  {C_NAME}_release(mem);
  ALC_WORK_FREE()
  return count;
}}
#undef ALC_WORK_ALLOC
#undef ALC_WORK_FREE

/* The draws alc_mc uses in modes 0 and 1, for samples first..last-1, as rows of out. */
ALC_EXPORT int alc_draw(int mode, const double* scale, uint64_t key,
                        long long first, long long last, double* out) {{
  long long i;
  int k;
  for (i = first; i < last; ++i) {{
    uint64_t slot = (uint64_t)i * ALC_NP;
    double* row = out + (i - first) * ALC_NP;
    if (mode == 0) for (k = 0; k < ALC_NP; ++k) row[k] = scale[k] * alc_rng_normal(key, slot + (uint64_t)k);
    else for (k = 0; k < ALC_NP; ++k) row[k] = scale[k] * alc_rng_uniform(key, slot + (uint64_t)k);
  }}
  return 0;
}}
"""


def supports_mc(fun: casadi.Function) -> bool:
    """Whether ``fun`` has the Monte Carlo shape: one vector input, one output.

    Parameters
    ----------
    fun
        The (dense-wrapped or original) function.

    Returns
    -------
    bool
        True for ``f(delta[n]) -> e[m]`` with ``n, m ≥ 1``.
    """
    return (
        fun.n_in() == 1
        and fun.n_out() == 1
        and fun.size2_in(0) == 1
        and fun.numel_in(0) >= 1
        and fun.numel_out(0) >= 1
    )


def generate_source(wrapped: casadi.Function) -> str:
    """C source of a dense-wrapped function plus its drivers.

    Parameters
    ----------
    wrapped
        Output of :func:`dense_wrapper`.

    Returns
    -------
    str
        A self-contained C translation unit.
    """
    generator = casadi.CodeGenerator(C_NAME, {"with_header": False, "verbose": False})
    generator.add(wrapped)
    nnz_out = ", ".join(str(wrapped.nnz_out(k)) for k in range(wrapped.n_out())) or "0"
    parts = [
        "/* Generated by allocator.compiled.codegen from a CasADi Function. */\n",
        generator.dump(),
        _PRELUDE,
        f"static const long long alc_nnz_out[] = {{{nnz_out}}};\n",
        _batch_driver(wrapped),
    ]
    if supports_mc(wrapped):
        parts.append(_mc_driver(wrapped))
    return "".join(parts)


def _bind(handle: ctypes.CDLL, has_mc: bool) -> None:
    vp, ll = ctypes.c_void_p, ctypes.c_longlong
    handle.alc_batch.restype = ctypes.c_int
    handle.alc_batch.argtypes = [vp, vp, vp, ll, ll]
    if has_mc:
        handle.alc_mc.restype = ll
        handle.alc_mc.argtypes = [ctypes.c_int, vp, vp, ctypes.c_uint64, ll, ll, ctypes.c_double, vp]
        handle.alc_draw.restype = ctypes.c_int
        handle.alc_draw.argtypes = [ctypes.c_int, vp, ctypes.c_uint64, ll, ll, vp]
        if hasattr(handle, "alc_lane_width"):
            handle.alc_lane_width.restype = ctypes.c_int
            handle.alc_lane_width.argtypes = []
            handle.alc_sincos.restype = ctypes.c_int
            handle.alc_sincos.argtypes = [vp, ll, vp, vp]


def _compile(command: list[str], source: str, target: Path, march: tuple[str, ...] = ()) -> str:
    """Compile ``source`` into ``target`` atomically; return an error text or ''.

    A compiler that rejects the ``march`` flags (too old for ``x86-64-v3``) is
    asked again without them.
    """
    error = _compile_once(command, source, target, march)
    if error and march:
        error = _compile_once(command, source, target, ())
        if not error:
            _built_march[target] = ""
    return error


def _compile_once(command: list[str], source: str, target: Path, march: tuple[str, ...]) -> str:
    global _compile_count
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, c_path = tempfile.mkstemp(prefix=target.stem + ".", suffix=".c", dir=target.parent)
    so_tmp = Path(c_path).with_suffix(".so.tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(source)
        _compile_count += 1
        try:
            done = subprocess.run(
                [*command, *CFLAGS, *march, c_path, "-o", str(so_tmp), *LDLIBS],
                capture_output=True,
                text=True,
                timeout=COMPILE_TIMEOUT_S,
                check=False,
            )
        except (OSError, subprocess.SubprocessError) as exc:
            return f"C compiler {shlex.join(command)!r} could not run: {exc}"
        if done.returncode != 0 or not so_tmp.exists():
            lines = [ln for ln in (done.stderr or done.stdout).splitlines() if ln.strip()]
            detail = lines[0] if lines else f"exit status {done.returncode}"
            return f"C compiler {shlex.join(command)!r} failed: {detail}"
        os.replace(so_tmp, target)
        os.replace(c_path, target.with_suffix(".c"))
        return ""
    finally:
        for leftover in (Path(c_path), so_tmp):
            try:
                leftover.unlink()
            except FileNotFoundError:
                pass


def load_library(
    fun: casadi.Function, *, cache_dir: str | os.PathLike[str] | None = None
) -> tuple[CompiledLibrary | None, casadi.Function, str]:
    """Generate, compile (or find in the cache) and load the library of ``fun``.

    Parameters
    ----------
    fun
        The function to compile.
    cache_dir
        Cache directory; see :func:`cache_directory`.

    Returns
    -------
    library : CompiledLibrary or None
        The loaded library, or ``None`` when compiled evaluation is unavailable.
    wrapped : casadi.Function
        The dense wrapper (the reference the library computes; the fallback
        evaluates it on the CasADi virtual machine).
    reason : str
        Why ``library`` is ``None`` (empty otherwise).
    """
    wrapped = dense_wrapper(fun)
    try:
        source = generate_source(wrapped)
    except RuntimeError as exc:
        return None, wrapped, f"CasADi cannot generate C for {fun.name()!r}: {str(exc).splitlines()[-1]}"
    command, reason = find_compiler()
    if command is None:
        return None, wrapped, reason
    march = target_flags()
    digest = hashlib.sha256(
        "\0".join([source, shlex.join(command), _compiler_id(command), *CFLAGS, *march, *LDLIBS, sys.platform]).encode()
    ).hexdigest()[:32]
    directory = cache_directory(cache_dir)
    target = directory / f"alc_{digest}.so"
    has_mc = supports_mc(wrapped)
    with _lock:
        handle = _loaded.get(target)
        if handle is None and target in _failed:
            return None, wrapped, _failed[target]
        if handle is None:
            if not target.exists():
                try:
                    error = _compile(command, source, target, march)
                except OSError as exc:
                    error = f"cannot write the compile cache {str(directory)!r}: {exc.strerror or exc}"
                if error:
                    _failed[target] = error
                    return None, wrapped, error
            try:
                handle = ctypes.CDLL(str(target))
                _bind(handle, has_mc)
            except (OSError, AttributeError) as exc:
                return None, wrapped, f"cannot load compiled library {str(target)!r}: {exc}"
            _loaded[target] = handle
    library = CompiledLibrary(
        path=target,
        handle=handle,
        n_in=wrapped.n_in(),
        n_out=wrapped.n_out(),
        nnz_in=tuple(wrapped.nnz_in(i) for i in range(wrapped.n_in())),
        nnz_out=tuple(wrapped.nnz_out(k) for k in range(wrapped.n_out())),
        has_mc=has_mc,
        lanes=int(handle.alc_lane_width()) if has_mc and hasattr(handle, "alc_lane_width") else 0,
        march=_built_march.get(target, " ".join(march)),
    )
    return library, wrapped, ""


def warn_fallback(reason: str, *, stacklevel: int = 3) -> None:
    """Warn, once per process, that the CasADi virtual machine replaces compiled code.

    Parameters
    ----------
    reason
        Why compiled evaluation is unavailable.
    stacklevel
        Passed to :func:`warnings.warn`.
    """
    global _fallback_warned
    if _fallback_warned:
        return
    _fallback_warned = True
    warnings.warn(
        f"allocator.compiled: using the CasADi virtual machine (10-100x slower) because {reason}; "
        "to fix, install a C compiler (e.g. `apt-get install gcc`) or set CC to one",
        CompilerFallbackWarning,
        stacklevel=stacklevel,
    )
