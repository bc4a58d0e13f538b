"""Connecting to a Dask scheduler and running tasks with progress on stderr."""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import re
import sys
import time
from typing import Any, Callable, Iterator, Sequence

from allocator.errors import AllocatorError

__all__ = ["LOCAL_WORKERS", "connect", "dask_available", "run_tasks"]

LOCAL_WORKERS = 2
"""Workers of the embedded LocalCluster (one thread each, separate processes)."""

_TCP = re.compile(r"tcp://[^\s:/]+:\d{1,5}")
_said_in_process = False


def dask_available() -> bool:
    """True when ``dask.distributed`` can be imported."""
    return importlib.util.find_spec("dask") is not None and importlib.util.find_spec("distributed") is not None


def _say_in_process(reason: str) -> None:
    # Once per process: a sweep of many commands should not repeat it.
    global _said_in_process
    if not _said_in_process:
        sys.stderr.write(f"allocator: {reason}; running in-process\n")
        sys.stderr.flush()
        _said_in_process = True


def check_scheduler(scheduler: str | None) -> str | None:
    """``None``, ``"local"`` or ``"tcp://HOST:PORT"``; anything else is refused in one line."""
    if scheduler is None or scheduler == "local" or _TCP.fullmatch(str(scheduler)):
        return scheduler
    raise AllocatorError(f"--scheduler: found {scheduler!r}; allowed: 'local' (an embedded 2-worker cluster) "
                         "or tcp://HOST:PORT of a running dask scheduler")


@contextlib.contextmanager
def connect(scheduler: str | None, *, n_workers: int = LOCAL_WORKERS) -> Iterator[Any]:
    """A ``distributed.Client`` for ``scheduler``, or None (run in-process).

    Parameters
    ----------
    scheduler
        ``None`` (in-process), ``"local"`` (an embedded LocalCluster of ``n_workers``
        processes with one thread each, closed on exit) or ``"tcp://HOST:PORT"``.
    n_workers
        Workers of the local cluster.

    Yields
    ------
    distributed.Client or None
        None without a scheduler, or when Dask is not installed (said once on stderr).
    """
    scheduler = check_scheduler(scheduler)
    if scheduler is None:
        yield None
        return
    if not dask_available():
        _say_in_process('dask.distributed is not installed (pip install "allocator[dask]")')
        yield None
        return
    from distributed import Client, LocalCluster

    if scheduler == "local":
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True,
                               dashboard_address=":0", worker_dashboard_address=None,
                               # A task's error comes back as the client's exception, one line
                               # from the command; the worker's own log of it would be a traceback.
                               silence_logs=logging.CRITICAL)
        try:
            with Client(cluster) as client:
                yield client
        finally:
            cluster.close()
        return
    try:
        client = Client(scheduler, timeout="10s")
    except OSError as exc:
        raise AllocatorError(f"--scheduler: cannot reach {scheduler} ({exc}); allowed: the address of a running "
                             "dask scheduler") from None
    with client:
        yield client


def run_tasks(
    client: Any,
    fn: Callable[..., Any],
    calls: Sequence[tuple],
    *,
    label: str = "tasks",
    progress: bool = True,
    on_result: Callable[[int, int], None] | None = None,
) -> list[Any]:
    """``[fn(*args) for args in calls]``, on the cluster when ``client`` is given.

    Tasks are pure (the same arguments give the same result), so a task whose worker
    dies is simply run again elsewhere by the scheduler. Results come back in the order
    of ``calls``; progress is one stderr line per finished task (via ``as_completed``).

    Parameters
    ----------
    client
        A ``distributed.Client`` or None (in-process, in order).
    fn, calls
        The task function and its argument tuples (picklable).
    label
        Name shown in the progress lines.
    progress
        Write progress lines on stderr.
    on_result
        Called with (tasks done, tasks in all) after every finished task.
    """
    total = len(calls)
    start = time.perf_counter()
    out: list[Any] = [None] * total

    def report(done: int) -> None:
        if progress:
            sys.stderr.write(f"  {label}: {done}/{total} done, {time.perf_counter() - start:.1f} s\n")
            sys.stderr.flush()
        if on_result is not None:
            on_result(done, total)

    if client is None:
        for i, args in enumerate(calls):
            out[i] = fn(*args)
            report(i + 1)
        return out
    from distributed import as_completed

    # pure=True keys a task by its arguments: a retry or a repeated call is the same task.
    futures = [client.submit(fn, *args, pure=True) for args in calls]
    index: dict[Any, list[int]] = {}
    for i, f in enumerate(futures):
        index.setdefault(f.key, []).append(i)
    unique = [futures[ids[0]] for ids in index.values()]
    done = 0
    for future in as_completed(unique):
        value = future.result()
        for i in index[future.key]:
            out[i] = value
        done += len(index[future.key])
        report(done)
    return out
