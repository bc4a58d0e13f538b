"""Bad input at the front door: model files, command lines, output folders, interrupts, progress.

Every refusal is one ``allocator: error:`` line with exit code 2 naming what was found and
what is allowed; accepted extremes are checked against closed forms (a normalised axis,
integers spelled three ways); output folders are checked file by file before and after a
failed or interrupted run; progress is checked line by line on a fake search.
"""

from __future__ import annotations

import errno
import io
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Callable

import pytest

from allocator.cli import build_parser, main
from allocator.errors import ModelError
from allocator.model import builtin_models, load_model, machine_from_dict
from allocator.report.io import OutputFolderError, StagedFolder, signals_deferred

ROOT = Path(__file__).resolve().parents[1]
POSE = "z=350,x=-150,c=198"

ONE_AXIS = """
[machine]
name = "one-axis slide"
base = "bed"

[variables.x]
kind = "length"
range = [0.0, 300.0]

[bodies.slide]
parent = "bed"
joint = "prismatic"
axis = [1, 0, 0]
variable = "x"
translation = [0.0, 0.0, 100.0]
errors = { mot = ["ex", "ey", "ez", "ax", "ay", "az"] }

[[stations]]
name = "tip"
part = "bed"
tool = "slide"
tool_point = [0.0, 0.0, 50.0]

[components.slide]
grades = [3, 6]
cost = { model = "table", costs = { "3" = 40.0, "4" = 25.0, "5" = 15.0, "6" = 10.0 } }
[[components.slide.governs]]
parameters = ["bed-slide.mot.e*"]
table = "gbt1184_B1"
size = 300.0
[[components.slide.governs]]
parameters = ["bed-slide.mot.a*"]
table = "gbt1184_B3"
size = 300.0
span = 200.0

[schemes.plain]
slide = 5

[budget]
scheme = "plain"
fraction = 1.0
"""

MODELS = ("shoe_last", "vmc_3axis", "five_axis", "one_axis")


def model_text(name: str) -> str:
    return ONE_AXIS if name == "one_axis" else builtin_models()[name].read_text(encoding="utf-8")


def write(tmp_path: Path, text: str | bytes, name: str = "m.toml") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text, encoding="utf-8")
    return path


def one_line(capsys: pytest.CaptureFixture, argv: list[str]) -> str:
    """Run the CLI in-process; assert exit 2 and exactly one error line; return it."""
    rc = main(argv)
    out, err = capsys.readouterr()
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, (argv, rc, err)
    assert len(lines) == 1 and lines[0].startswith("allocator: error:"), err
    assert "Traceback" not in err
    return lines[0]


def first_axis_line(text: str) -> str:
    return next(ln for ln in text.splitlines() if ln.startswith("axis = "))


# -- model files: bytes, numbers, cost tables ------------------------------------------------

@pytest.mark.parametrize("model", MODELS)
def test_invalid_utf8_is_one_line_naming_file_line_and_byte(tmp_path: Path, model: str) -> None:
    raw = model_text(model).encode("utf-8")
    at = raw.index(b"[variables")
    path = write(tmp_path, raw[:at] + b"\xff" + raw[at:])
    with pytest.raises(ModelError) as exc:
        load_model(path)
    msg = str(exc.value)
    assert str(path) in msg and "(encoding)" in msg and "0xff" in msg and "UTF-8" in msg
    line = raw[:at].count(b"\n") + 1
    assert f"line {line}" in msg


@pytest.mark.parametrize("model", MODELS)
def test_huge_axis_is_normalised_without_overflow(tmp_path: Path, model: str) -> None:
    text = model_text(model)
    line = first_axis_line(text)
    for big, expect in (("1e200", 1 / math.sqrt(2)), ("1e-200", 1 / math.sqrt(2))):
        path = write(tmp_path, text.replace(line, f"axis = [{big}, 0, {big}]", 1))
        machine = load_model(path)
        joint = next(j for j in machine.joints.values() if j.axis is not None)
        assert joint.axis[0] == pytest.approx(expect, rel=1e-15)
        assert joint.axis[2] == pytest.approx(expect, rel=1e-15) and joint.axis[1] == 0.0


@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("old,new,key", [
    ("span = ", "span = 1e-320 #", "span"),
    ("translation = ", "translation = [1e308, 0, 0] #", "translation"),
    ("translation = ", "translation = [99999999999999999999999999999999, 0, 0] #", "translation"),
    ("size = ", "size = 99999999999999999999999999999999999 #", "size"),
    ("fraction = ", "fraction = 1e200 #", "fraction"),
])
def test_numbers_out_of_range_are_one_line_naming_the_key(tmp_path: Path, model: str, old: str, new: str,
                                                          key: str) -> None:
    text = model_text(model)
    if old not in text:
        pytest.skip(f"{model} has no {old.strip()}")
    path = write(tmp_path, text.replace(old, new, 1))
    with pytest.raises(ModelError) as exc:
        load_model(path)
    assert exc.value.key.endswith(key) and str(path) in str(exc.value)


COST_TABLE = 'cost = {{ model = "table", costs = {{ {} }} }}'


