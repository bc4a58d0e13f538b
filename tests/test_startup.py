"""A fast start: ``import allocator`` and ``allocator check`` load none of the heavy modules.

cvxpy, scipy.stats, scipy.optimize and matplotlib together take about a second to import;
they are imported where they are used. Each case runs in a fresh interpreter, since this test
process has long since imported everything. The time itself is measured in
``experiments/bench_startup.py``, not here.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

HEAVY = ("cvxpy", "matplotlib", "scipy.stats", "scipy.optimize")

# One prismatic axis, one station, one component: a machine none of the shipped files resembles.
SLIDE_TOML = """
[machine]
name = "one slide"
base = "bed"

[variables.u]
kind = "length"
range = [0.0, 200.0]

[bodies.slide]
parent = "bed"
joint = "prismatic"
axis = [0, 1, 0]
variable = "u"
translation = [0.0, 0.0, 50.0]
errors = { mot = ["ex", "ey", "ez", "ax", "ay", "az"] }

[[stations]]
name = "probe"
part = "bed"
tool = "slide"
tool_point = [0.0, 0.0, -20.0]

[components.guide]
grades = [4, 8]
cost = { model = "reciprocal", a = 100.0, b = 1000.0 }
[[components.guide.governs]]
parameters = ["bed-slide.mot.e*"]
table = "gbt1184_B1"
size = 200.0
[[components.guide.governs]]
parameters = ["bed-slide.mot.a*"]
table = "gbt1184_B3"
size = 200.0
span = 100.0

[schemes.middle]
guide = 6

[budget]
scheme = "middle"
fraction = 1.0
"""


def _loaded(code: str) -> dict:
    """Run ``code`` in a fresh interpreter; the heavy modules and compiler runs it left behind."""
    probe = textwrap.dedent(
        f"""
        import json, sys
        {code}
        import allocator.compiled
        print(json.dumps({{
            "heavy": [m for m in {HEAVY!r} if m in sys.modules],
            "compiles": allocator.compiled.compile_count(),
            "scipy": sorted(m for m in sys.modules if m.startswith("scipy")),
        }}))
        """
    )
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_import_allocator_loads_no_heavy_module() -> None:
    seen = _loaded("import allocator")
    assert seen["heavy"] == []
    assert seen["scipy"] == []
    assert seen["compiles"] == 0


@pytest.mark.parametrize("model", ["shoe_last", "vmc_3axis", "five_axis", "slide"])
def test_check_loads_no_heavy_module_and_compiles_nothing(model: str, tmp_path: Path) -> None:
    if model == "slide":
        path = tmp_path / "slide.toml"
        path.write_text(SLIDE_TOML, encoding="utf-8")
        model = str(path)
    code = (
        "import contextlib, io\n"
        "from allocator.cli import main\n"
        "with contextlib.redirect_stdout(io.StringIO()) as text:\n"
        f"    code = main(['check', {model!r}])\n"
        "assert code == 0, code\n"
        "assert 'stations' in text.getvalue(), text.getvalue()\n"
    )
    seen = _loaded(code.replace("\n", "\n        "))
    assert seen["heavy"] == []
    assert seen["compiles"] == 0


def test_a_probability_needs_no_heavy_module() -> None:
    """The exact probability at a given pose is numpy + casadi work only."""
    code = (
        "import allocator\n"
        "m = allocator.load_model('shoe_last')\n"
        "p = allocator.probability(m, 'way2', station=1, pose={'z': 350, 'x': -150, 'c': 300})\n"
        "assert 0 < p < 1, p\n"
    )
    seen = _loaded(code.replace("\n", "\n        "))
    assert seen["heavy"] == []


def test_heavy_modules_arrive_on_first_use() -> None:
    """The stand-ins are the real modules once used: allocation still solves with cvxpy."""
    code = (
        "import allocator\n"
        "from allocator.allocation import exact\n"
        "assert 'cvxpy' not in sys.modules\n"
        "v = exact.cp.Variable(2)\n"
        "import cvxpy\n"
        "assert isinstance(v, cvxpy.Variable)\n"
        "from allocator.synthesis import montecarlo\n"
        "import scipy.stats\n"
        "assert montecarlo.stats.chi2 is scipy.stats.chi2\n"
    )
    seen = _loaded(code.replace("\n", "\n        "))
    assert "cvxpy" in seen["heavy"] and "scipy.stats" in seen["heavy"]


def test_status_names_match_cvxpy() -> None:
    """The solver adapters key cvxpy's statuses by their string values, written out."""
    import cvxpy as cp
    import cvxpy.settings as cps

    from allocator.allocation.solvers.base import CVXPY_STATUS, Status

    expected = {
        cp.OPTIMAL: Status.OPTIMAL,
        cp.INFEASIBLE: Status.INFEASIBLE,
        cp.INFEASIBLE_INACCURATE: Status.INFEASIBLE,
        cp.USER_LIMIT: Status.TIME_LIMIT,
        cp.OPTIMAL_INACCURATE: Status.ERROR,
        cp.UNBOUNDED: Status.ERROR,
        cp.UNBOUNDED_INACCURATE: Status.ERROR,
        cps.INFEASIBLE_OR_UNBOUNDED: Status.ERROR,
        cp.SOLVER_ERROR: Status.ERROR,
    }
    assert CVXPY_STATUS == expected


def test_lazy_function_forwards_arguments() -> None:
    from allocator import _lazy_function

    minimize = _lazy_function("scipy.optimize", "minimize")
    res = minimize(lambda x: (x[0] - 3.0) ** 2, [0.0], method="BFGS")
    assert abs(res.x[0] - 3.0) < 1e-5
    assert minimize.__name__ == "minimize"


def test_option_defaults_written_in_the_cli_equal_the_library_constants() -> None:
    from allocator.cli import common
    from allocator.report import study
    from allocator.analysis import designs
    from allocator.synthesis import exact, importance, orientation

    assert common.DEFAULT_RADIUS == exact.DEFAULT_RADIUS == study.DEFAULT_RADIUS
    assert common.DEFAULT_TARGET == study.DEFAULT_TARGET
    assert common.DEFAULT_MARGIN == importance.DEFAULT_MARGIN
    assert common.ANGLE_LIMIT_FLOOR == orientation.ANGLE_LIMIT_FLOOR
    assert common.GRID_POSE_LIMIT == designs.MAX_POSES
    from allocator.allocation import exact as allocation_exact
    from allocator.cli import allocation_cmd

    assert allocation_cmd.MAX_WORKERS == allocation_exact.MAX_WORKERS


def test_every_lazily_exported_name_resolves_to_its_module() -> None:
    import allocator
    from allocator import allocation

    for name in allocation.__all__:
        value = getattr(allocation, name)
        assert value.__module__.startswith("allocator.allocation."), name
    for name in ("allocate", "certify", "critical_pose", "probability"):
        assert callable(getattr(allocator, name)), name
    assert set(allocation.__all__) <= set(dir(allocation))
