"""Interrupts end a command with one line: Ctrl-C (SIGINT) and SIGTERM become exceptions
that unwind through ``finally`` blocks, so staged output folders and temporary files are
removed and the previous outputs stay as they were."""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import threading
from pathlib import Path
from typing import Iterator


class Terminated(BaseException):
    """SIGTERM arrived. A BaseException like KeyboardInterrupt: ``except Exception`` must not swallow it."""


_received: list[int] = []
"""Signals that arrived inside :func:`handled`. The handler raises at once as well; the
record is for :func:`check`, because an exception raised while the interpreter runs a
finaliser or a garbage-collection callback is printed and dropped, not propagated."""


def _on_term(signum: int, frame: object) -> None:
    _received.append(signum)
    raise Terminated


def _on_int(signum: int, frame: object) -> None:
    _received.append(signum)
    raise KeyboardInterrupt


def check() -> None:
    """Raise again a signal that arrived but whose exception was lost (see ``_received``).

    Called at each progress step, so a lost interrupt still ends the run before it writes.
    """
    if _received:
        signum = _received[-1]
        _received.clear()
        raise KeyboardInterrupt if signum == signal.SIGINT else Terminated


def pending() -> int | None:
    """The last signal that arrived inside :func:`handled` and was not raised again by
    :func:`check`, or None.

    An exception other than KeyboardInterrupt or :class:`Terminated` reaching the command's
    top while a signal is pending is that signal's exception turned into another by a C
    extension: casadi's SWIG wrappers, whose overload dispatch catches what a call raises
    and reports ``NotImplementedError: Wrong number or type of arguments``.
    """
    return _received[-1] if _received else None


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Terminated` and SIGINT raises KeyboardInterrupt.

    The previous handlers come back afterwards (the CLI also runs in-process, in tests).
    Outside the main thread signals cannot be handled, and the block changes nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _received.clear()
    old_term = signal.signal(signal.SIGTERM, _on_term)
    # A run started with SIGINT ignored (nohup, a background job) keeps ignoring it.
    old_int = signal.getsignal(signal.SIGINT)
    if old_int is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, _on_int)
    try:
        yield
    finally:
        _received.clear()
        signal.signal(signal.SIGTERM, old_term)
        if old_int is not None:
            signal.signal(signal.SIGINT, old_int)


def invoked_as_command() -> bool:
    """Whether this process is the ``allocator`` command (console script or ``python -m allocator``),
    not a program that imports the library."""
    argv = list(getattr(sys, "orig_argv", ()))
    if "-m" in argv:
        i = argv.index("-m")
        return argv[i + 1:i + 2] == ["allocator"]
    return len(argv) > 1 and Path(argv[1]).name == "allocator"


def leave(code: int) -> int:
    """The exit code of an interrupted command, final in the ``allocator`` process itself.

    Once a KeyboardInterrupt has passed through code a C extension ran (``PyRun_*``), the
    interpreter remembers it and, at exit, kills itself with SIGINT whatever the exit code
    was (status −2 instead of 130, seen under load). The command has already cleaned up
    and said its one line, so it flushes and ends here; in-process callers (tests, other
    programs) get the code back.
    """
    if not invoked_as_command() or threading.current_thread() is not threading.main_thread():
        return code
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):
            pass
    os._exit(code)


def finished() -> None:
    """The command has done its work: Ctrl-C or SIGTERM from now on change nothing.

    The interpreter puts the default handlers back while it shuts down, so a signal in that
    last moment killed a command whose output was complete (exit −2). An ignored signal
    stays ignored through the shutdown. Only in the ``allocator`` process itself.
    """
    if not invoked_as_command() or threading.current_thread() is not threading.main_thread():
        return
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)


def _startup_signal(signum: int, frame: object) -> None:
    # Nothing is written yet while the libraries load: leave at once, with one line.
    sys.stderr.write(f"allocator: {'interrupted' if signum == signal.SIGINT else 'terminated'}\n")
    sys.stderr.flush()
    os._exit(130 if signum == signal.SIGINT else 143)


def quiet_startup() -> None:
    """Ctrl-C or SIGTERM while the command is still importing ends in one line, not a traceback.

    Called first thing when the package is imported by the ``allocator`` command; :func:`main`
    replaces these handlers by :func:`handled` once it runs. A library import changes nothing.
    """
    if threading.current_thread() is not threading.main_thread() or not invoked_as_command():
        return
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        signal.signal(signal.SIGINT, _startup_signal)
    if signal.getsignal(signal.SIGTERM) in (signal.SIG_DFL, None):
        signal.signal(signal.SIGTERM, _startup_signal)


# Run on import: the package imports this module first thing, and the command line imports
# the package before anything else.
quiet_startup()