COST_LINE = re.compile(r'cost = \{ model = "table", costs = \{[^}]*\} \}|cost = \{[^{}\n]*\}')


def with_cost_table(text: str, keys: list[str]) -> str:
    """The first component's cost model replaced by a table with these keys."""
    table = ", ".join(f"{k} = {10.0 + i}" for i, k in enumerate(keys))
    return COST_LINE.sub(lambda m: COST_TABLE.format(table), text, count=1)


def first_component_grades(text: str) -> tuple[int, int]:
    import tomllib

    comp = next(iter(tomllib.loads(text)["components"].values()))
    return tuple(comp["grades"])  # type: ignore[return-value]


@pytest.mark.parametrize("model", MODELS)
def test_cost_table_keys_are_exact_integers_covering_the_range(tmp_path: Path, model: str) -> None:
    text = model_text(model)
    lo, hi = first_component_grades(text)
    grades = [f'"{g}"' for g in range(lo, hi + 1)]
    assert load_model(write(tmp_path, with_cost_table(text, grades)))  # the complete table loads
    for bad in ('"--5"', '"²"', f'" {lo} "', f'"0{lo}"', '"1.0"'):
        path = write(tmp_path, with_cost_table(text, [bad] + grades[1:]))
        with pytest.raises(ModelError) as exc:
            load_model(path)
        assert "costs" in exc.value.key and str(path) in str(exc.value)
    path = write(tmp_path, with_cost_table(text, grades[:-1]))  # the loosest grade has no cost
    with pytest.raises(ModelError) as exc:
        load_model(path)
    assert f"grade(s) {hi}" in str(exc.value) and f"{lo}..{hi}" in str(exc.value)


@pytest.mark.parametrize("model_value", ['["reciprocal"]', '{ x = 1 }'])
def test_cost_model_that_is_not_a_name_is_one_line(capsys: pytest.CaptureFixture, tmp_path: Path,
                                                   model_value: str) -> None:
    text = COST_LINE.sub(f"cost = {{ model = {model_value}, a = 1000.0, b = 20000.0 }}", model_text("shoe_last"), count=1)
    path = write(tmp_path, text)
    line = one_line(capsys, ["check", str(path)])
    assert str(path) in line and ".cost: model: found " in line
    assert "allowed: table | reciprocal_power | reciprocal | spotts | exponential" in line


