"""The vectorised (structure-of-arrays) Monte Carlo kernel against the CasADi VM and libm."""

from __future__ import annotations

import math
import tomllib

import casadi as ca
import numpy as np
import pytest

import allocator
from allocator import sigmas
from allocator.compiled import MonteCarloKernel, codegen, rng, soa
from allocator.errors import AllocatorError
from allocator.kinematics.errormodel import error_model

needs_cc = pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler on this machine")

# A machine written here: a tilting rotary table and a cross slide, 15 error parameters.
SMALL_MACHINE = """
[machine]
name = "tilt table and cross slide"
base = "bed"

[variables.a]
kind = "angle"
range = [-30.0, 90.0]

[variables.x]
kind = "length"
range = [0.0, 300.0]

[bodies.table]
parent = "bed"
joint = "revolute"
axis = [1, 0, 0]
variable = "a"
translation = [0.0, 20.0, 80.0]
errors = { pos = ["ax", "ay", "az"], mot = ["ex", "ey", "ez", "ax", "ay", "az"] }

[bodies.slide]
parent = "bed"
joint = "prismatic"
axis = [1, 0, 0]
variable = "x"
translation = [-40.0, 0.0, 350.0]
errors = { mot = ["ex", "ey", "ez", "ax", "ay", "az"] }

[[stations]]
name = "tool"
part = "table"
tool = "slide"
tool_point = [0.0, 0.0, -120.0]

[components."table bearing"]
grades = [4, 6]
cost = { model = "table", costs = { "4" = 500.0, "5" = 330.0, "6" = 200.0 } }
[[components."table bearing".governs]]
parameters = ["bed-table.mot.e*"]
table = "gbt1184_B4"
size = 200.0
[[components."table bearing".governs]]
parameters = ["bed-table.mot.a*", "bed-table.pos.a*"]
table = "gbt1184_B3"
size = 300.0
span = 300.0

[components."slide guide"]
grades = [4, 6]
cost = { model = "table", costs = { "4" = 420.0, "5" = 260.0, "6" = 150.0 } }
[[components."slide guide".governs]]
parameters = ["bed-slide.mot.e*"]
table = "gbt1184_B1"
size = 300.0
[[components."slide guide".governs]]
parameters = ["bed-slide.mot.a*"]
table = "gbt1184_B3"
size = 300.0
span = 250.0

[schemes.fine]
"table bearing" = 4
"slide guide" = 4

[schemes.coarse]
"table bearing" = 6
"slide guide" = 6

[budget]
scheme = "coarse"
fraction = 1.0
"""


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory):
    return tmp_path_factory.mktemp("alloc-soa-cache")


def _machine(name: str) -> allocator.Machine:
    if name == "small":
        return allocator.machine_from_dict(tomllib.loads(SMALL_MACHINE), source="<test>")
    return allocator.load_model(name)


def _case(name: str) -> tuple[ca.Function, np.ndarray]:
    """The station-1 error function at a pose inside the workspace and σ of one scheme."""
    machine = _machine(name)
    model = error_model(machine, 1)
    bounds = machine.bounds_internal()
    q = bounds[:, 0] + 0.37 * (bounds[:, 1] - bounds[:, 0])
    fun = model.at_pose(q)
    sig = sigmas(machine, sorted(machine.schemes)[0])
    scale = np.array([sig[p] for p in model.parameters])
    return fun, scale


def _between(values: np.ndarray, q: float = 0.5) -> float:
    """A radius halfway between two neighbouring sorted values (never on a sample)."""
    v = np.sort(values)
    k = int(q * (v.size - 1))
    return float(0.5 * (v[k] + v[k + 1]))


def _vm_values(fun: ca.Function, delta: np.ndarray) -> np.ndarray:
    """‖e‖ per row on the CasADi VM, summed in the kernel's order (e₀² + e₁² + …)."""
    e = np.asarray(fun.map(delta.shape[0])(ca.DM(delta.T)).full()).T
    s = e[:, 0] * e[:, 0]
    for k in range(1, e.shape[1]):
        s = s + e[:, k] * e[:, k]
    return np.sqrt(s)


MODELS = ["shoe_last", "vmc_3axis", "five_axis", "small"]


