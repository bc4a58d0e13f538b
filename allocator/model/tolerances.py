"""Grades → tolerance bands → standard deviations of every error parameter (paper §4.1).

A component's grade selects a tolerance ``t`` from a standards table for each rule it
governs: linear parameters get the band ``t`` (µm → mm), angular ones ``t / span`` (rad).
The normal model uses ``σ = t / 6`` (the 3σ rule: the band is ±3σ); the uniform model
spreads the parameter over ``[−t/2, t/2]``.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from allocator.model import standards
from allocator.errors import AllocatorError, did_you_mean
from allocator.model.machine import Component, Governs, Machine
from allocator.kinematics.transforms import is_angular

DISTRIBUTIONS = ("normal", "uniform")


def rule_bands(rule: Governs, grade: int) -> dict[str, float]:
    """Bands (mm or rad) of the parameters of one rule at ``grade``."""
    t_mm = standards.tolerance_um(rule.table, rule.size, grade, module_mm=rule.module) * 1e-3
    return {p: (t_mm / rule.span if is_angular(p) else t_mm) for p in rule.parameters}


def component_bands(component: Component, grade: int) -> dict[str, float]:
    """Bands of every parameter a component governs at ``grade``."""
    lo, hi = component.grades
    if not lo <= grade <= hi:
        raise AllocatorError(
            f"component {component.name!r}: grade {grade} is outside its range {lo}..{hi}"
        )
    out: dict[str, float] = {}
    for rule in component.governs:
        out.update(rule_bands(rule, grade))
    return out


def resolve_grades(machine: Machine, grades: str | Mapping[str, int], overrides: Mapping[str, int] | None = None) -> dict[str, int]:
    """A scheme name or a grade mapping (plus overrides) → a full, checked assignment."""
    if isinstance(grades, str):
        if grades not in machine.schemes:
            from allocator.model.loader import display_source

            raise AllocatorError(
                f"{display_source(machine.source)}: scheme: found {grades!r}; allowed: {', '.join(machine.schemes)}"
                + did_you_mean(grades, machine.schemes)
            )
        full = dict(machine.schemes[grades])
    else:
        full = {}
        if set(grades) != set(machine.components):
            base = next(iter(machine.schemes.values()))
            full.update(base)  # partial assignments start from the first scheme
        full.update(grades)
    full.update(overrides or {})
    for name, g in full.items():
        if name not in machine.components:
            raise AllocatorError(
                f"grades: found unknown component {name!r}; allowed: components {', '.join(machine.components)}"
                + did_you_mean(name, machine.components)
            )
        comp = machine.components[name]
        if isinstance(g, bool) or not isinstance(g, (int, np.integer)):
            raise AllocatorError(f"grades: {name!r}: found {g!r}; allowed: an integer grade {comp.grades[0]}..{comp.grades[1]}")
        if not comp.grades[0] <= g <= comp.grades[1]:
            raise AllocatorError(
                f"grades: {name!r}: found {g}; allowed: {comp.grades[0]}..{comp.grades[1]}"
            )
    return {k: int(full[k]) for k in machine.components}


def tolerance_bands(machine: Machine, grades: str | Mapping[str, int]) -> dict[str, float]:
    """Tolerance band ``t`` of every governed parameter (mm or rad), keyed by name."""
    assignment = resolve_grades(machine, grades)
    out: dict[str, float] = {}
    for name, comp in machine.components.items():
        out.update(component_bands(comp, assignment[name]))
    return out


def sigmas(machine: Machine, grades: str | Mapping[str, int]) -> dict[str, float]:
    """Standard deviation ``σ = t / 6`` of every parameter under the normal model."""
    return {p: t / 6.0 for p, t in tolerance_bands(machine, grades).items()}


def scales(machine: Machine, grades: str | Mapping[str, int], distribution: str = "normal") -> dict[str, float]:
    """Per-parameter scale of the sampling distribution.

    ``normal``: σ = t/6. ``uniform``: the half-width t/2 of ``U(−t/2, t/2)``.
    """
    if distribution not in DISTRIBUTIONS:
        raise AllocatorError(f"distribution {distribution!r}; allowed: {', '.join(DISTRIBUTIONS)}")
    div = 6.0 if distribution == "normal" else 2.0
    return {p: t / div for p, t in tolerance_bands(machine, grades).items()}


def variances(machine: Machine, grades: str | Mapping[str, int], distribution: str = "normal") -> dict[str, float]:
    """Variance of every parameter: (t/6)² for normal, (t/2)²/3 for uniform."""
    bands = tolerance_bands(machine, grades)
    if distribution == "normal":
        return {p: (t / 6.0) ** 2 for p, t in bands.items()}
    if distribution == "uniform":
        return {p: (t / 2.0) ** 2 / 3.0 for p, t in bands.items()}
    raise AllocatorError(f"distribution {distribution!r}; allowed: {', '.join(DISTRIBUTIONS)}")


def budget_vector(machine: Machine) -> dict[str, float]:
    """The workspace-analysis error vector: ``sign · fraction · t / 2`` per parameter."""
    b = machine.budget
    bands = tolerance_bands(machine, b.scheme)
    return {p: b.signs.get(p, 1) * b.fraction * t / 2.0 for p, t in bands.items()}