def test_a_directory_or_an_oversized_file_is_not_a_model(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    from allocator.model.loader import MODEL_SIZE_LIMIT

    line = one_line(capsys, ["check", str(tmp_path)])
    assert line.endswith(f"{tmp_path}: (file): found 'a directory'; allowed: a regular file"), line
    big = write(tmp_path, model_text("shoe_last") + "#" * MODEL_SIZE_LIMIT)
    line = one_line(capsys, ["check", str(big)])
    assert f"more than {MODEL_SIZE_LIMIT} bytes" in line and "16 MiB" in line, line


def _limited_memory() -> None:
    import resource

    # Reading /dev/zero without a bound must end in a MemoryError here, not take the machine.
    resource.setrlimit(resource.RLIMIT_AS, (4 << 30, 4 << 30))


@pytest.mark.skipif(not hasattr(os, "mkfifo") or not os.path.exists("/dev/zero"), reason="needs a FIFO and /dev/zero")
def test_a_fifo_or_a_device_is_refused_without_reading_it(tmp_path: Path) -> None:
    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    link = tmp_path / "zero.toml"
    link.symlink_to("/dev/zero")  # symlinks are followed: what counts is the file they name
    for path, kind in ((fifo, "a FIFO"), (link, "a character device"), (Path("/dev/zero"), "a character device")):
        proc = subprocess.run([sys.executable, "-m", "allocator", "check", str(path)], env=subprocess_env(),
                              capture_output=True, text=True, timeout=120, preexec_fn=_limited_memory)
        assert proc.returncode == 2, (path, proc.returncode, proc.stderr[-500:])
        assert proc.stderr.splitlines() == [f"allocator: error: {path}: (file): found {kind!r}; allowed: a regular file"]


def test_one_grade_spelled_twice_is_refused(shoe_last_dict: dict) -> None:
    comp = next(iter(shoe_last_dict["components"].values()))
    lo, hi = comp["grades"]
    comp["cost"] = {"model": "table", "costs": {**{str(g): 1.0 for g in range(lo, hi + 1)}, lo: 2.0}}
    with pytest.raises(ModelError, match="each grade once"):
        machine_from_dict(shoe_last_dict)


# -- the command line ---------------------------------------------------------------------------

def test_integers_may_be_written_1e6_or_with_underscores() -> None:
    parser = build_parser()
    for text in ("1000000", "1_000_000", "1e6", "1E6"):
        assert parser.parse_args(["simulate", "shoe_last", "--samples", text]).samples == 10**6


BAD_ARGV = [
    # (argv, words the one line must hold)
    (["simulate", "shoe_last", "--samples", "1.5e0"], ["--samples", "1.5e0", "integer"]),
    (["simulate", "shoe_last", "--samples", "100000000000000000000"], ["--samples", "<= 1000000000"]),
    (["simulate", "shoe_last", "--samples", "-3"], ["--samples", "-3"]),
    (["simulate", "shoe_last", "--method", "montecarlo"], ["simulate", "--method", "montecarlo", "exact, mc"]),
    (["simulate", "shoe_last", "--method", "exakt"], ["did you mean 'exact'"]),
    (["simulate", "shoe_last", "--distribution", "gaussian"], ["--distribution", "normal, uniform"]),
    (["simulate", "shoe_last", "--radius", "nan"], ["--radius", "nan"]),
    (["simulate", "shoe_last", "--radius", "inf"], ["--radius", "inf"]),
    (["simulate", "shoe_last", "--radius", "1e-200"], ["--radius", "1e-200", ">= 1e-150"]),
    (["sweep", "shoe_last", "--radii", "0.05,1e-200"], ["--radii", "1e-200", ">= 1e-150"]),
    (["reproduce", "shoe_last"], ["reproduce", "'shoe_last'", "--model shoe_last", "usage: allocator reproduce"]),
    (["reproduce", "--json"], ["reproduce", "--json", "usage: allocator reproduce"]),
    (["allocate", "shoe_last", "--grade", "x guide rail=3"], ["allocate", "--grade", "usage: allocator allocate"]),
    (["allocate", "shoe_last", "--target", "0.9999999999"], ["--target", "probability"]),
    (["allocate", "shoe_last", "--target", "1"], ["--target"]),
    (["allocate", "shoe_last", "--time-limit", "0"], ["--time-limit", "> 0"]),
    (["simulate", "shoe_last", "--method", "is", "--margin", "nan"], ["--margin", "'nan'", ">= 0 and <= 0.999999999"]),
    (["simulate", "shoe_last", "--method", "is", "--margin", "1"], ["--margin", "found 1;", "fraction of the failure radius"]),
    (["pareto", "shoe_last", "--targets", "0.5:0.9999999999:3"], ["--targets"]),
    (["pareto", "shoe_last", "--targets", "0.5:0.9:1e9"], ["--targets"]),
    (["pareto", "shoe_last", "--budgets", "-5"], ["--budgets", "-5", ">= 0"]),
    (["pareto", "shoe_last", "--budgets", "nan"], ["--budgets", "nan"]),
    (["analyze", "shoe_last", "--pose", "z=350,x=-150,c=198,c=10"], ["--pose", "'c' twice"]),
    (["analyze", "shoe_last", "--pose", "z=nan,x=-150,c=198"], ["--pose", "z=nan"]),
    (["analyze", "shoe_last", "--pose", "z=inf,x=-150,c=198"], ["--pose", "z=inf"]),
    (["analyze", "shoe_last", "--pose", "z=1e300,x=-150,c=198"], ["--pose", "1e+06"]),
    (["analyze", "shoe_last", "--pose", "zz=350,x=-150,c=198"], ["zz", "did you mean 'z'"]),
    (["analyze", "shoe_last", "--out", "", "--pose", POSE], ["--out", "empty"]),
    (["analyze", "shoe_last", "--grid", "100000"], ["--grid", "100000"]),
    (["analyze", "vmc_3axis", "--grid", "10000"],
     ["--grid", "'10000'", "10000 x 10000 x 10000 = 1000000000000 poses", "at most 2000000 poses in all", "x, y, z"]),
    (["allocate", "vmc_3axis", "--grid", "1000", "--samples", "0"], ["--grid", "1000000000 poses", "at most 2000000"]),
    (["sensitivity", "shoe_last", "--grid", "z=2,x=1000,c=1001"], ["--grid", "2002000 poses", "at most 2000000"]),
    (["check", "shoe_lst"], ["shoe_lst", "did you mean 'shoe_last'"]),
    (["chek", "shoe_last"], ["chek", "did you mean 'check'"]),
    (["check"], ["check", "MODEL", "usage: allocator check"]),
    (["simulate", "shoe_last", "--scheme", "way3"], ["way3", "did you mean 'way2'", "shoe_last:"]),
    (["simulate", "shoe_last", "--grade", "x guide rial=3"], ["did you mean 'x guide rail'"]),
    (["simulate", "shoe_last", "--grade", "x guide rail=99"], ["x guide rail", "found 99", "1..10"]),
    (["simulate", "vmc_3axis", "--station", "spindel"], ["spindel", "did you mean 'spindle'", "vmc_3axis:"]),
    (["simulate", "shoe_last", "--angle-limit", "1e400urad"], ["--angle-limit"]),
    (["allocate", "shoe_last", "--reference", "prim"], ["prim", "did you mean 'primary'"]),
]


@pytest.mark.parametrize("argv,words", BAD_ARGV, ids=[" ".join(a)[:60] for a, _ in BAD_ARGV])
def test_bad_command_lines_are_one_line(capsys: pytest.CaptureFixture, argv: list[str], words: list[str]) -> None:
    line = one_line(capsys, argv)
    for w in words:
        assert w in line, (w, line)
    assert "site-packages" not in line and "models/" not in line  # built-in models by name


def test_output_folder_errors_say_so(capsys: pytest.CaptureFixture, tmp_path: Path) -> None:
    a_file = write(tmp_path, "not a folder", "a_file")
    line = one_line(capsys, ["analyze", "shoe_last", "--pose", POSE, "--out", str(a_file)])
    assert "output folder" in line and str(a_file) in line
    line = one_line(capsys, ["analyze", "shoe_last", "--pose", POSE, "--out", str(a_file / "sub")])
    assert "output folder" in line and str(a_file) in line


# -- output folders stay whole -------------------------------------------------------------

def snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def staging_leftovers(folder: Path) -> list[str]:
    return [p.name for p in folder.parent.iterdir() if ".staging-" in p.name]


def old_report(tmp_path: Path) -> Path:
    out = tmp_path / "out"
    (out / "figures").mkdir(parents=True)
    (out / "report.md").write_text("old report\n", encoding="utf-8")
    (out / "figures" / "fig3_angle.png").write_bytes(b"old figure")
    return out


def test_staged_folder_new_is_one_rename_and_existing_keeps_other_files(tmp_path: Path) -> None:
    new = tmp_path / "deep" / "new"
    with StagedFolder(new) as stage:
        (stage / "report.md").write_text("r\n", encoding="utf-8")
        assert not new.exists()  # nothing visible until the block ends
    assert snapshot(new) == {"report.md": b"r\n"} and staging_leftovers(new) == []
    out = old_report(tmp_path)
    (out / "notes.txt").write_text("mine\n", encoding="utf-8")
    with StagedFolder(out) as stage:
        (stage / "report.md").write_text("new report\n", encoding="utf-8")
    assert snapshot(out) == {"figures/fig3_angle.png": b"old figure", "notes.txt": b"mine\n",
                             "report.md": b"new report\n"}


def test_a_failed_report_leaves_the_old_folder_as_it_was(capsys: pytest.CaptureFixture, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    from allocator.report import study

    out = old_report(tmp_path)
    before = snapshot(out)

    def broken(*args, **kwargs):
        raise ModelError("x.toml", "sensitivity", "a failure half-way", "no failure")

    monkeypatch.setattr(study, "sensitivity_analysis", broken)  # after the workspace figures are written
    one_line(capsys, ["report", "vmc_3axis", "--out", str(out), "--samples", "0"])
    assert snapshot(out) == before and staging_leftovers(out) == []


def test_signals_are_held_back_while_a_folder_moves_into_place() -> None:
    # Python's own Ctrl-C handler, whatever this process inherited: a job started in the
    # background of a shell ignores SIGINT, and the block hands the signal back to that.
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    order = []
    try:
        with pytest.raises(KeyboardInterrupt):
            with signals_deferred():
                os.kill(os.getpid(), signal.SIGINT)
                order.append("moved")
            order.append("after")  # not reached: the interrupt lands as the block ends
    finally:
        signal.signal(signal.SIGINT, previous)
    assert order == ["moved"]


def test_an_ignored_interrupt_stays_ignored_after_the_block() -> None:
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    order = []
    try:
        with signals_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            order.append("moved")
        order.append("after")
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)
    assert order == ["moved", "after"]


def subprocess_env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


@pytest.mark.parametrize("sig,code,word", [(signal.SIGTERM, 143, "terminated"), (signal.SIGINT, 130, "interrupted")])
def test_an_interrupted_report_leaves_the_old_folder_and_one_line(tmp_path: Path, sig: int, code: int,
                                                                   word: str) -> None:
    out = old_report(tmp_path)
    before = snapshot(out)
    proc = subprocess.Popen([sys.executable, "-m", "allocator", "report", "vmc_3axis", "--out", str(out),
                             "--samples", "0", "--progress"], cwd=tmp_path, env=subprocess_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # Wait until the run is inside the study (its first progress line), then interrupt it.
    first = proc.stderr.readline()
    assert "workspace analysis" in first, first
    time.sleep(0.5)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=120)
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("[")]
    assert proc.returncode == code, err
    assert lines == [f"allocator: {word}"], err
    assert snapshot(out) == before and staging_leftovers(out) == []


