"""Stations are found by name first, then by 1-based index, in the library and the CLI."""

from __future__ import annotations

import copy
import json

import pytest

import allocator
from allocator.cli import main
from allocator.errors import AllocatorError
from allocator.model import machine_from_dict

_TWO_STATIONS = {
    "machine": {"name": "two-heads", "base": "bed"},
    "variables": {"x": {"kind": "length", "range": [0, 100]}},
    "bodies": {
        "table": {"parent": "bed", "joint": "prismatic", "axis": [1, 0, 0], "variable": "x",
                  "errors": {"mot": ["ex", "ey", "az"]}},
        "left": {"parent": "bed", "joint": "fixed", "translation": [0, 0, 50],
                 "errors": {"pos": ["ex", "ay"]}},
        "right": {"parent": "bed", "joint": "fixed", "translation": [0, 100, 50],
                  "errors": {"pos": ["ey", "ax"]}},
    },
    "stations": [
        {"name": "2", "part": "table", "tool": "left"},
        {"name": "cut", "part": "table", "tool": "right"},
    ],
    "schemes": {"nominal": {"all": 6}},
    "budget": {"scheme": "nominal", "fraction": 1.0},
    "components": {
        "all": {"grades": [3, 8], "governs": [{"parameters": ["*"], "table": "iso286", "size": 50.0, "span": 100.0}]},
    },
}


def _machine(data=_TWO_STATIONS):
    return machine_from_dict(copy.deepcopy(data), source="two.toml")


def test_named_stations_by_index_and_digit_string() -> None:
    machine = _machine()
    assert machine.station(2).name == "cut"
    assert machine.station("cut").name == "cut"
    assert allocator.error_model(machine, 2) is allocator.error_model(machine, "cut")


def test_a_numeric_name_wins_over_the_index() -> None:
    machine = _machine()
    assert machine.station("2").name == "2"  # the name, not the second station
    assert machine.station("1").name == "2"  # no station is named "1": the first one


@pytest.mark.parametrize("bad", [0, 3, "3", "nope", -1, "\u00b2", "\u0661", "9" * 5000])
def test_unknown_station_names_what_is_allowed(bad) -> None:
    with pytest.raises(AllocatorError, match=r"station: found .*allowed: a station name \(2, cut\) or a 1-based index 1\.\.2"):
        _machine().station(bad)


def test_cli_station_by_index_on_named_stations(capsys) -> None:
    vmc = allocator.load_model("vmc_3axis")
    name = vmc.stations[0].name
    assert name != "1"
    code = main(["analyze", "vmc_3axis", "--station", "1", "--pose", "x=100,y=100,z=-100", "--json"])
    by_index = json.loads(capsys.readouterr().out)
    code2 = main(["analyze", "vmc_3axis", "--station", name, "--pose", "x=100,y=100,z=-100", "--json"])
    by_name = json.loads(capsys.readouterr().out)
    assert code == code2 == 0
    assert by_index["error"] == by_name["error"]


def test_cli_station_superscript_digit_is_one_line(capsys) -> None:
    # '²'.isdigit() is True but int('²') fails: only ASCII digits are an index.
    code = main(["analyze", "vmc_3axis", "--station", "\u00b2", "--pose", "x=100,y=100,z=-100"])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    assert len(err.splitlines()) == 1 and err.startswith("allocator: error: vmc_3axis: station: found '\u00b2'"), err
