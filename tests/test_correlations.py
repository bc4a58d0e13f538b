"""Correlated error parameters: ``[[correlations]]`` in the model file, the exact P, Monte Carlo, allocation.

Oracles: covariances assembled pair by pair from the groups as written in the test (not
from the library's correlation matrix), the independent sphere integral of test_synthesis,
large correlated Monte Carlo on the nonlinear chain with a Wilson interval, sample
correlations of the drawn errors, and brute-force enumeration of every grade assignment on
the correlated first-order P.
"""

from __future__ import annotations

import copy
import fnmatch
import itertools
from typing import Any, Mapping

import numpy as np
import pytest

from allocator import synthesis
from allocator.allocation import correlated
from allocator.allocation.design import allocate, component_cost, scheme_cost
from allocator.cli import main
from allocator.errors import ModelError
from allocator.kinematics.errormodel import error_model
from allocator.model import Machine, machine_from_dict
from allocator.model.tolerances import sigmas
from allocator.prob import ball_probability, wilson_interval
from allocator.synthesis import montecarlo

from .test_synthesis import sphere_cdf

ALL6 = ["ex", "ey", "ez", "ax", "ay", "az"]

# A small XY stage under a fixed head, written here: 5 x 5 x 5 grade assignments.
XY: dict[str, Any] = {
    "machine": {"name": "xy stage test machine", "base": "bed"},
    "variables": {"x": {"kind": "length", "range": [-100, 100]}, "y": {"kind": "length", "range": [-80, 80]}},
    "bodies": {
        "xs": {"parent": "bed", "joint": "prismatic", "axis": [1, 0, 0], "variable": "x", "errors": {"mot": ALL6}},
        "ys": {"parent": "xs", "joint": "prismatic", "axis": [0, 1, 0], "variable": "y",
               "translation": [0, 0, 50], "errors": {"mot": ALL6}},
        "head": {"parent": "bed", "joint": "fixed", "translation": [0, 0, 300],
                 "errors": {"pos": ["ex", "ey", "ez", "ax", "ay"]}},
    },
    "stations": [{"name": "spot", "part": "ys", "tool": "head", "tool_point": [0, 0, -200]}],
    "components": {
        name: {"grades": [3, 7], "cost": {"model": "reciprocal", "a": a, "b": 10 * a}, "governs": [
            {"parameters": [f"{joint}.e*"], "table": table, "size": size},
            {"parameters": [f"{joint}.a*"], "table": "gbt1184_B3", "size": 200.0, "span": 150.0}]}
        for name, joint, table, size, a in [("x rail", "bed-xs.mot", "gbt1184_B1", 400.0, 100.0),
                                             ("y rail", "xs-ys.mot", "gbt1184_B1", 300.0, 120.0),
                                             ("head", "bed-head.pos", "gbt1184_B4", 80.0, 90.0)]
    },
    "schemes": {"nominal": {"x rail": 5, "y rail": 5, "head": 5}},
    "budget": {"scheme": "nominal", "fraction": 1.0},
}
XY_POSE = {"x": 80.0, "y": -60.0}
SHOE_POSE = {"z": 350.0, "x": -150.0, "c": 30.0}


def xy(groups: list[dict] | None = None, **edits: Any) -> Machine:
    data = copy.deepcopy(XY)
    if groups is not None:
        data["correlations"] = groups
    data.update(edits)
    return machine_from_dict(data, source="xy_test.toml")


def shoe(shoe_last_dict: dict, groups: list[dict]) -> Machine:
    data = copy.deepcopy(shoe_last_dict)
    data["correlations"] = groups
    return machine_from_dict(data, source="shoe_last_corr.toml")


def hand_correlation(machine: Machine, groups: list[dict], parameters: list[str]) -> np.ndarray:
    """ρ of every pair, from the groups as the test wrote them (patterns or components)."""
    c = np.eye(len(parameters))
    for g in groups:
        if "components" in g:
            members = {p for comp in g["components"] for p in machine.components[comp].parameters}
        else:
            members = {p for p in parameters if any(fnmatch.fnmatchcase(p, pat) for pat in g["parameters"])}
        for i, a in enumerate(parameters):
            for j, b in enumerate(parameters):
                if i != j and a in members and b in members:
                    c[i, j] = g["coefficient"]
    return c


