"""Counter-based random draws shared, bit for bit, by the C kernel and numpy.

The Monte Carlo kernel draws its error parameters inside C, because numpy's
``standard_normal`` (about 10 ns a number here) alone would hold a 24-parameter
chain below 5·10⁶ samples/s on two cores. The stream is defined so that a pure
numpy implementation (used when no C compiler exists, and by the tests) yields
exactly the same numbers:

* **Key.** ``key = SeedSequence(seed).generate_state(1, uint64)[0]``.
* **Raw 64-bit words.** Draw ``a`` (``a = 0, 1, 2, …``) of *slot* ``s`` is
  ``mix64(key + c · γ)`` with ``c = (a << 48) | s``, ``γ = 0x9E3779B97F4A7C15``
  and ``mix64`` the SplitMix64 finaliser (Stafford's variant 13); all arithmetic
  modulo 2⁶⁴. Every word is therefore one element of a single SplitMix64 Weyl
  sequence, and distinct (slot, attempt) pairs never share one while
  ``s < 2⁴⁸``.
* **Slots.** Parameter ``k`` of sample ``i`` of an ``n``-parameter draw is slot
  ``s = i · n + k``. A number depends only on (seed, i, k): not on the chunk
  size, the thread count or the order of evaluation.
* **Normal.** A 256-layer Marsaglia–Tsang ziggurat (the layout of numpy's
  ``random_standard_normal``): of a word ``w``, bits 0–7 pick the layer, bit 8
  is the sign and bits 12–63 (52 bits) the abscissa. About 98.5 % of slots finish on
  their first word; the wedge and tail tests consume further attempts of the
  same slot, with uniforms ``(w >> 11) · 2⁻⁵³`` (wedge) and
  ``((w >> 11) + 1) · 2⁻⁵³`` (tail, never 0 so its logarithm is finite).
* **Uniform.** ``u = (w >> 11) · 2⁻⁵³ ∈ [0, 1)`` from attempt 0, mapped to
  ``2u − 1 ∈ [−1, 1)``.

The ziggurat tables are computed here once, in double precision, and written
into the C source as hexadecimal floating literals, so both sides use the very
same constants; the rare rejection branches use ``math.exp``/``math.log``, which
call the same C library functions as the kernel.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from allocator.errors import AllocatorError

GAMMA = 0x9E3779B97F4A7C15
"""Weyl increment of SplitMix64 (odd, so ``c ↦ key + c·γ`` is a bijection)."""

SLOT_BITS = 48
"""Bits of the counter that hold the slot; the attempt number sits above them."""

MAX_SLOTS = 1 << SLOT_BITS

ZIGGURAT_R = 3.6541528853610088
"""Start of the tail of the 256-layer normal ziggurat."""

ZIGGURAT_V = 0.00492867323399
"""Area of each ziggurat layer, for the unnormalised density exp(−x²/2)."""

_MASK = (1 << 64) - 1
_M1 = float(1 << 52)
_TWO_M53 = 2.0**-53


def stream_key(seed: int | np.random.SeedSequence) -> int:
    """Return the 64-bit stream key of a user seed.

    Parameters
    ----------
    seed
        A non-negative integer, or a :class:`numpy.random.SeedSequence`.

    Returns
    -------
    int
        ``SeedSequence(seed).generate_state(1, uint64)[0]``.
    """
    if isinstance(seed, np.random.SeedSequence):
        sequence = seed
    else:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise AllocatorError(
                f"random seed: found {seed!r}; allowed: a non-negative integer or a numpy SeedSequence"
            )
        sequence = np.random.SeedSequence(int(seed))
    return int(sequence.generate_state(1, np.uint64)[0])


@lru_cache(maxsize=1)
def ziggurat_tables() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Return the ziggurat tables ``(ki, wi, fi)`` for 256 layers and 52-bit abscissae.

    Returns
    -------
    ki : numpy.ndarray of uint64, shape (256,)
        Acceptance thresholds: an abscissa ``m < ki[i]`` lies in the inner
        rectangle of layer ``i``.
    wi : numpy.ndarray of float64, shape (256,)
        ``x = m · wi[i]`` maps the 52-bit integer to the layer's width.
    fi : numpy.ndarray of float64, shape (256,)
        ``exp(−x_i²/2)`` at the layer's right edge.
    """
    ki = np.zeros(256, dtype=np.uint64)
    wi = np.zeros(256, dtype=np.float64)
    fi = np.zeros(256, dtype=np.float64)
    dn = ZIGGURAT_R
    tn = dn
    q = ZIGGURAT_V / math.exp(-0.5 * dn * dn)
    ki[0] = int((dn / q) * _M1)
    ki[1] = 0
    wi[0] = q / _M1
    wi[255] = dn / _M1
    fi[0] = 1.0
    fi[255] = math.exp(-0.5 * dn * dn)
    for i in range(254, 0, -1):
        dn = math.sqrt(-2.0 * math.log(ZIGGURAT_V / dn + math.exp(-0.5 * dn * dn)))
        ki[i + 1] = int((dn / tn) * _M1)
        tn = dn
        fi[i] = math.exp(-0.5 * dn * dn)
        wi[i] = dn / _M1
    for table in (ki, wi, fi):
        table.setflags(write=False)
    return ki, wi, fi


