"""Tests of allocator.standards against the published tables and their construction rules.

Oracles: cells of the published standards (GB/T 1184-1996 Annex B, ISO 286-1 Table 1,
ISO 1328-1:1995 Tables 1 and 2), the ISO 286 tolerance-unit formulas, the B2 = ISO 286
shifted-by-three-grades relation, the ISO 1328-1 formulas re-evaluated here with
exact decimal arithmetic, and the published band limits.
"""

from __future__ import annotations

import math
import subprocess
import sys
import zipfile
from decimal import ROUND_HALF_UP, Decimal, getcontext
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from allocator.model import standards
from allocator.errors import StandardsError
from allocator.model.standards import (
    TABLES,
    grade_range,
    module_bands,
    size_bands,
    size_range,
    tolerance_um,
    worm_gear_angular_error_rad,
)

# Band limits as printed in the standards (upper limits; the first band starts at 0,
# or at 5 mm / 0.5 mm for ISO 1328-1).
PUBLISHED_LIMITS = {
    "gbt1184_B1": (10, 16, 25, 40, 63, 100, 160, 250, 400, 630, 1000, 1600, 2500, 4000, 6300, 10000),
    "gbt1184_B2": (3, 6, 10, 18, 30, 50, 80, 120, 180, 250, 315, 400, 500),
    "gbt1184_B3": (10, 16, 25, 40, 63, 100, 160, 250, 400, 630, 1000, 1600, 2500, 4000, 6300, 10000),
    "gbt1184_B4": (1, 3, 6, 10, 18, 30, 50, 120, 250, 500, 800, 1250, 2000, 3150, 5000, 8000, 10000),
    "iso286": (3, 6, 10, 18, 30, 50, 80, 120, 180, 250, 315, 400, 500,
               630, 800, 1000, 1250, 1600, 2000, 2500, 3150),
}
ISO1328_D = (5, 20, 50, 125, 280, 560, 1000, 1600, 2500, 4000, 6000, 8000, 10000)
ISO1328_M = (0.5, 2, 3.5, 6, 10, 16, 25, 40, 70)
CSV_TABLES = tuple(PUBLISHED_LIMITS)
GEAR_TABLES = ("iso1328_Fp", "iso1328_fpt")


def _bands(limits, start=0.0):
    lows = (start,) + tuple(limits[:-1])
    return list(zip(lows, limits))


def _defined(table, size, grade):
    """Value, or None where the standard leaves the cell undefined."""
    try:
        return tolerance_um(table, size, grade)
    except StandardsError:
        return None


# --------------------------------------------------------------------------- spot values

# (table, size in mm, grade, published value in µm)
PUBLISHED_CELLS = [
    ("iso286", 65.0, 7, 30.0),      # IT7, 50 < D <= 80
    ("iso286", 25.0, 6, 13.0),      # IT6, 18 < D <= 30
    ("iso286", 40.0, 8, 39.0),      # IT8, 30 < D <= 50
    ("iso286", 150.0, 11, 250.0),   # IT11, 120 < D <= 180
    ("iso286", 450.0, 5, 27.0),     # IT5, 400 < D <= 500
    ("iso286", 2.0, 9, 25.0),       # IT9, D <= 3
    ("iso286", 2.0, -1, 0.3),       # IT01, D <= 3
    ("iso286", 150.0, 0, 2.0),      # IT0, 120 < D <= 180
    ("iso286", 900.0, 7, 90.0),     # IT7, 800 < D <= 1000
    ("iso286", 3000.0, 6, 135.0),   # IT6, 2500 < D <= 3150
    ("iso286", 8.0, 12, 150.0),     # IT12, 6 < D <= 10
    ("gbt1184_B1", 80.0, 5, 6.0),   # 63 < L <= 100
    ("gbt1184_B1", 120.0, 5, 8.0),  # 100 < L <= 160
    ("gbt1184_B1", 5.0, 1, 0.2),
    ("gbt1184_B1", 8000.0, 12, 2000.0),
    ("gbt1184_B1", 300.0, 7, 30.0),
    ("gbt1184_B1", 1200.0, 6, 40.0),
    ("gbt1184_B2", 2.0, 0, 0.1),
    ("gbt1184_B2", 25.0, 5, 2.5),
    ("gbt1184_B2", 100.0, 7, 10.0),
    ("gbt1184_B2", 450.0, 12, 155.0),
    ("gbt1184_B2", 40.0, 6, 4.0),
    ("gbt1184_B3", 120.0, 5, 20.0),
    ("gbt1184_B3", 5.0, 1, 0.4),
    ("gbt1184_B3", 8000.0, 12, 4000.0),
    ("gbt1184_B3", 300.0, 7, 80.0),
    ("gbt1184_B3", 50.0, 4, 8.0),
    ("gbt1184_B4", 0.5, 1, 0.4),
    ("gbt1184_B4", 2.0, 9, 20.0),
    ("gbt1184_B4", 100.0, 7, 25.0),
    ("gbt1184_B4", 9000.0, 12, 4000.0),
    ("gbt1184_B4", 25.0, 5, 6.0),
    ("gbt1184_B4", 200.0, 8, 50.0),
]


