"""Fuzz the front door: malformed model files and command lines end in one line, exit 2.

Hypothesis draws mutations of the shipped model files (byte-level, structural, semantic)
and of command lines; each case runs the CLI in-process (``main(argv)``, stderr captured)
and must end either normally (exit 0: the mutation left a valid input) or with exactly one
``allocator: error:`` line and exit 2: never a traceback, never another exception. The heavy
work behind a valid command line (Monte Carlo, the exact search, a whole report) is
replaced by a sentinel, because the point is that input is checked before it starts.

``python -m tests.test_fuzz N [OUT.json [SEED]]`` runs a larger campaign: N model-file cases
and N command lines from a seeded generator, the failures grouped by class (the figures
quoted in the change notes, ``experiments/results/fuzz_campaign.json``).
"""

from __future__ import annotations

import contextlib
import io
import math
import re
import sys
import tempfile
import traceback
from collections import Counter
from pathlib import Path
from typing import Callable

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from allocator.cli import main
from allocator.model import builtin_models

class Draws:
    """Random choices from hypothesis (in the suite) or from a seeded ``random.Random`` (campaign)."""

    def __init__(self, source) -> None:
        self.source = source

    def _get(self, strategy, fallback):
        if isinstance(self.source, st.DataObject):
            return self.source.draw(strategy)
        return fallback(self.source)

    def int(self, lo: int, hi: int) -> int:
        return self._get(st.integers(lo, hi), lambda rng: rng.randint(lo, hi))

    def choice(self, items):
        items = list(items)
        return self._get(st.sampled_from(items), lambda rng: rng.choice(items))

    def coin(self) -> bool:
        return self._get(st.booleans(), lambda rng: rng.random() < 0.5)


MODELS = ("shoe_last", "vmc_3axis", "five_axis")
TEXTS = {m: builtin_models()[m].read_bytes() for m in MODELS}

# Values a careless or hostile file or command line may hold where a number belongs.
NASTY_NUMBERS = (
    "0", "-0.0", "-1", "1e200", "-1e200", "1e-320", "1e308", "1e400", "nan", "inf", "-inf",
    "99999999999999999999999999999", "-99999999999999999999999", "0.5", "3.7", "true", '"5"', "[]", "{}",
    "[1e200, 1e200, 0]", "[0, 0, 0]", "[1, 2]", "1_000", "0x10",
)
NASTY_KEYS = ('"--5"', '"²"', '" 5 "', '"05"', '"5.0"', '"-1"', '"999999999999999999999"', '""', '"x"')
NASTY_STRINGS = ('""', '"nope"', '"o"', '"a1"', '"*"', '"\\u00e9"', '"x guide rail"', '"c"', '"z"')
BAD_BYTES = (b"\xff", b"\xfe\xfe", b"\xc3", b"\x00", b"\xed\xa0\x80", b"\xe2\x82", b"\r", b"\x1b[31m")

NUMBER = re.compile(rb"(?<=[=\[,] )-?[0-9][0-9_.eE+-]*|(?<=\[)-?[0-9][0-9_.eE+-]*")
STRING = re.compile(rb'(?<== )"[^"\n]*"')


# -- mutations of model files --------------------------------------------------------------

def _lines(data: bytes) -> list[bytes]:
    return data.split(b"\n")


def byte_flip(data: bytes, r: "Draws") -> bytes:
    i = r.int(0, len(data) - 1)
    return data[:i] + bytes([data[i] ^ r.int(1, 255)]) + data[i + 1:]


def byte_insert(data: bytes, r: "Draws") -> bytes:
    i = r.int(0, len(data))
    return data[:i] + r.choice(BAD_BYTES) + data[i:]


def truncate(data: bytes, r: "Draws") -> bytes:
    return data[: r.int(0, len(data) - 1)]


def delete_line(data: bytes, r: "Draws") -> bytes:
    lines = _lines(data)
    del lines[r.int(0, len(lines) - 1)]
    return b"\n".join(lines)


def duplicate_line(data: bytes, r: "Draws") -> bytes:
    lines = _lines(data)
    i = r.int(0, len(lines) - 1)
    lines.insert(r.int(0, len(lines)), lines[i])
    return b"\n".join(lines)


