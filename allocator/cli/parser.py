"""The command line's error layer: every parse error is one line, exit code 2.

:class:`Parser` is the ``argparse.ArgumentParser`` every command is registered on (sub-parsers
inherit the class), so a command added later gets the same treatment without code of its
own: options declared ``type=int`` / ``type=float`` are parsed strictly (``1e6`` and
``1_000_000`` are integers; ``nan`` and ``inf`` are not numbers here) and checked against
the bounds in :data:`BOUNDS`; ``choices`` errors list what is allowed and suggest the
closest; empty values are refused; and each message names the option, what was found
and what is allowed, in the sub-command's context.
"""

from __future__ import annotations

import argparse
import math
import re
from typing import Any, NoReturn, Sequence

from ..errors import AllocatorError, did_you_mean

MAX_INT = 10**12
"""Largest magnitude of an integer option without its own bound."""

MAX_FLOAT = 1e12
"""Largest magnitude of a real option without its own bound."""

BOUNDS: dict[str, tuple[float, float, bool, str]] = {
    # option: (low, high, low is exclusive, what it is)
    "--samples": (0, 10**9, False, "a number of samples"),
    "--seed": (0, 2**63 - 1, False, "a random seed"),
    "--target": (0.0, 1.0 - 1e-9, True, "a probability"),
    # Below 1e-150 mm r² is no longer a normal float (allocator.prob.gchisq.RADIUS_MIN).
    "--radius": (1e-150, 1e6, False, "a limit on e_v in mm"),
    "--time-limit": (0.0, 1e7, True, "a time in seconds"),
    "--margin": (0.0, 1.0 - 1e-9, False, "a fraction of the failure radius"),
}
"""Bounds of the options commands share. A target at or above 1 − 1e-9 is refused: the
probabilities are computed to about 1e-10, so a tighter target cannot be told from 1."""


def in_bounds(option: str, value: float) -> bool:
    """Whether ``value`` lies within ``BOUNDS[option]`` (NaN does not)."""
    low, high, open_low, _ = BOUNDS[option]
    return ((low < value) if open_low else (low <= value)) and value <= high


def bounds_text(option: str, integer: bool = False) -> str:
    """``"> 0 and <= 1e+07"``: the range of ``BOUNDS[option]`` as the messages write it."""
    low, high, open_low, _ = BOUNDS[option]
    # Ten digits, not %g: the target's bound 1 − 1e-9 had read "<= 1", and 1 is refused.
    show = (lambda v: f"{int(v)}") if integer else (lambda v: f"{v:.10g}")
    return f"{'>' if open_low else '>='} {show(low)} and <= {show(high)}"


class CliError(AllocatorError):
    """A command line that cannot be parsed: one line, exit code 2."""


def parse_int(text: str) -> int:
    """``"1000000"``, ``"1_000_000"`` or ``"1e6"`` → 1000000; anything else raises ``ValueError``."""
    raw = text.strip()
    if re.fullmatch(r"[+-]?[0-9](_?[0-9])*", raw):
        return int(raw)
    value = float(raw)  # "1e6"; raises ValueError on words
    if not math.isfinite(value) or not value.is_integer() or abs(value) > 2.0**53:
        raise ValueError(text)
    return int(value)


def parse_float(text: str) -> float:
    """A finite real number; ``nan``, ``inf`` and words raise ``ValueError``."""
    value = float(text.strip())
    if not math.isfinite(value):
        raise ValueError(text)
    return value


def option_name(action: argparse.Action | None) -> str:
    """How messages name an argument: its long option, else its metavar."""
    if action is None:
        return "argument"
    if action.option_strings:
        return max(action.option_strings, key=len)
    return str(action.metavar or action.dest).upper() if action.dest != argparse.SUPPRESS else "COMMAND"


def _help_clause(action: argparse.Action) -> str:
    text = (action.help or "").split(";")[0]
    if text.count("(") > text.count(")"):
        text = text[:text.rfind("(")]  # the ';' fell inside a parenthesis: drop its start
    return re.sub(r"\s+", " ", text).strip() or "a value"