def hand_covariance(machine: Machine, groups: list[dict], grades, station, pose) -> np.ndarray:
    """Σ = Σ_k Σ_l ρ_kl σ_k σ_l J_k J_lᵀ, pair by pair."""
    model = error_model(machine, station)
    jac = model.jacobian(pose)
    params = list(model.parameters)
    sd = sigmas(machine, grades)
    rho = hand_correlation(machine, groups, params)
    cov = np.zeros((3, 3))
    for k, a in enumerate(params):
        for m, b in enumerate(params):
            if rho[k, m]:
                cov += rho[k, m] * sd[a] * sd[b] * np.outer(jac[:, k], jac[:, m])
    return cov


# -- loading and validation --------------------------------------------------------------

def test_groups_load_by_pattern_and_by_component(shoe_last_dict: dict) -> None:
    m = shoe(shoe_last_dict, [{"parameters": ["a1-a2.pos.a?"], "coefficient": 0.5},
                              {"components": ["worm gear"], "coefficient": -0.1, "description": "one hob"}])
    a, b = m.correlations
    assert a.parameters == ("a1-a2.pos.ax", "a1-a2.pos.ay", "a1-a2.pos.az") and a.coefficient == 0.5
    assert set(b.parameters) == set(m.components["worm gear"].parameters) and b.key == "correlations[1]"


BAD = [
    ("no match", [{"parameters": ["nope.*"], "coefficient": 0.5}], "correlations[0].parameters", "nope.*"),
    ("rho > 1", [{"parameters": ["a1-a2.pos.a?"], "coefficient": 1.5}], "correlations[0].coefficient", "<= 1"),
    ("rho < -1", [{"parameters": ["a1-a2.pos.a?"], "coefficient": -2}], "correlations[0].coefficient", ">= -1"),
    ("both keys", [{"parameters": ["a1-a2.pos.a?"], "components": ["worm gear"], "coefficient": 0.1}],
     "correlations[0]", "exactly one"),
    ("one parameter", [{"parameters": ["a1-a2.pos.ax"], "coefficient": 0.1}], "correlations[0].parameters",
     "at least two"),
    ("unknown component", [{"components": ["spindle"], "coefficient": 0.1}], "correlations[0].components", "spindle"),
    ("unknown key", [{"parameters": ["a1-a2.pos.a?"], "coefficient": 0.1, "rho": 1}], "correlations[0].rho", "unknown"),
    ("pair twice", [{"parameters": ["a1-a2.pos.a?"], "coefficient": 0.1},
                    {"parameters": ["a1-a2.pos.ax", "a1-a2.pos.ay"], "coefficient": 0.2}], "correlations[1]",
     "correlations[0]"),
    # Three parameters at ρ = -0.9: smallest eigenvalue 1 + 2ρ = -0.8.
    ("not PSD", [{"parameters": ["a1-a2.pos.a?"], "coefficient": -0.9}], "correlations[0].coefficient", "-0.8"),
    # Each pair is PSD alone; together (1, -1, 1) gives 3 - 5.4 < 0.
    ("joint not PSD", [{"parameters": ["a1-a2.pos.ax", "a1-a2.pos.ay"], "coefficient": 0.9},
                       {"parameters": ["a1-a2.pos.ay", "a1-a2.pos.az"], "coefficient": 0.9},
                       {"parameters": ["a1-a2.pos.ax", "a1-a2.pos.az"], "coefficient": -0.9}],
     "correlations[0], correlations[1], correlations[2]", "smallest eigenvalue -0.8 "),
]


@pytest.mark.parametrize("case,groups,key,words", BAD, ids=[b[0] for b in BAD])
def test_bad_correlations_are_one_line(shoe_last_dict: dict, case: str, groups, key: str, words: str) -> None:
    with pytest.raises(ModelError) as info:
        shoe(shoe_last_dict, groups)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith("shoe_last_corr.toml: " + key + ":"), msg
    assert words in msg, msg


