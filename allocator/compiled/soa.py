"""Structure-of-arrays C for the Monte Carlo kernel: several samples per vector instruction.

CasADi's own code generator writes one sample at a time as scalar C, and the
compiler cannot vectorise across calls. Here the instruction list of an SX
Function (``Function.instruction_id`` and friends, the program CasADi's virtual
machine runs) is written out again with every work register a GNU C vector of
:data:`LANES` doubles (``__attribute__((vector_size))``, understood by gcc and
clang), so one ``+`` or ``*`` of the chain processes :data:`LANES` samples. The
compiler maps the vectors onto SSE2, AVX2 or AVX-512 registers, whatever the
flags allow.

Every operation is the one the CasADi VM performs (``OP_SQ`` is ``x*x``,
``OP_TWICE`` ``2*x``, …), in the same order, compiled with
``-ffp-contract=off``, so each lane is bit-identical to the VM, except for one
deliberate change:

**Small-angle sin/cos.** ``sin`` and ``cos`` of ``|x| ≤`` :data:`SMALL_ANGLE`
(2·10⁻³ rad) are evaluated by their Taylor polynomials up to ``x⁷`` and ``x⁶``
(Horner form, ``x + x·x²·(−1/6 + x²·(1/120 − x²/5040))`` and
``1 + x²·(−1/2 + x²·(1/24 − x²/720))``). The truncation error is below
``x⁹/9! ≤ 1.5·10⁻³⁰`` (sin, relative ``x⁸/9! ≤ 7.1·10⁻²⁸``) and ``x⁸/8! ≤ 6.4·10⁻²⁷``
(cos), and the correction term is at most 6.7·10⁻⁷ (sin) or 2·10⁻⁶ (cos) of the
leading term, so its rounding error is that fraction of an ulp: the only
rounding that matters is the final addition (sin also copies the sign of x, so
that sin(−0) = −0). The result is therefore the correctly rounded value
except when the exact value lies within ~10⁻⁶ ulp of a rounding midpoint;
against glibc (itself correct to < 1 ulp, correctly rounded in practice)
the two differ by at most 1 ulp, and ``tests/test_compiled_soa.py`` bounds
how often they differ at all (on 10⁶ uniform arguments here: never). Arguments beyond the threshold (or NaN/inf)
take the exact libm ``sin``/``cos`` lane by lane. A Monte Carlo count can
then differ from the VM's only for a sample whose ``‖e‖²`` lies within a few
ulp of ``r²``.

The counter-based draws of :mod:`allocator.compiled.rng` are vectorised too,
in explicit lane vectors (the same loop left to the compiler's vectoriser ran
the draws at about a third of the speed): SplitMix64 words, the ziggurat's two
table look-ups (hardware gathers on AVX2 and AVX-512) and its first-word
acceptance for all lanes at once. Rejected slots (1.5 %) are only noted in the
vector pass, appended branch-free to a list (one AVX-512 compress, or a store
per lane), and are finished after it by the scalar routine, starting from the
first word already drawn, so the numbers are the same as the scalar stream.
Finishing them inside the vector pass, behind a branch per parameter (taken
for one parameter in nine with eight lanes, so poorly predicted), cost more
than all the other draws together.

:func:`lane_program` returns ``None`` for functions it cannot write (MX
functions that do not expand, operations outside :data:`UNARY` /
:data:`BINARY`); the caller then keeps the scalar driver.
"""

from __future__ import annotations

import casadi

LANES = (4, 8)
"""Samples per block: 8 (one AVX-512 register per work value) when the compiler
targets AVX-512, else 4 (one AVX2 register, or two SSE2 registers); chosen in the
C source by ``__AVX512F__``. Results do not depend on it."""

SMALL_ANGLE = 2e-3
"""Largest |x| (rad) for which sin/cos use the polynomial."""