def swap_lines(data: bytes, r: "Draws") -> bytes:
    lines = _lines(data)
    i, j = r.int(0, len(lines) - 1), r.int(0, len(lines) - 1)
    lines[i], lines[j] = lines[j], lines[i]
    return b"\n".join(lines)


def drop_table(data: bytes, r: "Draws") -> bytes:
    """Delete one ``[table]`` block (header up to the next header)."""
    lines = _lines(data)
    heads = [i for i, ln in enumerate(lines) if ln.startswith(b"[")]
    i = r.choice(heads)
    j = next((k for k in heads if k > i), len(lines))
    return b"\n".join(lines[:i] + lines[j:])


def replace_number(data: bytes, r: "Draws") -> bytes:
    spots = list(NUMBER.finditer(data))
    m = r.choice(spots)
    return data[: m.start()] + r.choice(NASTY_NUMBERS).encode() + data[m.end():]


def replace_string(data: bytes, r: "Draws") -> bytes:
    spots = list(STRING.finditer(data))
    m = r.choice(spots)
    return data[: m.start()] + r.choice(NASTY_STRINGS).encode() + data[m.end():]


def replace_cost_key(data: bytes, r: "Draws") -> bytes:
    """Rename one grade key of a cost table (``"5" = 12.0``), or add one beside it."""
    spots = list(re.finditer(rb'"(-?[0-9]+)" = ', data))
    if not spots:
        return replace_number(data, r)
    m = r.choice(spots)
    key = r.choice(NASTY_KEYS).encode()
    if r.coin():
        return data[: m.start()] + key + b" = " + data[m.end():]
    return data[: m.start()] + key + b" = 1.0, " + data[m.start():]


def cost_table(data: bytes, r: "Draws") -> bytes:
    """Give one component a cost table over grades 0..12 with one key missing, renamed or doubled."""
    spots = list(re.finditer(rb"cost = \{[^}\n]*\}", data))
    if not spots:
        return replace_number(data, r)
    m = r.choice(spots)
    keys = [f'"{g}"' for g in range(13)]
    i = r.int(0, len(keys) - 1)
    how = r.choice(("drop", "rename", "double"))
    if how == "drop":
        del keys[i]
    elif how == "rename":
        keys[i] = r.choice(NASTY_KEYS)
    else:
        keys.insert(i, r.choice(NASTY_KEYS))
    table = ", ".join(f"{k} = {10.0 + n}" for n, k in enumerate(keys))
    return data[: m.start()] + f'cost = {{ model = "table", costs = {{ {table} }} }}'.encode() + data[m.end():]


CORRELATION_VALUES = ("0.8", "-1", "1", "1.5", "nan", "1e400", "99999999999999999999", '"x"', "[]")


def add_correlation(data: bytes, r: "Draws") -> bytes:
    """Append a [[correlations]] group over a pattern or the components, with a drawn coefficient,
    or give a component a drawn error shape."""
    if r.coin():
        spots = list(re.finditer(rb"^grades = .*$", data, re.M))
        shape = r.choice(('"uniform"', '"truncated_normal"', '"cauchy"', '""', "1", "[]"))
        m = r.choice(spots)
        return data[: m.end()] + b"\ndistribution = " + shape.encode() + data[m.end():]
    names = re.findall(rb'^\[components\.("[^"]+"|\w+)\]', data, re.M)
    who = r.choice((b'parameters = ["*.pos.e*"]', b'parameters = ["*"]', b'parameters = ["nope"]',
                    b"components = [" + b", ".join(names[:2]) + b"]", b"components = []"))
    rho = r.choice(CORRELATION_VALUES).encode()
    return data + b"\n[[correlations]]\n" + who + b"\ncoefficient = " + rho + b"\n"


MODEL_MUTATIONS: dict[str, tuple[str, Callable]] = {
    "byte_flip": ("byte", byte_flip), "byte_insert": ("byte", byte_insert), "truncate": ("byte", truncate),
    "delete_line": ("structural", delete_line), "duplicate_line": ("structural", duplicate_line),
    "swap_lines": ("structural", swap_lines), "drop_table": ("structural", drop_table),
    "replace_number": ("semantic", replace_number), "replace_string": ("semantic", replace_string),
    "replace_cost_key": ("semantic", replace_cost_key), "cost_table": ("semantic", cost_table),
    "add_correlation": ("semantic", add_correlation),
}


