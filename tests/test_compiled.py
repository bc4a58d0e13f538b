"""Compiled batch evaluation and the Monte Carlo kernel against independent references."""

from __future__ import annotations

import shutil
import subprocess
import sys
import textwrap
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from scipy import stats

from allocator.compiled import (
    BatchFunction,
    CompilerFallbackWarning,
    MonteCarloKernel,
    codegen,
    compile_count,
    monte_carlo_count,
    rng,
    sobol_chunks,
)
from allocator.errors import AllocatorError

needs_cc = pytest.mark.skipif(codegen.find_compiler()[0] is None, reason="no C compiler on this machine")


# --------------------------------------------------------------------------- test functions
def _rx(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(1, 0, 0, 0), ca.horzcat(0, c, -s, 0), ca.horzcat(0, s, c, 0), ca.horzcat(0, 0, 0, 1))


def _ry(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, 0, s, 0), ca.horzcat(0, 1, 0, 0), ca.horzcat(-s, 0, c, 0), ca.horzcat(0, 0, 0, 1))


def _rz(a):
    c, s = ca.cos(a), ca.sin(a)
    return ca.vertcat(ca.horzcat(c, -s, 0, 0), ca.horzcat(s, c, 0, 0), ca.horzcat(0, 0, 1, 0), ca.horzcat(0, 0, 0, 1))


def _trans(x, y, z):
    return ca.vertcat(ca.horzcat(1, 0, 0, x), ca.horzcat(0, 1, 0, y), ca.horzcat(0, 0, 1, z), ca.horzcat(0, 0, 0, 1))


def _small_error(d):
    return _trans(d[0], d[1], d[2]) @ _rx(d[3]) @ _ry(d[4]) @ _rz(d[5])


OFFSETS = [(120.0, -40.0, 300.0), (0.0, 250.0, 80.0), (-60.0, 10.0, 150.0), (35.0, 0.0, -220.0)]
TOOL = (5.0, -12.0, 90.0)


def chain_function() -> ca.Function:
    """e(q, δ): a 24-parameter chain O → z slide → x slide → tool, minus its nominal (exact HTMs)."""
    q = ca.SX.sym("q", 3)
    d = ca.SX.sym("d", 24)

    def point(delta):
        t = _trans(*OFFSETS[0]) @ _small_error(delta[0:6]) @ _trans(0, 0, q[0]) @ _small_error(delta[6:12])
        t = t @ _trans(*OFFSETS[1]) @ _small_error(delta[12:18]) @ _trans(q[1], 0, 0) @ _rz(q[2])
        t = t @ _small_error(delta[18:24]) @ _trans(*OFFSETS[2]) @ _trans(*OFFSETS[3])
        p = t @ ca.vertcat(*TOOL, 1)
        return p[0:3]

    e = point(d) - point(ca.DM.zeros(24))
    return ca.Function("chain", [q, d], [e], ["q", "d"], ["e"])