@pytest.mark.parametrize(("table", "size", "grade", "expected"), PUBLISHED_CELLS)
def test_published_cells(table, size, grade, expected):
    assert tolerance_um(table, size, grade) == pytest.approx(expected, abs=1e-12)


@pytest.mark.parametrize("table", CSV_TABLES)
def test_band_limits_are_the_published_ones(table):
    assert size_bands(table) == tuple(
        (float(a), float(b)) for a, b in _bands(PUBLISHED_LIMITS[table])
    )
    assert size_range(table) == (0.0, float(PUBLISHED_LIMITS[table][-1]))


def test_gear_bands_are_the_published_ones():
    for table in GEAR_TABLES:
        assert size_bands(table) == tuple(zip(map(float, ISO1328_D[:-1]), map(float, ISO1328_D[1:])))
        assert module_bands(table) == tuple(zip(map(float, ISO1328_M[:-1]), map(float, ISO1328_M[1:])))
        assert size_range(table) == (5.0, 10000.0)


def test_grade_ranges():
    expected = {"gbt1184_B1": (1, 12), "gbt1184_B2": (0, 12), "gbt1184_B3": (1, 12),
                "gbt1184_B4": (1, 12), "iso286": (-1, 18), "iso1328_Fp": (0, 12),
                "iso1328_fpt": (0, 12)}
    assert set(TABLES) == set(expected)
    for table, rng in expected.items():
        assert grade_range(table) == rng


# --------------------------------------------------------------------------- ISO 286 formulas

ISO286_K_UP_TO_500 = dict(zip(range(5, 19), (7, 10, 16, 25, 40, 64, 100, 160, 250, 400, 640, 1000, 1600, 2500)))
ISO286_K_ABOVE_500 = dict(zip(range(1, 19), (2, 2.7, 3.7, 5, 7, 10, 16, 25, 40, 64, 100, 160, 250,
                                              400, 640, 1000, 1600, 2500)))


def test_iso286_tolerance_unit_up_to_500mm():
    """IT_k ≈ k·i, i = 0.45·∛D + 0.001·D, D the geometric mean of the band (3 < D <= 500)."""
    checked = 0
    for lo, hi in _bands(PUBLISHED_LIMITS["iso286"]):
        if lo < 3 or hi > 500:
            continue
        d = math.sqrt(lo * hi)
        i = 0.45 * d ** (1 / 3) + 0.001 * d
        for grade, k in ISO286_K_UP_TO_500.items():
            value = tolerance_um("iso286", hi, grade)
            assert abs(value - k * i) <= 0.15 * k * i, (lo, hi, grade, value, k * i)
            checked += 1
    assert checked == 12 * 14


def test_iso286_tolerance_unit_above_500mm():
    """IT_k ≈ k·I, I = 0.004·D + 2.1, for 500 < D <= 3150 (ISO 286-1 Annex A)."""
    for lo, hi in _bands(PUBLISHED_LIMITS["iso286"]):
        if lo < 500:
            continue
        big_i = 0.004 * math.sqrt(lo * hi) + 2.1
        for grade, k in ISO286_K_ABOVE_500.items():
            value = tolerance_um("iso286", hi, grade)
            assert abs(value - k * big_i) <= 0.15 * k * big_i, (lo, hi, grade, value, k * big_i)