UNARY: dict[int, str] = {
    casadi.OP_ASSIGN: "{0}",
    casadi.OP_NEG: "-{0}",
    casadi.OP_SQ: "{0} * {0}",
    casadi.OP_TWICE: "2.0 * {0}",
    casadi.OP_INV: "1.0 / {0}",
    casadi.OP_SIN: "alc_vsin({0})",
    casadi.OP_COS: "alc_vcos({0})",
    casadi.OP_SQRT: "alc_vmap(sqrt, {0})",
    casadi.OP_FABS: "alc_vmap(fabs, {0})",
    casadi.OP_EXP: "alc_vmap(exp, {0})",
    casadi.OP_LOG: "alc_vmap(log, {0})",
    casadi.OP_TAN: "alc_vmap(tan, {0})",
    casadi.OP_ATAN: "alc_vmap(atan, {0})",
    casadi.OP_ASIN: "alc_vmap(asin, {0})",
    casadi.OP_ACOS: "alc_vmap(acos, {0})",
    casadi.OP_TANH: "alc_vmap(tanh, {0})",
    casadi.OP_SINH: "alc_vmap(sinh, {0})",
    casadi.OP_COSH: "alc_vmap(cosh, {0})",
}
"""Unary operations written lane-wise, each exactly as the CasADi VM evaluates it."""

BINARY: dict[int, str] = {
    casadi.OP_ADD: "{0} + {1}",
    casadi.OP_SUB: "{0} - {1}",
    casadi.OP_MUL: "{0} * {1}",
    casadi.OP_DIV: "{0} / {1}",
    casadi.OP_POW: "alc_vmap2(pow, {0}, {1})",
    casadi.OP_ATAN2: "alc_vmap2(atan2, {0}, {1})",
}
"""Binary operations written lane-wise."""

_FLOPS = {casadi.OP_ADD, casadi.OP_SUB, casadi.OP_MUL, casadi.OP_DIV, casadi.OP_NEG, casadi.OP_SQ,
          casadi.OP_TWICE, casadi.OP_INV}


def _sx_function(fun: casadi.Function) -> casadi.Function | None:
    if fun.is_a("SXFunction"):
        return fun
    try:
        return fun.expand()
    except RuntimeError:
        return None


def lane_program(fun: casadi.Function) -> str | None:
    """C text of ``alc_lanes(const double* d, alc_v* e)`` for a dense ``f(δ) -> e``.

    ``d`` holds parameter ``k`` of lane ``l`` at ``d[k·LANES + l]``.

    Parameters
    ----------
    fun
        Dense-wrapped function with one vector input and one output.

    Returns
    -------
    str or None
        The function definition, or ``None`` when some operation has no lane form.
    """
    sx = _sx_function(fun)
    if sx is None:
        return None
    n_w = max(1, sx.sz_w())
    lines = [
        "static inline void alc_lanes(const double* restrict d, alc_v* restrict e) {",
        "  alc_v " + ", ".join(f"w{k}" for k in range(n_w)) + ";",
        f"  int k; for (k = 0; k < {sx.nnz_out(0)}; ++k) e[k] = alc_vzero();",
    ]
    for k in range(sx.n_instructions()):
        op = sx.instruction_id(k)
        ins = sx.instruction_input(k)
        outs = sx.instruction_output(k)
        if op == casadi.OP_CONST:
            lines.append(f"  w{outs[0]} = alc_vset({float(sx.instruction_constant(k)).hex()});")
        elif op == casadi.OP_INPUT:
            lines.append(f"  memcpy(&w{outs[0]}, d + {ins[1]} * ALC_L, sizeof(alc_v));")
        elif op == casadi.OP_OUTPUT:
            lines.append(f"  e[{outs[1]}] = w{ins[0]};")
        elif op in UNARY:
            lines.append(f"  w{outs[0]} = {UNARY[op].format(f'w{ins[0]}')};")
        elif op in BINARY:
            lines.append(f"  w{outs[0]} = {BINARY[op].format(f'w{ins[0]}', f'w{ins[1]}')};")
        else:
            return None
    lines.append("}")
    return "\n".join(lines) + "\n"


def operation_counts(fun: casadi.Function) -> dict[str, int]:
    """Arithmetic and transcendental operations per sample of ``f`` (for the fraction of peak).

    Parameters
    ----------
    fun
        The function the kernel evaluates.

    Returns
    -------
    dict
        ``flops`` (additions, subtractions, multiplications, divisions and
        negations of the chain, plus the ``2m − 1`` of ``‖e‖²``), ``sin``,
        ``cos``, ``other`` (remaining libm calls) and ``instructions``.
    """
    sx = _sx_function(fun)
    if sx is None:
        return {"flops": 0, "sin": 0, "cos": 0, "other": 0, "instructions": 0}
    ids = [sx.instruction_id(k) for k in range(sx.n_instructions())]
    moves = {casadi.OP_CONST, casadi.OP_INPUT, casadi.OP_OUTPUT, casadi.OP_ASSIGN}
    return {
        "flops": sum(op in _FLOPS for op in ids) + 2 * sx.nnz_out(0) - 1,
        "sin": ids.count(casadi.OP_SIN),
        "cos": ids.count(casadi.OP_COS),
        "other": sum(op not in _FLOPS and op not in moves and op not in (casadi.OP_SIN, casadi.OP_COS) for op in ids),
        "instructions": len(ids),
    }