def test_joint_eigenvalue_in_the_message_is_the_true_one() -> None:
    c = np.array([[1, 0.9, -0.9], [0.9, 1, 0.9], [-0.9, 0.9, 1]])
    assert round(float(np.linalg.eigvalsh(c).min()), 6) == -0.8


def test_check_command_exits_2_on_a_non_psd_group(tmp_path, capsys) -> None:
    from allocator.model import builtin_models

    text = builtin_models()["shoe_last"].read_text(encoding="utf-8")
    path = tmp_path / "bad_corr.toml"
    path.write_text(text + '\n[[correlations]]\nparameters = ["o-b1.mot.e?"]\ncoefficient = -0.75\n', encoding="utf-8")
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err
    assert str(path) in lines[0] and "correlations[0]" in lines[0] and "-0.5" in lines[0]


# -- exact probability -------------------------------------------------------------------

GROUPS_SHOE = [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": 0.8},
               {"parameters": ["o-b1.pos.a?"], "coefficient": -0.6}]
GROUPS_XY = [{"parameters": ["bed-xs.mot.a?"], "coefficient": 0.7},
             {"parameters": ["bed-xs.mot.az", "xs-ys.mot.az"], "coefficient": -0.5}]


def test_covariance_matches_the_pairwise_sum(shoe_last_dict: dict) -> None:
    m = shoe(shoe_last_dict, GROUPS_SHOE)
    want = hand_covariance(m, GROUPS_SHOE, m.schemes["primary"], "1", SHOE_POSE)
    got = synthesis.covariance(m, "primary", station="1", pose=SHOE_POSE)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-18)
    mx = xy(GROUPS_XY)
    want = hand_covariance(mx, GROUPS_XY, mx.schemes["nominal"], "spot", XY_POSE)
    np.testing.assert_allclose(synthesis.covariance(mx, "nominal", station="spot", pose=XY_POSE), want,
                               rtol=1e-12, atol=1e-18)
    p = synthesis.probability(m, "primary", station="1", pose=SHOE_POSE)
    oracle = sphere_cdf(np.linalg.eigvalsh(hand_covariance(m, GROUPS_SHOE, m.schemes["primary"], "1", SHOE_POSE)),
                        0.05 ** 2)
    assert abs(p - oracle) < 1e-7


def test_vectorised_poses_and_critical_search_use_the_correlations(shoe_last_dict: dict) -> None:
    m = shoe(shoe_last_dict, GROUPS_SHOE)
    poses = np.array([m.pose_vector(SHOE_POSE), m.pose_vector({"z": 100.0, "x": 20.0, "c": 200.0})])
    many = synthesis.probabilities_on_poses(m, "primary", "1", poses, 0.05)
    one = [synthesis.probability(m, "primary", station="1", pose=m.pose_mapping(q)) for q in poses]
    np.testing.assert_allclose(many, one, rtol=1e-12)
    crit = synthesis.critical_pose(m, "primary", stations=["1"])
    assert abs(crit.probability - synthesis.probability(m, "primary", station="1", pose=crit.pose)) < 1e-12


def test_zero_coefficient_is_the_independent_model_exactly(shoe_last_dict: dict, shoe_last: Machine) -> None:
    zero = shoe(shoe_last_dict, [{**g, "coefficient": 0.0} for g in GROUPS_SHOE])
    for st in ("1", "4"):
        assert np.array_equal(synthesis.covariance(zero, "primary", station=st, pose=SHOE_POSE),
                              synthesis.covariance(shoe_last, "primary", station=st, pose=SHOE_POSE))
    a = montecarlo.simulate(zero, "primary", station="1", pose=SHOE_POSE, samples=50_000, seed=5)
    b = montecarlo.simulate(shoe_last, "primary", station="1", pose=SHOE_POSE, samples=50_000, seed=5)
    assert a.hits == b.hits
    da = allocate(zero, mc_samples=0, with_relaxation=False)
    db = allocate(shoe_last, mc_samples=0, with_relaxation=False)
    assert da.grades == db.grades and da.probability == db.probability and da.exact


# -- Monte Carlo -------------------------------------------------------------------------

