"""The tangent branch and bound with helper processes.

Oracles: brute force on enumerable instances (infeasible targets included, through
``solve``), the one-process search on larger ones, and a known optimum for time-limited
runs. The rounds are synchronous, so two runs with the same workers give the same boxes.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from allocator.allocation import branching
from allocator.allocation.bruteforce import brute_force
from allocator.allocation.exact import solve
from allocator.allocation.synthetic import random_problem
from allocator.allocation.workers import can_fork
from allocator.errors import InfeasibleError, SolverError

pytestmark = pytest.mark.skipif(not can_fork(), reason="helper processes are forked")


def _cell(seed: int, components: int, constraints: int):
    return random_problem(seed, n_parameters=(2 * components, 3 * components), n_components=components,
                          n_grades=(6, 8), n_constraints=constraints, monotone_costs=True, infeasible_fraction=0.0)


@pytest.mark.parametrize("enumerate_up_to", [0, 60])
def test_proven_results_with_helpers_equal_brute_force(enumerate_up_to: int, monkeypatch) -> None:
    # These instances fit the enumeration of small boxes whole: it is held off (0) or
    # lowered to boxes of a few dozen points, so that the helpers take boxes of both kinds.
    monkeypatch.setattr(branching, "_ENUMERATE", enumerate_up_to)
    branched = compared = infeasible = 0
    for seed in range(40):
        problem = random_problem(9700 + seed, n_parameters=(8, 14), n_components=(5, 7), n_grades=(3, 5),
                                 n_constraints=(1, 4), monotone_costs=bool(seed % 3))
        want = brute_force(problem)
        try:
            got = solve(problem, method="tangent", workers=3)
        except InfeasibleError:
            assert want is None
            infeasible += 1
            continue
        assert want is not None and got.optimal
        assert got.cost == pytest.approx(want.cost, rel=1e-12), f"seed {seed}"
        assert problem.min_probability(problem.indices_of(got.grades)) >= problem.target
        compared += 1
        branched += got.nodes >= 4  # enough boxes that the helpers took some
    assert compared >= 25 and branched >= 10 and infeasible >= 1


@pytest.mark.parametrize("seed", [3, 4, 13])
def test_helpers_give_the_one_process_optimum_and_the_same_run_twice(seed: int) -> None:
    problem = _cell(seed, 20, 6)
    alone = solve(problem, method="tangent")
    first = solve(problem, method="tangent", workers=2)
    second = solve(problem, method="tangent", workers=2)
    assert alone.optimal and first.optimal
    assert first.cost == pytest.approx(alone.cost, rel=1e-12)
    assert (first.grades, first.cost, first.nodes, first.iterations, first.cuts) == \
        (second.grades, second.cost, second.nodes, second.iterations, second.cuts)
    assert first.iterations > 0 and sum(first.cuts.values()) > 0


def test_time_limited_run_with_helpers_brackets_the_optimum() -> None:
    problem = _cell(14, 20, 6)
    optimum = solve(problem, method="tangent").cost  # proven in one process (~250 boxes)
    got = solve(problem, method="tangent", workers=2, time_limit=0.3)
    assert got.lower_bound <= optimum * (1 + 1e-9) and optimum <= got.cost * (1 + 1e-9)
    assert got.gap == pytest.approx((got.cost - got.lower_bound) / got.cost)
    if got.optimal:  # a machine fast enough to prove it within the limit
        assert got.cost == pytest.approx(optimum, rel=1e-12)
    else:
        assert got.status == "time_limit"


def test_a_failing_helper_is_reported_in_one_line(monkeypatch) -> None:
    parent = os.getpid()
    expand = branching._Expander.expand

    def failing(self, *args, **kwargs):
        if os.getpid() != parent:
            raise FloatingPointError("injected")
        return expand(self, *args, **kwargs)

    monkeypatch.setattr(branching._Expander, "expand", failing)
    with pytest.raises(SolverError, match=r"helper process 1 failed: FloatingPointError: injected"):
        solve(_cell(3, 20, 6), method="tangent", workers=2)


@pytest.mark.parametrize("workers", [0, -1, 1.5, True, "2", 65, 10**12])
def test_workers_must_be_a_whole_number_of_processes(workers) -> None:
    with pytest.raises(SolverError, match=r"workers = .*; allowed: a whole number of processes from 1 to 64"):
        solve(_cell(3, 5, 2), method="tangent", workers=workers)


def _state(pid: int) -> str | None:
    """The process state letter from /proc (None when the process is gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return None


@pytest.mark.skipif(not os.path.isdir("/proc/self"), reason="reads process states from /proc")
def test_helpers_end_when_the_search_process_is_killed(tmp_path) -> None:
    import signal
    import subprocess
    import sys
    import time

    script = tmp_path / "run.py"
    script.write_text(
        "import sys\n"
        "from allocator.allocation import workers\n"
        "from allocator.allocation.exact import solve\n"
        "from allocator.allocation.synthetic import random_problem\n"
        "start = workers.BoxPool.__init__\n"
        "def init(self, *a, **k):\n"
        "    start(self, *a, **k)\n"
        "    print(' '.join(str(p.pid) for p in self._procs), flush=True)\n"
        "workers.BoxPool.__init__ = init\n"
        "p = random_problem(7, n_parameters=(40, 60), n_components=20, n_grades=(6, 8), n_constraints=6,\n"
        "                   monotone_costs=True, infeasible_fraction=0.0)\n"
        "solve(p, method='tangent', workers=3, time_limit=60)\n")
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    try:
        helpers = [int(pid) for pid in proc.stdout.readline().split()]
        assert len(helpers) == 2
        time.sleep(0.3)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and any(_state(pid) not in (None, "Z", "X") for pid in helpers):
            time.sleep(0.05)
        assert all(_state(pid) in (None, "Z", "X") for pid in helpers), "a helper outlived its search"
    finally:
        if proc.poll() is None:
            proc.kill()
