"""Malformed model files: each case gives its own one-line ModelError naming file, key, finding, rule.

Every bad file is the shipped shoe_last.toml with one edit, written back as TOML (inline
tables, see ``to_toml``) to a temporary file and read by ``allocator.load_model``, so the
whole path from file to message is exercised. The expected key and words come from the
edit itself, not from running the loader.
"""

from __future__ import annotations

import json
import re
import tomllib
import traceback
from pathlib import Path
from typing import Any, Callable

import pytest

from allocator.errors import ModelError
from allocator.model import load_model, machine_from_dict


def _value(v: Any) -> str:
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {_value(x)}" for k, x in v.items()) + "}"
    if isinstance(v, list):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    raise TypeError(type(v))


def to_toml(data: dict[str, Any]) -> str:
    """TOML text of a parsed model: one ``"key" = <inline value>`` line per top-level key."""
    return "".join(f"{json.dumps(k)} = {_value(v)}\n" for k, v in data.items())


def _write(tmp_path: Path, name: str, data: dict[str, Any]) -> Path:
    path = tmp_path / f"{name}.toml"
    path.write_text(to_toml(data), encoding="utf-8")
    return path


# -- the cases: (id, edit of the parsed dict, dotted key, words the message must hold) ------

Edit = Callable[[dict[str, Any]], None]


def _rule(d: dict[str, Any], component: str, i: int) -> dict[str, Any]:
    return d["components"][component]["governs"][i]


def _set(path: list[Any], value: Any) -> Edit:
    def edit(d: dict[str, Any]) -> None:
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
    return edit


def _delete(path: list[Any]) -> Edit:
    def edit(d: dict[str, Any]) -> None:
        for k in path[:-1]:
            d = d[k]
        del d[path[-1]]
    return edit


def _append_pattern(component: str, i: int, pattern: str) -> Edit:
    return lambda d: _rule(d, component, i)["parameters"].append(pattern)


def _drop_pattern(component: str, i: int, pattern: str) -> Edit:
    return lambda d: _rule(d, component, i)["parameters"].remove(pattern)


def _add_idle_station(d: dict[str, Any]) -> None:
    # A probe fixed on b1 without errors: the station b1 -> probe has no parameter at all.
    d["bodies"]["probe"] = {"parent": "b1", "joint": "fixed", "translation": [10.0, 0.0, 0.0]}
    d["stations"].append({"name": "idle", "part": "b1", "tool": "probe"})


