"""Exception types. Every message is one line that names what failed and what is allowed."""

from __future__ import annotations

from typing import Any, Iterable


class AllocatorError(Exception):
    """Base class of every error allocator raises on bad input or an impossible request."""


class ModelError(AllocatorError):
    """A model file (or an equivalent dictionary) is malformed.

    Parameters
    ----------
    file
        Path of the model file, or ``"<dict>"`` for in-memory models.
    key
        Dotted key of the offending entry, e.g. ``bodies.a1.range``.
    found
        What was found there.
    allowed
        What is allowed instead, in words.
    """

    def __init__(self, file: str, key: str, found: Any, allowed: str) -> None:
        self.file, self.key, self.found, self.allowed = str(file), key, found, allowed
        super().__init__(f"{self.file}: {key}: found {_show(found)}; allowed: {allowed}")


class StandardsError(AllocatorError):
    """A standards-table lookup outside the table (size or grade).

    ``argument`` names the input at fault (``"size"``, ``"module"``, ``"grade"``), so that a
    model-file message can point at its key.
    """

    def __init__(self, message: str, argument: str = "size") -> None:
        super().__init__(message)
        self.argument = argument


class InfeasibleError(AllocatorError):
    """A probability target that no grade assignment reaches."""


class SolverError(AllocatorError):
    """An optimisation solver failed or hit a limit."""


def did_you_mean(word: Any, options: Iterable[Any]) -> str:
    """``"; did you mean 'way2'?"`` for the closest of ``options`` to ``word``, else ``""``.

    Parameters
    ----------
    word
        What was given.
    options
        What is allowed.

    Returns
    -------
    str
        A suffix for an error line (empty when nothing is close).
    """
    import difflib

    text = str(word).strip()
    names = [str(o) for o in options]
    lower = {n.lower(): n for n in names}
    close = difflib.get_close_matches(text.lower(), list(lower), n=1, cutoff=0.6)
    if not close:
        # An unambiguous prefix ('prim' for 'primary') is as good a guess.
        starts = [n for n in names if text and n.lower().startswith(text.lower())]
        close = [starts[0].lower()] if len(starts) == 1 else []
    if not close or lower[close[0]] == text:
        return ""
    return f"; did you mean {lower[close[0]]!r}?"


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."
