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


def _on_term(signum: int, frame: object) -> None:
    raise Terminated


@contextlib.contextmanager
def handled() -> Iterator[None]:
    """Within the block SIGTERM raises :class:`Terminated` and SIGINT raises KeyboardInterrupt.

    The previous handlers come back afterwards (the CLI also runs in-process, in tests).
    Outside the main thread signals cannot be handled, and the block changes nothing.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old_term = signal.signal(signal.SIGTERM, _on_term)
    # A run started with SIGINT ignored (nohup, a background job) keeps ignoring it.
    old_int = signal.getsignal(signal.SIGINT)
    if old_int is not signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        yield
    finally:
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