CASES: list[tuple[str, Edit, str, list[str]]] = [
    ("missing_key", _delete(["machine", "base"]), "machine.base", ["missing key", "required"]),
    ("missing_section", _delete(["budget"]), "budget", ["missing key"]),
    ("unknown_top_key", _set(["extras"], {"a": 1}), "extras",
     ["unknown key", "one of machine, variables, bodies"]),
    ("unknown_nested_key", _set(["bodies", "a1", "colour"], "red"), "bodies.a1.colour",
     ["unknown key", "parent", "translation"]),
    ("unknown_deep_key", _set(["components", "cutter support", "governs", 0, "tolerance"], 5.0),
     "components.cutter support.governs[0].tolerance", ["unknown key", "table", "span"]),
    ("string_for_number", _set(["components", "cutter support", "governs", 0, "size"], "80"),
     "components.cutter support.governs[0].size", ["'80'", "a length in mm"]),
    ("string_in_vector", _set(["bodies", "a2", "translation"], [0.0, "0", 150.0]),
     "bodies.a2.translation", ["[0.0, '0', 150.0]", "a list of 3 finite numbers in mm"]),
    ("number_for_list", _set(["variables", "z", "range"], 350.0), "variables.z.range",
     ["350.0", "a list of 2 finite numbers in mm"]),
    ("negative_size", _set(["components", "x guide rail", "governs", 0, "size"], -400.0),
     "components.x guide rail.governs[0].size", ["-400.0", "> 0"]),
    ("negative_span", _set(["components", "reducer housing", "governs", 1, "span"], -115.0),
     "components.reducer housing.governs[1].span", ["-115.0", "> 0"]),
    ("unknown_component_in_scheme", _set(["schemes", "way1", "spindle motor"], 5),
     "schemes.way1.spindle motor", ["unknown key", "cutter support", "worm gear"]),
    ("component_grades_below_table", _set(["components", "x guide rail", "grades"], [0, 10]),
     "components.x guide rail.grades", ["[0, 10]", "gbt1184_B1", "1..12"]),
    ("component_grades_above_table", _set(["components", "worm gear", "grades"], [3, 13]),
     "components.worm gear.grades", ["[3, 13]", "iso1328_Fp", "0..12"]),
    ("scheme_grade_above_component", _set(["schemes", "primary", "x guide rail"], 11),
     "schemes.primary.x guide rail", ["found 11", "range 1..10"]),
    ("scheme_grade_below_component", _set(["schemes", "way2", "cutter support"], 2),
     "schemes.way2.cutter support", ["found 2", "range 3..10"]),
    ("cyclic_tree", _set(["bodies", "a1", "parent"], "a2"), "bodies.a1.parent",
     ["cycle a1 -> a2 -> a1", "tree", "'o'"]),
    ("disconnected_tree", _set(["bodies", "a1", "parent"], "ground"), "bodies.a1.parent",
     ["'ground'", "disconnected"]),
    ("station_unknown_body", _set(["stations", 2, "tool"], "t9"), "stations[2].tool",
     ["'t9'", "'t3'", "one of"]),
    ("reference_not_a_string", _set(["machine", "reference"], 5), "machine.reference", ["found 5", "a non-empty string"]),
    ("cost_without_model", _set(["components", "worm gear", "cost"], {}), "components.worm gear.cost: model",
     ["found 'nothing (missing key)'", "table | reciprocal_power"]),
    ("calibration_constant_not_in_file", _set(["calibration", "constants"], ['components."reducer housing".governs[7].span']),
     "calibration.constants[0]", ["governs[7].span", "the dotted key of a number in this file"]),
    ("calibration_constant_not_a_number", _set(["calibration", "constants"], ['components."reducer housing".governs[1]']),
     "calibration.constants[0]", ["the dotted key of a number in this file"]),
    ("no_schemes", _set(["schemes"], {}), "schemes", ["found 'no schemes'", "at least one named scheme"]),
    ("gear_module_outside_table", _set(["components", "worm gear", "governs", 0, "module"], 100.0),
     "components.worm gear.governs[0].module", ["found 100.0", "module 100 mm is outside the table (0.5 <= m <= 70 mm)"]),
    ("variable_name_with_equals", _set(["variables", "a=b"], {"kind": "length", "range": [0.0, 1.0]}),
     "variables.a=b", ["found 'a=b'", "a variable name of letters, digits and '_'"]),
    ("station_without_parameters", _add_idle_station, "stations[6]",
     ["station 'idle'", "no error parameters along its chain b1 -> probe", "at least one error parameter between part and tool"]),
    ("pattern_matches_nothing", _append_pattern("cutter support", 0, "a2-q?.pos.ez"),
     "components.cutter support.governs[0].parameters", ["'a2-q?.pos.ez'", "matching at least one"]),
    ("governed_twice", _append_pattern("x guide rail", 0, "o-a1.pos.ex"),
     "components.z guide rail.governs[0].parameters", ["'o-a1.pos.ex'", "already governed", "'x guide rail'"]),
    ("governed_by_nobody", _drop_pattern("cutter support", 0, "a2-t?.pos.ez"), "components",
     ["'a2-t1.pos.ez'", "governed by no component", "(and 5 more)", "exactly one"]),
]


def _load_error(path: Path) -> ModelError:
    with pytest.raises(ModelError) as info:
        load_model(path)
    return info.value


def _check_one_line(exc: ModelError, path: Path, key: str, words: list[str]) -> str:
    msg = str(exc)
    assert "\n" not in msg and "\r" not in msg, msg
    assert msg.startswith(f"{path}: {key}: found "), msg
    assert "; allowed: " in msg, msg
    for w in words:
        assert w in msg, (w, msg)
    # Nothing that looks like a traceback or a chained exception.
    for bad in ("Traceback", 'File "', "During handling", "tomllib", "Error:"):
        assert bad not in msg, msg
    assert not re.search(r"line \d+, in ", msg), msg
    assert exc.__cause__ is None
    lines = traceback.format_exception_only(type(exc), exc)
    assert len(lines) == 1 and lines[0].count("\n") == 1
    return msg


def test_unedited_round_trip_loads(tmp_path, shoe_last_dict, shoe_last):
    # The writer used by the cases below is faithful: the unedited dict loads to the same machine.
    text = to_toml(shoe_last_dict)
    assert tomllib.loads(text) == shoe_last_dict
    machine = load_model(_write(tmp_path, "unedited", shoe_last_dict))
    assert machine.parameters == shoe_last.parameters
    assert dict(machine.governing_component) == dict(shoe_last.governing_component)


@pytest.mark.parametrize("case, edit, key, words", CASES, ids=[c[0] for c in CASES])
def test_malformed_model_message(tmp_path, shoe_last_dict, case, edit, key, words):
    edit(shoe_last_dict)
    path = _write(tmp_path, case, shoe_last_dict)
    _check_one_line(_load_error(path), path, key, words)


