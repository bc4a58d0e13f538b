"""CPU time per sample of the Monte Carlo kernel's normal draws, by variant, in one C program.

The kernel's source for station 1 of the shoe-last machine at the benchmark's pose
(:mod:`experiments.benchmark`) is compiled with the library's flags together with a
timing harness; every figure is the best CPU time of ``--repeats`` runs on one thread, in
ns per sample (24 normal draws), and ratios are against the first row, run in the same
program:

* ``autovec``: the previous draws, one flat loop left to the compiler's vectoriser, each
  rejected slot finished behind a branch inside the loop (the baseline);
* ``lanes``: the shipped ``alc_draws`` (explicit lane vectors, gathered tables, rejected
  slots listed branch-free and finished after the vector pass); the same numbers;
* ``as241_central``: one SplitMix64 word per normal and the central rational
  approximation of Wichura's AS241 inverse normal CDF on every slot, i.e. a lower bound
  for an inverse-CDF stream (its tails, 15 % of slots, need a log and a sqrt on top);
* ``mc``: ``alc_mc`` end to end (draws and the chain) and ``chain``: the chain alone on
  one fixed block of draws.

The draws-only rows call each variant through a non-inlined function, where the previous
loop vectorises worse than inlined into the old ``alc_mc``: the end-to-end gain is smaller
than the ``autovec / lanes`` ratio (``experiments/benchmark.py`` measures it).

Usage::

    python experiments/bench_normal_draws.py [--out PATH] [--samples N] [--repeats R]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import benchmark as bench  # noqa: E402

from allocator import error_model, load_model, sigmas, synthesis  # noqa: E402
from allocator.compiled import codegen  # noqa: E402

# The draws as they were before the lane rewrite (same stream), for the baseline row.
_AUTOVEC = r"""
typedef union { double d; uint64_t u; } alc_bits;
#define ALC_NREJ ((ALC_NP * ALC_L + 7) / 8 * 8)
static inline void alc_draws_autovec(int mode, uint64_t key, uint64_t base, const double* restrict scale,
                             double* restrict out) {
  unsigned char reject[ALC_NREJ] __attribute__((aligned(8)));
  int64_t any = 0;
  int j;
  for (j = ALC_NP * ALC_L; j < ALC_NREJ; ++j) reject[j] = 0;
  /* key + (base + l·n + k)·γ = (key + base·γ) + (l·n + k)·γ: one table add per word. */
  uint64_t zbase = key + base * 0x9E3779B97F4A7C15ULL;
  if (mode == 0) {
    for (j = 0; j < ALC_NP * ALC_L; ++j) {
      uint64_t k = (uint64_t)j / ALC_L;
      uint64_t z = zbase + alc_slot_gamma[j];
      uint64_t idx, m;
      alc_bits a, x;
      int64_t r;
      z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
      z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
      z = z ^ (z >> 31);
      idx = z & 0xFF;
      m = z >> 12;
      /* m < 2^52: OR-ed into the mantissa of 2^52, minus 2^52, it is (double)m exactly. */
      a.u = m | 0x4330000000000000ULL;
      x.d = (a.d - 0x1p52) * alc_zig_wi[idx];
      x.u ^= (z & 0x100) << 55;
      r = (int64_t)(m >= alc_zig_ki[idx]);
      reject[j] = (unsigned char)r;
      any |= r;
      out[j] = scale[k] * x.d;
    }
    /* About one slot in 67 (1.5 %) is rejected: find them eight flags at a time, so that the
       scan costs 1/8 of the branches (and their mispredictions) of a plain loop. */
    if (any)
      for (j = 0; j < ALC_NREJ; j += 8) {
        uint64_t flags;
        memcpy(&flags, reject + j, 8);
        while (flags) {
          int at = j + __builtin_ctzll(flags) / 8;
          uint64_t k = (uint64_t)at / ALC_L, l = (uint64_t)at % ALC_L;
          out[at] = scale[k] * alc_rng_normal_slow(key, base + l * ALC_NP + k);
          flags &= flags - 1;
        }
      }
  } else {
    for (j = 0; j < ALC_NP * ALC_L; ++j) {
      uint64_t k = (uint64_t)j / ALC_L;
      uint64_t z = zbase + alc_slot_gamma[j];
      uint64_t v;
      alc_bits hi, lo;
      z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
      z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
      z = z ^ (z >> 31);
      v = z >> 11;
      /* (double)v for v < 2^53, exactly, as (v >> 32) * 2^32 + (v & (2^32 - 1)). */
      hi.u = (v >> 32) | 0x4530000000000000ULL;
      lo.u = (v & 0xFFFFFFFFULL) | 0x4330000000000000ULL;
      out[j] = scale[k] * (2.0 * (((hi.d - 0x1p84) + (lo.d - 0x1p52)) * ALC_TWO_M53) - 1.0);
    }
  }
}
"""

_HARNESS = r"""
#include <stdio.h>
#include <time.h>
static double alc_cpu(void) {
  struct timespec t; clock_gettime(CLOCK_PROCESS_CPUTIME_ID, &t); return t.tv_sec + 1e-9 * t.tv_nsec;
}
static void __attribute__((noinline)) v_autovec(uint64_t key, uint64_t base, const double* s, double* o) {
  alc_draws_autovec(0, key, base, s, o);
}
static void __attribute__((noinline)) v_lanes(uint64_t key, uint64_t base, const double* s, double* o) {
  alc_draws(0, key, base, s, o);
}
static void __attribute__((noinline)) v_as241_central(uint64_t key, uint64_t base, const double* s, double* o) {
  uint64_t zbase = key + base * 0x9E3779B97F4A7C15ULL;
  int k;
  for (k = 0; k < ALC_NP; ++k) {
    alc_u z;
    alc_v q, r, num, den, x;
    memcpy(&z, alc_slot_gamma + k * ALC_L, sizeof z);
    z = alc_vmix(z + zbase);
    q = (((alc_v)((z >> 12) | 0x4330000000000000ULL) - 0x1p52) + 0.5) * 0x1p-52 - 0.5;
    r = 0.180625 - q * q;
    num = (((((((2509.0809287301226727 * r + 33430.575583588128105) * r + 67265.770927008700853) * r
              + 45921.953931549871457) * r + 13731.693765509461125) * r + 1971.5909503065514427) * r
            + 133.14166789178437745) * r + 3.387132872796366608);
    den = (((((((5226.495278852545925 * r + 28729.085735721942674) * r + 39307.89580009271061) * r
              + 21213.794301586595867) * r + 5394.1960214247511077) * r + 687.1870074920579083) * r
            + 42.313330701600911252) * r + 1.0);
    x = s[k] * (q * num / den);
    memcpy(o + k * ALC_L, &x, sizeof x);
  }
}
typedef void (*alc_variant)(uint64_t, uint64_t, const double*, double*);
static double time_draws(alc_variant f, long long n, const double* s) {
  double d[ALC_NP * ALC_L] __attribute__((aligned(64)));
  double acc = 0.0, t0 = alc_cpu();
  long long b;
  for (b = 0; b < n; b += ALC_L) { f(12345ULL, (uint64_t)b * ALC_NP, s, d); acc += d[b % (ALC_NP * ALC_L)]; }
  t0 = alc_cpu() - t0;
  if (acc == 12345.678) printf("#");
  return t0;
}
static double __attribute__((noinline)) time_chain(long long n, const double* s, long long* count) {
  double d[ALC_NP * ALC_L] __attribute__((aligned(64)));
  alc_v e[ALC_NE];
  long long b, c = 0;
  int k, l;
  double t0;
  alc_draws(0, 12345ULL, 0, s, d);
  t0 = alc_cpu();
  for (b = 0; b < n; b += ALC_L) {
    alc_v q;
    d[b % (ALC_NP * ALC_L)] *= 1.0000000001;  /* the chain cannot be hoisted out of the loop */
    alc_lanes(d, e);
    q = e[0] * e[0];
    for (k = 1; k < ALC_NE; ++k) q = q + e[k] * e[k];
    for (l = 0; l < ALC_L; ++l) c += (q[l] <= 0.0025);
  }
  *count = c;
  return alc_cpu() - t0;
}
int main(int argc, char** argv) {
  long long n = atoll(argv[1]), c;
  int reps = atoi(argv[2]), i, v;
  const char* names[] = {"autovec", "lanes", "as241_central", "mc", "chain"};
  double best[5];
  for (v = 0; v < 5; ++v) best[v] = 1e300;
  for (i = 0; i < reps; ++i) {
    double t[5];
    t[0] = time_draws(v_autovec, n, ALC_SCALE);
    t[1] = time_draws(v_lanes, n, ALC_SCALE);
    t[2] = time_draws(v_as241_central, n, ALC_SCALE);
    t[3] = alc_cpu(); c = alc_mc(0, 0, ALC_SCALE, 12345ULL, 0, n, 0.0025, 0); t[3] = alc_cpu() - t[3];
    t[4] = time_chain(n, ALC_SCALE, &c);
    for (v = 0; v < 5; ++v) if (t[v] < best[v]) best[v] = t[v];
  }
  printf("{");
  for (v = 0; v < 5; ++v) printf("%s\"%s\": %.6g", v ? ", " : "", names[v], 1e9 * best[v] / n);
  printf(", \"lane_width\": %d}\n", ALC_L);
  return 0;
}
"""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", default=str(Path(__file__).resolve().parent / "results" / "bench_normal_draws.json"))
    parser.add_argument("--samples", type=int, default=20_000_000)
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args(argv)
    command, reason = codegen.find_compiler()
    if command is None:
        print(f"bench_normal_draws: no C compiler ({reason})", file=sys.stderr)
        return 2
    machine = load_model("shoe_last")
    pose = synthesis.critical_pose(machine, bench.SCHEME, radius=bench.RADIUS, stations=["1"]).pose
    model = error_model(machine, "1")
    sig = sigmas(machine, bench.SCHEME)
    scale = np.array([sig[p] for p in model.parameters])
    source = codegen.generate_source(codegen.dense_wrapper(model.at_pose(pose)))
    scale_c = "static const double ALC_SCALE[] = {" + ", ".join(float(s).hex() for s in scale) + "};\n"
    flags = [f for f in codegen.CFLAGS if f not in ("-shared", "-fPIC", "-fvisibility=hidden")]
    march = list(codegen.target_flags())
    load_before = bench._load()
    with tempfile.TemporaryDirectory() as tmp:
        c_path, exe = Path(tmp) / "draws.c", Path(tmp) / "draws"
        c_path.write_text(source + _AUTOVEC + scale_c + _HARNESS, encoding="utf-8")
        subprocess.run([*command, *flags, *march, str(c_path), "-o", str(exe), *codegen.LDLIBS], check=True)
        done = subprocess.run([str(exe), str(args.samples), str(args.repeats)], capture_output=True, text=True,
                              check=True)
    ns = json.loads(done.stdout)
    lanes = ns.pop("lane_width")
    record = {
        "benchmark": "bench_normal_draws", "machine": bench.machine_info(), "load_before": load_before,
        "load_after": bench._load(), "march": " ".join(march), "lanes": lanes, "samples": args.samples,
        "timing": f"best CPU time of {args.repeats} runs, one thread, ns per sample ({len(scale)} normals)",
        "ns_per_sample": ns,
        "draws_ratio_vs_autovec": {k: ns["autovec"] / ns[k] for k in ("autovec", "lanes", "as241_central")},
    }
    for name, value in ns.items():
        print(f"{name:14s} {value:7.2f} ns/sample")
    print(f"draws: autovec / lanes {ns['autovec'] / ns['lanes']:.2f}, autovec / as241_central "
          f"{ns['autovec'] / ns['as241_central']:.2f}; chain share of mc {ns['chain'] / ns['mc']:.2f}")
    print(f"load before {load_before}, after {record['load_after']}; {lanes} lanes, {' '.join(march) or 'no -march'}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp_out = out.with_suffix(".json.tmp")
    tmp_out.write_text(json.dumps(record, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp_out, out)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
