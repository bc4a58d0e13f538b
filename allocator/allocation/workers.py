"""Helper processes that expand boxes of the tangent branch and bound.

Each helper is forked from the search after its root box, so it starts with the problem
and the root's tangent rows in memory; it builds its own HiGHS LP from them (a HiGHS
model is not shared across processes) and then expands the boxes it is sent, one round
at a time, returning their children and the assignments that passed. Its LP gathers its
own cuts from then on. Forking keeps the start to ~0.1 s (a spawned process would import
the package again, ~1 s); where the platform cannot fork, ``workers`` must be 1.
"""

from __future__ import annotations

import multiprocessing
import signal
from typing import TYPE_CHECKING

import numpy as np

from allocator.errors import SolverError

if TYPE_CHECKING:
    from allocator.allocation.branching import Box, _CutLP
    from allocator.allocation.problem import AllocationProblem

__all__ = ["BoxPool", "can_fork"]

Stats = tuple[int, dict[str, int], int]


def can_fork() -> bool:
    """Whether helper processes can be forked here."""
    return "fork" in multiprocessing.get_all_start_methods()


def _serve(conn, inherited: list, problem: AllocationProblem, records: list[tuple[np.ndarray, float]],
           incumbent: np.ndarray) -> None:
    # The parent handles Ctrl-C and stops the helpers; a helper must not print a traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # The fork copied the parent's ends of this helper's pipe and of the earlier helpers'
    # pipes; closed here, so that recv() ends with EOFError when the parent dies (killed, or
    # stopped without cleaning up) instead of waiting for ever.
    for other in inherited:
        other.close()
    from allocator.allocation.branching import _CutLP, _Expander

    try:
        lp = _CutLP(problem, incumbent, tangent_rows=False)
        for row, rhs in records:
            lp._add(row, rhs, "tangent")
        expander = _Expander(problem, lp)
        while True:
            message = conn.recv()
            if message is None:
                conn.send(("stats", expander.stats()))
                return
            boxes, best_cost, deadline = message
            results = [expander.expand(box, best_cost, repair, deadline) for box, repair in boxes]
            conn.send(("results", results, expander.stats()))
    except (EOFError, KeyboardInterrupt):
        return
    except Exception as exc:  # reported to the parent, which raises it as a SolverError
        try:
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        except (OSError, EOFError):
            pass


class BoxPool:
    """``size`` helper processes, each expanding the boxes it is sent with its own LP.

    Parameters
    ----------
    problem
        The allocation problem.
    lp
        The search's LP; its current tangent rows seed each helper's.
    incumbent
        The assignment the search's LP took its hull rows from (the helpers take the same).
    size
        Number of helper processes, ≥ 1.
    """

    def __init__(self, problem: AllocationProblem, lp: _CutLP, incumbent: np.ndarray, size: int) -> None:
        if not can_fork():
            raise SolverError("tangent search: workers > 1 needs processes started by fork, which this "
                              "platform does not offer; allowed: workers = 1")
        context = multiprocessing.get_context("fork")
        self.size = int(size)
        self._conns = []
        self._procs = []
        self._stats: list[Stats] = [(0, {}, 0)] * self.size
        self._busy = [False] * self.size
        records = list(lp.records)
        for _ in range(self.size):
            parent, child = context.Pipe()
            inherited = self._conns + [parent]
            proc = context.Process(target=_serve, args=(child, inherited, problem, records, incumbent), daemon=True)
            try:
                proc.start()
            except BaseException as exc:
                parent.close()
                child.close()
                self.close()
                if isinstance(exc, AssertionError):  # multiprocessing: a daemonic process has no children
                    raise SolverError("tangent search: workers > 1 inside a daemonic process (e.g. a pool "
                                      "worker), which may not start helpers; allowed: workers = 1 there") from None
                if isinstance(exc, OSError):
                    raise SolverError(f"tangent search: could not start helper process {len(self._procs) + 1} "
                                      f"of {self.size}: {exc}; allowed: fewer workers, or workers = 1") from None
                raise
            child.close()
            self._conns.append(parent)
            self._procs.append(proc)

    def submit(self, boxes: list[tuple[Box, bool]], best_cost: float, deadline: float) -> None:
        """Send helper ``k`` the boxes ``k, k + size, …`` (box, repair flag) of ``boxes``."""
        for k, conn in enumerate(self._conns):
            part = boxes[k::self.size]
            self._busy[k] = bool(part)
            if part:
                conn.send((part, best_cost, deadline))

    def collect(self) -> list[tuple[list[Box], list[np.ndarray]]]:
        """The results of the last :meth:`submit`, in its box order."""
        parts: list[list] = [[] for _ in range(self.size)]
        for k, conn in enumerate(self._conns):
            if self._busy[k]:
                parts[k] = self._receive(k, "results")
                self._busy[k] = False
        out = []
        for i in range(max((len(p) for p in parts), default=0)):
            out.extend(p[i] for p in parts if i < len(p))
        return out

    def _receive(self, k: int, kind: str):
        try:
            message = self._conns[k].recv()
        except EOFError:
            self._procs[k].join(timeout=1.0)  # reaped, so that its exit code is known
            raise SolverError(f"tangent search: helper process {k + 1} of {self.size} ended without an "
                              f"answer (exit code {self._procs[k].exitcode}); allowed: workers = 1") from None
        if message[0] == "error":
            raise SolverError(f"tangent search: helper process {k + 1} failed: {message[1]}")
        if message[0] != kind:
            raise SolverError(f"tangent search: helper process {k + 1} answered {message[0]!r}, expected {kind!r}")
        self._stats[k] = message[-1]
        return message[1] if kind == "results" else None

    def stats(self) -> list[Stats]:
        """LP solves, cuts by kind and exact evaluations of each helper, as last reported."""
        return list(self._stats)

    def close(self) -> list[Stats]:
        """Stop the helpers and return their final :meth:`stats`.

        A helper that does not stop when asked (or a second Ctrl-C while asking) is
        terminated; none is left running.
        """
        try:
            for k, conn in enumerate(self._conns):
                try:
                    if self._busy[k]:
                        conn.recv()  # an interrupted round: drain it
                        self._busy[k] = False
                    conn.send(None)
                    self._receive(k, "stats")
                except (OSError, EOFError, SolverError):
                    pass
        finally:
            for conn in self._conns:
                conn.close()  # a helper still waiting for a round ends with EOFError
            for proc in self._procs:
                proc.join(timeout=2.0)
                if proc.is_alive():
                    proc.terminate()
                    proc.join(timeout=2.0)
        return list(self._stats)