def test_every_case_has_its_own_message(tmp_path, shoe_last_dict):
    import copy

    bodies = set()
    for case, edit, key, _ in CASES:
        d = copy.deepcopy(shoe_last_dict)
        edit(d)
        path = _write(tmp_path, case, d)
        msg = str(_load_error(path))
        bodies.add(msg[len(str(path)):])  # compare without the file name, which differs anyway
    assert len(bodies) == len(CASES)


def test_dict_source_is_named_in_message(shoe_last_dict):
    shoe_last_dict["bodies"]["b3"]["joint"] = "screw"
    with pytest.raises(ModelError) as info:
        machine_from_dict(shoe_last_dict, source="my_machine.toml")
    _check_one_line(info.value, Path("my_machine.toml"), "bodies.b3.joint",
                    ["'screw'", "'fixed'", "'prismatic'", "'revolute'"])
    with pytest.raises(ModelError, match=r"^<dict>: bodies\.b3\.joint: "):
        machine_from_dict(shoe_last_dict)


def test_bad_toml_syntax(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text('[machine\nname = "x"\n', encoding="utf-8")
    exc = _load_error(path)
    _check_one_line(exc, path, "(syntax)", ["valid TOML", "line 1"])
    assert exc.__suppress_context__


def test_missing_file(tmp_path):
    path = tmp_path / "absent.toml"
    exc = _load_error(path)
    _check_one_line(exc, path, "(file)", ["no such file", "shoe_last"])


def test_syntax_and_file_messages_differ_from_each_other(tmp_path):
    broken = tmp_path / "m.toml"
    broken.write_text("a = = 1\n", encoding="utf-8")
    first = str(_load_error(broken))
    broken.unlink()
    second = str(_load_error(broken))
    assert first != second


AMBIGUOUS_NAMES = """\
# Two different joints whose parameters get the same name under <parent>-<child>:
# body "b" on body "o-a" and body "a-b" on the base "o" both give "o-a-b.pos.ex".
[machine]
name = "ambiguous"
base = "o"

[variables.x]
kind = "length"
range = [0.0, 100.0]

[bodies."o-a"]
parent = "o"
joint = "prismatic"
axis = [1, 0, 0]
variable = "x"

[bodies.b]
parent = "o-a"
joint = "fixed"
translation = [0.0, 0.0, 10.0]
errors = { pos = ["ex"] }

[bodies."a-b"]
parent = "o"
joint = "fixed"
translation = [0.0, 0.0, 50.0]
errors = { pos = ["ex"] }

[[stations]]
part = "a-b"
tool = "b"

[components.c]
grades = [3, 6]
[[components.c.governs]]
parameters = ["*"]
table = "gbt1184_B1"
size = 100.0

[schemes.s]
c = 4

[budget]
scheme = "s"
fraction = 1.0
"""


def test_colliding_parameter_names_are_rejected(tmp_path):
    """Two physically different errors must never share a name (results are keyed by names).

    Loaded as it is, this model gives a Jacobian of zeros: both joints read the one symbol
    of the shared name, and their effects on tool and part cancel.
    """
    path = tmp_path / "ambiguous.toml"
    path.write_text(AMBIGUOUS_NAMES, encoding="utf-8")
    exc = _load_error(path)
    msg = str(exc)
    assert "\n" not in msg and msg.startswith(f"{path}: ") and "o-a" in msg, msg


UNDEFINED_LOOSE_GRADE = """\
# ISO 286 leaves IT14..IT18 undefined for sizes up to 1 mm: grades 5..16 at 0.8 mm reach
# into empty cells of the table, and the primary scheme uses one of them.
[machine]
name = "pin"
base = "o"

[variables.x]
kind = "length"
range = [0.0, 1.0]

[bodies.a]
parent = "o"
joint = "prismatic"
axis = [1, 0, 0]
variable = "x"
errors = { pos = ["ey"] }

[[stations]]
part = "o"
tool = "a"

[components.pin]
grades = [5, 16]
[[components.pin.governs]]
parameters = ["o-a.pos.ey"]
table = "iso286"
size = 0.8

[schemes.primary]
pin = 16

[budget]
scheme = "primary"
fraction = 1.0
"""


def test_every_allowed_grade_must_have_a_tolerance(tmp_path):
    """A component's grade range may only hold grades the table defines at the rule's size.

    Otherwise the file loads and the first use of its own scheme fails later with a
    StandardsError that names neither the file nor the key.
    """
    path = tmp_path / "pin.toml"
    path.write_text(UNDEFINED_LOOSE_GRADE, encoding="utf-8")
    exc = _load_error(path)
    msg = str(exc)
    assert "\n" not in msg and msg.startswith(f"{path}: components.pin"), msg
    assert "IT14" in msg or "16" in msg, msg
