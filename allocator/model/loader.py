"""Load and validate a machine model file (TOML) into a :class:`~allocator.model.machine.Machine`.

The format is documented in the README ("Model file format"). Every failure is a single
:class:`~allocator.errors.ModelError` line naming the file, the dotted key, what was found
and what is allowed; unknown keys are errors.
"""

from __future__ import annotations

import math
import os
import re
import stat
import tomllib
from importlib import resources
from pathlib import Path
from typing import Any, Mapping



from ..errors import ModelError, StandardsError, did_you_mean
from allocator.kinematics.transforms import ERROR_COMPONENTS, is_angular
from .machine import (
    JOINT_TYPES,
    SLOTS,
    VARIABLE_KINDS,
    Budget,
    Calibration,
    Component,
    Governs,
    Joint,
    Machine,
    Station,
    Variable,
)
from .correlations import parse_correlations
from .distributions import SHAPES
from .validate import DIRECTION_LIMIT, Reader

NAME_RULE = re.compile(r"[A-Za-z0-9_]+")
"""Body names: they become parts of parameter names '<parent>-<child>.<slot>.<c>' and patterns."""

TOP_KEYS = ("machine", "variables", "bodies", "stations", "components", "schemes", "budget", "calibration",
            "correlations")


def builtin_models() -> dict[str, Path]:
    """Names and paths of the model files shipped with the package (e.g. ``shoe_last``)."""
    folder = resources.files("allocator") / "models"
    return {Path(str(p)).stem: Path(str(p)) for p in folder.iterdir() if str(p).endswith(".toml")}


def resolve_model_path(name_or_path: str | Path) -> Path:
    """A path as given if it exists, else a built-in model by name (``shoe_last``)."""
    path = Path(name_or_path)
    if path.exists():
        return path
    models = builtin_models()
    stem = path.stem if path.suffix == ".toml" else str(name_or_path)
    if stem in models and path.parent in (Path("."), Path("models")):
        return models[stem]
    known = ", ".join(sorted(models))
    if path.is_symlink():
        raise ModelError(str(name_or_path), "(file)", "a symbolic link that leads nowhere (a loop or a missing target)",
                         "a link to an existing file")
    raise ModelError(str(name_or_path), "(file)", "no such file",
                     f"an existing path or a built-in model: {known}" + did_you_mean(stem, models))


def display_source(source: str | Path) -> str:
    """How messages name a model: a built-in model by its name, any other file by its path."""
    for name, path in builtin_models().items():
        if str(path) == str(source):
            return name
    return str(source)


def load_model(path: str | Path) -> Machine:
    """Load a machine model file.

    Parameters
    ----------
    path
        Path of a TOML model file, or the name of a built-in model (``"shoe_last"``,
        ``"vmc_3axis"``, ``"five_axis"``).

    Returns
    -------
    Machine

    Raises
    ------
    allocator.errors.ModelError
        One line naming the file, the key, what was found and what is allowed.
    """
    file = resolve_model_path(path)
    raw = read_model_bytes(file)
    text = decode_model_text(raw, str(file))
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ModelError(str(file), "(syntax)", str(exc), "valid TOML") from None
    except RecursionError:
        raise ModelError(str(file), "(syntax)", "arrays or tables nested too deeply", "valid TOML") from None
    return machine_from_dict(data, source=str(file))


MODEL_SIZE_LIMIT = 16 * 2**20
"""Most bytes of a model file (16 MiB): the shipped models are a few kB, and a TOML
document that large is a wrong path, not a machine."""

_FILE_KINDS = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
               (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))