def _mix64(z: np.ndarray) -> np.ndarray:
    # uint64 arithmetic in numpy wraps modulo 2**64, as in C.
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


def _mix64_int(z: int) -> int:
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
    return z ^ (z >> 31)


def _word(key: int, slot: int, attempt: int) -> int:
    return _mix64_int((key + (((attempt << SLOT_BITS) | slot) * GAMMA)) & _MASK)


def _first_words(key: int, first_slot: int, count: int) -> np.ndarray:
    _check_slots(first_slot, count)
    slots = np.arange(first_slot, first_slot + count, dtype=np.uint64)
    return _mix64(np.uint64(key) + slots * np.uint64(GAMMA))


def _check_slots(first_slot: int, count: int) -> None:
    if first_slot < 0 or count < 0 or first_slot + count > MAX_SLOTS:
        raise AllocatorError(
            f"random stream slots [{first_slot}, {first_slot + count}): allowed: within [0, 2**{SLOT_BITS})"
        )


def _normal_slow(key: int, slot: int, ki: np.ndarray, wi: np.ndarray, fi: np.ndarray) -> float:
    """Finish one slot whose first word was rejected (mirrors the C code line by line)."""
    attempt = 0
    while True:
        w = _word(key, slot, attempt)
        attempt += 1
        idx = w & 0xFF
        negative = (w >> 8) & 1
        m = w >> 12
        x = float(m) * float(wi[idx])
        if m < int(ki[idx]):
            return -x if negative else x
        if idx == 0:
            while True:
                u1 = float((_word(key, slot, attempt) >> 11) + 1) * _TWO_M53
                u2 = float((_word(key, slot, attempt + 1) >> 11) + 1) * _TWO_M53
                attempt += 2
                xx = -math.log(u1) / ZIGGURAT_R
                yy = -math.log(u2)
                if yy + yy > xx * xx:
                    return -(ZIGGURAT_R + xx) if negative else ZIGGURAT_R + xx
        u = float(_word(key, slot, attempt) >> 11) * _TWO_M53
        attempt += 1
        if float(fi[idx]) + u * (float(fi[idx - 1]) - float(fi[idx])) < math.exp(-0.5 * x * x):
            return -x if negative else x


def standard_normals(key: int, first_slot: int, count: int) -> np.ndarray:
    """Standard normal numbers of slots ``first_slot … first_slot + count − 1`` (numpy path).

    Parameters
    ----------
    key
        Stream key from :func:`stream_key`.
    first_slot
        First slot (``sample_index · n_params + param_index``).
    count
        Number of consecutive slots.

    Returns
    -------
    numpy.ndarray of float64, shape (count,)
        Bit-identical to what the compiled kernel draws for the same slots.
    """
    ki, wi, fi = ziggurat_tables()
    words = _first_words(key, first_slot, count)
    idx = (words & np.uint64(0xFF)).astype(np.intp)
    negative = ((words >> np.uint64(8)) & np.uint64(1)).astype(bool)
    m = words >> np.uint64(12)
    x = m.astype(np.float64) * wi[idx]
    np.negative(x, out=x, where=negative)
    for j in np.flatnonzero(m >= ki[idx]):
        x[j] = _normal_slow(key, first_slot + int(j), ki, wi, fi)
    return x