# -- mutations of command lines --------------------------------------------------------------

POSES = {"shoe_last": "z=350,x=-150,c=198", "vmc_3axis": "x=100,y=50,z=-20", "five_axis": None}
BASE_ARGV = [
    ["check", "{m}"],
    ["analyze", "{m}", "--station", "1", "--pose", "{pose}"],
    ["simulate", "{m}", "--station", "1", "--pose", "{pose}", "--method", "mc", "--samples", "1000"],
    ["sensitivity", "{m}", "--pose", "{pose}"],
    ["allocate", "{m}", "--target", "0.667", "--radius", "0.05", "--samples", "1000"],
    ["pareto", "{m}", "--targets", "0.5:0.8:4", "--budgets", "100,200"],
    ["report", "{m}", "--out", "{out}", "--samples", "0"],
    ["reproduce", "--out", "{out}", "--samples", "1000"],
]
OPTION_VALUES = (
    "", " ", "nan", "inf", "-inf", "-1", "0", "1e6", "1_000_000", "1e-320", "1e400", "100000000000000000000",
    "0.9999999", "1", "2", "-5", "abc", "z=nan,x=0,c=0", "z=inf,x=0,c=0", "z=350,x=-150,c=198,c=10", "z=1,x=2",
    "x guide rail=3", "x guide rail=99", "spindle=3", "=3", "shoe_lst", "montecarlo", "gaussian", "prim",
    "0.5:0.9:0", "0.5:0.9:1e9", "0.9:0.5:3", "1e6urad", "20", "20urad", "x=8,y=6", "x=1", "é", "/proc/x",
    "/etc/passwd", "--json",
)
EXTRA_OPTIONS = ("--samples", "--seed", "--target", "--radius", "--station", "--pose", "--grade", "--scheme",
                 "--method", "--distribution", "--time-limit", "--grid", "--angle-limit", "--targets", "--budgets",
                 "--out", "--model", "--bogus", "--samp")


class Reached(Exception):
    """The command got past its input checks to the heavy work: the input was accepted."""


def _stop(*args, **kwargs):
    raise Reached


def _stop_after_loading(*args, **kwargs):
    """``study(model, out, ...)`` / ``reproduce(out, model=...)``: they load the model first."""
    from allocator.model import load_model

    load_model(kwargs["model"] if "model" in kwargs else args[0])
    raise Reached


ALWAYS_BAD = {"", " ", "nan", "inf", "-inf", "1e400", "100000000000000000000", "z=nan,x=0,c=0", "z=inf,x=0,c=0",
              "z=350,x=-150,c=198,c=10"}
"""Values no option but a folder name may take: a command line holding one must be refused."""


def mutate_argv(argv: list[str], r: "Draws") -> tuple[list[str], bool]:
    """A mutated command line, and whether it must be refused (it holds an ALWAYS_BAD value)."""
    argv = list(argv)
    kind = r.choice(("value", "value", "add", "drop", "command", "positional"))
    values = [i for i, a in enumerate(argv) if i > 0 and not a.startswith("--")]
    must_fail = False
    if kind == "value" and values:
        i = r.choice(values)
        argv[i] = r.choice(OPTION_VALUES)
        must_fail = argv[i] in ALWAYS_BAD and (argv[i - 1] != "--out" or not argv[i].strip())
    elif kind == "add":
        option, value = r.choice(EXTRA_OPTIONS), r.choice(OPTION_VALUES)
        argv += [option, value]
        must_fail = value in ALWAYS_BAD and (option != "--out" or not value.strip())
    elif kind == "drop" and len(argv) > 1:
        del argv[r.int(1, len(argv) - 1)]
    elif kind == "command":
        argv[0] = r.choice(("chek", "simulat", "allocat", "repro", "", "-h x", "analyse"))
    else:
        argv.insert(1, r.choice(("shoe_last", "extra", "--json")))
    return argv, must_fail


# -- running one case ------------------------------------------------------------------------