# -- progress -----------------------------------------------------------------------------------

def test_progress_is_off_for_pipes_and_quiet_on_when_asked() -> None:
    from argparse import Namespace

    from allocator.cli.progress import Progress

    assert Progress.from_args(Namespace(quiet=False, progress=True)).enabled
    assert not Progress.from_args(Namespace(quiet=True, progress=False)).enabled
    assert not Progress.from_args(Namespace(quiet=False, progress=False)).enabled  # pytest's stderr is no tty


def test_search_progress_reports_each_step_at_most_once_a_second() -> None:
    from allocator.cli.progress import Progress

    stream = io.StringIO()
    report = Progress(True, stream).search("pareto")
    base = {"master_solves": 3, "cuts": {"initial": 4, "tangent": 2}, "lower_bound": 90.0, "upper_bound": 100.0}
    for t, target in ((0.5, 0.6), (1.2, 0.6), (1.5, 0.6), (2.3, 0.6), (2.4, 0.7)):
        report({**base, "elapsed_s": t, "target": target})
    lines = stream.getvalue().splitlines()
    assert len(lines) == 3, lines  # 0.5 s: too early; 1.5 s: within the second of 1.2 s
    assert "target 0.6: 1.2 s" in lines[0] and "target 0.7: 2.4 s" in lines[2]
    assert "6 cuts" in lines[0] and "gap 10.00 %" in lines[0]
    assert Progress(False).search("pareto") is None