def chain_numpy(q: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Independent numpy implementation of :func:`chain_function` for one item."""

    def rot(axis, a):
        c, s = np.cos(a), np.sin(a)
        m = np.eye(4)
        i, j = [(1, 2), (0, 2), (0, 1)][axis]
        m[i, i], m[i, j], m[j, i], m[j, j] = c, -s, s, c
        if axis == 1:
            m[i, j], m[j, i] = s, -s
        return m

    def trans(x, y, z):
        m = np.eye(4)
        m[:3, 3] = (x, y, z)
        return m

    def err(v):
        return trans(*v[:3]) @ rot(0, v[3]) @ rot(1, v[4]) @ rot(2, v[5])

    def point(delta):
        t = trans(*OFFSETS[0]) @ err(delta[0:6]) @ trans(0, 0, q[0]) @ err(delta[6:12])
        t = t @ trans(*OFFSETS[1]) @ err(delta[12:18]) @ trans(q[1], 0, 0) @ rot(2, q[2])
        t = t @ err(delta[18:24]) @ trans(*OFFSETS[2]) @ trans(*OFFSETS[3])
        return (t @ np.array([*TOOL, 1.0]))[:3]

    return point(d) - point(np.zeros(24))


def chain_at_pose(q=(120.0, -75.0, 0.7)) -> ca.Function:
    full = chain_function()
    d = ca.SX.sym("d", 24)
    return ca.Function("chain_pose", [d], [full(ca.DM(q), d)], ["d"], ["e"])


def vector_function() -> ca.Function:
    x = ca.SX.sym("x", 3)
    p = ca.SX.sym("p", 2)
    y1 = ca.sin(x) * p[0] + ca.exp(p[1] * x[2]) - ca.atan2(x[1], x[0] + 3)
    y2 = ca.sqrt(ca.sumsqr(x) + 1) * ca.tanh(p[1])
    return ca.Function("vec", [x, p], [y1, y2], ["x", "p"], ["y1", "y2"])


def matrix_function() -> ca.Function:
    a = ca.SX.sym("A", 2, 3)
    v = ca.SX.sym("v", 3)
    return ca.Function(
        "mat", [a, v], [a @ v, a.T @ a + ca.cos(v @ v.T), ca.triu(ca.sin(a[:, 0:2]))], ["A", "v"], ["Av", "AtA", "U"]
    )


def mx_function() -> ca.Function:
    x = ca.MX.sym("x", 4)
    m = ca.MX.sym("m", 2, 2)
    return ca.Function("mxf", [x, m], [ca.mtimes(m, x[0:2]) + ca.log1p(x[2:4] ** 2), ca.det(m) * x])


def linear3() -> ca.Function:
    """e = first three parameters of six (for closed-form probabilities)."""
    d = ca.SX.sym("d", 6)
    return ca.Function("lin3", [d], [d[0:3]])


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("alloc-cache")


def vm_reference(fun: ca.Function, items: list[np.ndarray]) -> list[np.ndarray]:
    """Per-item CasADi VM values, each output flattened column-major."""
    out = [[] for _ in range(fun.n_out())]
    for args in zip(*items):
        res = fun.call([ca.DM(np.asarray(a)) for a in args])
        for k, r in enumerate(res):
            out[k].append(np.asarray(r.full()).reshape(-1, order="F"))
    return [np.array(o) for o in out]


def random_inputs(fun: ca.Function, n: int, seed: int) -> list[np.ndarray]:
    g = np.random.default_rng(seed)
    return [g.uniform(-1.5, 1.5, (n, fun.size1_in(j), fun.size2_in(j))) for j in range(fun.n_in())]


# --------------------------------------------------------------------------- batch evaluation
@needs_cc
@pytest.mark.parametrize("builder", [vector_function, matrix_function, mx_function, chain_function])
def test_batch_equals_vm(builder, cache):
    fun = builder()
    batch = BatchFunction(fun, cache_dir=cache)
    assert batch.compiled
    mats = random_inputs(fun, 150, seed=3)
    flat = [m.transpose(0, 2, 1).reshape(m.shape[0], -1) for m in mats]  # column-major per item
    got = batch(*flat)
    want = vm_reference(fun, [m[:, :, :] for m in mats])
    assert len(got) == fun.n_out()
    for g, w in zip(got, want):
        assert g.shape == w.shape
        np.testing.assert_allclose(g, w, rtol=0, atol=1e-12)
    # The (N, rows, cols) form of matrix inputs is reordered to the same flattening.
    for g, h in zip(got, batch(*mats)):
        np.testing.assert_array_equal(g, h)


@needs_cc
def test_large_work_arrays_are_heap_allocated_and_correct(cache):
    a = ca.MX.sym("A", 120, 120)
    x = ca.MX.sym("x", 120)
    fun = ca.Function("big", [a, x], [ca.mtimes(ca.mtimes(a, a), x), ca.sin(ca.mtimes(a.T, a))])
    assert fun.sz_w() > codegen._WORK_STACK_LIMIT
    batch = BatchFunction(fun, cache_dir=cache)
    mats = random_inputs(fun, 3, seed=2)
    for got, want in zip(batch(*mats), vm_reference(fun, mats)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)


@needs_cc
def test_chain_matches_independent_numpy(cache):
    fun = chain_function()
    batch = BatchFunction(fun, cache_dir=cache)
    g = np.random.default_rng(5)
    q = np.column_stack([g.uniform(0, 350, 40), g.uniform(-150, 0, 40), g.uniform(0, 2 * np.pi, 40)])
    d = g.normal(0, [1e-2] * 3 + [1e-4] * 3, (40, 4, 6)).reshape(40, 24)
    (e,) = batch(q, d)
    want = np.array([chain_numpy(qi, di) for qi, di in zip(q, d)])
    np.testing.assert_allclose(e, want, rtol=0, atol=1e-10)


@needs_cc
def test_broadcast_inputs_equal_repeated_rows(cache):
    fun = chain_function()
    batch = BatchFunction(fun, cache_dir=cache)
    d = np.random.default_rng(8).normal(0, 1e-3, (300, 24))
    q = np.array([200.0, -30.0, 1.1])
    (broadcast,) = batch(q, d)
    (repeated,) = batch(np.tile(q, (300, 1)), d)
    np.testing.assert_array_equal(broadcast, repeated)
    (one,) = batch(q, d[7])
    np.testing.assert_array_equal(one[0], broadcast[7])


@needs_cc
def test_batch_threads_give_identical_results(cache):
    fun = vector_function()
    x = np.random.default_rng(1).normal(size=(20000, 3))
    p = np.array([0.3, -0.7])
    one = BatchFunction(fun, threads=1, cache_dir=cache)(x, p)
    two = BatchFunction(fun, threads=2, cache_dir=cache)(x, p)
    for a, b in zip(one, two):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(one[0][-1], vm_reference(fun, [x[-1:], p[None]])[0][0], rtol=0, atol=1e-12)


def test_batch_rejects_bad_shapes(cache):
    batch = BatchFunction(vector_function(), cache_dir=cache)
    with pytest.raises(AllocatorError, match="input 0"):
        batch(np.zeros((5, 4)), np.zeros(2))
    with pytest.raises(AllocatorError, match="items"):
        batch(np.zeros((5, 3)), np.zeros((4, 2)))
    with pytest.raises(AllocatorError, match="exactly 2"):
        batch(np.zeros(3))


# --------------------------------------------------------------------------- compile cache
@needs_cc
def test_cache_is_reused_across_constructions_and_processes(tmp_path, monkeypatch):
    fun = vector_function()
    before = compile_count()
    first = BatchFunction(fun, cache_dir=tmp_path)
    assert compile_count() == before + 1
    libraries = list(tmp_path.glob("alc_*.so"))
    assert len(libraries) == 1
    stamp = libraries[0].stat().st_mtime_ns
    BatchFunction(fun, cache_dir=tmp_path)
    # Forget the loaded handles, as a new process would: the file on disk must be found.
    monkeypatch.setattr(codegen, "_loaded", {})
    monkeypatch.setattr(codegen, "_failed", {})
    again = BatchFunction(fun, cache_dir=tmp_path)
    assert compile_count() == before + 1
    assert libraries[0].stat().st_mtime_ns == stamp
    x = np.random.default_rng(0).normal(size=(10, 3))
    np.testing.assert_array_equal(first(x, [1.0, 2.0])[1], again(x, [1.0, 2.0])[1])
    # The environment variable selects the cache directory when no argument does.
    env_dir = tmp_path / "from-env"
    monkeypatch.setenv("ALLOCATOR_CACHE_DIR", str(env_dir))
    BatchFunction(fun)
    assert len(list(env_dir.glob("alc_*.so"))) == 1
    assert compile_count() == before + 2


@needs_cc
def test_concurrent_processes_share_one_cache(tmp_path):
    script = textwrap.dedent(
        f"""
        import sys, numpy as np, casadi as ca
        sys.path.insert(0, {str(Path(__file__).resolve().parents[1])!r})
        from allocator.compiled import BatchFunction
        x = ca.SX.sym("x", 2)
        f = ca.Function("race", [x], [ca.sin(x) * ca.cos(x[::-1])])
        b = BatchFunction(f, cache_dir={str(tmp_path)!r})
        print(b.compiled, repr(float(b(np.array([[0.5, 0.25]]))[0][0, 1])))
        """
    )
    procs = [subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True) for _ in range(3)]
    outputs = [p.communicate(timeout=120)[0].split() for p in procs]
    assert all(p.returncode == 0 for p in procs)
    expected = repr(float(np.sin(0.25) * np.cos(0.5)))
    assert all(o == ["True", expected] for o in outputs)
    assert len(list(tmp_path.glob("alc_*.so"))) == 1
    assert not list(tmp_path.glob("*.tmp"))


# --------------------------------------------------------------------------- random stream
@needs_cc
@pytest.mark.parametrize("distribution", ["normal", "uniform"])
def test_c_draws_equal_numpy_twin(distribution, cache):
    kernel = MonteCarloKernel(linear3(), cache_dir=cache)
    scale = np.array([1.0, 2.0, 0.5, 1e-3, 3.0, 1.0])
    c_draws = kernel.draw(scale, seed=42, start=1000, stop=41000, distribution=distribution)
    key = rng.stream_key(42)
    twin = rng.standard_normals if distribution == "normal" else rng.symmetric_uniforms
    np.testing.assert_array_equal(c_draws, scale * twin(key, 1000 * 6, 40000 * 6).reshape(40000, 6))


def test_normal_stream_is_standard_normal():
    # 6·10⁵ numbers: ~6000 take the wedge branch and ~150 the tail branch.
    z = rng.standard_normals(rng.stream_key(2024), 0, 600_000)
    assert stats.kstest(z, "norm").pvalue > 1e-4
    n = z.size
    for threshold in (1.0, 2.5, rng.ZIGGURAT_R):
        p = 2 * stats.norm.sf(threshold)
        hits = np.count_nonzero(np.abs(z) > threshold)
        assert abs(hits - n * p) < 5 * np.sqrt(n * p * (1 - p))
    assert abs(np.mean(z > 0) - 0.5) < 5 * np.sqrt(0.25 / n)


@needs_cc
def test_kernel_normals_moments_ks_and_tail_shape(cache):
    # 1.2·10⁷ draws of the compiled stream (what sample() uses: tested bit for bit against
    # draw() elsewhere): moments within 5 standard errors, KS on 10⁶, and the shape of the
    # ziggurat's tail branch (|z| > R ≈ 3.65: ~3100 draws, a few beyond 5σ) against the
    # normal tail by KS, since frequencies near ±6σ (2·10⁻⁹) cannot be counted here. A tail
    # branch with its exponential rate off by 30 % fails the KS with p ≈ 1e-27.
    kernel = MonteCarloKernel(linear3(), cache_dir=cache)
    z = kernel.draw(np.ones(6), seed=99, stop=2_000_000).ravel()
    n = z.size
    mean, var = z.mean(), z.var()
    skew = np.mean(z**3) / var**1.5
    kurt = np.mean(z**4) / var**2 - 3.0
    assert abs(mean) < 5 * np.sqrt(1 / n)
    assert abs(var - 1.0) < 5 * np.sqrt(2 / n)
    assert abs(skew) < 5 * np.sqrt(6 / n)
    assert abs(kurt) < 5 * np.sqrt(24 / n)
    assert stats.kstest(z[:1_000_000], "norm").pvalue > 1e-4
    r = rng.ZIGGURAT_R
    tail = np.abs(z[np.abs(z) > r])
    p_tail = 2 * stats.norm.sf(r)
    assert abs(tail.size - n * p_tail) < 5 * np.sqrt(n * p_tail)
    assert stats.kstest(tail, lambda t: 1.0 - stats.norm.sf(t) / stats.norm.sf(r)).pvalue > 1e-4
    for threshold in (4.0, 4.5, 5.0):
        p = 2 * stats.norm.sf(threshold)
        hits = np.count_nonzero(np.abs(z) > threshold)
        assert abs(hits - n * p) < 5 * np.sqrt(n * p) + 1
    assert np.abs(z).max() < 7.0  # P(any |z| > 7 in 1.2·10⁷) ≈ 3·10⁻⁵


def test_uniform_stream_is_uniform():
    u = rng.symmetric_uniforms(rng.stream_key(7), 123, 400_000)
    assert u.min() >= -1.0 and u.max() < 1.0
    assert stats.kstest(u, "uniform", args=(-1.0, 2.0)).pvalue > 1e-4


# --------------------------------------------------------------------------- Monte Carlo kernel
CHAIN_SCALE = np.tile([2e-3, 2e-3, 2e-3, 1e-5, 1e-5, 1e-5], 4)


def vm_count(fun: ca.Function, delta: np.ndarray, radius: float) -> tuple[int, np.ndarray]:
    e = np.asarray(fun.map(delta.shape[0])(ca.DM(delta.T)).full()).T
    ev = np.sqrt(np.sum(e * e, axis=1))
    return int(np.count_nonzero(ev <= radius)), ev


@needs_cc
@pytest.mark.parametrize(
    ("distribution", "generator"),
    [("normal", "splitmix-ziggurat"), ("uniform", "splitmix-ziggurat"), ("normal", "pcg64"), ("uniform", "pcg64")],
)
def test_mc_count_equals_vm_on_same_draws(distribution, generator, cache):
    fun = chain_at_pose()
    kernel = MonteCarloKernel(fun, cache_dir=cache, chunk_size=5000)
    n, radius = 70_000, 0.008
    result = kernel.sample(
        CHAIN_SCALE, radius=radius, n_samples=n, seed=9, distribution=distribution, generator=generator,
        return_values=True,
    )
    delta = kernel.draw(CHAIN_SCALE, seed=9, stop=n, distribution=distribution, generator=generator)
    want, ev = vm_count(fun, delta, radius)
    assert 0.05 * n < want < 0.95 * n
    assert result.n_within == want
    np.testing.assert_allclose(result.values, ev, rtol=0, atol=1e-12)
    assert kernel.count(delta, radius=radius).n_within == want


@needs_cc
@pytest.mark.parametrize("generator", ["splitmix-ziggurat", "pcg64"])
def test_mc_same_seed_same_count_any_threads_and_chunks(generator, cache):
    fun = chain_at_pose()
    counts = {
        (threads, chunk): MonteCarloKernel(fun, threads=threads, chunk_size=chunk, cache_dir=cache)
        .sample(CHAIN_SCALE, radius=0.008, n_samples=200_001, seed=123, generator=generator)
        .n_within
        for threads, chunk in [(1, 65536), (2, 65536), (2, 7777)]
    }
    assert len(set(counts.values())) == 1, counts
    other = MonteCarloKernel(fun, cache_dir=cache).sample(
        CHAIN_SCALE, radius=0.008, n_samples=200_001, seed=124, generator=generator
    )
    assert other.n_within != counts[(1, 65536)]


@needs_cc
@pytest.mark.parametrize("generator", ["splitmix-ziggurat", "pcg64"])
def test_mc_probability_matches_closed_forms(generator, cache):
    kernel = MonteCarloKernel(linear3(), cache_dir=cache)
    n, sigma, radius = 400_000, 0.5, 0.8
    # ‖e‖²/σ² ~ χ²₃ for normal draws.
    p = stats.chi2.cdf((radius / sigma) ** 2, 3)
    normal = kernel.sample(np.full(6, sigma), radius=radius, n_samples=n, seed=1, generator=generator)
    assert abs(normal.n_within - n * p) < 5 * np.sqrt(n * p * (1 - p))
    # Uniform on the cube [−h, h]³ with r ≤ h: the ball's volume over the cube's.
    h = 1.0
    p_u = (4 / 3 * np.pi * radius**3) / (2 * h) ** 3
    uniform = kernel.sample(
        np.full(6, h), radius=radius, n_samples=n, seed=2, distribution="uniform", generator=generator
    )
    assert abs(uniform.n_within - n * p_u) < 5 * np.sqrt(n * p_u * (1 - p_u))


@needs_cc
def test_sobol_chunks_estimate_and_consistency(cache):
    kernel = MonteCarloKernel(linear3(), cache_dir=cache)
    sigma, radius, n = 0.5, 0.8, 1 << 16
    p = stats.chi2.cdf((radius / sigma) ** 2, 3)
    scale = np.full(6, sigma)
    result = kernel.count(sobol_chunks(scale, n, seed=5, chunk_size=4096), radius=radius, return_values=True)
    assert result.n_samples == n
    # Far inside the plain Monte Carlo spread (sd ≈ 1.9e-3 at this n).
    assert abs(result.fraction - p) < 1.5e-3
    whole = np.concatenate(list(sobol_chunks(scale, n, seed=5, chunk_size=n)))
    assert np.all(np.isfinite(whole))
    again = kernel.count(whole, radius=radius, return_values=True)
    assert again.n_within == result.n_within
    np.testing.assert_array_equal(again.values, result.values)


def test_mc_rejects_bad_arguments(cache):
    kernel = MonteCarloKernel(linear3(), cache_dir=cache)
    with pytest.raises(AllocatorError, match="scale"):
        kernel.sample(np.ones(5), radius=1.0, n_samples=10, seed=0)
    with pytest.raises(AllocatorError, match="radius"):
        kernel.sample(np.ones(6), radius=-1.0, n_samples=10, seed=0)
    with pytest.raises(AllocatorError, match="distribution"):
        kernel.sample(np.ones(6), radius=1.0, n_samples=10, seed=0, distribution="cauchy")
    with pytest.raises(AllocatorError, match="one column-vector input"):
        MonteCarloKernel(vector_function(), cache_dir=cache)


# --------------------------------------------------------------------------- fallback
@needs_cc
def test_fallback_without_compiler_same_numbers_one_warning(tmp_path, monkeypatch, cache):
    chain = chain_function()
    pose = chain_at_pose()
    x = random_inputs(chain, 500, seed=4)
    q = x[0][:, :, 0] * 100
    d = x[1][:, :, 0] * 1e-3
    compiled_batch = BatchFunction(chain, cache_dir=cache)
    compiled_kernel = MonteCarloKernel(pose, cache_dir=cache)
    compiled_runs = {
        gen: compiled_kernel.sample(
            CHAIN_SCALE, radius=0.008, n_samples=30_000, seed=77, generator=gen, return_values=True
        )
        for gen in ("splitmix-ziggurat", "pcg64")
    }

    monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
    monkeypatch.setattr(codegen, "_fallback_warned", False)
    monkeypatch.setattr(codegen, "_loaded", {})
    monkeypatch.setattr(codegen, "_failed", {})
    before = compile_count()
    fresh = tmp_path / "fresh-cache"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        slow_batch = BatchFunction(chain, cache_dir=fresh)
        slow_kernel = MonteCarloKernel(pose, cache_dir=fresh)
        slow_matrix = BatchFunction(matrix_function(), cache_dir=fresh)
        slow_runs = {
            gen: slow_kernel.sample(
                CHAIN_SCALE, radius=0.008, n_samples=30_000, seed=77, generator=gen, return_values=True
            )
            for gen in ("splitmix-ziggurat", "pcg64")
        }
    fallback = [w for w in caught if issubclass(w.category, CompilerFallbackWarning)]
    assert len(fallback) == 1
    assert "no-such-compiler" in str(fallback[0].message) and "CC" in str(fallback[0].message)
    assert not slow_batch.compiled and not slow_kernel.compiled
    assert compile_count() == before
    assert not fresh.exists() or not list(fresh.glob("*.so"))

    np.testing.assert_allclose(slow_batch(q, d)[0], compiled_batch(q, d)[0], rtol=0, atol=1e-12)
    # Matrix inputs and outputs: the VM path's reshaping against the per-item reference.
    mats = random_inputs(matrix_function(), 9000, seed=6)  # more than one VM chunk
    for got, want in zip(slow_matrix(*mats), vm_reference(matrix_function(), mats)):
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    broadcast = slow_matrix(mats[0][0], mats[1])[1][5]
    want_one = vm_reference(matrix_function(), [mats[0][:1], mats[1][5:6]])[1][0]
    assert want_one.shape == (9,)
    np.testing.assert_allclose(broadcast, want_one, rtol=0, atol=1e-12)
    for gen, run in slow_runs.items():
        assert run.n_within == compiled_runs[gen].n_within
        np.testing.assert_allclose(run.values, compiled_runs[gen].values, rtol=0, atol=1e-12)
    delta = compiled_kernel.draw(CHAIN_SCALE, seed=77, stop=3000)
    np.testing.assert_array_equal(slow_kernel.draw(CHAIN_SCALE, seed=77, stop=3000), delta)
    assert slow_kernel.count(delta, radius=0.008).n_within == compiled_kernel.count(delta, radius=0.008).n_within


@pytest.mark.skipif(shutil.which("false") is None, reason="no `false` program to stand in for a broken compiler")
def test_failing_compiler_falls_back_with_reason(tmp_path, monkeypatch):
    monkeypatch.setenv("CC", "false")
    monkeypatch.setattr(codegen, "_fallback_warned", False)
    monkeypatch.setattr(codegen, "_loaded", {})
    monkeypatch.setattr(codegen, "_failed", {})
    with pytest.warns(CompilerFallbackWarning, match="failed"):
        result = monte_carlo_count(
            linear3(), np.full(6, 0.5), radius=0.8, n_samples=2000, seed=3, cache_dir=tmp_path
        )
    delta = MonteCarloKernel(linear3(), cache_dir=tmp_path).draw(np.full(6, 0.5), seed=3, stop=2000)
    assert result.n_within == int(np.count_nonzero(np.linalg.norm(delta[:, :3], axis=1) <= 0.8))


@needs_cc
def test_pcg64_stream_is_the_documented_spawned_child(cache):
    from allocator.compiled.mc_kernel import PCG64_BLOCK

    kernel = MonteCarloKernel(linear3(), cache_dir=cache)
    scale = np.array([1.0, 0.5, 2.0, 1.0, 1.0, 3.0])
    got = kernel.draw(scale, seed=31, start=PCG64_BLOCK + 10, stop=PCG64_BLOCK + 110, generator="pcg64")
    child = np.random.SeedSequence(31).spawn(2)[1]
    want = np.random.Generator(np.random.PCG64(child)).standard_normal((110, 6))[10:]
    np.testing.assert_array_equal(got, scale * want)
