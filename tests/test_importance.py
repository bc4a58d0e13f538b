"""Rare failures by importance sampling.

Oracles:

- a linear model, where P(‖A δ‖ > r) is known exactly: the χ²₃ tail in closed form for an
  isotropic map, the generalized chi-square (:func:`ball_probability`) otherwise, for
  p_fail from 1e-3 to 1e-9;
- coverage of the 95 % interval over many seeds (the interval is honest, not only the mean);
- the machines' first-order chains against their exact first-order value;
- the nonlinear chain against plain Monte Carlo at a moderate p_fail.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy import stats

import allocator
from allocator.cli import main
from allocator.errors import AllocatorError
from allocator.prob import ball_probability
from allocator.synthesis import exact, importance, montecarlo
from tests.test_ndim import model_text

# Within 3.3 standard errors (99.9 %): a bias shows, a fixed seed's bad luck does not.
Z_CHECK = 3.3
P_FAILS = [1e-3, 1e-5, 1e-7, 1e-9]


def _linear(a: np.ndarray):
    return lambda delta: np.linalg.norm(delta @ a.T, axis=1)


def _radius_of(cov: np.ndarray, p_fail: float) -> float:
    """The radius whose exact first-order tail is ``p_fail`` (bisection on the exact CDF)."""
    lo, hi = 0.0, 10.0 * float(np.sqrt(np.trace(cov)))
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if 1.0 - ball_probability(cov, mid) > p_fail else (lo, mid)
    return 0.5 * (lo + hi)


def _se(est: importance.ImportanceEstimate) -> float:
    return (est.ci_fail[1] - est.ci_fail[0]) / (2 * 1.959964)


@pytest.mark.parametrize("p_fail", P_FAILS)
def test_isotropic_linear_model_against_the_chi_square_tail(p_fail: float) -> None:
    # ‖A δ‖² / σ² ~ χ²₃ when A has orthonormal rows scaled by σ: the tail is closed form.
    rng = np.random.default_rng(1)
    q, _ = np.linalg.qr(rng.standard_normal((7, 3)))
    a = 0.02 * q.T  # 3 x 7, singular values 0.02
    scale = np.ones(7)
    r = 0.02 * np.sqrt(stats.chi2.isf(p_fail, 3))
    truth = stats.chi2.sf((r / 0.02) ** 2, 3)
    est = importance.failure_probability(_linear(a), a, scale, r, samples=20_000, seed=3)
    assert abs(est.p_fail - truth) <= Z_CHECK * _se(est)
    # Isotropic: every weight is the same, only the margin slice is random (≈ 1/√N).
    assert _se(est) / truth < 0.01


@pytest.mark.parametrize("p_fail", P_FAILS)
def test_anisotropic_linear_model_against_the_generalized_chi_square(p_fail: float) -> None:
    rng = np.random.default_rng(2)
    u, _ = np.linalg.qr(rng.standard_normal((3, 3)))
    v, _ = np.linalg.qr(rng.standard_normal((9, 3)))
    a = u @ np.diag([0.03, 0.012, 0.004]) @ v.T
    scale = rng.uniform(0.5, 2.0, 9)
    cov = (a * scale**2) @ a.T
    r = _radius_of(cov, p_fail)
    truth = 1.0 - ball_probability(cov, r)
    assert truth == pytest.approx(p_fail, rel=1e-3)
    est = importance.failure_probability(_linear(a), a, scale, r, samples=100_000, seed=4)
    assert abs(est.p_fail - truth) <= Z_CHECK * _se(est)
    # The target of the issue: 10 % relative error (95 %) with the default sample count.
    assert est.relative_half_width <= 0.10
    assert 0 < est.ess <= est.samples and est.rank == 3


def test_the_interval_covers_the_truth_at_its_nominal_rate() -> None:
    a = np.array([[0.03, 0.0, 0.0, 0.01], [0.0, 0.015, 0.0, 0.0], [0.0, 0.0, 0.002, 0.0]])
    scale = np.ones(4)
    cov = a @ a.T
    r = 0.2
    truth = 1.0 - ball_probability(cov, r)
    assert 1e-10 < truth < 1e-8
    seeds = range(300)
    hits = 0
    for seed in seeds:
        est = importance.failure_probability(_linear(a), a, scale, r, samples=1000, seed=seed)
        hits += est.ci_fail[0] <= truth <= est.ci_fail[1]
    coverage = hits / len(seeds)
    # 300 seeds: a binomial sd of 1.3 % around 95 %; the band is about ±3.5 sd.
    assert 0.90 <= coverage <= 0.99, coverage


def test_same_seed_same_numbers_and_seeds_differ() -> None:
    a = np.diag([0.02, 0.01, 0.005])
    r = 0.12
    one = importance.failure_probability(_linear(a), a, np.ones(3), r, samples=50_000, seed=7)
    two = importance.failure_probability(_linear(a), a, np.ones(3), r, samples=50_000, seed=7)
    other = importance.failure_probability(_linear(a), a, np.ones(3), r, samples=50_000, seed=8)
    assert (one.p_fail, one.ci_fail, one.ess) == (two.p_fail, two.ci_fail, two.ess)
    assert one.p_fail != other.p_fail


def test_a_failure_inside_the_truncation_is_reported() -> None:
    # A chain 10 % larger than its first-order map fails where the proposal does not look:
    # the estimate is biased low, and says so.
    a = np.diag([0.02, 0.01, 0.005])
    r = 0.12
    with pytest.warns(RuntimeWarning, match="truncation"):
        est = importance.failure_probability(lambda d: 1.1 * np.linalg.norm(d @ a.T, axis=1), a, np.ones(3), r,
                                             samples=20_000, seed=1)
    assert est.min_radius_ratio < 1.0 - 0.5 * importance.DEFAULT_MARGIN
    # A wide enough margin removes the bias: the truth is the tail at r / 1.1.
    truth = 1.0 - ball_probability(1.21 * a @ a.T, r)
    wide = importance.failure_probability(lambda d: 1.1 * np.linalg.norm(d @ a.T, axis=1), a, np.ones(3), r,
                                          samples=100_000, seed=1, margin=0.2)
    assert abs(wide.p_fail - truth) <= Z_CHECK * _se(wide)


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> allocator.Machine:
    path = tmp_path_factory.mktemp("is") / "two_axis.toml"
    path.write_text(model_text(2))
    return allocator.load_model(path)


def _machines(written: allocator.Machine) -> list[allocator.Machine]:
    return [allocator.load_model(n) for n in ("shoe_last", "vmc_3axis", "five_axis")] + [written]


def _radius_for(machine, scheme, station, pose, p_fail: float) -> float:
    return _radius_of(exact.covariance(machine, scheme, station=station, pose=pose), p_fail)


def test_first_order_chain_of_every_machine_against_its_exact_value(written) -> None:
    for machine in _machines(written):
        scheme = next(iter(machine.schemes))
        crit = exact.critical_pose(machine, scheme, radius=0.05)
        r = _radius_for(machine, scheme, crit.station, crit.pose, 1e-6)
        est = importance.simulate(machine, scheme, station=crit.station, pose=crit.pose, radius=r,
                                  samples=30_000, seed=11, chain="first-order")
        assert est.p_fail_first_order == pytest.approx(1e-6, rel=1e-3)
        assert abs(est.p_fail - est.p_fail_first_order) <= Z_CHECK * _se(est), machine.name


def _against_plain_monte_carlo(machine: allocator.Machine, seed: int) -> importance.ImportanceEstimate:
    scheme = next(iter(machine.schemes))
    crit = exact.critical_pose(machine, scheme, radius=0.05)
    r = _radius_for(machine, scheme, crit.station, crit.pose, 5e-3)
    mc = montecarlo.simulate(machine, scheme, station=crit.station, pose=crit.pose, radius=r,
                             samples=2_000_000, seed=seed)
    est = importance.simulate(machine, scheme, station=crit.station, pose=crit.pose, radius=r,
                              samples=40_000, seed=seed)
    p_mc = 1.0 - mc.p
    se_mc = np.sqrt(p_mc * (1 - p_mc) / mc.samples)
    assert abs(est.p_fail - p_mc) <= Z_CHECK * np.hypot(se_mc, _se(est)), machine.name
    assert est.chain == "nonlinear" and est.p == pytest.approx(1.0 - est.p_fail)
    return est


def test_nonlinear_chain_against_plain_monte_carlo(written) -> None:
    for machine in (allocator.load_model("shoe_last"), written):
        assert not _against_plain_monte_carlo(machine, seed=5).correlated


def test_bad_input_is_one_clear_error() -> None:
    machine = allocator.load_model("vmc_3axis")
    pose = {"x": 0.0, "y": 0.0, "z": 0.0}
    with pytest.raises(AllocatorError, match="distribution 'uniform'; allowed: 'normal'"):
        importance.simulate(machine, "standard", station=1, pose=pose, distribution="uniform")
    with pytest.raises(AllocatorError, match="samples"):
        importance.simulate(machine, "standard", station=1, pose=pose, samples=1)
    with pytest.raises(AllocatorError, match="margin"):
        importance.simulate(machine, "standard", station=1, pose=pose, margin=1.5)
    with pytest.raises(AllocatorError, match="identically zero"):
        importance.failure_probability(lambda d: np.zeros(len(d)), np.zeros((3, 2)), np.ones(2), 0.1, samples=10)


def test_cli_method_is_json(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["simulate", "vmc_3axis", "--station", "1", "--pose", "x=0,y=0,z=0", "--radius", "0.05",
                 "--method", "is", "--samples", "20000", "--seed", "2", "--json"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    lib = importance.simulate(allocator.load_model("vmc_3axis"), "standard", station=1,
                              pose={"x": 0.0, "y": 0.0, "z": 0.0}, radius=0.05, samples=20_000, seed=2)
    assert data["p_fail"] == lib.p_fail and data["ci_fail"] == list(lib.ci_fail) and data["ess"] == lib.ess
    assert data["p"] == pytest.approx(1.0 - data["p_fail"])
    se = (data["ci_fail"][1] - data["ci_fail"][0]) / (2 * 1.959964)
    assert abs(data["p_fail"] - data["is"]["p_fail_first_order"]) <= Z_CHECK * se


def test_cli_uniform_with_is_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["simulate", "vmc_3axis", "--station", "1", "--pose", "x=0,y=0,z=0", "--method", "is",
                 "--distribution", "uniform"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "allowed: 'normal'" in err


def test_shaped_model_is_refused_not_ignored(tmp_path) -> None:
    # The proposal assumes normal errors: a model file that says otherwise must stop with
    # one line rather than give a number for another model.
    from allocator.model import builtin_models

    text = builtin_models()["vmc_3axis"].read_text(encoding="utf-8")
    pose = {"x": 0.0, "y": 0.0, "z": 0.0}
    shaped = tmp_path / "shaped.toml"
    shaped.write_text(text.replace('[components."y axis"]', '[components."y axis"]\ndistribution = "uniform"', 1),
                      encoding="utf-8")
    machine = allocator.load_model(shaped)
    with pytest.raises(AllocatorError, match=r"non-normal errors: distribution of 'y axis' \(uniform\)"):
        importance.simulate(machine, "standard", station=1, pose=pose, samples=1000, distribution="model")
    # "normal" overrides the shape, as in the other methods.
    assert importance.simulate(machine, "standard", station=1, pose=pose, samples=1000,
                               distribution="normal").samples == 1000
    # The shipped file has neither: "model" is the same as "normal".
    plain = allocator.load_model("vmc_3axis")
    a = importance.simulate(plain, "standard", station=1, pose=pose, samples=5000, seed=3, distribution="model")
    b = importance.simulate(plain, "standard", station=1, pose=pose, samples=5000, seed=3, distribution="normal")
    assert a.p_fail == b.p_fail and not a.correlated


def _factor(corr: np.ndarray) -> np.ndarray:
    lam, vec = np.linalg.eigh(corr)
    return vec * np.sqrt(np.clip(lam, 0.0, None))


@pytest.mark.parametrize("p_fail", [1e-3, 1e-6, 1e-9])
def test_correlated_linear_model_against_the_generalized_chi_square(p_fail: float) -> None:
    rng = np.random.default_rng(8)
    a = rng.standard_normal((3, 7)) * 0.01
    scale = rng.uniform(0.5, 2.0, 7)
    # ρ = 0.9 within {0, 1, 2}, ρ = -0.4 for the pair {3, 4}, 5 and 6 independent.
    corr = np.eye(7)
    corr[:3, :3] = 0.9 + 0.1 * np.eye(3)
    corr[3, 4] = corr[4, 3] = -0.4
    fac = _factor(corr)
    assert np.allclose(fac @ fac.T, corr)
    cov = (a * scale) @ corr @ (a * scale).T
    r = _radius_of(cov, p_fail)
    truth = 1.0 - ball_probability(cov, r)
    independent = 1.0 - ball_probability((a * scale**2) @ a.T, r)
    est = importance.failure_probability(_linear(a), a, scale, r, samples=100_000, seed=6, factor=fac)
    assert abs(est.p_fail - truth) <= Z_CHECK * _se(est)
    assert est.relative_half_width <= 0.10
    # The correlations matter here: ignoring them would be far outside the interval.
    assert abs(independent - truth) > 20 * _se(est)
    # F = I is the independent estimator, bit for bit.
    plain = importance.failure_probability(_linear(a), a, scale, r, samples=20_000, seed=6)
    same = importance.failure_probability(_linear(a), a, scale, r, samples=20_000, seed=6, factor=np.eye(7))
    assert plain.p_fail == pytest.approx(same.p_fail, rel=1e-12)


def test_a_bad_factor_is_one_clear_error() -> None:
    a = np.eye(3)
    with pytest.raises(AllocatorError, match=r"factor shape \(2, 2\) for 3 parameters"):
        importance.failure_probability(_linear(a), a, np.ones(3), 1.0, samples=100, factor=np.eye(2))


def _correlated(text: str, machine: allocator.Machine, tmp_path, name: str, rho: float = 0.8) -> allocator.Machine:
    # Every parameter of the component with the most parameters, correlated pairwise.
    comp = max(machine.components, key=lambda c: len(machine.components[c].parameters))
    path = tmp_path / f"{name}_corr.toml"
    path.write_text(text + f'\n[[correlations]]\ncomponents = ["{comp}"]\ncoefficient = {rho}\n', encoding="utf-8")
    return allocator.load_model(path)


def _correlated_machines(written: allocator.Machine, tmp_path) -> list[allocator.Machine]:
    from allocator.model import builtin_models

    texts = {n: builtin_models()[n].read_text(encoding="utf-8") for n in ("shoe_last", "vmc_3axis", "five_axis")}
    out = [_correlated(t, allocator.load_model(n), tmp_path, n) for n, t in texts.items()]
    return out + [_correlated(model_text(2), written, tmp_path, "written")]


def test_correlated_machines_first_order_chain_against_their_exact_value(written, tmp_path) -> None:
    for machine in _correlated_machines(written, tmp_path):
        assert machine.correlations, machine.name
        scheme = next(iter(machine.schemes))
        crit = exact.critical_pose(machine, scheme, radius=0.05)
        r = _radius_for(machine, scheme, crit.station, crit.pose, 1e-6)
        est = importance.simulate(machine, scheme, station=crit.station, pose=crit.pose, radius=r,
                                  samples=30_000, seed=12, chain="first-order")
        # Its first-order value is the exact one of the correlated model, not of the independent one.
        assert est.correlated and est.p_fail_first_order == pytest.approx(1e-6, rel=1e-3), machine.name
        assert abs(est.p_fail - est.p_fail_first_order) <= Z_CHECK * _se(est), machine.name


def test_correlated_nonlinear_chain_against_plain_monte_carlo(written, tmp_path) -> None:
    for machine in _correlated_machines(written, tmp_path)[1::3]:  # vmc_3axis and the written machine
        assert _against_plain_monte_carlo(machine, seed=7).correlated


def test_cli_method_is_on_a_correlated_model(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    from allocator.model import builtin_models

    text = builtin_models()["vmc_3axis"].read_text(encoding="utf-8")
    machine = _correlated(text, allocator.load_model("vmc_3axis"), tmp_path, "cli")
    path = tmp_path / "cli_corr.toml"
    code = main(["simulate", str(path), "--station", "1", "--pose", "x=0,y=0,z=0", "--radius", "0.05",
                 "--method", "is", "--samples", "20000", "--seed", "2", "--json"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    cov = exact.covariance(machine, "standard", station=1, pose={"x": 0.0, "y": 0.0, "z": 0.0})
    assert data["is"]["correlated"] is True
    assert data["is"]["p_fail_first_order"] == pytest.approx(1.0 - ball_probability(cov, 0.05), rel=1e-9)


def test_a_singular_correlation_samples_only_its_directions(tmp_path) -> None:
    # ρ = 1 over every parameter: one direction of error. The factor's columns beyond the
    # first are exactly zero, so the proposal samples one direction, not three.
    from allocator.model import builtin_models
    from allocator.model.correlations import correlation_factor

    text = builtin_models()["vmc_3axis"].read_text(encoding="utf-8")
    path = tmp_path / "rank_one.toml"
    path.write_text(text + '\n[[correlations]]\nparameters = ["*"]\ncoefficient = 1.0\n', encoding="utf-8")
    machine = allocator.load_model(path)
    pose = {"x": 0.0, "y": 0.0, "z": 0.0}
    model = allocator.error_model(machine, 1)
    fac = correlation_factor(machine, model.parameters)
    assert np.count_nonzero(np.abs(fac).sum(axis=0)) == 1
    assert np.allclose(fac @ fac.T, 1.0)
    r = _radius_for(machine, "standard", 1, pose, 1e-5)
    est = importance.simulate(machine, "standard", station=1, pose=pose, radius=r, samples=20_000, seed=1,
                              chain="first-order")
    assert est.rank == 1 and est.correlated
    assert est.p_fail_first_order == pytest.approx(1e-5, rel=1e-3)
    assert abs(est.p_fail - est.p_fail_first_order) <= Z_CHECK * _se(est)
    # One direction sampled: the interval is that of a one-dimensional tail (≈ 0.6 % at
    # 20 000 samples), where the ~1e-8 columns of a rounded factor had tripled it.
    assert est.relative_half_width < 0.02