def test_report_progress_goes_to_stderr_only_when_asked(capsys: pytest.CaptureFixture, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    from allocator.report import study

    # The sections themselves are not the point here: stop after the first two.
    def stop(*args, **kwargs):
        raise ModelError("x.toml", "stop", "a planned stop", "none")

    monkeypatch.setattr(study, "sensitivity_analysis", stop)
    main(["report", "vmc_3axis", "--out", str(tmp_path / "a"), "--samples", "0", "--progress"])
    err = capsys.readouterr().err
    assert "] workspace analysis" in err and "] sensitivity" in err
    main(["report", "vmc_3axis", "--out", str(tmp_path / "b"), "--samples", "0", "--quiet"])
    err = capsys.readouterr().err
    assert "workspace analysis" not in err and len(err.splitlines()) == 1


def test_ctrl_c_while_the_command_starts_is_one_line(tmp_path: Path) -> None:
    # The package installs its startup handler first thing when it is the allocator command:
    # an interrupt at any moment after that (the numerical libraries still loading) is one
    # line and exit 130, or, once the command has finished, nothing at all. -X importtime
    # tells when the handler's module is in (before it, Python is still finding the package).
    for delay in (0.0, 0.05, 0.15, 0.3):
        proc = subprocess.Popen([sys.executable, "-X", "importtime", "-m", "allocator", "check", "shoe_last"],
                                cwd=tmp_path, env=subprocess_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        while "allocator.cli.interrupts" not in (proc.stderr.readline() or "allocator.cli.interrupts"):
            pass
        time.sleep(delay)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=120)
        lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith("import time:")]
        assert "Traceback" not in err and "KeyboardInterrupt" not in err, (delay, err[-2000:])
        if proc.returncode == 130:
            assert lines == ["allocator: interrupted"], (delay, lines)
        else:
            assert out.rstrip().endswith("ok") and lines == [], (delay, proc.returncode, lines)


def test_importing_the_library_leaves_the_signal_handlers_alone() -> None:
    code = ("import signal, allocator; assert signal.getsignal(signal.SIGINT) is signal.default_int_handler; "
            "assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL")
    proc = subprocess.run([sys.executable, "-c", code], env=subprocess_env(), capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr


def test_ctrl_c_turned_into_another_error_by_an_extension_is_still_one_line(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    # casadi's SWIG overload dispatch catches a KeyboardInterrupt raised inside a call and
    # reports "NotImplementedError: Wrong number or type of arguments"; a Ctrl-C at that
    # moment (about 0.2 s into `allocator check shoe_last`) had ended in that traceback.
    from allocator.cli import common

    def swallowing(args):
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(5.0)
        except KeyboardInterrupt:
            raise NotImplementedError("Wrong number or type of arguments for function 'mtimes'.") from None
        return 0

    # Python's own Ctrl-C handler, whatever this process inherited (a background job ignores SIGINT).
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        monkeypatch.setattr(common, "run_command", swallowing)
        assert main(["check", "vmc_3axis"]) == 130
    finally:
        signal.signal(signal.SIGINT, previous)
    assert capsys.readouterr().err.strip().splitlines() == ["allocator: interrupted"]
    # Without a signal the same error is not hidden.
    monkeypatch.setattr(common, "run_command", lambda args: (_ for _ in ()).throw(NotImplementedError("no")))
    with pytest.raises(NotImplementedError):
        main(["check", "vmc_3axis"])


def test_a_finished_command_ignores_signals_through_the_shutdown(monkeypatch: pytest.MonkeyPatch,
                                                                  capsys: pytest.CaptureFixture) -> None:
    # The interpreter puts the default handlers back while it shuts down: a Ctrl-C just after
    # the output had killed the command (exit -2). The command's own process ignores them
    # once its work is done; a program calling main in-process keeps its handlers.
    from allocator.cli import interrupts

    previous = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        assert main(["check", "vmc_3axis"]) == 0
        assert signal.getsignal(signal.SIGINT) is previous[signal.SIGINT]
        monkeypatch.setattr(interrupts, "invoked_as_command", lambda: True)
        assert main(["check", "vmc_3axis"]) == 0
        assert signal.getsignal(signal.SIGINT) == signal.SIG_IGN and signal.getsignal(signal.SIGTERM) == signal.SIG_IGN
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)
    capsys.readouterr()


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")
def test_a_signal_whose_exception_was_dropped_ends_the_run_at_the_next_step() -> None:
    # An exception raised by a signal handler while a finaliser runs is dropped by the
    # interpreter; the record makes the next progress step raise it again, even with
    # progress lines switched off.
    from allocator.cli import interrupts
    from allocator.cli.progress import Progress

    class Dropper:
        def __del__(self) -> None:
            os.kill(os.getpid(), signal.SIGINT)

    with interrupts.handled():
        Dropper()  # the KeyboardInterrupt raised inside __del__ is printed and dropped
        time.sleep(0.01)
        with pytest.raises(KeyboardInterrupt):
            Progress(False)("next step")
        Progress(False)("and only once")


def test_sweep_tasks_write_progress_only_when_progress_is_on(capsys: pytest.CaptureFixture) -> None:
    argv = ["sweep", "vmc_3axis", "--targets", "0.6", "--radii", "0.05"]
    assert main([*argv, "--quiet"]) == 0
    assert capsys.readouterr().err == ""  # a pipe, and --quiet: no task lines
    assert main([*argv, "--progress"]) == 0
    assert "sweep allocations: 1/1 done" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "allowed"), [
    (["allocate", "vmc_3axis", "--target", "1"], "a number > 0 and <= 0.999999999"),
    (["simulate", "vmc_3axis", "--seed", "1e18"], "<= 9223372036854775807 (e.g. 1000000, 1_000_000 or 1e6; e-notation up to 2^53)"),
])
def test_bounds_are_quoted_as_they_are_applied(capsys: pytest.CaptureFixture, argv: list[str], allowed: str) -> None:
    # The value found is refused, so the bound quoted must exclude it too.
    assert allowed in one_line(capsys, argv)