@needs_cc
@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("distribution", ["normal", "uniform"])
def test_lane_kernel_equals_vm_on_the_same_draws(name, distribution, cache):
    fun, scale = _case(name)
    kernel = MonteCarloKernel(fun, cache_dir=cache, chunk_size=3001)
    assert kernel.compiled and kernel.lanes in soa.LANES
    n = 40_003
    delta = kernel.draw(scale, seed=11, stop=n, distribution=distribution)
    want = _vm_values(fun, delta)
    radius = _between(want)
    result = kernel.sample(scale, radius=radius, n_samples=n, seed=11, distribution=distribution,
                           return_values=True)
    # Bit-identical ‖e‖, hence identical counts (the documented tolerance is never used here).
    np.testing.assert_array_equal(result.values, want)
    assert result.n_within == int(np.count_nonzero(want <= radius))
    assert 0.3 * n < result.n_within < 0.7 * n
    again = kernel.count(delta, radius=radius, return_values=True)
    np.testing.assert_array_equal(again.values, want)


@needs_cc
@pytest.mark.parametrize("name", ["shoe_last", "small"])
def test_counts_equal_for_any_thread_count_and_chunk_size(name, cache):
    fun, scale = _case(name)
    n = 100_003  # not a multiple of any lane width
    reference = MonteCarloKernel(fun, threads=1, cache_dir=cache, chunk_size=65536)
    base = reference.sample(scale, radius=1.0, n_samples=n, seed=5, return_values=True)
    radius = _between(base.values)
    runs = {}
    for threads in (1, 2, 3):
        for chunk in (1, 7, 4096, 65536):
            if chunk == 1 and threads > 1:
                continue
            kernel = MonteCarloKernel(fun, threads=threads, cache_dir=cache, chunk_size=chunk)
            got = kernel.sample(scale, radius=radius, n_samples=n if chunk > 1 else 5003, seed=5, return_values=True)
            np.testing.assert_array_equal(got.values, base.values[: got.n_samples])
            runs[(threads, chunk)] = got.n_within
            if chunk > 1:
                delta = kernel.draw(scale, seed=5, stop=n)
                assert kernel.count(delta, radius=radius).n_within == got.n_within
    full = {k: v for k, v in runs.items() if k[1] > 1}
    assert len(set(full.values())) == 1, full
    assert runs[(1, 1)] == int(np.count_nonzero(base.values[:5003] <= radius))
    other = reference.sample(scale, radius=radius, n_samples=n, seed=6)
    assert other.n_within != full[(1, 65536)]


