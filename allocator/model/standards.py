"""Tolerance values from standards tables (GB/T 1184-1996 Annex B, ISO 286-1, ISO 1328-1 proxy).

Every lookup takes a stable table id (the strings in :data:`TABLES`, used in model
files), a main dimension in mm and an integer grade, and returns the tolerance in
µm, the unit the standards print. Converting to mm is left to the caller, at the
edge of the model.

Range convention
----------------
The tables list main-dimension bands as "over a up to and including b", so a size
equal to a band limit belongs to the lower band. The first band of the GB/T 1184
and ISO 286 tables is printed as "<= b": it is read as ``0 < size <= b``; a size of
zero or below is an error, since no feature has it. The ISO 1328-1 bands start
with an inclusive lower limit (``5 <= d``, ``0.5 <= m``), as printed in that
standard.

ISO 1328-1 proxy
----------------
``iso1328_fpt`` and ``iso1328_Fp`` evaluate the ISO 1328-1:1995 grade-5 formulas

* single pitch deviation  ``fpt = 0.3 (m + 0.4 sqrt(d)) + 4``
* total cumulative pitch  ``Fp = 0.3 m + 1.25 sqrt(d) + 7``

with ``d`` and ``m`` replaced by the geometric mean of the limits of their bands,
scale the unrounded grade-5 value by ``2 ** ((Q - 5) / 2)`` for grade ``Q`` and
round as ISO 1328-1 does: values above 10 µm to the nearest whole µm, values from
5 µm to 10 µm to the nearest 0.5 µm, values below 5 µm to the nearest 0.1 µm
(halves upward). This reproduces the published ISO 1328-1 tables. It is used as a
proxy for the indexing accuracy of worm-driven rotary axes because the worm-gear
tables (GB/T 10089-1988) were not available; a model that relies on it must say so.
"""

from __future__ import annotations

import csv
import functools
import io
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass
from importlib import resources
from types import MappingProxyType

from allocator.errors import StandardsError

__all__ = [
    "TABLES",
    "grade_range",
    "module_bands",
    "size_bands",
    "size_range",
    "tolerance_um",
    "worm_gear_angular_error_rad",
]

TABLES: Mapping[str, str] = MappingProxyType(
    {
        "gbt1184_B1": "GB/T 1184-1996 Table B1: straightness and flatness, grades 1-12, by length L",
        "gbt1184_B2": "GB/T 1184-1996 Table B2: roundness and cylindricity, grades 0-12, by diameter d",
        "gbt1184_B3": (
            "GB/T 1184-1996 Table B3: parallelism, perpendicularity and inclination, "
            "grades 1-12, by length L or diameter d"
        ),
        "gbt1184_B4": (
            "GB/T 1184-1996 Table B4: coaxiality, symmetry, circular and total run-out, "
            "grades 1-12, by diameter d, width B or length L"
        ),
        "iso286": (
            "ISO 286-1:2010 Table 1 (= GB/T 1800.1): standard tolerance grades IT01-IT18 "
            "(grade -1 = IT01, 0 = IT0, n = ITn), by nominal size D"
        ),
        "iso1328_Fp": (
            "ISO 1328-1:1995 formula: total cumulative pitch deviation Fp of a cylindrical gear, "
            "grades 0-12, by reference diameter d and module m"
        ),
        "iso1328_fpt": (
            "ISO 1328-1:1995 formula: single pitch deviation fpt of a cylindrical gear, "
            "grades 0-12, by reference diameter d and module m"
        ),
    }
)


@dataclass(frozen=True)
class _Spec:
    """How a table is stored and how its main dimension is named in messages."""

    file: str | None  # csv in allocator/data, or None for a formula table
    word: str  # what the main dimension is, for messages
    symbol: str  # its symbol in the standard
    lower_inclusive: bool  # whether the first band includes its lower limit


_SPECS: dict[str, _Spec] = {
    "gbt1184_B1": _Spec("gbt1184_B1_straightness_flatness.csv", "length", "L", False),
    "gbt1184_B2": _Spec("gbt1184_B2_roundness_cylindricity.csv", "diameter", "d", False),
    "gbt1184_B3": _Spec("gbt1184_B3_parallelism_perpendicularity.csv", "length", "L", False),
    "gbt1184_B4": _Spec("gbt1184_B4_coaxiality_symmetry_runout.csv", "size", "L", False),
    "iso286": _Spec("iso286_IT_grades.csv", "nominal size", "D", False),
    "iso1328_Fp": _Spec(None, "reference diameter", "d", True),
    "iso1328_fpt": _Spec(None, "reference diameter", "d", True),
}