def test_a_move_that_fails_half_way_puts_back_the_files_moved_before_it(tmp_path: Path) -> None:
    out = tmp_path / "out"
    (out / "b.png").mkdir(parents=True)  # a folder where the new file must go
    (out / "a.png").write_bytes(b"old a")
    (out / "c.png").write_bytes(b"old c")
    before = snapshot(out)
    with pytest.raises(OutputFolderError, match=r"cannot be written \(.*: '.*out/b.png'\)"):
        with StagedFolder(out) as stage:
            for name in ("a.png", "b.png", "c.png", "new/d.png"):
                (stage / name).parent.mkdir(parents=True, exist_ok=True)
                (stage / name).write_bytes(b"new")
    # a.png moved in before b.png failed: it is the old one again, and new/ is gone.
    assert snapshot(out) == before and not (out / "new").exists() and staging_leftovers(out) == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.parametrize(("argv", "expected"), [
    (["allocate", "vmc_3axis", "--station", "1", "--station", "spindle"],
     "--station: found '1' and 'spindle', both station 'spindle'; allowed: each station once"),
    (["pareto", "vmc_3axis", "--station", "spindle", "--station", "spindle"],
     "--station: found 'spindle' twice, both station 'spindle'"),
    (["allocate", "vmc_3axis", "--pose", "x=0,y=250,z=-200", "--pose", "x=0,y=250,z=-200"],
     "--pose: found 'x=0,y=250,z=-200' twice; allowed: each pose once"),
    (["allocate", "vmc_3axis", "--robust", "--station", "1"], "--robust with --station; allowed: one of them"),
    (["pareto", "vmc_3axis", "--robust", "--station", "1"], "--robust with --station; allowed: one of them"),
    (["allocate", "vmc_3axis", "--yield-target", "0.5", "--robust"], "--yield-target with --robust"),
    (["allocate", "vmc_3axis", "--yield-target", "0.5", "--target", "0.667"],
     "--target 0.667 with --yield-target 0.5; allowed: one of them"),
    (["allocate", "vmc_3axis", "--workers", "4", "--method", "lattice"],
     "--workers 4 with --method lattice; allowed: --workers above 1 with --method tangent"),
    (["allocate", "vmc_3axis", "--workers", "2"], "--workers 2 with --method auto; allowed: --workers above 1 with --method tangent"),
    (["allocate", "vmc_3axis", "--workers", "1000"], "--workers: found 1000; allowed: a whole number of processes from 1 to 64"),
])
def test_options_that_would_be_ignored_or_repeated_are_refused(capsys: pytest.CaptureFixture, argv: list[str],
                                                               expected: str) -> None:
    # Each of these had run, ignoring an option or failing on an internal name.
    assert expected in one_line(capsys, argv + (["--samples", "0"] if argv[0] == "allocate" else []))


@pytest.mark.parametrize(("argv", "expected"), [
    (["simulate", "vmc_3axis", "--pose", "x=0"], "--pose 'x=0': pose: missing variable(s) ['y', 'z']"),
    (["analyze", "vmc_3axis", "--pose", "x=0,y=0,z=0,q=1"], "--pose 'x=0,y=0,z=0,q=1': pose: found unknown variable(s) ['q']"),
    (["allocate", "vmc_3axis", "--pose", "x=0", "--samples", "0"], "--pose 'x=0': pose: missing variable(s)"),
    (["simulate", "vmc_3axis", "--grade", "x axis=30"], "--grade: grades: 'x axis': found 30; allowed: 3..9"),
    (["certify", "vmc_3axis", "--grade", "x_axis=3"], "--grade: grades: found unknown component 'x_axis'"),
])
def test_pose_and_grade_errors_name_their_option(capsys: pytest.CaptureFixture, argv: list[str], expected: str) -> None:
    assert expected in one_line(capsys, argv)


