"""The stage folders hold the modules, and the names they had at the package root still work."""

from __future__ import annotations

import subprocess
import sys

import pytest

OLD_TO_NEW = {
    "design": "allocator.allocation.design",
    "errormodel": "allocator.kinematics.errormodel",
    "evaluate": "allocator.kinematics.evaluate",
    "transforms": "allocator.kinematics.transforms",
    "figures": "allocator.report.figures",
    "figures_allocation": "allocator.report.figures_allocation",
    "io": "allocator.report.io",
    "montecarlo": "allocator.synthesis.montecarlo",
    "sensitivity": "allocator.analysis.sensitivity",
    "workspace": "allocator.analysis.workspace",
    "standards": "allocator.model.standards",
    "tolerances": "allocator.model.tolerances",
}


@pytest.mark.parametrize("old", sorted(OLD_TO_NEW))
def test_old_module_names_resolve_to_the_moved_module(old: str) -> None:
    code = (
        f"import allocator.{old} as a; from allocator import {old} as b; import {OLD_TO_NEW[old]} as c; "
        "print(a is b is c, c.__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["True", OLD_TO_NEW[old]]


def test_synthesis_package_keeps_the_module_functions() -> None:
    from allocator import synthesis
    from allocator.synthesis import exact

    assert synthesis.probability is exact.probability
    assert synthesis.critical_pose is exact.critical_pose


def test_unknown_attribute_is_an_attribute_error() -> None:
    import allocator

    with pytest.raises(AttributeError, match="no_such_module"):
        allocator.no_such_module  # noqa: B018



def test_the_model_package_does_not_import_the_error_model() -> None:
    """model/ sits upstream of kinematics/: a machine does not build its own error model."""
    import ast
    from pathlib import Path

    import allocator.model

    for path in Path(allocator.model.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom):
                assert "errormodel" not in (node.module or ""), path.name
