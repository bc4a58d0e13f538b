"""Progress lines on stderr for the steps that take more than about a second.

stdout stays the result (text or JSON); progress goes to stderr, and only when someone is
watching: on when stderr is a terminal, off when it is not (pipes, CI logs) unless
``--progress`` is given, and off with ``--quiet``. Each line is stamped with the time since
the command started.
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Callable, TextIO

from allocator.cli import interrupts


class Progress:
    """Writes ``[  3.2 s] what`` lines to a stream, or nothing when disabled.

    Parameters
    ----------
    enabled
        Whether to write at all.
    stream
        Where to write (default: ``sys.stderr`` at the time of each write).
    every_s
        Least time between two lines of one search (its callback is called far more often).
    """

    def __init__(self, enabled: bool, stream: TextIO | None = None, every_s: float = 1.0) -> None:
        self.enabled = enabled
        self.stream = stream
        self.every_s = every_s
        self.t0 = time.perf_counter()

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "Progress":
        """On for a terminal, off for a pipe; ``--progress`` forces it on, ``--quiet`` off."""
        if getattr(args, "quiet", False):
            return cls(False)
        if getattr(args, "progress", False):
            return cls(True)
        isatty = getattr(sys.stderr, "isatty", None)
        return cls(bool(isatty and isatty()))

    def __call__(self, message: str) -> None:
        """One progress line (the start of a step)."""
        interrupts.check()
        if not self.enabled:
            return
        out = self.stream or sys.stderr
        out.write(f"[{time.perf_counter() - self.t0:6.1f} s] {message}\n")
        out.flush()

    def search(self, what: str) -> Callable[[dict], None] | None:
        """A ``progress=`` callback for the exact searches (allocation rounds, Pareto targets).

        It reports at most once per ``every_s`` seconds, and the first time after a search
        has run for a second: quick searches stay silent. ``None`` when disabled, so the
        searches skip the bookkeeping.
        """
        if not self.enabled:
            return None
        last = {"t": -1.0, "key": None}

        def report(state: dict) -> None:
            t = float(state.get("elapsed_s", 0.0))
            key = (state.get("target"), state.get("pose_round"))
            new_step = key != last["key"]
            if t < 1.0 or (not new_step and t - last["t"] < self.every_s):
                return
            last["t"], last["key"] = t, key
            lb, ub = state.get("lower_bound"), state.get("upper_bound")
            where = "".join(f", {k} {state[k]:g}" for k in ("target", "pose_round") if k in state)
            bound = ""
            if lb is not None and ub is not None:
                gap = (ub - lb) / abs(ub) if ub else 0.0
                bound = f", best {ub:.6g}, lower bound {lb:.6g} (gap {100 * gap:.2f} %)"
            cuts = state.get("cuts")
            ncuts = sum(cuts.values()) if isinstance(cuts, dict) else cuts
            self(f"{what}{where}: {t:.1f} s, {state.get('master_solves', 0)} master solves, {ncuts or 0} cuts{bound}")

        return report