@pytest.mark.parametrize(("argv", "expected"), [
    (["simulate", "vmc_3axis", "--method", "mc", "--margin", "0.05", "--samples", "1000"],
     "--margin with --method mc; allowed: --margin with --method is"),
    (["simulate", "vmc_3axis", "--pose", "x=0,y=250,z=-200", "--grid", "4"], "--grid with --pose; allowed: one of them"),
])
def test_simulate_refuses_options_its_method_would_not_read(capsys: pytest.CaptureFixture, argv: list[str],
                                                            expected: str) -> None:
    assert expected in one_line(capsys, argv)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_stdout_that_cannot_be_written_is_named_in_one_line() -> None:
    with open("/dev/full", "w") as full:
        done = subprocess.run([sys.executable, "-m", "allocator", "check", "vmc_3axis"], stdout=full,
                              stderr=subprocess.PIPE, text=True, env=subprocess_env(), timeout=120)
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == ["allocator: error: <stdout>: No space left on device"]


@pytest.mark.parametrize(("argv", "expected"), [
    (["allocate", "vmc_3axis", "--angle-limit", "-5urad"], "(a value that starts with '-' is written --angle-limit=VALUE)"),
    (["allocate", "vmc_3axis", "--station="], "allowed: constrain this station (see:"),
])
def test_argument_messages_read_whole(capsys: pytest.CaptureFixture, argv: list[str], expected: str) -> None:
    assert expected in one_line(capsys, argv)


def test_a_symlink_loop_is_not_called_a_missing_file(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "a.toml").symlink_to(tmp_path / "b.toml")
    (tmp_path / "b.toml").symlink_to(tmp_path / "a.toml")
    assert "found 'a symbolic link that leads nowhere (a loop or a missing target)'" in one_line(
        capsys, ["check", str(tmp_path / "a.toml")])


def _failing_move(monkeypatch: pytest.MonkeyPatch, fails: Callable[[str, str], bool]) -> None:
    from allocator.report import io as report_io

    real = os.replace

    def replace(src, dst, *args, **kwargs):
        if fails(str(src), str(dst)):
            raise OSError(errno.ENOSPC, "No space left on device", str(src))
        return real(src, dst, *args, **kwargs)

    monkeypatch.setattr(report_io.os, "replace", replace)