class Parser(argparse.ArgumentParser):
    """``ArgumentParser`` whose errors are one :class:`CliError` line (see the module notes)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)

    # -- values --------------------------------------------------------------------------
    def _get_value(self, action: argparse.Action, arg_string: str) -> Any:
        name = option_name(action)
        if (isinstance(arg_string, str) and not arg_string.strip() and action.nargs not in ("?", "*")
                and not isinstance(action, argparse._SubParsersAction)):
            raise argparse.ArgumentError(action, f"found an empty value; allowed: {self._allowed(action)}")
        if action.type in (int, float):
            try:
                value = parse_int(arg_string) if action.type is int else parse_float(arg_string)
            except (ValueError, OverflowError):
                raise argparse.ArgumentError(
                    action, f"found {arg_string!r}; allowed: {self._allowed(action)}") from None
            self._check_bounds(action, name, arg_string, value)
            return value
        return super()._get_value(action, arg_string)

    def _allowed(self, action: argparse.Action) -> str:
        name = option_name(action)
        if action.choices is not None and not isinstance(action, argparse._SubParsersAction):
            return ", ".join(map(str, action.choices))
        if action.type in (int, float) and name in BOUNDS:
            what = BOUNDS[name][3]
            kind = "an integer" if action.type is int else "a number"
            return f"{what}, {kind} {bounds_text(name, action.type is int)}" + (
                " (e.g. 1000000, 1_000_000 or 1e6; e-notation up to 2^53)" if action.type is int else "")
        if action.type is int:
            return f"an integer within ±{MAX_INT:g} (e.g. 1000000, 1_000_000 or 1e6; e-notation up to 2^53)"
        if action.type is float:
            return f"a finite number within ±{MAX_FLOAT:g}"
        return _help_clause(action)

    def _check_bounds(self, action: argparse.Action, name: str, text: str, value: float) -> None:
        if name in BOUNDS:
            ok = in_bounds(name, value)
        else:
            limit = MAX_INT if action.type is int else MAX_FLOAT
            ok = -limit <= value <= limit
        if not ok:
            raise argparse.ArgumentError(action, f"found {text.strip()}; allowed: {self._allowed(action)}")

    def _check_value(self, action: argparse.Action, value: Any) -> None:
        if action.choices is not None and value not in action.choices:
            choices = list(action.choices)
            raise argparse.ArgumentError(
                action, f"found {value!r}; allowed: {', '.join(map(str, choices))}" + did_you_mean(value, choices))

    # -- errors ----------------------------------------------------------------------------
    def command(self) -> str:
        """``"reproduce"`` for the sub-parser of ``allocator reproduce``; ``""`` at the top."""
        return " ".join(self.prog.split()[1:])

    def one_line_usage(self) -> str:
        return re.sub(r"^usage:\s*", "", re.sub(r"\s+", " ", self.format_usage()).strip())

    def error(self, message: str) -> NoReturn:
        raise CliError(self.rephrase(message))

    def rephrase(self, message: str) -> str:
        """argparse's message → 'SUB: OPTION: found ...; allowed: ...' with the sub-command's usage."""
        where = f"{self.command()}: " if self.command() else ""
        help_hint = f" (see: {self.prog} --help)"
        m = re.match(r"argument (\S+?)(?:/\S+)?: (.*)$", message, re.S)
        if m:
            name, rest = m.group(1), m.group(2)
            if name.startswith("-"):
                name = max(name.split("/"), key=len)
            if rest.startswith("expected one argument"):
                action = self._action_for(name)
                rest = "found no value; allowed: " + (self._allowed(action) if action else "a value") + (
                    f" (a value that starts with '-' is written {name}=VALUE)")
            elif rest.startswith("expected"):
                rest = f"found too few values; allowed: {rest}"
            elif rest.startswith("ignored explicit argument"):
                rest = f"found {rest[len('ignored explicit argument '):]}; allowed: no value (a flag)"
            return f"{where}{name}: {rest}{help_hint}"
        m = re.match(r"the following arguments are required: (.*)$", message)
        if m:
            names = m.group(1)
            action = self._action_for(names.split(",")[0].strip())
            allowed = self._allowed(action) if action else "a value"
            return f"{where}{names}: found nothing; allowed: {allowed}; usage: {self.one_line_usage()}"
        m = re.match(r"unrecognized arguments: (.*)$", message)
        if m:
            extra = m.group(1).split()
            return f"{where}found unexpected argument(s) {' '.join(extra)!r}; allowed: the options of " \
                   f"{self.prog}{self._guess(extra[0])}; usage: {self.one_line_usage()}"
        m = re.match(r"ambiguous option: (\S+) could match (.*)$", message)
        if m:
            return f"{where}{m.group(1)}: found an ambiguous abbreviation; allowed: one of {m.group(2)}{help_hint}"
        return f"{where}{message}{help_hint}"

    def _action_for(self, name: str) -> argparse.Action | None:
        for action in self._actions:
            if name in action.option_strings or option_name(action) == name or action.dest == name:
                return action
        return None

    def _guess(self, word: str) -> str:
        options = [o for a in self._actions for o in a.option_strings if o.startswith("--")]
        if word.startswith("-"):
            key = word.split("=")[0]
            return did_you_mean(key, options)
        # A bare word where an option was expected: most often MODEL given to a command
        # that takes --model, or a value whose option was forgotten.
        if "--model" in options and (word.endswith(".toml") or _is_builtin(word)):
            return f"; did you mean '--model {word}'?"
        return ""


def _is_builtin(word: str) -> bool:
    from ..model.loader import builtin_models

    return word in builtin_models()


def add_common_flags(parsers: Sequence[argparse.ArgumentParser]) -> None:
    """``--quiet`` / ``--progress`` on every command (stderr progress; see :mod:`.progress`)."""
    for p in parsers:
        if any({"--quiet", "--progress"} & set(a.option_strings) for a in p._actions):
            continue  # the command defines its own
        group = p.add_mutually_exclusive_group()
        group.add_argument("--quiet", action="store_true", help="no progress lines on stderr")
        group.add_argument("--progress", action="store_true",
                           help="progress lines on stderr even when it is not a terminal")