@pytest.mark.parametrize("which", ["shoe_last", "xy"])
def test_correlated_monte_carlo_agrees_with_correlated_exact(shoe_last_dict: dict, shoe_last: Machine,
                                                             which: str) -> None:
    if which == "shoe_last":
        m, plain, grades, st, pose = shoe(shoe_last_dict, GROUPS_SHOE), shoe_last, "primary", "1", SHOE_POSE
    else:
        m, plain, grades, st, pose = xy(GROUPS_XY), xy(), "nominal", "spot", XY_POSE
    radius = 0.05 if which == "shoe_last" else float(np.sqrt(np.trace(
        synthesis.covariance(m, grades, station=st, pose=pose))))
    exact = synthesis.probability(m, grades, station=st, pose=pose, radius=radius)
    independent = synthesis.probability(plain, grades, station=st, pose=pose, radius=radius)
    n = 400_000
    est = montecarlo.simulate(m, grades, station=st, pose=pose, radius=radius, samples=n, seed=11)
    lo, hi = wilson_interval(est.hits, n, confidence=0.999)
    assert lo <= exact <= hi, (exact, lo, hi)
    # The test can fail: the correlations move P well outside the interval.
    assert not lo <= independent <= hi, (independent, lo, hi)
    again = montecarlo.simulate(m, grades, station=st, pose=pose, radius=radius, samples=n, seed=11)
    assert again.hits == est.hits


@pytest.mark.parametrize("distribution", ["normal", "uniform"])
def test_joint_monte_carlo_draws_the_correlated_errors(shoe_last_dict: dict, shoe_last: Machine,
                                                       distribution: str) -> None:
    from allocator.synthesis import orientation

    m = shoe(shoe_last_dict, GROUPS_SHOE)
    n = 200_000
    theta = 150e-6
    est = orientation.joint_monte_carlo(m, "primary", station="1", pose=SHOE_POSE, radius=0.05, angle_limit=theta,
                                        samples=n, seed=4, distribution=distribution)
    # Its marginal of the same draws is simulate's correlated estimate (same transform).
    ref = montecarlo.simulate(m, "primary", station="1", pose=SHOE_POSE, radius=0.05, samples=n, seed=4,
                              distribution=distribution)
    lo, hi = wilson_interval(int(round(est.p_position * n)), n, confidence=0.999)
    r_lo, r_hi = wilson_interval(ref.hits, n, confidence=0.999)
    assert lo <= r_hi and r_lo <= hi, (est.p_position, ref.p)
    if distribution == "normal":
        exact = synthesis.probability(m, "primary", station="1", pose=SHOE_POSE, radius=0.05)
        independent = synthesis.probability(shoe_last, "primary", station="1", pose=SHOE_POSE, radius=0.05)
        assert lo <= exact <= hi, (exact, lo, hi)
        assert not lo <= independent <= hi, (independent, lo, hi)
        # The tilt marginal: the (linear) tilt probability with the correlations, within its interval.
        tilt = orientation.tilt_probability(m, "primary", station="1", pose=SHOE_POSE, angle_limit=theta)
        t_lo, t_hi = wilson_interval(int(round(est.p_tilt * n)), n, confidence=0.999)
        assert t_lo <= tilt <= t_hi, (tilt, t_lo, t_hi)
    again = orientation.joint_monte_carlo(m, "primary", station="1", pose=SHOE_POSE, radius=0.05, angle_limit=theta,
                                          samples=n, seed=4, distribution=distribution)
    assert again.hits == est.hits


