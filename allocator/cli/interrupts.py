"""Interrupts end a command with one line: Ctrl-C (SIGINT) and SIGTERM become exceptions
that unwind through ``finally`` blocks, so staged output folders and temporary files are
removed and the previous outputs stay as they were."""

from __future__ import annotations

import contextlib
import signal
import threading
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