def _ulps(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance in units in the last place between same-sign finite doubles."""
    ia = a.view(np.int64).astype(object)
    ib = b.view(np.int64).astype(object)
    return np.array([abs(x - y) for x, y in zip(ia, ib)], dtype=np.int64)


@pytest.fixture(scope="module")
def lane_library(cache):
    fun, _ = _case("small")
    kernel = MonteCarloKernel(fun, cache_dir=cache)
    if not kernel.compiled:
        pytest.skip("no C compiler on this machine")
    return kernel._batch.library


def _lane_sincos(library, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.ascontiguousarray(x, dtype=np.float64)
    s, c = np.empty_like(x), np.empty_like(x)
    library.handle.alc_sincos(x.ctypes.data, x.size, s.ctypes.data, c.ctypes.data)
    return s, c


def test_polynomial_sin_cos_within_one_ulp_of_libm_over_its_range(lane_library):
    g = np.random.default_rng(3)
    t = soa.SMALL_ANGLE
    x = np.concatenate([
        g.uniform(-t, t, 150_000),
        np.geomspace(1e-300, t, 20_000) * g.choice([-1.0, 1.0], 20_000),
        np.array([0.0, -0.0, 5e-324, -5e-324, 2.2e-308, 1e-8, t, -t, np.nextafter(t, 0.0), np.nextafter(-t, 0.0)]),
    ])
    s, c = _lane_sincos(lane_library, x)
    libm_s = np.array([math.sin(v) for v in x])
    libm_c = np.array([math.cos(v) for v in x])
    assert np.all(np.signbit(s) == np.signbit(libm_s))
    assert _ulps(s, libm_s).max() <= 1
    assert _ulps(c, libm_c).max() <= 1
    # Not just close: the polynomial is correctly rounded except within ~1e-6 ulp of a
    # midpoint, so disagreements with libm are rare (none at all here is typical).
    assert np.count_nonzero(s != libm_s) + np.count_nonzero(c != libm_c) <= 20
    # Tiny arguments are exact: sin x = x and cos x = 1 below 2^-27.
    tiny = np.abs(x) < 2.0**-27
    np.testing.assert_array_equal(s[tiny], x[tiny])
    assert np.all(c[tiny] == 1.0)


def test_large_angles_fall_back_to_libm_exactly(lane_library):
    t = soa.SMALL_ANGLE
    x = np.array([np.nextafter(t, 1.0), -np.nextafter(t, 1.0), 0.01, -0.5, 1.0, 3.0, 100.0, 1e10, -1e300,
                  np.inf, -np.inf, np.nan, 1e-4, 0.3])  # mixed in one lane block with small ones
    s, c = _lane_sincos(lane_library, x)
    for v, sv, cv in zip(x, s, c):
        if math.isfinite(v):
            assert sv == math.sin(v) or abs(v) <= t
            assert cv == math.cos(v) or abs(v) <= t
        else:
            assert math.isnan(sv) and math.isnan(cv)


@needs_cc
def test_large_angle_draws_take_the_libm_path_and_still_match_the_vm(cache):
    # Uniform angles up to ±1 rad: nearly every sin/cos argument leaves the polynomial's range.
    d = ca.SX.sym("d", 4)
    e = ca.vertcat(ca.sin(d[0]) * 10 + ca.cos(d[1]) * d[2], ca.cos(d[0]) - ca.sin(d[3]), d[1] * d[3])
    fun = ca.Function("angles", [d], [e])
    kernel = MonteCarloKernel(fun, cache_dir=cache)
    assert kernel.lanes > 0
    scale = np.array([1.0, 1.0, 2.0, 1e-3])
    n = 20_001
    got = kernel.sample(scale, radius=5.0, n_samples=n, seed=2, distribution="uniform", return_values=True)
    want = _vm_values(fun, kernel.draw(scale, seed=2, stop=n, distribution="uniform"))
    np.testing.assert_array_equal(got.values, want)


@needs_cc
def test_unsupported_operation_keeps_the_scalar_driver(cache):
    d = ca.SX.sym("d", 3)
    fun = ca.Function("erfy", [d], [ca.vertcat(ca.erf(d[0]), ca.floor(d[1] * 3) * d[2], d[2])])
    assert soa.lane_program(codegen.dense_wrapper(fun)) is None
    kernel = MonteCarloKernel(fun, cache_dir=cache)
    assert kernel.compiled and kernel.lanes == 0
    scale = np.array([1.0, 1.0, 0.5])
    got = kernel.sample(scale, radius=1.0, n_samples=5000, seed=4, return_values=True)
    np.testing.assert_array_equal(got.values, _vm_values(fun, kernel.draw(scale, seed=4, stop=5000)))


@needs_cc
def test_instruction_level_does_not_change_the_numbers(cache, monkeypatch):
    fun, scale = _case("five_axis")
    default = MonteCarloKernel(fun, cache_dir=cache).sample(scale, radius=0.05, n_samples=30_000, seed=8,
                                                             return_values=True)
    monkeypatch.setenv("ALLOCATOR_MARCH", "none")
    assert codegen.target_flags() == ()
    plain = MonteCarloKernel(fun, cache_dir=cache)
    assert plain.march == "" and plain.lanes == soa.LANES[0]
    got = plain.sample(scale, radius=0.05, n_samples=30_000, seed=8, return_values=True)
    np.testing.assert_array_equal(got.values, default.values)
    # x86-64-v3: four lanes with AVX2 gathers for the ziggurat tables (the default here may
    # be AVX-512 with eight lanes, and "none" takes the plain lane loops).
    if codegen._CPU_V3 <= codegen._cpu_flags():
        monkeypatch.setenv("ALLOCATOR_MARCH", "x86-64-v3")
        avx2 = MonteCarloKernel(fun, cache_dir=cache)
        assert avx2.march == "-march=x86-64-v3" and avx2.lanes == soa.LANES[0]
        got = avx2.sample(scale, radius=0.05, n_samples=30_000, seed=8, return_values=True)
        np.testing.assert_array_equal(got.values, default.values)
    monkeypatch.setenv("ALLOCATOR_MARCH", "pentium")
    with pytest.raises(AllocatorError, match="ALLOCATOR_MARCH: found 'pentium'"):
        codegen.target_flags()


def test_operation_counts_of_the_reference_chain():
    fun, _ = _case("shoe_last")
    counts = soa.operation_counts(fun)
    sx = fun if fun.is_a("SXFunction") else fun.expand()
    ids = [sx.instruction_id(k) for k in range(sx.n_instructions())]
    arithmetic = sum(ids.count(op) for op in (ca.OP_ADD, ca.OP_SUB, ca.OP_MUL))
    assert counts["flops"] == arithmetic + 2 * 3 - 1
    assert counts["sin"] == ids.count(ca.OP_SIN) and counts["cos"] == ids.count(ca.OP_COS)
    assert counts["instructions"] == len(ids)


@needs_cc
def test_compiler_refusing_march_is_asked_again_without_it(tmp_path, monkeypatch, cache):
    fun, scale = _case("small")
    want = MonteCarloKernel(fun, cache_dir=cache).sample(scale, radius=0.05, n_samples=20_001, seed=3,
                                                        return_values=True)
    real = codegen.find_compiler()[0]
    wrapper = tmp_path / "old-cc"
    wrapper.write_text(
        "#!/bin/sh\n"
        'for a in "$@"; do case "$a" in -march=*) echo "error: bad value for -march" >&2; exit 1;; esac; done\n'
        f'exec {" ".join(real)} "$@"\n'
    )
    wrapper.chmod(0o755)
    monkeypatch.setenv("CC", str(wrapper))
    monkeypatch.setenv("ALLOCATOR_MARCH", "x86-64-v3")
    before = codegen.compile_count()
    kernel = MonteCarloKernel(fun, cache_dir=tmp_path / "cache")
    assert kernel.compiled and kernel.march == "" and kernel.lanes == soa.LANES[0]
    assert codegen.compile_count() == before + 2  # refused with the flag, built without
    got = kernel.sample(scale, radius=0.05, n_samples=20_001, seed=3, return_values=True)
    np.testing.assert_array_equal(got.values, want.values)
    assert got.n_within == want.n_within


@needs_cc
@pytest.mark.parametrize("march", ["default", "none"])
def test_lane_draws_equal_the_numpy_stream_beyond_64_parameters(march, cache, monkeypatch):
    # 70 parameters: the block's bitmap of parameters with rejected slots spans two words, and
    # with σ = 1 about one block in three has rejected slots in both words. A linear f with
    # distinct weights makes ‖e‖ a function of every draw, so the kernel's ‖e‖ equal the VM's
    # on the numpy reference draws only if every lane draw equals rng.standard_normals.
    if march == "none":
        monkeypatch.setenv("ALLOCATOR_MARCH", "none")
    n_par = 70
    d = ca.SX.sym("d", n_par)
    weights = 1.0 + np.arange(n_par) / 7.0
    e = ca.vertcat(ca.dot(ca.DM(weights), d), d[0] * d[n_par - 1], d[33] - d[64])
    fun = ca.Function("wide", [d], [e])
    kernel = MonteCarloKernel(fun, cache_dir=cache, chunk_size=1001)
    assert kernel.lanes in soa.LANES
    scale = np.linspace(0.5, 2.0, n_par)
    n = 6_003
    key = rng.stream_key(21)
    unit = rng.standard_normals(key, 0, n * n_par).reshape(n, n_par)
    words = rng._first_words(key, 0, n * n_par)
    rejected = (words >> np.uint64(12)) >= rng.ziggurat_tables()[0][(words & np.uint64(0xFF)).astype(np.intp)]
    assert np.count_nonzero(rejected.reshape(n, n_par)[:, 64:]) > 50  # the second word is used
    want = _vm_values(fun, scale * unit)
    got = kernel.sample(scale, radius=_between(want), n_samples=n, seed=21, return_values=True)
    np.testing.assert_array_equal(got.values, want)
    np.testing.assert_array_equal(kernel.draw(scale, seed=21, stop=n), scale * unit)