# ISO 1328-1 bands of reference diameter and module (mm).
_ISO1328_D_LIMITS: tuple[float, ...] = (
    5.0, 20.0, 50.0, 125.0, 280.0, 560.0, 1000.0, 1600.0, 2500.0, 4000.0, 6000.0, 8000.0, 10000.0
)
_ISO1328_M_LIMITS: tuple[float, ...] = (0.5, 2.0, 3.5, 6.0, 10.0, 16.0, 25.0, 40.0, 70.0)
_ISO1328_GRADES: tuple[int, int] = (0, 12)

# ISO 286-1 Table 1 footnotes: IT01 and IT0 are tabulated only up to 500 mm, and
# IT14..IT18 are not used for nominal sizes up to and including 1 mm.
_ISO286_COARSE_MIN_MM = 1.0


@dataclass(frozen=True)
class _Table:
    """A loaded table: band limits and one value column per grade (None = empty cell)."""

    lower: tuple[float, ...]
    upper: tuple[float, ...]
    grades: tuple[int, ...]
    values: Mapping[int, tuple[float | None, ...]]


def _column_grade(name: str) -> int:
    """Grade number of a csv column: ``g5`` -> 5, ``IT7`` -> 7, ``IT0`` -> 0, ``IT01`` -> -1."""
    if name.startswith("IT"):
        return -1 if name == "IT01" else int(name[2:])
    if name.startswith("g"):
        return int(name[1:])
    raise StandardsError(f"standards data: unexpected column {name!r}; allowed: gN or ITN")


@functools.cache
def _load(table: str) -> _Table:
    """Read one csv from the package data once; later calls return the same object."""
    spec = _SPECS[table]
    if spec.file is None:
        raise StandardsError(f"{table}: is a formula table and has no csv")
    text = resources.files("allocator").joinpath("data", spec.file).read_text(encoding="utf-8")
    reader = csv.reader(io.StringIO(text))
    header = next(reader)
    grade_cols = [(j, _column_grade(name)) for j, name in enumerate(header[2:], start=2)]
    lower: list[float] = []
    upper: list[float] = []
    columns: dict[int, list[float | None]] = {g: [] for _, g in grade_cols}
    for line_no, row in enumerate(reader, start=2):
        if not row:
            continue
        lo, hi = float(row[0]), float(row[1])
        # Bands must tile the axis; a gap or overlap would make a lookup ambiguous.
        if (upper and lo != upper[-1]) or hi <= lo:
            raise StandardsError(
                f"{spec.file}: line {line_no}: band {lo:g}..{hi:g} mm does not follow "
                f"{upper[-1] if upper else 0:g} mm; bands must be contiguous and increasing"
            )
        lower.append(lo)
        upper.append(hi)
        for j, g in grade_cols:
            cell = row[j].strip()
            columns[g].append(float(cell) if cell else None)
    grades = tuple(sorted(columns))
    return _Table(
        lower=tuple(lower),
        upper=tuple(upper),
        grades=grades,
        values=MappingProxyType({g: tuple(columns[g]) for g in grades}),
    )


def _fmt(x: float) -> str:
    """Short form of a number for messages, exact enough to show why it fell outside."""
    short = f"{x:g}"
    return short if float(short) == x else repr(float(x))


def _check_table(table: object) -> str:
    if not isinstance(table, str) or table not in _SPECS:
        raise StandardsError(
            f"unknown standards table {table!r}; known tables: {', '.join(TABLES)}"
        )
    return table


def _check_number(table: str, what: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real) or not math.isfinite(value):
        raise StandardsError(f"{table}: {what} must be a finite number in mm, found {value!r}", what)
    return float(value)


def _is_gear(table: str) -> bool:
    return table.startswith("iso1328_")


def _range_text(table: str) -> str:
    spec = _SPECS[table]
    lo, hi = size_range(table)
    rel = "<=" if spec.lower_inclusive else "<"
    return f"{_fmt(lo)} {rel} {spec.symbol} <= {_fmt(hi)} mm"


def _grade_text(table: str) -> str:
    lo, hi = grade_range(table)
    if table == "iso286":
        return f"grades -1 (IT01), 0 (IT0), 1..{hi} (IT1..IT{hi})"
    return f"grades {lo}..{hi}"


def _check_grade(table: str, grade: object) -> int:
    # Integral covers numpy integers; bool is excluded because True/False as a grade is a bug.
    if isinstance(grade, bool) or not isinstance(grade, numbers.Integral):
        raise StandardsError(f"{table}: grade must be an integer, found {grade!r}")
    g = int(grade)
    lo, hi = grade_range(table)
    if not lo <= g <= hi:
        raise StandardsError(f"{table}: grade {g} is outside the table ({_grade_text(table)})")
    return g