def read_model_bytes(file: Path) -> bytes:
    """The bytes of a model file: a regular file (symlinks followed) of at most :data:`MODEL_SIZE_LIMIT` bytes.

    The file is opened non-blocking and checked on the open descriptor: a FIFO would block
    the open (and then the read) for ever, and ``/dev/zero`` would be read without end.
    """
    limit = f"a regular file of at most {MODEL_SIZE_LIMIT} bytes (16 MiB)"
    try:
        fd = os.open(file, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except OSError as exc:
        raise ModelError(str(file), "(file)", exc.strerror or str(exc), "a readable TOML file") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        kind = next((what for test, what in _FILE_KINDS if test(mode)), "not a regular file")
        raise ModelError(str(file), "(file)", kind, "a regular file")
    with os.fdopen(fd, "rb") as handle:
        try:
            raw = handle.read(MODEL_SIZE_LIMIT + 1)
        except OSError as exc:
            raise ModelError(str(file), "(file)", exc.strerror or str(exc), "a readable TOML file") from None
    if len(raw) > MODEL_SIZE_LIMIT:
        raise ModelError(str(file), "(file)", f"more than {MODEL_SIZE_LIMIT} bytes", limit)
    return raw


def decode_model_text(raw: bytes, file: str) -> str:
    """The bytes of a model file as text: UTF-8 (a BOM is allowed), or one line saying where not."""
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        raise ModelError(
            file, "(encoding)", f"byte 0x{raw[exc.start]:02x} at line {line}, offset {exc.start} ({exc.reason})",
            "a UTF-8 text file",
        ) from None


def machine_from_dict(data: Mapping[str, Any], *, source: str = "<dict>") -> Machine:
    """Build a :class:`Machine` from an already-parsed model dictionary (same rules as files)."""
    top = Reader(source, data)
    top.only(TOP_KEYS)

    head = top.table("machine")
    head.only(("name", "base", "description", "reference"))
    name = head.string("name")
    base = head.string("base")
    if not NAME_RULE.fullmatch(base):
        raise head.fail("base", base, "a body name of letters, digits and '_' (it becomes part of parameter names)")
    description = head.string("description", "")
    head.string("reference", "")  # a citation for readers; checked, not used

    variables = _variables(top.table("variables"))
    joints = _bodies(top.table("bodies"), base, variables)
    probe = Machine(
        name=name, base=base, variables=variables, joints=joints, stations=(), components={},
        schemes={}, budget=Budget("", 0.0, {}), calibration=Calibration(), source=source,
    )
    stations = _stations(top, probe)
    probe.stations = stations
    components = _components(top.table("components"), probe, stations)
    schemes = _schemes(top.table("schemes"), components)
    budget = _budget(top.table("budget"), probe, schemes)
    calibration = _calibration(top.table("calibration", default={}), top.data)
    probe.components = components
    correlations = parse_correlations(top, probe)
    return Machine(
        name=name, base=base, variables=variables, joints=joints, stations=stations,
        components=components, schemes=schemes, budget=budget, calibration=calibration,
        description=description, source=source, correlations=correlations,
    )


def _variables(section: Reader) -> dict[str, Variable]:
    if not section.data:
        raise section.fail("", "an empty table", "at least one variable, e.g. [variables.z]")
    out: dict[str, Variable] = {}
    for key, _ in section.items():
        if not NAME_RULE.fullmatch(key):
            # --pose x=1,y=2 and --grid x=8 split on ',' and '=': a name holding either,
            # or a space, could never be given a value.
            raise section.fail(key, key, "a variable name of letters, digits and '_' (it is written in --pose V=VAL,...)")
        v = section.table(key)
        v.only(("kind", "range", "description"))
        kind = v.string("kind", choices=VARIABLE_KINDS)
        low, high = v.vector("range", 2, unit="mm" if kind == "length" else "deg")
        if not low < high:
            raise v.fail("range", [low, high], "[lower, upper] with lower < upper")
        out[key] = Variable(key, kind, low, high, v.string("description", ""))
    return out


def _unit(vec: tuple[float, ...], reader: Reader, name: str) -> tuple[float, float, float]:
    # Scale by the largest component first: squaring 1e200 overflows and squaring 1e-200
    # underflows, and either would turn a valid direction into (0, 0, 0).
    big = max(abs(c) for c in vec)
    if big == 0.0:
        raise reader.fail(name, list(vec), "a non-zero direction vector")
    scaled = [c / big for c in vec]
    norm = math.sqrt(sum(c * c for c in scaled))
    return tuple(c / norm for c in scaled)  # type: ignore[return-value]


def _bodies(section: Reader, base: str, variables: Mapping[str, Variable]) -> dict[str, Joint]:
    joints: dict[str, Joint] = {}
    for body, _ in section.items():
        if not NAME_RULE.fullmatch(body):
            raise section.fail(body, body, "a body name of letters, digits and '_' (no '-', '.', '*', '?', '[': '<parent>-<child>' must name one joint)")
        b = section.table(body)
        if body == base:
            raise b.fail("", "the base body", f"entries for the bodies that move relative to the base {base!r}; the base has no parent joint")
        b.only(("parent", "joint", "axis", "variable", "translation", "rotation", "errors", "description"))
        parent = b.string("parent")
        jtype = b.string("joint", choices=JOINT_TYPES)
        translation = b.vector("translation", 3, (0.0, 0.0, 0.0), unit="mm")
        rotation_deg = b.vector("rotation", 3, (0.0, 0.0, 0.0), unit="deg")
        axis = variable = None
        if jtype == "fixed":
            for k in ("axis", "variable"):
                if b.has(k):
                    raise b.fail(k, b.raw(k), "nothing: a fixed joint has no axis or variable")
        else:
            axis = _unit(b.vector("axis", 3, limit=DIRECTION_LIMIT), b, "axis")
            variable = b.string("variable", choices=list(variables))
            need = "length" if jtype == "prismatic" else "angle"
            if variables[variable].kind != need:
                raise b.fail("variable", variable, f"a variable of kind {need!r} for a {jtype} joint")
        errors: dict[str, tuple[str, ...]] = {}
        if b.has("errors"):
            e = b.table("errors")
            e.only(SLOTS)
            for slot, _ in e.items():
                comps = e.strings(slot)
                for c in comps:
                    if c not in ERROR_COMPONENTS:
                        raise e.fail(slot, c, "error names from " + ", ".join(ERROR_COMPONENTS))
                if len(set(comps)) != len(comps):
                    raise e.fail(slot, list(comps), "each error name at most once")
                if slot == "mot" and jtype == "fixed":
                    raise e.fail(slot, list(comps), "no motion errors on a fixed joint (use pos)")
                errors[slot] = tuple(c for c in ERROR_COMPONENTS if c in comps)
        joints[body] = Joint(
            parent=parent, child=body, type=jtype, translation=translation,
            rotation=tuple(math.radians(a) for a in rotation_deg),  # type: ignore[arg-type]
            axis=axis, variable=variable, errors=errors, description=b.string("description", ""),
        )
    # Every body must reach the base through known parents, without a cycle.
    for body, joint in joints.items():
        seen = [body]
        parent = joint.parent
        while parent != base:
            if parent not in joints:
                raise ModelError(
                    section.file, f"bodies.{seen[-1]}.parent", parent,
                    f"the base {base!r} or a body defined under [bodies] (the tree is disconnected)",
                )
            if parent in seen:
                cycle = " -> ".join(seen[seen.index(parent):] + [parent])
                raise ModelError(
                    section.file, f"bodies.{body}.parent", f"a cycle {cycle}",
                    f"a tree: every body reaches the base {base!r} by its parents",
                )
            seen.append(parent)
            parent = joints[parent].parent
    return joints


def _stations(top: Reader, machine: Machine) -> tuple[Station, ...]:
    bodies = [machine.base, *machine.joints]
    out: list[Station] = []
    for s in top.tables("stations"):
        s.only(("name", "part", "tool", "tool_point", "tool_axis", "description"))
        name = s.string("name") if s.has("name") else str(len(out) + 1)
        if not isinstance(s.raw("name", name), str):
            raise s.fail("name", s.raw("name"), "a string")
        part = s.string("part", choices=bodies)
        tool = s.string("tool", choices=bodies)
        if part == tool:
            raise s.fail("tool", tool, "a body other than the part")
        if any(o.name == name for o in out):
            raise s.fail("name", name, "a name not used by another station")
        tool_axis = _unit(s.vector("tool_axis", 3, limit=DIRECTION_LIMIT), s, "tool_axis") if s.has("tool_axis") else (0.0, 0.0, 1.0)
        station = Station(name, part, tool, s.vector("tool_point", 3, (0.0, 0.0, 0.0), unit="mm"),
                          s.string("description", ""), tool_axis)
        # Without a parameter between part and tool the station's error is identically
        # zero: its Jacobian is empty and every analysis of it would divide by nothing.
        if not any(j.parameter_names() for side in machine.chain(station) for j in side):
            raise ModelError(
                s.file, s.key, f"station {name!r}: no error parameters along its chain {part} -> {tool}",
                "at least one error parameter between part and tool (an errors table on a joint of the chain)",
            )
        out.append(station)
    if not out:
        raise top.fail("stations", [], "at least one [[stations]] entry")
    return tuple(out)


def _components(section: Reader, machine: Machine, stations: tuple[Station, ...]) -> dict[str, Component]:
    from allocator.model import standards

    on_chains = {
        p for st in stations for side in machine.chain(st) for j in side for p in j.parameter_names()
    }
    owner: dict[str, str] = {}
    out: dict[str, Component] = {}
    for cname, _ in section.items():
        c = section.table(cname)
        c.only(("grades", "governs", "cost", "distribution", "description"))
        grades_raw = c.raw("grades")
        if (
            not isinstance(grades_raw, list) or len(grades_raw) != 2
            or not all(isinstance(g, int) and not isinstance(g, bool) for g in grades_raw)
            or grades_raw[0] > grades_raw[1]
        ):
            raise c.fail("grades", grades_raw, "[tightest, loosest] integer grades, tightest <= loosest")
        rules: list[Governs] = []
        if not c.raw("governs"):
            raise c.fail("governs", [], "at least one [[...governs]] rule")
        for g in c.tables("governs"):
            g.only(("parameters", "table", "size", "span", "module", "reason"))
            patterns = g.strings("parameters")
            matched: list[str] = []
            for pat in patterns:
                hits = machine.match(pat)
                if not hits:
                    raise g.fail("parameters", pat, "a name or pattern matching at least one error parameter (e.g. 'o-a1.pos.e*')")
                matched.extend(h for h in hits if h not in matched)
            for p in matched:
                if p in owner:
                    raise g.fail("parameters", p, f"parameters not already governed (it is governed by {owner[p]!r})")
                owner[p] = cname
            table = g.string("table", choices=list(standards.TABLES))
            size = g.number("size", positive=True, what="a length in mm")
            angular = [p for p in matched if is_angular(p)]
            span = None
            if angular or g.has("span"):
                if not g.has("span"):
                    raise g.fail("span", "nothing (missing key)", f"a length in mm over which the tolerance tilts the angular parameters ({angular[0]})")
                # Angular bands are t / span: below a micrometre they leave double precision.
                span = g.number("span", positive=True, low=1e-3, high=1e6, what="a length in mm")
            module = g.number("module", None, positive=True, low=1e-3, high=1e4, what="a gear module in mm")
            if table.startswith("iso1328") and module is None:
                raise g.fail("module", "nothing (missing key)", "a gear module in mm for ISO 1328 tables")
            lo, hi = standards.grade_range(table)
            if grades_raw[0] < lo or grades_raw[1] > hi:
                raise c.fail("grades", grades_raw, f"grades within {table}'s range {lo}..{hi}")
            try:
                standards.tolerance_um(table, size, grades_raw[0], module_mm=module)
            except StandardsError as exc:
                key = "module" if exc.argument == "module" else "size"
                raise g.fail(key, module if key == "module" else size, str(exc)) from None
            # Every allowed grade must have a tolerance at this size, not just the tightest.
            for grade in range(grades_raw[0] + 1, grades_raw[1] + 1):
                try:
                    standards.tolerance_um(table, size, grade, module_mm=module)
                except StandardsError as exc:
                    raise c.fail("grades", grades_raw, f"grades that {table} defines at size {size:g} mm ({exc})") from None
            rules.append(Governs(tuple(matched), table, size, span, module, g.string("reason", "")))
        cost = None
        if c.has("cost"):
            from ..allocation.costs import check_cost_covers, cost_model_from_dict

            cost = cost_model_from_dict(c.table("cost").data, where=f"{section.file}: {c.where('cost')}")
            check_cost_covers(cost, (grades_raw[0], grades_raw[1]), rules, where=f"{section.file}: {c.where('cost')}")
        out[cname] = Component(cname, (grades_raw[0], grades_raw[1]), tuple(rules), cost,
                               c.string("description", ""), c.string("distribution", "normal", choices=SHAPES))
    ungoverned = sorted(on_chains - set(owner))
    if ungoverned:
        raise ModelError(
            section.file, "components", f"parameter {ungoverned[0]!r} governed by no component"
            + (f" (and {len(ungoverned) - 1} more)" if len(ungoverned) > 1 else ""),
            "every error parameter on a station chain governed by exactly one component",
        )
    if not out:
        raise section.fail("", "no components", "at least one component")
    return out


def _schemes(section: Reader, components: Mapping[str, Component]) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for sname, _ in section.items():
        s = section.table(sname)
        s.only(components)
        grades: dict[str, int] = {}
        for cname, comp in components.items():
            g = s.integer(cname)
            lo, hi = comp.grades
            if not lo <= g <= hi:
                raise s.fail(cname, g, f"a grade of {cname!r} within its range {lo}..{hi}")
            grades[cname] = g
        out[sname] = grades
    if not out:
        raise section.fail("", "no schemes", "at least one named scheme, e.g. [schemes.primary]")
    return out


def _budget(section: Reader, machine: Machine, schemes: Mapping[str, Any]) -> Budget:
    section.only(("scheme", "fraction", "signs"))
    scheme = section.string("scheme", choices=list(schemes))
    fraction = section.number("fraction", positive=True, high=1e3, what="a fraction of the half band")
    signs: dict[str, int] = {}
    if section.has("signs"):
        s = section.table("signs")
        for pattern, value in s.items():
            if value not in (1, -1) or isinstance(value, bool):
                raise s.fail(pattern, value, "+1 or -1")
            hits = machine.match(pattern)
            if not hits:
                raise s.fail(pattern, pattern, "a name or pattern matching at least one error parameter")
            for h in hits:
                signs[h] = int(value)
    return Budget(scheme, fraction, signs)


_KEY_STEP = re.compile(r'(?:"([^"]+)"|([A-Za-z0-9_-]+))((?:\[\d+\])*)')


def _key_value(data: Any, path: str) -> Any:
    """The value at a dotted key of the model file (``components."reducer housing".governs[1].span``),
    or raise KeyError."""
    at, pos = data, 0
    while True:
        m = _KEY_STEP.match(path, pos)
        if not m or not isinstance(at, Mapping) or (m.group(1) or m.group(2)) not in at:
            raise KeyError(path)
        at = at[m.group(1) or m.group(2)]
        for index in re.findall(r"\[(\d+)\]", m.group(3)):
            if not isinstance(at, list) or int(index) >= len(at):
                raise KeyError(path)
            at = at[int(index)]
        pos = m.end()
        if pos == len(path):
            return at
        if path[pos] != ".":
            raise KeyError(path)
        pos += 1


def _calibration(section: Reader, data: Mapping[str, Any]) -> Calibration:
    section.only(("constants", "target", "method"))
    constants = section.strings("constants", ())
    for i, key in enumerate(constants):
        # A fitted constant names a number of this file; a wrong name would document nothing.
        try:
            value = _key_value(data, key)
        except KeyError:
            value = None
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise section.fail(f"constants[{i}]", key, 'the dotted key of a number in this file, e.g. '
                               'components."reducer housing".governs[1].span')
    return Calibration(constants, section.string("target", ""), section.string("method", ""))