def test_gbt1184_b2_is_iso286_shifted_by_three_grades():
    checked = 0
    for lo, hi in _bands(PUBLISHED_LIMITS["gbt1184_B2"]):
        for size in (hi, 0.5 * (lo + hi)):
            for grade in range(2, 13):  # grade 2 <-> IT01 (= -1), grade 3 <-> IT0
                assert tolerance_um("gbt1184_B2", size, grade) == tolerance_um("iso286", size, grade - 3)
                checked += 1
    assert checked == 13 * 2 * 11


def test_iso286_undefined_cells():
    # IT01 and IT0 are tabulated only up to 500 mm.
    for grade in (-1, 0):
        assert tolerance_um("iso286", 500.0, grade) > 0
        with pytest.raises(StandardsError, match=r"not defined for D = 501 mm"):
            tolerance_um("iso286", 501.0, grade)
    # IT14..IT18 are not used at or below 1 mm.
    for grade in range(14, 19):
        with pytest.raises(StandardsError, match=r"not used for D = 1 mm"):
            tolerance_um("iso286", 1.0, grade)
        assert tolerance_um("iso286", 1.5, grade) == tolerance_um("iso286", 3.0, grade)
    assert tolerance_um("iso286", 1.0, 13) == 140.0


# --------------------------------------------------------------------------- monotonicity

def _rep_sizes(table):
    return [0.5 * (a + b) for a, b in size_bands(table)]


@pytest.mark.parametrize("table", CSV_TABLES)
def test_strictly_increasing_in_grade(table):
    lo, hi = grade_range(table)
    for size in _rep_sizes(table):
        values = [v for g in range(lo, hi + 1) if (v := _defined(table, size, g)) is not None]
        assert len(values) >= 12
        assert all(b > a for a, b in zip(values, values[1:])), (table, size, values)


@pytest.mark.parametrize("table", CSV_TABLES)
def test_non_decreasing_in_size(table):
    lo, hi = grade_range(table)
    sizes = _rep_sizes(table)
    for g in range(lo, hi + 1):
        values = [v for s in sizes if (v := _defined(table, s, g)) is not None]
        assert len(values) >= 2
        assert all(b >= a for a, b in zip(values, values[1:])), (table, g, values)
        assert values[-1] > values[0]


@pytest.mark.parametrize("table", GEAR_TABLES)
def test_gear_tables_monotonic(table):
    d_reps = [math.sqrt(a * b) for a, b in size_bands(table)]
    m_reps = [math.sqrt(a * b) for a, b in module_bands(table)]
    grid = np.array([[[tolerance_um(table, d, q, module_mm=m) for q in range(13)]
                      for m in m_reps] for d in d_reps])
    assert np.all(np.diff(grid, axis=2) > 0)   # grade
    assert np.all(np.diff(grid, axis=0) >= 0)  # diameter
    assert np.all(np.diff(grid, axis=1) >= 0)  # module
    if table == "iso1328_Fp":
        # Fp grows with diameter faster than with module; both must matter.
        assert np.all(grid[-1, :, 5] > grid[0, :, 5])
    assert np.all(grid[:, -1, 5] > grid[:, 0, 5])


# --------------------------------------------------------------------------- boundaries

@pytest.mark.parametrize("table", CSV_TABLES)
def test_a_size_on_a_limit_belongs_to_the_lower_band(table):
    bands = _bands(PUBLISHED_LIMITS[table])
    lo_g, hi_g = grade_range(table)
    differing = 0
    for (a, b), (_, c) in zip(bands, bands[1:]):
        for g in range(lo_g, hi_g + 1):
            below = _defined(table, 0.5 * (a + b), g)
            above = _defined(table, 0.5 * (b + c), g)
            if below is None or above is None:
                continue
            assert tolerance_um(table, float(b), g) == below
            assert tolerance_um(table, math.nextafter(float(b), math.inf), g) == above
            differing += below != above
    assert differing > 0  # the check above can tell the bands apart