def symmetric_uniforms(key: int, first_slot: int, count: int) -> np.ndarray:
    """Uniform numbers on [−1, 1) of the given slots (numpy path).

    Parameters
    ----------
    key
        Stream key from :func:`stream_key`.
    first_slot
        First slot.
    count
        Number of consecutive slots.

    Returns
    -------
    numpy.ndarray of float64, shape (count,)
        ``2u − 1`` with ``u = (w >> 11) · 2⁻⁵³``; bit-identical to the C kernel.
    """
    words = _first_words(key, first_slot, count)
    u = (words >> np.uint64(11)).astype(np.float64) * _TWO_M53
    return 2.0 * u - 1.0


def c_source() -> str:
    """C99 text of the same generator: tables and ``alc_rng_normal`` / ``alc_rng_uniform``.

    Returns
    -------
    str
        Source to paste into a translation unit that includes ``<math.h>`` and
        ``<stdint.h>``; every symbol is ``static``.
    """
    ki, wi, fi = ziggurat_tables()
    ki_text = ",\n  ".join(", ".join(f"{int(v)}ULL" for v in ki[i : i + 4]) for i in range(0, 256, 4))
    wi_text = ",\n  ".join(", ".join(float(v).hex() for v in wi[i : i + 4]) for i in range(0, 256, 4))
    fi_text = ",\n  ".join(", ".join(float(v).hex() for v in fi[i : i + 4]) for i in range(0, 256, 4))
    return f"""
/* Counter-based SplitMix64 words and a 256-layer ziggurat; see allocator/compiled/rng.py. */
static const uint64_t alc_zig_ki[256] = {{
  {ki_text}
}};
static const double alc_zig_wi[256] = {{
  {wi_text}
}};
static const double alc_zig_fi[256] = {{
  {fi_text}
}};
#define ALC_ZIG_R {ZIGGURAT_R.hex()}
#define ALC_TWO_M53 0x1p-53

static inline uint64_t alc_rng_word(uint64_t key, uint64_t slot, uint64_t attempt) {{
  uint64_t z = key + (((attempt << {SLOT_BITS}) | slot) * 0x{GAMMA:X}ULL);
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}}

/* Slot `slot` whose first word w (attempt 0) is already known; the rejection loop from there. */
static double alc_rng_normal_rest(uint64_t key, uint64_t slot, uint64_t w) {{
  uint64_t attempt = 1;
  for (;;) {{
    int idx = (int)(w & 0xFF);
    int negative = (int)((w >> 8) & 1);
    uint64_t m = w >> 12;
    double x = (double)m * alc_zig_wi[idx];
    if (m < alc_zig_ki[idx]) return negative ? -x : x;
    if (idx == 0) {{
      for (;;) {{
        double u1 = (double)((alc_rng_word(key, slot, attempt) >> 11) + 1) * ALC_TWO_M53;
        double u2 = (double)((alc_rng_word(key, slot, attempt + 1) >> 11) + 1) * ALC_TWO_M53;
        double xx, yy;
        attempt += 2;
        xx = -log(u1) / ALC_ZIG_R;
        yy = -log(u2);
        if (yy + yy > xx * xx) return negative ? -(ALC_ZIG_R + xx) : ALC_ZIG_R + xx;
      }}
    }} else {{
      double u = (double)(alc_rng_word(key, slot, attempt) >> 11) * ALC_TWO_M53;
      attempt++;
      if (alc_zig_fi[idx] + u * (alc_zig_fi[idx - 1] - alc_zig_fi[idx]) < exp(-0.5 * x * x))
        return negative ? -x : x;
    }}
    w = alc_rng_word(key, slot, attempt++);
  }}
}}

static double alc_rng_normal_slow(uint64_t key, uint64_t slot) {{
  return alc_rng_normal_rest(key, slot, alc_rng_word(key, slot, 0));
}}

static inline double alc_rng_normal(uint64_t key, uint64_t slot) {{
  uint64_t w = alc_rng_word(key, slot, 0);
  int idx = (int)(w & 0xFF);
  uint64_t m = w >> 12;
  if (m < alc_zig_ki[idx]) {{
    /* Sign by flipping the sign bit: a branch here would mispredict half the time. */
    union {{ double d; uint64_t u; }} x;
    x.d = (double)(int64_t)m * alc_zig_wi[idx];
    x.u ^= (w & 0x100) << 55;
    return x.d;
  }}
  return alc_rng_normal_slow(key, slot);
}}

static inline double alc_rng_uniform(uint64_t key, uint64_t slot) {{
  double u = (double)(int64_t)(alc_rng_word(key, slot, 0) >> 11) * ALC_TWO_M53;
  return 2.0 * u - 1.0;
}}
"""
