"""Small typed readers for nested model-file dictionaries.

Each reader knows the file and the dotted key it is reading, so every failure becomes one
:class:`~allocator.errors.ModelError` line: file, key, what was found, what is allowed.
"""

from __future__ import annotations

import math
from typing import Any, Iterable, Mapping

from ..errors import ModelError

_MISSING = object()

# Largest magnitude accepted for a number in a model file, by unit. A machine tool is
# metres, not kilometres: beyond these a value is a typo, and squares or products of it
# (axis norms, Jacobians, variances) would overflow double precision downstream.
LIMITS = {"mm": 1e6, "deg": 1e5, "": 1e12}
DIRECTION_LIMIT = 1e300
"""Direction vectors are normalised by their largest component: any finite size will do."""


class Reader:
    """Read values out of a dictionary, raising :class:`ModelError` with full context."""

    def __init__(self, file: str, data: Mapping[str, Any], key: str = "") -> None:
        self.file, self.data, self.key = file, data, key

    def where(self, name: str) -> str:
        """Dotted key of ``name`` inside this table (the table's own key for ``""``)."""
        if not name:
            return self.key
        return f"{self.key}.{name}" if self.key else name

    def fail(self, name: str, found: Any, allowed: str) -> ModelError:
        """Build the error for entry ``name``."""
        return ModelError(self.file, self.where(name), found, allowed)

    def only(self, allowed: Iterable[str]) -> None:
        """Reject keys that are not in ``allowed`` (unknown keys are errors, not ignored)."""
        allowed = list(allowed)
        for k in self.data:
            if k not in allowed:
                raise ModelError(
                    self.file, self.where(k), "an unknown key", "one of " + ", ".join(allowed)
                )

    def has(self, name: str) -> bool:
        return name in self.data

    def raw(self, name: str, default: Any = _MISSING) -> Any:
        if name in self.data:
            return self.data[name]
        if default is _MISSING:
            raise ModelError(self.file, self.where(name), "nothing (missing key)", "a value is required")
        return default

    def table(self, name: str, default: Any = _MISSING) -> "Reader":
        value = self.raw(name, {} if default is not _MISSING else _MISSING)
        if not isinstance(value, Mapping):
            raise self.fail(name, value, "a table")
        return Reader(self.file, value, self.where(name))

    def tables(self, name: str) -> list["Reader"]:
        """An array of tables (``[[name]]``)."""
        value = self.raw(name)
        if not isinstance(value, list) or not all(isinstance(v, Mapping) for v in value):
            raise self.fail(name, value, "an array of tables ([[...]])")
        return [Reader(self.file, v, f"{self.where(name)}[{i}]") for i, v in enumerate(value)]

    def items(self) -> list[tuple[str, Any]]:
        return list(self.data.items())

    def string(self, name: str, default: Any = _MISSING, *, choices: Iterable[str] | None = None) -> str:
        value = self.raw(name, default)
        if value is default and default is not _MISSING:
            return value
        if not isinstance(value, str) or not value:
            raise self.fail(name, value, "a non-empty string")
        if choices is not None:
            choices = list(choices)
            if value not in choices:
                raise self.fail(name, value, "one of " + ", ".join(repr(c) for c in choices))
        return value

    def number(
        self,
        name: str,
        default: Any = _MISSING,
        *,
        positive: bool = False,
        low: float | None = None,
        high: float | None = None,
        what: str = "a number",
    ) -> float:
        value = self.raw(name, default)
        if value is default and default is not _MISSING:
            return value
        return check_number(self, name, value, positive=positive, low=low, high=high, what=what)

    def integer(self, name: str, default: Any = _MISSING) -> int:
        value = self.raw(name, default)
        if value is default and default is not _MISSING:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(name, value, "an integer")
        return value

    def vector(self, name: str, length: int, default: Any = _MISSING, *, unit: str = "",
               limit: float | None = None) -> tuple[float, ...]:
        value = self.raw(name, default)
        if value is default and default is not _MISSING:
            return value
        limit = LIMITS.get(unit, LIMITS[""]) if limit is None else limit
        if (
            not isinstance(value, list)
            or len(value) != length
            or not all(is_finite_number(v) and abs(v) <= limit for v in value)
        ):
            raise self.fail(
                name, value, f"a list of {length} finite numbers{' in ' + unit if unit else ''}, each within ±{limit:g}"
            )
        return tuple(float(v) for v in value)

    def strings(self, name: str, default: Any = _MISSING) -> tuple[str, ...]:
        value = self.raw(name, default)
        if value is default and default is not _MISSING:
            return value
        if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
            raise self.fail(name, value, "a list of non-empty strings")
        return tuple(value)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def is_finite_number(value: Any) -> bool:
    """An int or float that converts to a finite float (a 400-digit TOML integer does not)."""
    if not _is_number(value):
        return False
    if isinstance(value, int):
        return abs(value) <= 1e300  # compared as ints: float(value) could overflow
    return math.isfinite(value)


def check_number(
    reader: Reader,
    name: str,
    value: Any,
    *,
    positive: bool = False,
    low: float | None = None,
    high: float | None = None,
    what: str = "a number",
) -> float:
    """Validate one number found at ``reader.where(name)``."""
    if not is_finite_number(value):
        raise reader.fail(name, value, f"{what} (finite)")
    if high is None and abs(value) > LIMITS[""]:
        raise reader.fail(name, value, f"{what} within ±{LIMITS['']:g}")
    if positive and value <= 0:
        raise reader.fail(name, value, f"{what} > 0")
    if low is not None and value < low:
        raise reader.fail(name, value, f"{what} >= {low:g}")
    if high is not None and value > high:
        raise reader.fail(name, value, f"{what} <= {high:g}")
    return float(value)