def test_boundary_example_b1():
    assert tolerance_um("gbt1184_B1", 100.0, 5) == 6.0
    assert tolerance_um("gbt1184_B1", 100.001, 5) == 8.0
    assert tolerance_um("gbt1184_B1", 10000.0, 12) == 2000.0


def test_gear_boundaries_first_band_includes_its_lower_limit():
    for table in GEAR_TABLES:
        at5 = tolerance_um(table, 5.0, 7, module_mm=0.5)
        assert at5 == tolerance_um(table, 10.0, 7, module_mm=1.0)
        assert tolerance_um(table, 20.0, 7, module_mm=2.0) == at5
        assert tolerance_um(table, 20.0001, 7, module_mm=2.0) == tolerance_um(table, 35.0, 7, module_mm=1.0)
        assert tolerance_um(table, 20.0, 7, module_mm=2.0001) == tolerance_um(table, 10.0, 7, module_mm=3.0)
        assert tolerance_um(table, 10000.0, 7, module_mm=70.0) > 0
        with pytest.raises(StandardsError):
            tolerance_um(table, math.nextafter(5.0, 0.0), 7, module_mm=1.0)
        with pytest.raises(StandardsError):
            tolerance_um(table, 10.0, 7, module_mm=math.nextafter(0.5, 0.0))


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(["gbt1184_B1", "gbt1184_B3", "gbt1184_B4", "iso286"]),
       st.floats(min_value=1e-6, max_value=1.0),
       st.integers(min_value=1, max_value=12))
def test_lookup_matches_independent_band_search(table, frac, grade):
    """Any size inside the table gives the value of the published band that holds it."""
    limits = PUBLISHED_LIMITS[table]
    size = frac * limits[-1]
    k = next(j for j, hi in enumerate(limits) if size <= hi)
    lo = 0.0 if k == 0 else limits[k - 1]
    mid = 0.5 * (lo + limits[k])
    assert _defined(table, size, grade) == _defined(table, mid, grade)


# --------------------------------------------------------------------------- ISO 1328-1

# ISO 1328-1:1995 Table 1 (fpt, ±) and Table 2 (Fp), grades 0..12, row 5 <= d <= 20, 0.5 <= m <= 2.
PUBLISHED_FPT_5_20_M05_2 = (0.8, 1.2, 1.7, 2.3, 3.3, 4.7, 6.5, 9.5, 13, 19, 26, 37, 53)
PUBLISHED_FP_5_20_M05_2 = (2.0, 2.8, 4.0, 5.5, 8.0, 11, 16, 23, 32, 45, 64, 90, 127)


def test_iso1328_published_rows_small_gear():
    for q in range(13):
        assert tolerance_um("iso1328_fpt", 12.0, q, module_mm=1.0) == PUBLISHED_FPT_5_20_M05_2[q]
        assert tolerance_um("iso1328_Fp", 12.0, q, module_mm=1.0) == PUBLISHED_FP_5_20_M05_2[q]


@pytest.mark.parametrize(("table", "module", "grades_5_to_8"), [
    ("iso1328_Fp", 3.0, (19, 27, 38, 53)),     # 50 < d <= 125, 2 < m <= 3.5
    ("iso1328_fpt", 3.0, (6.0, 8.5, 12, 17)),
    ("iso1328_Fp", 1.0, (18, 26, 37, 52)),     # 50 < d <= 125, 0.5 <= m <= 2
    ("iso1328_fpt", 1.0, (5.5, 7.5, 11, 15)),
])
def test_iso1328_published_cells_mid_gear(table, module, grades_5_to_8):
    got = tuple(tolerance_um(table, 80.0, q, module_mm=module) for q in range(5, 9))
    assert got == tuple(float(v) for v in grades_5_to_8)


def _decimal_reference(table, d_lo, d_hi, m_lo, m_hi, grade):
    """ISO 1328-1 value and its rounding step, evaluated in 40-digit decimal arithmetic."""
    getcontext().prec = 40
    d = (Decimal(d_lo) * Decimal(d_hi)).sqrt()
    m = (Decimal(str(m_lo)) * Decimal(str(m_hi))).sqrt()
    if table == "iso1328_fpt":
        base = Decimal("0.3") * (m + Decimal("0.4") * d.sqrt()) + 4
    else:
        base = Decimal("0.3") * m + Decimal("1.25") * d.sqrt() + 7
    exact = base * Decimal(2).sqrt() ** (grade - 5) if grade >= 5 else base / Decimal(2).sqrt() ** (5 - grade)
    step = Decimal(1) if exact > 10 else (Decimal("0.5") if exact >= 5 else Decimal("0.1"))
    rounded = (exact / step).quantize(Decimal(1), rounding=ROUND_HALF_UP) * step
    return float(exact), float(rounded), float(step)