def _slot_table(n_params: int, lanes: int) -> str:
    gamma, mask = 0x9E3779B97F4A7C15, (1 << 64) - 1
    values = [((j % lanes) * n_params + j // lanes) * gamma & mask for j in range(n_params * lanes)]
    body = ",\n  ".join(", ".join(f"0x{v:016X}ULL" for v in values[i : i + 4]) for i in range(0, len(values), 4))
    return f"static const uint64_t alc_slot_gamma[ALC_NP * ALC_L] = {{\n  {body}\n}};"


def _slot_tables(n_params: int) -> str:
    small, large = LANES
    return f"#if ALC_L == {large}\n{_slot_table(n_params, large)}\n#else\n{_slot_table(n_params, small)}\n#endif"


def prelude(n_params: int) -> str:
    """Vector types, lane helpers, small-angle sin/cos and lane draws (C text; needs ``<math.h>``).

    Parameters
    ----------
    n_params
        Entries of δ (the draws' slot table depends on it).
    """
    t = SMALL_ANGLE.hex()
    return f"""
#include <string.h>
#if defined(__AVX512F__)
#define ALC_L {LANES[1]}
#else
#define ALC_L {LANES[0]}
#endif
typedef double alc_v __attribute__((vector_size(8 * ALC_L)));
typedef int64_t alc_i __attribute__((vector_size(8 * ALC_L)));
typedef uint64_t alc_u __attribute__((vector_size(8 * ALC_L)));
#define ALC_LANE for (alc_l = 0; alc_l < ALC_L; ++alc_l)

static inline alc_v alc_vset(double x) {{ alc_v v; int alc_l; ALC_LANE v[alc_l] = x; return v; }}
static inline alc_v alc_vzero(void) {{ return alc_vset(0.0); }}
static inline alc_v alc_vmap(double (*fn)(double), alc_v x) {{
  int alc_l; ALC_LANE x[alc_l] = fn(x[alc_l]); return x;
}}
static inline alc_v alc_vmap2(double (*fn)(double, double), alc_v x, alc_v y) {{
  int alc_l; ALC_LANE x[alc_l] = fn(x[alc_l], y[alc_l]); return x;
}}
static inline int alc_vany(alc_i m) {{
  int64_t a = 0; int alc_l; ALC_LANE a |= m[alc_l]; return a != 0;
}}
static inline alc_v alc_vabs(alc_v x) {{
  return (alc_v)((alc_u)x & 0x7FFFFFFFFFFFFFFFULL);
}}

/* Small-angle sin/cos: Taylor polynomials to x^7 / x^6 for |x| <= {SMALL_ANGLE}, exact libm
   beyond (and for NaN/inf, which fail the comparison the right way: !(|x| <= t)).
   See allocator/compiled/soa.py for the error bound. */
static inline alc_v alc_vsin(alc_v x) {{
  alc_v x2 = x * x;
  alc_v y = x + x * x2 * (-0x1.5555555555555p-3 + x2 * (0x1.1111111111111p-7 - x2 * 0x1.a01a01a01a01ap-13));
  /* sin keeps the sign of x, also of -0.0 (where the sum above gives +0.0). */
  y = (alc_v)(((alc_u)y & 0x7FFFFFFFFFFFFFFFULL) | ((alc_u)x & 0x8000000000000000ULL));
  alc_i big = (alc_vabs(x) > {t}) | (x != x);
  if (alc_vany(big)) {{ int alc_l; ALC_LANE if (big[alc_l]) y[alc_l] = sin(x[alc_l]); }}
  return y;
}}
static inline alc_v alc_vcos(alc_v x) {{
  alc_v x2 = x * x;
  alc_v y = 1.0 + x2 * (-0.5 + x2 * (0x1.5555555555555p-5 - x2 * 0x1.6c16c16c16c17p-10));
  alc_i big = (alc_vabs(x) > {t}) | (x != x);
  if (alc_vany(big)) {{ int alc_l; ALC_LANE if (big[alc_l]) y[alc_l] = cos(x[alc_l]); }}
  return y;
}}

/* The counter-based stream of rng.py for the ALC_NP x ALC_L slots of one block (entry
   j = k * ALC_L + l is parameter k of lane l), written in explicit lane vectors: left to
   the auto-vectoriser the same loop ran at a third of this speed. The ziggurat's two
   table look-ups are hardware gathers where the target has them (AVX2, AVX-512);
   rejected slots (1.5 %) are finished by the scalar routine, so every number equals
   alc_rng_normal's / alc_rng_uniform's. */
#if defined(__AVX512F__) || defined(__AVX2__)
#include <immintrin.h>
#endif
{_slot_tables(n_params)}
static inline alc_u alc_vmix(alc_u z) {{
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}}
static inline void alc_zig_lookup(alc_u idx, alc_v* restrict w, alc_u* restrict k) {{
#if ALC_L == 8 && defined(__AVX512F__)
  *w = (alc_v)_mm512_i64gather_pd((__m512i)idx, alc_zig_wi, 8);
  *k = (alc_u)_mm512_i64gather_epi64((__m512i)idx, (const void*)alc_zig_ki, 8);
#elif ALC_L == 4 && defined(__AVX2__)
  *w = (alc_v)_mm256_i64gather_pd(alc_zig_wi, (__m256i)idx, 8);
  *k = (alc_u)_mm256_i64gather_epi64((const long long*)alc_zig_ki, (__m256i)idx, 8);
#else
  int alc_l;
  ALC_LANE {{ (*w)[alc_l] = alc_zig_wi[idx[alc_l]]; (*k)[alc_l] = alc_zig_ki[idx[alc_l]]; }}
#endif
}}
/* Append the entries j0 + l of the lanes l where m is set to list[n...]; return the new n.
   Branch-free: with AVX-512 one compress, otherwise every lane's index is written and
   the count advanced by its flag (list needs ALC_L spare entries). */
static inline int alc_note_lanes(alc_i m, int j0, int* restrict list, int n) {{
#if ALC_L == 8 && defined(__AVX512F__) && defined(__AVX512VL__)
  __mmask8 bits = _mm512_test_epi64_mask((__m512i)m, (__m512i)m);
  __m256i idx = _mm256_add_epi32(_mm256_set1_epi32(j0), _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7));
  _mm256_storeu_si256((__m256i*)(list + n), _mm256_maskz_compress_epi32(bits, idx));
  return n + __builtin_popcount((unsigned)bits);
#else
  int alc_l;
  ALC_LANE {{ list[n] = j0 + alc_l; n += (int)(m[alc_l] & 1); }}
  return n;
#endif
}}
static inline void alc_draws(int mode, uint64_t key, uint64_t base, const double* restrict scale,
                             double* restrict out) {{
  /* key + (base + l·n + k)·γ = (key + base·γ) + (l·n + k)·γ: one table add per word. */
  uint64_t zbase = key + base * 0x9E3779B97F4A7C15ULL;
  int list[ALC_NP * ALC_L + ALC_L];
  uint64_t words[ALC_NP * ALC_L] __attribute__((aligned(64)));
  int k, n = 0;
  for (k = 0; k < ALC_NP; ++k) {{
    alc_u z, idx, m, ki;
    alc_v x, wi;
    memcpy(&z, alc_slot_gamma + k * ALC_L, sizeof z);
    z = alc_vmix(z + zbase);
    if (mode == 0) {{
      idx = z & 0xFF;
      m = z >> 12;
      alc_zig_lookup(idx, &wi, &ki);
      /* m < 2^52: OR-ed into the mantissa of 2^52, minus 2^52, it is (double)m exactly;
         the sign by flipping the sign bit, as the scalar fast path does. */
      x = ((alc_v)(m | 0x4330000000000000ULL) - 0x1p52) * wi;
      x = (alc_v)((alc_u)x ^ ((z & 0x100) << 55));
      x = scale[k] * x;
      memcpy(out + k * ALC_L, &x, sizeof x);
      /* Rejected lanes are only noted here (a branch would be taken for one parameter in
         nine with eight lanes, too often to predict), and finished after the loop. */
      n = alc_note_lanes((alc_i)(m >= ki), k * ALC_L, list, n);
      memcpy(words + k * ALC_L, &z, sizeof z);
    }} else {{
      /* (double)v for v < 2^53, exactly, as (v >> 32) * 2^32 + (v & (2^32 - 1)). */
      alc_u v = z >> 11;
      alc_v hi = (alc_v)((v >> 32) | 0x4530000000000000ULL) - 0x1p84;
      alc_v lo = (alc_v)((v & 0xFFFFFFFFULL) | 0x4330000000000000ULL) - 0x1p52;
      x = scale[k] * (2.0 * ((hi + lo) * ALC_TWO_M53) - 1.0);
      memcpy(out + k * ALC_L, &x, sizeof x);
    }}
  }}
  for (k = 0; k < n; ++k) {{
    int j = list[k];
    uint64_t p = (uint64_t)(j / ALC_L), l = (uint64_t)(j % ALC_L);
    out[j] = scale[p] * alc_rng_normal_rest(key, base + l * ALC_NP + p, words[j]);
  }}
}}
"""


def driver() -> str:
    """C text of ``alc_mc`` and ``alc_draw`` over lane blocks (same contract as the scalar driver)."""
    return """
ALC_EXPORT long long alc_mc(int mode, const double* src, const double* scale, uint64_t key,
                            long long first, long long last, double r2, double* ev) {
  long long b, count = 0;
  int k, alc_l;
  double d[ALC_NP * ALC_L] __attribute__((aligned(64)));
  alc_v e[ALC_NE];
  for (b = first; b < last; b += ALC_L) {
    int nl = (last - b < ALC_L) ? (int)(last - b) : ALC_L;
    alc_v s;
    if (mode <= 1) {
      alc_draws(mode, key, (uint64_t)b * ALC_NP, scale, d);
    } else {
      const double* rows = src + (b - first) * ALC_NP;
      for (k = 0; k < ALC_NP; ++k) {
        /* Lanes past the end of the chunk get zeros; they are not counted. */
        ALC_LANE {
          double v = alc_l < nl ? rows[alc_l * ALC_NP + k] : 0.0;
          d[k * ALC_L + alc_l] = mode == 2 ? v : (mode == 3 ? scale[k] * v : scale[k] * (2.0 * v - 1.0));
        }
      }
    }
    alc_lanes(d, e);
    s = e[0] * e[0];
    for (k = 1; k < ALC_NE; ++k) s = s + e[k] * e[k];
    for (alc_l = 0; alc_l < nl; ++alc_l) count += (s[alc_l] <= r2);
    if (ev) for (alc_l = 0; alc_l < nl; ++alc_l) ev[b - first + alc_l] = sqrt(s[alc_l]);
  }
  return count;
}

/* The lane sin/cos of the kernel on n values (for tests against libm), and the lane width. */
ALC_EXPORT int alc_sincos(const double* x, long long n, double* s, double* c) {
  long long b;
  int alc_l;
  for (b = 0; b < n; b += ALC_L) {
    int nl = (n - b < ALC_L) ? (int)(n - b) : ALC_L;
    alc_v v = alc_vzero(), vs, vc;
    for (alc_l = 0; alc_l < nl; ++alc_l) v[alc_l] = x[b + alc_l];
    vs = alc_vsin(v);
    vc = alc_vcos(v);
    for (alc_l = 0; alc_l < nl; ++alc_l) { s[b + alc_l] = vs[alc_l]; c[b + alc_l] = vc[alc_l]; }
  }
  return 0;
}
ALC_EXPORT int alc_lane_width(void) { return ALC_L; }

/* The draws alc_mc uses in modes 0 and 1, for samples first..last-1, as rows of out. */
ALC_EXPORT int alc_draw(int mode, const double* scale, uint64_t key,
                        long long first, long long last, double* out) {
  long long i;
  int k;
  for (i = first; i < last; ++i) {
    uint64_t slot = (uint64_t)i * ALC_NP;
    double* row = out + (i - first) * ALC_NP;
    if (mode == 0) for (k = 0; k < ALC_NP; ++k) row[k] = scale[k] * alc_rng_normal(key, slot + (uint64_t)k);
    else for (k = 0; k < ALC_NP; ++k) row[k] = scale[k] * alc_rng_uniform(key, slot + (uint64_t)k);
  }
  return 0;
}
"""