def _band_index(limits_lower: tuple[float, ...], limits_upper: tuple[float, ...], x: float,
                lower_inclusive: bool) -> int | None:
    """Index of the band holding x (lower limit exclusive, upper inclusive), or None."""
    first = limits_lower[0]
    if x < first or (x == first and not lower_inclusive) or x > limits_upper[-1]:
        return None
    # Linear scan: tables have at most 21 rows, and it keeps the boundary rule obvious.
    for k, hi in enumerate(limits_upper):
        if x <= hi:
            return k
    return None  # unreachable: x <= limits_upper[-1] was checked


def grade_range(table: str) -> tuple[int, int]:
    """Lowest and highest grade a table defines.

    Parameters
    ----------
    table
        Table id, one of :data:`TABLES`.

    Returns
    -------
    tuple of int
        ``(lowest, highest)``. For ``"iso286"`` the lowest is -1 (IT01).

    Raises
    ------
    StandardsError
        If the table id is unknown.
    """
    table = _check_table(table)
    if _is_gear(table):
        return _ISO1328_GRADES
    grades = _load(table).grades
    return grades[0], grades[-1]


def size_bands(table: str) -> tuple[tuple[float, float], ...]:
    """Main-dimension bands of a table, in mm, in increasing order.

    Parameters
    ----------
    table
        Table id, one of :data:`TABLES`.

    Returns
    -------
    tuple of (float, float)
        ``(lower, upper)`` per band; a size equal to ``upper`` belongs to that band.
        For the ISO 1328 tables these are the reference-diameter bands.

    Raises
    ------
    StandardsError
        If the table id is unknown.
    """
    table = _check_table(table)
    if _is_gear(table):
        lim = _ISO1328_D_LIMITS
        return tuple(zip(lim[:-1], lim[1:]))
    t = _load(table)
    return tuple(zip(t.lower, t.upper))


def module_bands(table: str) -> tuple[tuple[float, float], ...]:
    """Module bands of an ISO 1328 table, in mm.

    Parameters
    ----------
    table
        ``"iso1328_Fp"`` or ``"iso1328_fpt"``.

    Returns
    -------
    tuple of (float, float)
        ``(lower, upper)`` per band; the first band includes its lower limit 0.5 mm.

    Raises
    ------
    StandardsError
        If the table id is unknown or the table is not indexed by module.
    """
    table = _check_table(table)
    if not _is_gear(table):
        raise StandardsError(f"{table}: is not indexed by module; tables with a module: "
                             f"{', '.join(t for t in TABLES if _is_gear(t))}")
    lim = _ISO1328_M_LIMITS
    return tuple(zip(lim[:-1], lim[1:]))


def size_range(table: str) -> tuple[float, float]:
    """Smallest band limit and largest size a table covers, in mm.

    Parameters
    ----------
    table
        Table id, one of :data:`TABLES`.

    Returns
    -------
    tuple of float
        ``(lower, upper)``. The lower limit itself is excluded for the GB/T 1184 and
        ISO 286 tables (their first band is ``0 < size``) and included for ISO 1328
        (``5 <= d``).

    Raises
    ------
    StandardsError
        If the table id is unknown.
    """
    bands = size_bands(table)
    return bands[0][0], bands[-1][1]


def _iso1328_round(x: float) -> float:
    """ISO 1328-1 rounding: >10 µm to 1 µm, 5..10 µm to 0.5 µm, <5 µm to 0.1 µm."""
    step = 1.0 if x > 10.0 else (0.5 if x >= 5.0 else 0.1)
    # round(..., 1) removes binary noise such as 5.8999999 from the multiplication.
    return round(math.floor(x / step + 0.5) * step, 1)


def _iso1328_value(table: str, d: float, m: float, grade: int) -> float:
    dm = math.sqrt(d)
    base = 0.3 * (m + 0.4 * dm) + 4.0 if table == "iso1328_fpt" else 0.3 * m + 1.25 * dm + 7.0
    return _iso1328_round(base * 2.0 ** ((grade - 5) / 2.0))