@pytest.mark.parametrize("table", GEAR_TABLES)
def test_iso1328_formula_and_rounding_everywhere(table):
    for d_lo, d_hi in zip(ISO1328_D[:-1], ISO1328_D[1:]):
        for m_lo, m_hi in zip(ISO1328_M[:-1], ISO1328_M[1:]):
            size = 0.5 * (d_lo + d_hi)
            module = 0.5 * (m_lo + m_hi)
            for q in range(13):
                value = tolerance_um(table, size, q, module_mm=module)
                exact, rounded, step = _decimal_reference(table, d_lo, d_hi, m_lo, m_hi, q)
                assert value == pytest.approx(rounded, abs=1e-9)
                assert abs(value - exact) <= step / 2 + 1e-9


def _half_step(value):
    """Half the ISO 1328-1 rounding step of a rounded value: the most rounding can move it."""
    return (1.0 if value > 10 else 0.5 if value >= 5 else 0.1) / 2


@pytest.mark.parametrize("table", GEAR_TABLES)
def test_iso1328_two_grades_double_the_value(table):
    """Step factor sqrt(2) per grade: two grades double the value, within rounding."""
    for size in (12.0, 80.0, 700.0, 9000.0):
        for module in (1.0, 8.0, 50.0):
            for q in range(11):
                v0 = tolerance_um(table, size, q, module_mm=module)
                v2 = tolerance_um(table, size, q + 2, module_mm=module)
                assert abs(v2 - 2 * v0) <= _half_step(v2) + 2 * _half_step(v0) + 1e-9


def test_worm_gear_angular_error():
    # Fp = 16 µm (grade 6, 5 <= d <= 20, m <= 2) over a 5 mm radius.
    assert worm_gear_angular_error_rad(6, 1.0, 10.0) == pytest.approx(16e-3 / 5.0, rel=1e-12)
    # Fp = 19 µm (grade 5, 50 < d <= 125, 2 < m <= 3.5) over the actual 60 mm radius.
    assert worm_gear_angular_error_rad(5, 3.0, 120.0) == pytest.approx(19e-3 / 60.0, rel=1e-12)
    values = [worm_gear_angular_error_rad(q, 4.0, 240.0) for q in range(13)]
    assert all(b > a for a, b in zip(values, values[1:]))
    with pytest.raises(StandardsError, match=r"^iso1328_Fp: reference diameter 3 mm"):
        worm_gear_angular_error_rad(6, 1.0, 3.0)


# --------------------------------------------------------------------------- errors