def run_cli(argv: list[str]) -> tuple[int | str, str]:
    """``main(argv)`` in-process: its exit code (or the exception that escaped) and stderr."""
    err = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
        try:
            rc: int | str = main(argv)
        except Reached:
            rc = 0
        except SystemExit as exc:
            rc = f"SystemExit({exc.code})"
        except BaseException as exc:  # noqa: BLE001 - anything escaping main is the finding
            rc = type(exc).__name__
            err.write(traceback.format_exc())
    return rc, err.getvalue()


def verdict(rc: int | str, err: str) -> str | None:
    """None when the case behaved; otherwise the class of the failure."""
    if rc == 0:
        return None
    if not isinstance(rc, int):
        return f"escaped {rc}"
    if "Traceback" in err:
        return "traceback"
    lines = [ln for ln in err.splitlines() if ln.strip()]
    if rc != 2:
        return f"exit {rc}"
    if len(lines) != 1:
        return f"{len(lines)} lines"
    if not lines[0].startswith("allocator: error:"):
        return "not an allocator error line"
    return None


@contextlib.contextmanager
def heavy_work_stubbed():
    """Replace the expensive steps behind a valid command line by the ``Reached`` sentinel."""
    from allocator.cli import allocation_cmd, report_cmd, reproduce_cmd, simulate_cmd

    patches = [(allocation_cmd.design, "allocate", _stop), (allocation_cmd, "pareto_front", _stop),
               (simulate_cmd.montecarlo, "simulate", _stop), (report_cmd, "study", _stop_after_loading),
               (reproduce_cmd, "reproduce", _stop_after_loading)]
    saved = [(obj, name, getattr(obj, name)) for obj, name, _ in patches]
    try:
        for obj, name, stub in patches:
            setattr(obj, name, stub)
        yield
    finally:
        for obj, name, value in saved:
            setattr(obj, name, value)


def model_case(tmp: Path, model: str, mutation: str, r: "Draws") -> tuple[str, str | None, str]:
    data = TEXTS[model]
    for _ in range(r.int(1, 2)):
        if not data:
            break  # truncated to nothing: no second mutation to apply
        data = MODEL_MUTATIONS[mutation][1](data, r)
    path = tmp / f"{model}.toml"
    path.write_bytes(data)
    rc, err = run_cli(["check", str(path)])
    bad = verdict(rc, err)
    if rc == 0 and bad is None:
        bad = accepted_but_unusable(path)
    return f"{MODEL_MUTATIONS[mutation][0]}/{mutation}", bad, err


def accepted_but_unusable(path: Path) -> str | None:
    """A file ``check`` accepts must give finite, positive σ and finite Jacobians everywhere
    the later commands look: at every grade of every component and at the centre and the
    corners of the workspace, on every station. None when it does."""
    import itertools

    import numpy as np

    from allocator.kinematics.errormodel import error_model
    from allocator.model import load_model
    from allocator.model.tolerances import sigmas

    machine = load_model(path)
    for name, comp in machine.components.items():
        for g in range(comp.grades[0], comp.grades[1] + 1):
            grades = dict(next(iter(machine.schemes.values())), **{name: g})
            values = np.array(list(sigmas(machine, grades).values()))
            if not (np.all(np.isfinite(values)) and np.all(values > 0)):
                return f"accepted, then sigma not finite and positive ({name} = {g})"
    from allocator.allocation.design import scheme_cost

    if all(c.cost is not None for c in machine.components.values()):
        for name, comp in machine.components.items():
            for g in range(comp.grades[0], comp.grades[1] + 1):
                try:
                    cost = scheme_cost(machine, dict(next(iter(machine.schemes.values())), **{name: g}))
                except Exception as exc:  # noqa: BLE001 - any failure here is the finding
                    return f"accepted, then no cost at a grade of the range ({type(exc).__name__})"
                if not math.isfinite(cost):
                    return "accepted, then a non-finite cost"
    bounds = machine.bounds_internal()
    corners = [bounds.mean(axis=1)] + [np.array(c) for c in itertools.islice(itertools.product(*bounds), 8)]
    for station in machine.stations:
        model = error_model(machine, station)
        for x in corners:
            jac = model.jacobian(x)
            if not np.all(np.isfinite(jac)):
                return f"accepted, then a non-finite Jacobian (station {station.name})"
    axes = [j.axis for j in machine.joints.values() if j.axis is not None]
    if any(not math.isclose(sum(c * c for c in a), 1.0, rel_tol=1e-9) for a in axes):
        return "accepted, then a joint axis that is not a unit vector"
    return None