def test_variance_contributions_take_the_correlations(shoe_last_dict: dict, shoe_last: Machine) -> None:
    from allocator.analysis import sensitivity

    m = shoe(shoe_last_dict, GROUPS_SHOE)
    vc = sensitivity.variance_contributions(m, "1", SHOE_POSE, "primary")
    cov = synthesis.covariance(m, "primary", station="1", pose=SHOE_POSE)
    plain = sensitivity.variance_contributions(shoe_last, "1", SHOE_POSE, "primary")
    # The shares add up to the correlated trace, which the independent one misses.
    assert vc.total == pytest.approx(np.trace(cov), rel=1e-12)
    assert abs(plain.total - np.trace(cov)) > 1e-3 * np.trace(cov)
    assert sum(vc.by_parameter.values()) == pytest.approx(100.0, abs=1e-9)
    # Each share is its row of Σ_km σ_k σ_m C_km J_k·J_m, by hand.
    model = error_model(m, "1")
    params = list(model.parameters)
    rho = hand_correlation(m, GROUPS_SHOE, params)
    sd = sigmas(m, "primary")
    d = np.array([sd[p] for p in params])
    jac = model.jacobian(SHOE_POSE)
    rows = [sum(d[k] * d[j] * rho[k, j] * float(jac[:, k] @ jac[:, j]) for j in range(len(params)))
            for k in range(len(params))]
    assert [vc.by_parameter[p] for p in params] == pytest.approx(list(100.0 * np.array(rows) / np.trace(cov)),
                                                                 rel=1e-9, abs=1e-12)
    # Strongly anti-correlated partners cancel: a share goes negative, still summing to the
    # trace, and the ranking goes by size, so that it is not pushed to the end.
    anti = shoe(shoe_last_dict, [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": -0.95}])
    av = sensitivity.variance_contributions(anti, "1", SHOE_POSE, "primary")
    assert av.by_parameter["o-a1.pos.az"] < 0
    assert av.total == pytest.approx(np.trace(synthesis.covariance(anti, "primary", station="1", pose=SHOE_POSE)),
                                     rel=1e-12)
    sizes = [abs(v) for _, v in av.ranking()]
    assert sizes == sorted(sizes, reverse=True) and len(sizes) == len(params)
    # A coefficient of zero gives the independent shares exactly.
    zero = shoe(shoe_last_dict, [{**g, "coefficient": 0.0} for g in GROUPS_SHOE])
    assert sensitivity.variance_contributions(zero, "1", SHOE_POSE, "primary").by_parameter == plain.by_parameter


def test_drawn_errors_have_the_group_correlation(shoe_last_dict: dict) -> None:
    m = shoe(shoe_last_dict, GROUPS_SHOE)
    n = 200_000
    deltas, _ = montecarlo.sample_errors(m, "primary", station="1", pose=SHOE_POSE, samples=n, seed=3)
    sd = sigmas(m, "primary")
    names = list(deltas)
    rho = hand_correlation(m, GROUPS_SHOE, names)
    x = np.stack([deltas[p] for p in names], axis=1)
    sample = np.corrcoef(x, rowvar=False)
    assert np.abs(sample - rho).max() < 5 / np.sqrt(n)
    np.testing.assert_allclose(x.std(axis=0), [sd[p] for p in names], rtol=5 / np.sqrt(n))


# -- allocation --------------------------------------------------------------------------

def brute_force_correlated(machine: Machine, groups: list[dict], constraints, target: float,
                           radius: float) -> tuple[float, dict[str, int]]:
    """Least cost over every assignment of the correlated P at the constraint poses."""
    names = list(machine.components)
    ranges = [machine.components[c].grade_values for c in names]
    jacs, rhos, params = [], [], []
    for st, pose in constraints:
        model = error_model(machine, st)
        jacs.append(model.jacobian(pose))
        params.append(list(model.parameters))
        rhos.append(hand_correlation(machine, groups, list(model.parameters)))
    # σ of every parameter per component and grade (each parameter has one component).
    first = {c: r[0] for c, r in zip(names, ranges)}
    tables = []
    for c, r in zip(names, ranges):
        own = set(machine.components[c].parameters)
        tables.append([{p: v for p, v in sigmas(machine, {**first, c: g}).items() if p in own} for g in r])
    combos = list(itertools.product(*[range(len(r)) for r in ranges]))
    idx = np.array(combos)
    ok = np.ones(len(combos), dtype=bool)
    for jac, rho, ps in zip(jacs, rhos, params):
        d = np.zeros((len(combos), len(ps)))
        for j, tab in enumerate(tables):
            per_grade = np.array([[t.get(p, 0.0) for p in ps] for t in tab])
            d += per_grade[idx[:, j]]
        scaled = jac[None] * d[:, None, :]
        cov = scaled @ rho @ np.swapaxes(scaled, 1, 2)
        ok &= np.asarray(ball_probability(cov, radius)) >= target
    # Ranked by the cost above each component's cheapest grade (exact differences of nearby
    # floats), so that a fixed cost per component does not round the premiums away.
    own = [np.array([component_cost(machine.components[c], g) for g in r]) for c, r in zip(names, ranges)]
    premiums = [o - o.min() for o in own]
    best = (np.inf, None)
    for combo in idx[ok]:
        premium = sum(float(pr[k]) for pr, k in zip(premiums, combo))
        # Relative: an absolute 1e-9 had kept a dearer assignment with costs ×1e-12.
        if premium < best[0] * (1.0 - 1e-12):
            best = (premium, {c: r[k] for c, r, k in zip(names, ranges, combo)})
    return scheme_cost(machine, best[1]), best[1]


WITHIN_SHOE = [{"parameters": ["a1-a2.pos.a?"], "coefficient": 0.7}]


def test_within_component_allocation_is_exact_and_matches_brute_force(shoe_last_dict: dict,
                                                                        shoe_last: Machine) -> None:
    m = shoe(shoe_last_dict, WITHIN_SHOE)
    d = allocate(m, mc_samples=0, with_relaxation=False)
    assert d.exact and d.optimal and d.correlations["clusters"][0]["exact"]
    cost, grades = brute_force_correlated(m, WITHIN_SHOE, d.constraints, 0.667, 0.05)
    assert d.grades == grades and abs(d.cost - cost) < 1e-9
    # The modes carry the correlation: P differs from the independent one at the same grades.
    st, pose = d.constraints[0]
    assert abs(synthesis.probability(m, d.grades, station=st, pose=pose)
               - synthesis.probability(shoe_last, d.grades, station=st, pose=pose)) > 1e-3


def test_within_component_allocation_on_the_test_machine(tmp_path) -> None:
    groups = [{"parameters": ["bed-xs.mot.a?"], "coefficient": 0.9}]
    m = xy(groups)
    radius = 0.02
    d = allocate(m, target=0.9, radius=radius, mc_samples=0, with_relaxation=False)
    assert d.exact
    assert brute_force_correlated(m, groups, d.constraints, 0.9, radius)[1] == d.grades


def test_across_components_is_not_exact_but_enumerated_to_the_optimum(shoe_last_dict: dict) -> None:
    groups = [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": -0.8}]
    m = shoe(shoe_last_dict, groups)
    d = allocate(m, mc_samples=0, with_relaxation=False)
    assert not d.exact and "'x guide rail'" in d.correlations["reason"] and "'z guide rail'" in d.correlations["reason"]
    cost, grades = brute_force_correlated(m, groups, d.constraints, 0.667, 0.05)
    assert d.grades == grades and abs(d.cost - cost) < 1e-9 and d.optimal
    assert d.to_dict()["exact"] is False


def test_across_components_without_enumeration_is_feasible_and_bounded(shoe_last_dict: dict, monkeypatch) -> None:
    monkeypatch.setattr(correlated, "ENUMERATION_LIMIT", 0)
    groups = [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": 0.8}]
    m = shoe(shoe_last_dict, groups)
    d = allocate(m, mc_samples=0, with_relaxation=False)
    assert not d.exact
    best, _ = brute_force_correlated(m, groups, d.constraints, 0.667, 0.05)
    lb = d.allocation.lower_bound
    assert lb <= best + 1e-9 <= d.cost + 2e-9
    # Verified feasible on the true correlated P at every constraint and at its critical pose.
    for st, pose in d.constraints:
        cov = hand_covariance(m, groups, d.grades, st, pose)
        assert float(ball_probability(cov, 0.05)) >= 0.667 - 1e-12
    assert d.probability >= 0.667 - 1e-12
    if d.cost > lb + 1e-6:
        assert not d.optimal and "not proven" in d.allocation.status


def _with_fixed_costs(shoe_last_dict: dict, unit: float, fixed: float) -> dict:
    data = copy.deepcopy(shoe_last_dict)
    for c in data["components"].values():
        c["cost"]["a"] = c["cost"]["a"] * unit + fixed
        c["cost"]["b"] = c["cost"]["b"] * unit
    return data


def test_a_fixed_cost_per_component_keeps_the_correlated_optimum(shoe_last_dict: dict) -> None:
    # Assignments were ranked by differences of totals: with 1e14 on every component and
    # premiums of ~1e-3, the enumeration returned grades 0.33 above the fixed total where
    # 0.14 passes.
    groups = [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": -0.8}]
    m = shoe(_with_fixed_costs(shoe_last_dict, 1e-4, 1e14), groups)
    d = allocate(m, mc_samples=0, with_relaxation=False)
    cost, grades = brute_force_correlated(m, groups, d.constraints, 0.667, 0.05)
    assert d.grades == grades and d.cost == cost and d.optimal


def test_a_fixed_cost_per_component_leaves_no_saving_in_the_improved_design(shoe_last_dict: dict,
                                                                           monkeypatch) -> None:
    # Without enumeration the design is loosened one grade at a time while the true P
    # passes. Savings taken as differences of totals of 5e14 were 0 where one component
    # saved 0.016, and the loosening stopped with every component still able to loosen.
    monkeypatch.setattr(correlated, "ENUMERATION_LIMIT", 0)
    groups = [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": -0.8}]
    m = shoe(_with_fixed_costs(shoe_last_dict, 1e-4, 1e14), groups)
    d = allocate(m, mc_samples=0, with_relaxation=False)

    def passes(grades) -> bool:
        return all(float(ball_probability(hand_covariance(m, groups, grades, st, pose), 0.05)) >= 0.667
                   for st, pose in d.constraints)

    assert passes(d.grades)
    for c, g in d.grades.items():
        comp = m.components[c]
        looser = [v for v in comp.grade_values if v > g]
        if looser and component_cost(comp, min(looser)) < component_cost(comp, g):
            assert not passes({**d.grades, c: min(looser)}), c


@pytest.mark.parametrize("unit, fixed", [(1e-3, 0.0), (1e-3, 1e14)])
def test_a_fixed_cost_per_component_proves_no_dearer_correlated_design(shoe_last_dict: dict, monkeypatch,
                                                                       unit: float, fixed: float) -> None:
    # The lambda_min bound proves the design when it meets the design's cost. Compared as
    # totals of 5e14, the rounding (~1.1) had closed a gap of 0.11 in premiums of ~1.2 and
    # called a design 9 % dearer than the optimum "optimal (bounds meet)".
    monkeypatch.setattr(correlated, "ENUMERATION_LIMIT", 0)
    groups = [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": -0.8}]
    m = shoe(_with_fixed_costs(shoe_last_dict, unit, fixed), groups)
    d = allocate(m, mc_samples=0, with_relaxation=False)
    result = d.allocation
    best_cost, best = brute_force_correlated(m, groups, d.constraints, 0.667, 0.05)

    def premium(grades) -> float:
        return sum(component_cost(m.components[c], g) - min(component_cost(m.components[c], v)
                                                            for v in m.components[c].grade_values)
                   for c, g in grades.items())

    dearer = premium(result.grades) - premium(best)
    assert dearer > 0.05  # the improved surrogate design is not the optimum here
    assert not result.optimal and "not proven" in result.status
    assert result.lower_bound <= best_cost <= result.cost and result.gap >= 0.0


def test_one_component_with_two_scales_is_not_exact() -> None:
    # ey (straightness table) and az (parallelism table over a span) scale differently
    # between grades; the plan must say so whenever the ratios differ.
    m = xy([{"parameters": ["bed-xs.mot.ey", "bed-xs.mot.az"], "coefficient": 0.9}])
    bands = [sigmas(m, {"x rail": g, "y rail": 5, "head": 5}) for g in range(3, 8)]
    ratios = [b["bed-xs.mot.ey"] / b["bed-xs.mot.az"] for b in bands]
    assert np.ptp(ratios) > 1e-3 * ratios[0]
    d = allocate(m, target=0.9, radius=0.02, mc_samples=0, with_relaxation=False)
    assert not d.exact and "scale differently" in d.correlations["reason"] and "'x rail'" in d.correlations["reason"]
    groups = [{"parameters": ["bed-xs.mot.ey", "bed-xs.mot.az"], "coefficient": 0.9}]
    assert brute_force_correlated(m, groups, d.constraints, 0.9, 0.02)[1] == d.grades


@pytest.mark.parametrize("name", ["vmc_3axis", "five_axis"])
def test_builtin_models_take_correlations(name: str) -> None:
    from .conftest import parsed_model

    data = parsed_model(name)
    comps = list(data["components"])[:2]
    groups = [{"components": comps, "coefficient": 0.6}]
    data["correlations"] = groups
    m = machine_from_dict(data, source=f"{name}_corr.toml")
    plain = machine_from_dict(parsed_model(name), source=f"{name}.toml")
    grades = next(iter(m.schemes))
    crit = synthesis.critical_pose(m, grades)
    want = hand_covariance(m, groups, m.schemes[grades], crit.station, crit.pose)
    np.testing.assert_allclose(synthesis.covariance(m, grades, station=crit.station, pose=crit.pose), want,
                               rtol=1e-12, atol=1e-18)
    radius = float(np.sqrt(np.trace(want)))
    exact = synthesis.probability(m, grades, station=crit.station, pose=crit.pose, radius=radius)
    n = 200_000
    est = montecarlo.simulate(m, grades, station=crit.station, pose=crit.pose, radius=radius, samples=n, seed=4)
    lo, hi = wilson_interval(est.hits, n, confidence=0.999)
    assert lo <= exact <= hi, (exact, lo, hi)
    independent = synthesis.probability(plain, grades, station=crit.station, pose=crit.pose, radius=radius)
    assert abs(independent - exact) > 1e-4
    if name == "vmc_3axis":
        # 7^4 assignments: the non-exact route enumerates them; so does the oracle.
        d = allocate(m, mc_samples=0, with_relaxation=False)
        assert not d.exact and d.optimal
        assert brute_force_correlated(m, groups, d.constraints, 0.667, 0.05)[1] == d.grades


def test_tilt_covariance_and_angle_limited_allocation_use_the_correlations(shoe_last_dict: dict) -> None:
    from allocator.synthesis import orientation

    groups = [{"parameters": ["a2-t1.pos.a?"], "coefficient": 0.8}]
    m = shoe(shoe_last_dict, groups)
    model = error_model(m, "1")
    tilt = model.tilt_jacobian(SHOE_POSE)
    params = list(model.parameters)
    sd = sigmas(m, "primary")
    rho = hand_correlation(m, groups, params)
    d = np.array([sd[p] for p in params])
    want = sum(rho[k, l] * d[k] * d[l] * np.outer(tilt[:, k], tilt[:, l])
               for k in range(len(params)) for l in range(len(params)) if rho[k, l])
    got = orientation.tilt_covariance(m, "primary", station="1", pose=SHOE_POSE)
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-24)
    res = allocate(m, angle_limit=250e-6, mc_samples=0, with_relaxation=False)
    assert res.exact and res.joint_bound >= 0.667 - 1e-9


def test_allocate_command_reports_the_exactness(tmp_path, capsys) -> None:
    import json

    from allocator.model import builtin_models

    text = builtin_models()["shoe_last"].read_text(encoding="utf-8")
    path = tmp_path / "corr.toml"
    path.write_text(text + '\n[[correlations]]\nparameters = ["a1-a2.pos.az", "o-a1.pos.az"]\ncoefficient = 0.8\n',
                    encoding="utf-8")
    assert main(["allocate", str(path), "--samples", "0"]) == 0
    out = capsys.readouterr().out
    assert "not exact" in out and "'x guide rail'" in out
    assert main(["allocate", str(path), "--samples", "0", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["exact"] is False and data["correlations"]["clusters"][0]["exact"] is False
    m = machine_from_dict(__import__("tomllib").loads(path.read_text(encoding="utf-8")), source=str(path))
    st, pose = data["constraints"][0]["station"], data["constraints"][0]["pose"]
    assert data["grades"] == brute_force_correlated(
        m, [{"parameters": ["a1-a2.pos.az", "o-a1.pos.az"], "coefficient": 0.8}],
        [(c["station"], c["pose"]) for c in data["constraints"]], 0.667, 0.05)[1]
    assert st and pose
