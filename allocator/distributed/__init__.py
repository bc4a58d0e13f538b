"""Runs beyond one process: Monte Carlo chunks, Pareto targets and sweeps as Dask tasks.

* :mod:`allocator.distributed.cluster` — connect to ``"local"`` (an embedded
  ``dask.distributed`` LocalCluster) or ``"tcp://HOST:PORT"``; :func:`run_tasks` maps
  tasks with progress through ``as_completed``, in-process when there is no scheduler.
* :mod:`allocator.distributed.tasks` — the task functions. Workers receive the model
  file's text, never compiled objects, and rebuild the machine and its kernel (the
  compiled library comes from the on-disk cache).
* :mod:`allocator.distributed.sweep` — least cost over a grid of targets, radii and cost
  assumptions, one allocation per task.

Dask is an optional extra (``pip install "allocator[dask]"``); without it every command
runs in-process and says so once.
"""

from allocator.distributed.cluster import connect, dask_available, run_tasks
from allocator.distributed.tasks import MachineSpec, certify_stations, pareto_front, simulate_mc

__all__ = ["MachineSpec", "certify_stations", "connect", "dask_available", "pareto_front", "run_tasks", "simulate_mc"]