def argv_case(tmp: Path, model: str, r: "Draws") -> tuple[str, str | None, str]:
    base = r.choice(BASE_ARGV)
    pose = POSES[model] or "x=0,y=0,z=0,a=0,c=0"
    argv = [a.format(m=model, pose=pose, out=str(tmp / "out")) for a in base]
    argv, must_fail = mutate_argv(argv, r)
    # Relative --out values land in the scratch folder, not in the caller's.
    with heavy_work_stubbed(), contextlib.chdir(tmp):
        rc, err = run_cli(argv)
    bad = verdict(rc, err)
    if bad is None and must_fail and rc == 0:
        bad = "accepted a value no option allows"
    return f"argv/{base[0]}", bad, f"{argv}\n{err}"


# -- the test in the suite --------------------------------------------------------------------

FAST = settings(max_examples=200, deadline=None, database=None, derandomize=True,
                suppress_health_check=list(HealthCheck))


@pytest.fixture(scope="module")
def scratch() -> Path:
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


@FAST
@given(model=st.sampled_from(MODELS), mutation=st.sampled_from(sorted(MODEL_MUTATIONS)), data=st.data())
def test_malformed_model_files_end_in_one_line(scratch: Path, model: str, mutation: str, data: st.DataObject) -> None:
    where, bad, err = model_case(scratch, model, mutation, Draws(data))
    assert bad is None, f"{where}: {bad}\n{err}"


@settings(FAST, max_examples=150)
@given(model=st.sampled_from(("shoe_last", "vmc_3axis")), data=st.data())
def test_malformed_command_lines_end_in_one_line(scratch: Path, model: str, data: st.DataObject) -> None:
    where, bad, err = argv_case(scratch, model, Draws(data))
    assert bad is None, f"{where}: {bad}\n{err}"


# -- the campaign ----------------------------------------------------------------------------

def campaign(n: int, seed: int = 0) -> dict:
    """``n`` random cases per family; failures counted by class and by exception."""
    import random

    results: Counter = Counter()
    cases: Counter = Counter()
    examples: dict[str, str] = {}
    rng = random.Random(seed)
    r = Draws(rng)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        for _ in range(n):
            model = rng.choice(MODELS)
            mutation = rng.choice(sorted(MODEL_MUTATIONS))
            for where, bad, err in (model_case(tmp, model, mutation, r),
                                    argv_case(tmp, rng.choice(("shoe_last", "vmc_3axis")), r)):
                cases[where.split("/")[0]] += 1
                if bad:
                    last = ([ln for ln in err.splitlines() if ln.strip()][-1:] or [""])[0]
                    exc = re.match(r"(\w+(Error|Exception|Interrupt)):", last)
                    kind = f"{where}: {bad}" + (f" ({exc.group(1)})" if exc and bad == "traceback" else "")
                    results[kind] += 1
                    examples.setdefault(kind, err[-600:])
    coarse: Counter = Counter()
    for kind, count in results.items():
        coarse[re.sub(r"^argv/\w+", "argv", re.sub(r"\(([^)]* = \d+|station [^)]*)\)", "", kind)).strip()] += count
    return {"cases": dict(cases), "failures": sum(results.values()), "classes": len(coarse),
            "by_coarse_class": dict(coarse.most_common()),
            "by_class": dict(results.most_common()), "examples": examples}


if __name__ == "__main__":  # pragma: no cover
    import json

    out = campaign(int(sys.argv[1]) if len(sys.argv) > 1 else 500, int(sys.argv[3]) if len(sys.argv) > 3 else 0)
    print(json.dumps({k: v for k, v in out.items() if k != "examples"}, indent=1))
    if len(sys.argv) > 2:
        Path(sys.argv[2]).write_text(json.dumps(out, indent=1), encoding="utf-8")