def test_a_move_that_fails_half_way_puts_back_files_and_links_alike(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (tmp_path / "target.csv").write_text("linked\n")
    (out / "a.csv").symlink_to(tmp_path / "target.csv")
    (out / "b.csv").write_text("old b\n")
    (out / "untouched").symlink_to(tmp_path / "nowhere")
    _failing_move(monkeypatch, lambda src, dst: dst.endswith("c.csv") and ".staging-" in src)
    with pytest.raises(OutputFolderError, match=r"No space left on device: '.*out/c.csv'"):
        with StagedFolder(out) as stage:
            for name in ("a.csv", "b.csv", "c.csv"):
                (stage / name).write_text("new\n")
    assert (out / "a.csv").is_symlink() and (out / "a.csv").read_text() == "linked\n"
    assert (out / "b.csv").read_text() == "old b\n" and not (out / "c.csv").exists()
    assert (out / "untouched").is_symlink()  # a link the run never wrote is not its to remove
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out", "target.csv"]


def test_old_files_that_cannot_be_put_back_are_kept_and_named(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "out"
    (out / "b").mkdir(parents=True)
    for name in ("a.csv", "b/x.csv", "c.csv"):
        (out / name).write_text(f"old {name}\n")
    # The move of c.csv fails, and so does putting the old copies back.
    _failing_move(monkeypatch, lambda src, dst: (dst.endswith("c.csv") and ".staging-" in src) or ".previous-" in src)
    with pytest.raises(OutputFolderError) as caught:
        with StagedFolder(out) as stage:
            (stage / "b").mkdir()
            for name in ("a.csv", "b/x.csv", "c.csv"):
                (stage / name).write_text("new\n")
    message = str(caught.value)
    assert "2 file(s) it had already replaced could not be put back" in message and "under the same names" in message
    kept = Path(re.search(r"their old contents are in '([^']+)'", message).group(1))
    # Each old file under its own name (files move in path order, c.csv after b/x.csv), and
    # nothing for c.csv, which was never replaced.
    assert {str(p.relative_to(kept)): p.read_text() for p in kept.rglob("*") if p.is_file()} == {
        "a.csv": "old a.csv\n", "b/x.csv": "old b/x.csv\n"}
    assert (out / "c.csv").read_text() == "old c.csv\n"


@pytest.mark.skipif(not Path("/dev/shm").is_dir(), reason="needs /dev/shm")
def test_an_output_folder_behind_a_link_to_another_file_system_is_updated(tmp_path: Path) -> None:
    import shutil
    import tempfile

    target = Path(tempfile.mkdtemp(dir="/dev/shm"))
    try:
        if os.stat(target).st_dev == os.stat(tmp_path).st_dev:
            pytest.skip("/dev/shm is on the same file system here")
        (target / "old.txt").write_text("kept\n")
        (tmp_path / "out").symlink_to(target)
        # The staging folder had gone beside the link: 'Invalid cross-device link'.
        assert main(["check", "vmc_3axis", "--out", str(tmp_path / "out")]) == 0
        assert sorted(p.name for p in target.iterdir()) == ["check.json", "old.txt"]
        assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
        assert sorted(p.name for p in target.parent.iterdir() if p.name.startswith(f".{target.name}.")) == []
    finally:
        shutil.rmtree(target, ignore_errors=True)


def test_a_mount_point_is_staged_inside_itself(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    # Where out is a mount point its parent is another file system; the staging folder then
    # goes inside out, and nothing of it is left there after the moves.
    from allocator.report import io as report_io

    out = tmp_path / "out"
    out.mkdir()
    (out / "old.txt").write_text("kept\n")
    monkeypatch.setattr(report_io, "_same_device", lambda a, b: False)
    with StagedFolder(out) as stage:
        assert stage.parent == out
        (stage / "new.txt").write_text("new\n")
    assert sorted(p.name for p in out.iterdir()) == ["new.txt", "old.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_a_link_on_the_same_file_system_is_staged_beside_the_link(tmp_path: Path) -> None:
    # Beside the link, not beside the folder it leads to, whose parent may not be writable
    # (a shared results folder): the same file system either way.
    (tmp_path / "shared" / "results").mkdir(parents=True)
    (tmp_path / "home").mkdir()
    (tmp_path / "home" / "out").symlink_to(Path("..") / "shared" / "results")
    with StagedFolder(tmp_path / "home" / "out") as stage:
        assert stage.parent == tmp_path / "home"
        (stage / "new.txt").write_text("new\n")
    assert [p.name for p in (tmp_path / "shared" / "results").iterdir()] == ["new.txt"]
    assert sorted(p.name for p in (tmp_path / "home").iterdir()) == ["out"]


def test_a_dangling_link_as_output_folder_is_refused_before_the_run(tmp_path: Path) -> None:
    (tmp_path / "out").symlink_to(tmp_path / "nowhere")
    ran = []
    with pytest.raises(OutputFolderError, match=r"found a symbolic link that leads nowhere"):
        with StagedFolder(tmp_path / "out"):
            ran.append(True)
    assert ran == []


def test_a_file_that_cannot_be_moved_aside_is_named_in_the_folder(tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    # The error of the rename that moves an old file aside names its destination in the
    # kept folder, which is gone by then: the message names the file in out instead.
    from allocator.report import io as report_io

    out = _folder_with_old_a(tmp_path)
    _no_copies(monkeypatch)

    def rename(src, dst):
        raise OSError(errno.EACCES, "Permission denied", str(src), None, str(dst))

    monkeypatch.setattr(report_io.os, "rename", rename)
    with pytest.raises(OutputFolderError) as caught:
        with StagedFolder(out) as stage:
            (stage / "a.csv").write_text("new a\n")
    message = str(caught.value)
    assert message.endswith(f"cannot be written (Permission denied: {str(out / 'a.csv')!r})"), message
    assert (out / "a.csv").read_text() == "old a\n" and sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def _folder_with_old_a(tmp_path: Path) -> Path:
    """An output folder holding one earlier result, a.csv."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "a.csv").write_text("old a\n")
    return out


def _no_copies(monkeypatch: pytest.MonkeyPatch) -> None:
    """A file system without hard links and with no room for a copy."""
    from allocator.report import io as report_io

    def refuse(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(report_io.os, "link", refuse)
    monkeypatch.setattr(report_io.shutil, "copy2", refuse)


def test_a_file_that_cannot_be_copied_is_moved_aside_and_put_back(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    # Without a copy the move used to go ahead as a plain rename, and a later failure lost
    # the old file; now the old file itself waits beside the folder until the moves are done.
    out = _folder_with_old_a(tmp_path)
    _no_copies(monkeypatch)
    _failing_move(monkeypatch, lambda src, dst: dst.endswith("b.csv") and ".staging-" in src)
    with pytest.raises(OutputFolderError, match=r"No space left on device: '.*out/b.csv'\)$"):
        with StagedFolder(out) as stage:
            (stage / "a.csv").write_text("new a\n")
            (stage / "b.csv").write_text("new b\n")
    assert sorted(p.name for p in out.iterdir()) == ["a.csv"] and (out / "a.csv").read_text() == "old a\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
    # And when putting it back fails too, it is where the message says.
    _failing_move(monkeypatch, lambda src, dst: ".previous-" in src)
    with pytest.raises(OutputFolderError) as caught:
        with StagedFolder(out) as stage:
            (stage / "a.csv").write_text("new a\n")
            (stage / "b.csv").write_text("new b\n")
    kept = Path(re.search(r"their old contents are in '([^']+)'", str(caught.value)).group(1))
    assert (kept / "a.csv").read_text() == "old a\n"
