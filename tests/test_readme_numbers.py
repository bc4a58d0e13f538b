"""The README's numbers agree with the committed records, and the records with the code."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

import allocator
from allocator import synthesis
from allocator.allocation import design
from allocator.report import paper
from allocator.synthesis import montecarlo

ROOT = Path(__file__).resolve().parents[1]


def _experiment(name: str = "readme_numbers"):
    """A script of ``experiments/``, loaded as a module."""
    spec = importlib.util.spec_from_file_location(name, ROOT / "experiments" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_readme_blocks_are_rendered_from_the_records() -> None:
    script = _experiment()
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert script.render(text) == text, "run: python experiments/readme_numbers.py write"


@pytest.fixture(scope="module")
def record() -> dict:
    import json

    return json.loads((ROOT / "experiments" / "results" / "reproduce.json").read_text(encoding="utf-8"))


def test_the_reproduce_record_is_what_the_code_computes(shoe_last, record) -> None:
    radius, seed = record["radius"], record["seed"]
    crit = synthesis.critical_pose(shoe_last, "primary", radius=radius)
    assert crit.station == record["critical_pose"]["station"]
    for k, v in record["critical_pose"]["pose"].items():
        assert crit.pose[k] == pytest.approx(v, abs=1e-6)
    for i, (name, row) in enumerate(record["rows"].items()):
        assert row["grades"] == dict(shoe_last.schemes[name])
        assert row["paper"] == paper.TABLE1_MEAN.get(name)
        assert row["cost"] == pytest.approx(design.scheme_cost(shoe_last, shoe_last.schemes[name]), rel=1e-12)
        exact = synthesis.probability(shoe_last, name, station=crit.station, pose=crit.pose, radius=radius)
        assert row["exact"] == pytest.approx(exact, abs=1e-9)
        proc = montecarlo.simulate(shoe_last, name, station=crit.station, pose=crit.pose, radius=radius,
                                   seed=row["procedure_seed"], method="paper")
        assert row["procedure_seed"] == seed + i and row["procedure_mean"] == pytest.approx(proc.p, abs=1e-12)
        mc = row["mc"]
        big = montecarlo.simulate(shoe_last, name, station=crit.station, pose=crit.pose, radius=radius,
                                  seed=mc["seed"], samples=mc["samples"])
        assert mc["seed"] == seed + 100 + i and mc["p"] == big.p  # same seed, same count


def test_the_recorded_optimum_is_the_least_cost(shoe_last, record) -> None:
    best = record["optimum"]
    got = design.allocate(shoe_last, target=record["target"], radius=record["radius"], mc_samples=0,
                          with_relaxation=False)
    assert got.optimal and got.cost == pytest.approx(best["cost"], rel=1e-12)
    # Ties at the least cost are allowed; the recorded grades must be one of the optima.
    assert design.scheme_cost(shoe_last, best["grades"]) == pytest.approx(got.cost, rel=1e-12)
    own = synthesis.critical_pose(shoe_last, best["grades"], radius=record["radius"])
    assert own.probability == pytest.approx(best["probability"], abs=1e-9)
    assert own.probability >= record["target"]
    mc = montecarlo.simulate(shoe_last, best["grades"], station=best["critical"]["station"],
                             pose=best["critical"]["pose"], radius=record["radius"], seed=best["mc"]["seed"],
                             samples=best["mc"]["samples"])
    assert mc.p == best["mc"]["p"]


def test_the_five_axis_example_record_is_what_the_code_computes() -> None:
    import json

    rec = json.loads((ROOT / "experiments" / "results" / "five_axis_example.json").read_text(encoding="utf-8"))
    machine = allocator.load_model("five_axis")
    got = design.allocate(machine, target=rec["target"], radius=rec["radius"], stations=[rec["station"]],
                          poses=[rec["pose"]], mc_samples=0, with_relaxation=False)
    assert got.optimal == rec["optimal"] is True
    assert got.cost == pytest.approx(rec["cost"], rel=1e-12)
    assert design.scheme_cost(machine, rec["grades"]) == pytest.approx(got.cost, rel=1e-12)
    p = synthesis.probability(machine, rec["grades"], station=rec["station"], pose=rec["pose"], radius=rec["radius"])
    assert p == pytest.approx(rec["probability"], abs=1e-9) and p >= rec["target"]
    for name, s in rec["schemes"].items():
        assert s["cost"] == pytest.approx(design.scheme_cost(machine, machine.schemes[name]), rel=1e-12)
        assert s["probability"] == pytest.approx(synthesis.probability(
            machine, name, station=rec["station"], pose=rec["pose"], radius=rec["radius"]), abs=1e-9)
    mc = montecarlo.simulate(machine, rec["grades"], station=rec["station"], pose=rec["pose"], radius=rec["radius"],
                             samples=rec["mc"]["samples"], seed=rec["mc"]["seed"])
    assert mc.p == rec["mc"]["p"]


def test_the_recorded_ties_are_every_least_cost_assignment(record) -> None:
    """The README lists the tied optima; brute force over the grade ranges finds the same ones."""
    ties = record["optimum"]["ties"]
    assert record["optimum"]["grades"] in ties
    assert _experiment().least_cost_ties(record) == ties
    costs = {round(design.scheme_cost(allocator.load_model("shoe_last"), t), 9) for t in ties}
    assert len(costs) == 1 and costs.pop() == pytest.approx(record["optimum"]["cost"], rel=1e-12)


def test_the_limits_sentences_on_targets_and_outer_approximation_follow_their_numbers() -> None:
    import copy
    import json

    limits = _experiment("allocation_limits")
    record = json.loads((ROOT / "experiments" / "results" / "allocation_limits.json").read_text(encoding="utf-8"))
    text = " ".join(limits.readme_block(record).split())
    low = [r["gap"] for r in record["targets"]["rows"] if r["target"] < 0.6]
    assert f"p below 0.6 are {min(low):.1%}–{max(low):.1%} from a proof" in text
    # The verdict on outer approximation is the comparison of the two bounds, not a fixed phrase.
    tree = next(r for r in record["targets"]["rows"] if r["seed"] == 0)["lower_bound"]
    recorded = "falls short of the tree" if record["outer"]["milp_bounds"][-1] < tree else "does better than the tree"
    assert recorded in text
    better = copy.deepcopy(record)
    better["outer"]["milp_bounds"].append(tree + 1.0)
    assert "does better than the tree" in " ".join(limits.readme_block(better).split())
    # No neighbourhood improved on any incumbent: the text says so rather than quoting a 0 %.
    none = copy.deepcopy(record)
    for row in none["targets"]["rows"]:
        row["neighbourhood_cost"] = row["cost"]
    assert "find no cheaper passing assignment." in " ".join(limits.readme_block(none).split())


def test_the_time_to_proof_sentences_follow_their_numbers() -> None:
    import copy
    import json

    limits = _experiment("allocation_limits")
    record = json.loads((ROOT / "experiments" / "results" / "allocation_limits.json").read_text(encoding="utf-8"))
    tp = record["time_to_proof"]
    text = " ".join(limits.readme_block(record).split())
    done = sorted((r for r in tp["rows"] if r["optimal"]), key=lambda r: r["seconds"])
    assert f"Given {tp['time_limit_s']:g} s instead of" in text
    if done:
        assert f"{len(done)} of {len(tp['rows'])} seeds of 40 × 24 are proven" in text
        assert f"seed {done[0]['seed']} (p = {done[0]['target']:.2f}) in {done[0]['seconds']:.0f} s" in text
    # The median claim follows the count: with every seed proven it is not made.
    proven = copy.deepcopy(record)
    for row in proven["time_to_proof"]["rows"]:
        row["optimal"], row["gap"] = True, 0.0
    all_text = " ".join(limits.readme_block(proven).split())
    assert "beyond" not in all_text.split("Given")[-1]
    assert f"{len(tp['rows'])} of {len(tp['rows'])} seeds of 40 × 24 are proven" in all_text
    none = copy.deepcopy(record)
    for row in none["time_to_proof"]["rows"]:
        row["optimal"] = False
    assert "no seed of 40 × 24 is proven" in " ".join(limits.readme_block(none).split())