ERROR_CASES = [
    # (call, pieces the one-line message must contain)
    (lambda: tolerance_um("gbt1184_B1", 12000, 5),
     ["gbt1184_B1: length 12000 mm is outside the table (0 < L <= 10000 mm)"]),
    (lambda: tolerance_um("gbt1184_B2", 0.0, 5), ["gbt1184_B2", "diameter 0 mm", "0 < d <= 500 mm"]),
    (lambda: tolerance_um("gbt1184_B3", -4.0, 5), ["gbt1184_B3", "length -4 mm", "0 < L <= 10000 mm"]),
    (lambda: tolerance_um("iso286", 3150.5, 7), ["iso286", "3150.5 mm", "0 < D <= 3150 mm"]),
    (lambda: tolerance_um("gbt1184_B4", 10.0, 13), ["gbt1184_B4", "grade 13", "grades 1..12"]),
    (lambda: tolerance_um("gbt1184_B1", 10.0, 0), ["gbt1184_B1", "grade 0", "grades 1..12"]),
    (lambda: tolerance_um("iso286", 10.0, -2), ["iso286", "grade -2", "-1 (IT01)", "1..18"]),
    (lambda: tolerance_um("iso286", 10.0, 7.0), ["iso286", "grade must be an integer", "7.0"]),
    (lambda: tolerance_um("gbt1184_B2", 10.0, True), ["gbt1184_B2", "grade must be an integer", "True"]),
    (lambda: tolerance_um("gbt1184_B2", float("nan"), 5), ["gbt1184_B2", "finite number", "nan"]),
    (lambda: tolerance_um("gbt1184_B1", "100", 5), ["gbt1184_B1", "finite number", "'100'"]),
    (lambda: tolerance_um("iso286", 630.0, -1), ["iso286", "IT01", "630 mm", "0 < D <= 500 mm"]),
    (lambda: tolerance_um("iso286", 0.8, 16), ["iso286", "IT16", "0.8 mm", "1 < D"]),
    (lambda: tolerance_um("din_876", 10.0, 5), ["din_876", *TABLES]),
    (lambda: tolerance_um("gbt1184_B1", 10.0, 5, module_mm=2.0), ["gbt1184_B1", "module_mm=2.0"]),
    (lambda: tolerance_um("iso1328_Fp", 100.0, 5), ["iso1328_Fp", "module_mm is required", "0.5 <= m <= 70"]),
    (lambda: tolerance_um("iso1328_fpt", 100.0, 5, module_mm=0.3),
     ["iso1328_fpt", "module 0.3 mm", "0.5 <= m <= 70 mm"]),
    (lambda: tolerance_um("iso1328_Fp", 12000.0, 5, module_mm=3.0),
     ["iso1328_Fp", "reference diameter 12000 mm", "5 <= d <= 10000 mm"]),
    (lambda: tolerance_um("iso1328_fpt", 100.0, 13, module_mm=3.0), ["iso1328_fpt", "grade 13", "grades 0..12"]),
    (lambda: grade_range("iso_286"), ["iso_286", "iso286"]),
    (lambda: size_range("B1"), ["'B1'", "gbt1184_B1"]),
    (lambda: module_bands("iso286"), ["iso286", "not indexed by module", "iso1328_Fp"]),
]


@pytest.mark.parametrize(("call", "pieces"), ERROR_CASES)
def test_error_messages(call, pieces):
    with pytest.raises(StandardsError) as info:
        call()
    message = str(info.value)
    assert "\n" not in message
    for piece in pieces:
        assert piece in message, (piece, message)


def test_each_error_case_has_its_own_message():
    messages = []
    for call, _ in ERROR_CASES:
        try:
            call()
        except StandardsError as err:
            messages.append(str(err))
    assert len(messages) == len(ERROR_CASES)
    assert len(set(messages)) == len(messages)


def test_numpy_scalars_are_accepted():
    assert tolerance_um("iso286", np.float64(65.0), np.int64(7)) == 30.0
    assert tolerance_um("iso1328_Fp", np.float32(12.0), np.int32(6), module_mm=np.float64(1.0)) == 16.0


# --------------------------------------------------------------------------- packaging

def test_tables_load_from_a_zipped_package(tmp_path: Path):
    """The data are read through importlib.resources, so a zipped (non-editable) package works."""
    pkg = Path(standards.__file__).parents[1]
    archive = tmp_path / "allocator_only.zip"
    with zipfile.ZipFile(archive, "w") as zf:
        # A bare __init__ keeps this test independent of the rest of the package.
        zf.writestr("allocator/__init__.py", "")
        zf.write(pkg / "errors.py", "allocator/errors.py")
        zf.writestr("allocator/model/__init__.py", "")
        zf.write(pkg / "model" / "standards.py", "allocator/model/standards.py")
        for csv_file in sorted((pkg / "data").glob("*.csv")):
            zf.write(csv_file, f"allocator/data/{csv_file.name}")
    code = (
        "import allocator.model.standards as s; "
        "assert s.__file__.startswith(%r), s.__file__; "
        "print(s.tolerance_um('iso286', 65.0, 7), s.tolerance_um('gbt1184_B4', 0.5, 1))" % str(archive)
    )
    out = subprocess.run([sys.executable, "-I", "-c", f"import sys; sys.path.insert(0, {str(archive)!r}); {code}"],
                         capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["30.0", "0.4"]