def tolerance_um(table: str, size_mm: float, grade: int, *, module_mm: float | None = None) -> float:
    """Tolerance value of a standards table, in µm.

    Parameters
    ----------
    table
        Table id, one of :data:`TABLES`.
    size_mm
        Main dimension in mm: length L, diameter d, nominal size D, or for the ISO
        1328 tables the reference diameter d of the gear. A size equal to a band's
        upper limit belongs to that band.
    grade
        Tolerance grade as an integer. For ``"iso286"``: n for ITn, 0 for IT0 and
        -1 for IT01.
    module_mm
        Module of the gear in mm; required for the ISO 1328 tables and not accepted
        by the others.

    Returns
    -------
    float
        The tabulated tolerance in µm (for ``iso1328_fpt`` the ± limit as printed).

    Raises
    ------
    StandardsError
        Unknown table; size, module or grade outside the table; grade not an
        integer; a module given to a table without one, or missing where needed;
        IT01/IT0 above 500 mm or IT14..IT18 at or below 1 mm (not defined by ISO 286).
    """
    table = _check_table(table)
    spec = _SPECS[table]
    size = _check_number(table, "size", size_mm)
    g = _check_grade(table, grade)

    if _is_gear(table):
        if module_mm is None:
            raise StandardsError(
                f"{table}: module_mm is required "
                f"({_fmt(_ISO1328_M_LIMITS[0])} <= m <= {_fmt(_ISO1328_M_LIMITS[-1])} mm)", "module"
            )
        m = _check_number(table, "module", module_mm)
        d_lim, m_lim = _ISO1328_D_LIMITS, _ISO1328_M_LIMITS
        kd = _band_index(d_lim[:-1], d_lim[1:], size, True)
        if kd is None:
            raise StandardsError(
                f"{table}: {spec.word} {_fmt(size)} mm is outside the table ({_range_text(table)})"
            )
        km = _band_index(m_lim[:-1], m_lim[1:], m, True)
        if km is None:
            raise StandardsError(
                f"{table}: module {_fmt(m)} mm is outside the table "
                f"({_fmt(m_lim[0])} <= m <= {_fmt(m_lim[-1])} mm)", "module"
            )
        # ISO 1328-1 evaluates its formulas at the geometric mean of each band.
        d_mean = math.sqrt(d_lim[kd] * d_lim[kd + 1])
        m_mean = math.sqrt(m_lim[km] * m_lim[km + 1])
        return _iso1328_value(table, d_mean, m_mean, g)

    if module_mm is not None:
        raise StandardsError(
            f"{table}: takes no module, found module_mm={module_mm!r}; "
            "only iso1328_Fp and iso1328_fpt take one", "module"
        )
    t = _load(table)
    k = _band_index(t.lower, t.upper, size, spec.lower_inclusive)
    if k is None:
        raise StandardsError(
            f"{table}: {spec.word} {_fmt(size)} mm is outside the table ({_range_text(table)})"
        )
    if table == "iso286" and 14 <= g and size <= _ISO286_COARSE_MIN_MM:
        raise StandardsError(
            f"iso286: IT{g} is not used for D = {_fmt(size)} mm "
            f"(IT14..IT18 only for {_fmt(_ISO286_COARSE_MIN_MM)} < D <= {_fmt(t.upper[-1])} mm)"
        )
    value = t.values[g][k]
    if value is None:
        defined = [hi for hi, v in zip(t.upper, t.values[g]) if v is not None]
        name = ("IT01" if g == -1 else f"IT{g}") if table == "iso286" else f"grade {g}"
        raise StandardsError(
            f"{table}: {name} is not defined for {spec.symbol} = {_fmt(size)} mm "
            f"({name} only for 0 < {spec.symbol} <= {_fmt(max(defined))} mm)"
        )
    return value


def worm_gear_angular_error_rad(grade: int, module_mm: float, diameter_mm: float) -> float:
    """Indexing (angular) error of a worm-driven rotary axis, ISO 1328-1 proxy, in rad.

    The total cumulative pitch deviation Fp of the worm wheel, taken as an arc on its
    reference circle, divided by the reference radius: ``Fp / (d / 2)``. Fp comes from
    ``tolerance_um("iso1328_Fp", d, grade, module_mm=m)``; the radius is that of the
    actual wheel, not of the band mean. ISO 1328-1 is for cylindrical gears; it stands
    in for the worm-gear standard GB/T 10089, whose tables were not available.

    Parameters
    ----------
    grade
        ISO 1328-1 accuracy grade, 0..12.
    module_mm
        Module of the worm wheel in mm (0.5..70).
    diameter_mm
        Reference diameter of the worm wheel in mm (5..10000).

    Returns
    -------
    float
        Angular error in radians.

    Raises
    ------
    StandardsError
        Any case :func:`tolerance_um` rejects for ``"iso1328_Fp"``.
    """
    fp_um = tolerance_um("iso1328_Fp", diameter_mm, grade, module_mm=module_mm)
    return fp_um * 1e-3 / (float(diameter_mm) / 2.0)
