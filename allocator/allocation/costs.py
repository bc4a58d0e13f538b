"""Cost–tolerance models: the cost of giving a component a grade.

A model is evaluated at a grade and its tolerance ``t`` in µm (the unit the standards
tables use). Tables ignore the tolerance; the continuous models ignore the grade.

- ``CostTable``:        C = table[grade]
- ``ReciprocalPower``:  C = a + b·t^(−k)           (``Reciprocal``: k = 1, ``Spotts``: k = 2)
- ``Exponential``:      C = a·exp(−b·t)
"""

from __future__ import annotations

import math
import numbers
import re
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Mapping

from allocator.errors import ModelError

__all__ = [
    "CostModel",
    "CostTable",
    "ReciprocalPower",
    "Reciprocal",
    "Spotts",
    "Exponential",
    "cost_model_from_dict",
]

_DEFAULT_WHERE = "<cost model>"


_LARGEST = 1e15
"""Largest cost or cost parameter accepted: sums and powers of larger ones overflow."""


def _is_real(value: Any) -> bool:
    if not isinstance(value, numbers.Real) or isinstance(value, bool):
        return False
    if isinstance(value, numbers.Integral):
        return abs(value) <= _LARGEST  # compared as ints: float() of a 400-digit int overflows
    return math.isfinite(value) and abs(value) <= _LARGEST


def _check(where: str, key: str, value: Any, ok: bool, allowed: str) -> None:
    if not (_is_real(value) and ok):
        # Every check admits magnitudes up to _LARGEST only: the message says so.
        raise ModelError(where, key, value, f"{allowed}, at most {_LARGEST:g}")


def _check_tolerance(where: str, tolerance_um: Any) -> float:
    if not (_is_real(tolerance_um) and tolerance_um > 0):
        raise ModelError(where, "tolerance_um", tolerance_um, f"a finite tolerance > 0 µm, at most {_LARGEST:g}")
    return float(tolerance_um)


class CostModel(ABC):
    """A cost–tolerance model. Subclasses give ``cost(grade, tolerance_um)``."""

    @abstractmethod
    def cost(self, grade: int, tolerance_um: float | None = None) -> float:
        """Cost of a component at ``grade`` whose tolerance is ``tolerance_um`` (µm)."""

    @abstractmethod
    def to_dict(self) -> dict[str, Any]:
        """The model as a model-file dictionary (inverse of ``cost_model_from_dict``)."""


@dataclass(frozen=True)
class CostTable(CostModel):
    """Cost per grade, as a user gives it.

    Parameters
    ----------
    costs
        Mapping grade → cost; grades are integers, costs finite and ≥ 0.
    where
        Where the table came from, for error messages.

    Raises
    ------
    ModelError
        On an empty table, a non-integer grade or a negative / non-finite cost.
    """

    costs: Mapping[int, float]
    where: str = field(default=_DEFAULT_WHERE, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.costs, Mapping) or not self.costs:
            raise ModelError(self.where, "costs", self.costs, "a non-empty table grade -> cost")
        clean: dict[int, float] = {}
        for grade, cost in self.costs.items():
            if isinstance(grade, bool) or not isinstance(grade, numbers.Integral):
                raise ModelError(self.where, "costs", grade, "integer grades as keys")
            _check(self.where, f"costs[{grade}]", cost, _is_real(cost) and cost >= 0, "a finite cost >= 0")
            clean[int(grade)] = float(cost)
        object.__setattr__(self, "costs", dict(sorted(clean.items())))

    def cost(self, grade: int, tolerance_um: float | None = None) -> float:
        """Cost at ``grade``; ``tolerance_um`` is ignored.

        Raises
        ------
        ModelError
            When ``grade`` is not in the table.
        """
        if grade not in self.costs:
            raise ModelError(self.where, "grade", grade, f"one of the tabled grades {list(self.costs)}")
        return self.costs[grade]

    def to_dict(self) -> dict[str, Any]:
        return {"model": "table", "costs": {str(g): c for g, c in self.costs.items()}}


@dataclass(frozen=True)
class ReciprocalPower(CostModel):
    """Reciprocal-power cost–tolerance model ``C(t) = a + b·t^(−k)``, t in µm.

    Parameters
    ----------
    a
        Fixed cost, finite and ≥ 0.
    b
        Scale of the tolerance-dependent cost, finite and > 0.
    k
        Exponent, finite and > 0 (k = 1 reciprocal, k = 2 Spotts).
    where
        Where the parameters came from, for error messages.
    """

    a: float
    b: float
    k: float
    where: str = field(default=_DEFAULT_WHERE, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check(self.where, "a", self.a, _is_real(self.a) and self.a >= 0, "a finite number >= 0")
        _check(self.where, "b", self.b, _is_real(self.b) and self.b > 0, "a finite number > 0")
        _check(self.where, "k", self.k, _is_real(self.k) and self.k > 0, "a finite exponent > 0")

    def cost(self, grade: int, tolerance_um: float | None = None) -> float:
        """``a + b·t^(−k)`` at ``t = tolerance_um``; ``grade`` is ignored."""
        t = _check_tolerance(self.where, tolerance_um)
        return float(self.a + self.b * t ** (-self.k))

    def to_dict(self) -> dict[str, Any]:
        return {"model": "reciprocal_power", "a": self.a, "b": self.b, "k": self.k}


class Reciprocal(ReciprocalPower):
    """Reciprocal model ``C(t) = a + b/t`` (``ReciprocalPower`` with k = 1)."""

    def __init__(self, a: float, b: float, *, where: str = _DEFAULT_WHERE) -> None:
        super().__init__(a, b, 1.0, where)

    def to_dict(self) -> dict[str, Any]:
        return {"model": "reciprocal", "a": self.a, "b": self.b}


class Spotts(ReciprocalPower):
    """Spotts' model ``C(t) = a + b/t²`` (``ReciprocalPower`` with k = 2)."""

    def __init__(self, a: float, b: float, *, where: str = _DEFAULT_WHERE) -> None:
        super().__init__(a, b, 2.0, where)

    def to_dict(self) -> dict[str, Any]:
        return {"model": "spotts", "a": self.a, "b": self.b}


@dataclass(frozen=True)
class Exponential(CostModel):
    """Exponential cost–tolerance model ``C(t) = a·exp(−b·t)``, t in µm.

    Parameters
    ----------
    a
        Cost scale, finite and > 0.
    b
        Decay rate per µm, finite and > 0.
    where
        Where the parameters came from, for error messages.
    """

    a: float
    b: float
    where: str = field(default=_DEFAULT_WHERE, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check(self.where, "a", self.a, _is_real(self.a) and self.a > 0, "a finite number > 0")
        _check(self.where, "b", self.b, _is_real(self.b) and self.b > 0, "a finite rate > 0 per µm")

    def cost(self, grade: int, tolerance_um: float | None = None) -> float:
        """``a·exp(−b·t)`` at ``t = tolerance_um``; ``grade`` is ignored."""
        t = _check_tolerance(self.where, tolerance_um)
        return float(self.a * math.exp(-self.b * t))

    def to_dict(self) -> dict[str, Any]:
        return {"model": "exponential", "a": self.a, "b": self.b}


_PARAMS: dict[str, tuple[str, ...]] = {
    "table": ("costs",),
    "reciprocal_power": ("a", "b", "k"),
    "reciprocal": ("a", "b"),
    "spotts": ("a", "b"),
    "exponential": ("a", "b"),
}


_GRADE_KEY = re.compile(r"-?(0|[1-9][0-9]{0,5})")
"""A grade key exactly as written: ASCII digits, an optional minus, no padding or leading
zeros (so "5", " 5 " and "05" cannot be three spellings of one grade)."""


def _table_from(raw: Any, where: str) -> dict[int, float]:
    if not isinstance(raw, Mapping):
        raise ModelError(where, "costs", raw, "a table grade -> cost")
    out: dict[int, float] = {}
    for key, value in raw.items():
        # Model files (TOML) only allow string keys, so "6" means grade 6.
        if isinstance(key, str) and _GRADE_KEY.fullmatch(key):
            grade = int(key)
        elif isinstance(key, int) and not isinstance(key, bool):
            grade = key
        else:
            raise ModelError(where, "costs", key, "integer grades as keys, written plainly (e.g. \"6\" = 4.5)")
        if grade in out:
            raise ModelError(where, f"costs.{key}", key, f"each grade once (grade {grade} is already tabled)")
        out[grade] = value
    return out


def check_cost_covers(model: CostModel, grades: tuple[int, int], rules: Any, *, where: str) -> None:
    """Check that ``model`` prices every grade of ``grades`` (inclusive) with a finite cost >= 0.

    Parameters
    ----------
    model
        The component's cost model.
    grades
        The component's ``(tightest, loosest)`` grades.
    rules
        The component's governing rules; the first one's tolerance prices continuous models.
    where
        Location for error messages.

    Raises
    ------
    ModelError
        Naming the first grade without a cost, or with a cost that is not finite and >= 0.
    """
    from allocator.model import standards

    lo, hi = grades
    if isinstance(model, CostTable):
        missing = [g for g in range(lo, hi + 1) if g not in model.costs]
        if missing:
            raise ModelError(where, "costs", f"no cost for grade(s) {', '.join(map(str, missing))}",
                             f"a cost for every grade of the component's range {lo}..{hi}")
        return
    rule = rules[0]
    for g in range(lo, hi + 1):
        t_um = standards.tolerance_um(rule.table, rule.size, g, module_mm=rule.module)
        try:
            c = model.cost(g, t_um)
        except OverflowError:
            c = math.inf
        if not (math.isfinite(c) and c >= 0):
            raise ModelError(where, "model", f"cost {c!r} at grade {g} (t = {t_um:g} µm)",
                             "parameters giving a finite cost >= 0 at every grade of the range")


def cost_model_from_dict(d: Mapping[str, Any], *, where: str) -> CostModel:
    """Build a cost model from a model-file dictionary.

    Parameters
    ----------
    d
        ``{"model": "table", "costs": {"4": 120.0, ...}}`` or
        ``{"model": "reciprocal_power", "a": ..., "b": ..., "k": ...}``,
        ``{"model": "reciprocal" | "spotts" | "exponential", "a": ..., "b": ...}``.
    where
        Location for error messages, e.g. ``"models/m.toml: components.x_guide.cost"``.

    Returns
    -------
    CostModel

    Raises
    ------
    ModelError
        Naming ``where`` and the key, on an unknown model, a missing or unknown
        parameter or a parameter out of range.
    """
    if not isinstance(d, Mapping):
        raise ModelError(where, "model", d, "a table with a 'model' key")
    kind = d.get("model")
    if kind is None:
        raise ModelError(where, "model", "nothing (missing key)", " | ".join(_PARAMS))
    # A TOML list or table here is unhashable: test the type before the name lookup.
    if not isinstance(kind, str) or kind not in _PARAMS:
        raise ModelError(where, "model", kind, " | ".join(_PARAMS))
    expected = _PARAMS[kind]
    given = set(d) - {"model"}
    missing = [p for p in expected if p not in given]
    if missing:
        raise ModelError(where, missing[0], "nothing", f"model '{kind}' needs {', '.join(expected)}")
    extra = sorted(given - set(expected))
    if extra:
        raise ModelError(where, extra[0], d[extra[0]], f"model '{kind}' takes only {', '.join(expected)}")
    if kind == "table":
        return CostTable(_table_from(d["costs"], where), where=where)
    if kind == "reciprocal_power":
        return ReciprocalPower(d["a"], d["b"], d["k"], where=where)
    if kind == "reciprocal":
        return Reciprocal(d["a"], d["b"], where=where)
    if kind == "spotts":
        return Spotts(d["a"], d["b"], where=where)
    return Exponential(d["a"], d["b"], where=where)
