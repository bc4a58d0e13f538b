"""Shared fixtures: the two shipped machines, loaded once, and their parsed TOML."""

from __future__ import annotations

import copy
import tomllib
from typing import Any

import numpy as np
import pytest

from allocator.model import Machine, builtin_models, load_model


def parsed_model(name: str) -> dict[str, Any]:
    """The shipped model file ``name`` parsed by tomllib alone (no allocator code)."""
    with open(builtin_models()[name], "rb") as fh:
        return tomllib.load(fh)


@pytest.fixture(scope="session")
def shoe_last() -> Machine:
    return load_model("shoe_last")


@pytest.fixture(scope="session")
def vmc() -> Machine:
    return load_model("vmc_3axis")


@pytest.fixture(scope="session")
def _shoe_last_parsed() -> dict[str, Any]:
    return parsed_model("shoe_last")


@pytest.fixture
def shoe_last_dict(_shoe_last_parsed: dict[str, Any]) -> dict[str, Any]:
    """A fresh deep copy of the parsed shoe_last.toml, free to edit in a test."""
    return copy.deepcopy(_shoe_last_parsed)


def random_poses(machine: Machine, rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` poses drawn uniformly inside the variable ranges, internal units (mm, rad)."""
    bounds = machine.bounds_internal()
    return rng.uniform(bounds[:, 0], bounds[:, 1], size=(n, len(bounds)))


@pytest.fixture(scope="session")
def dask_client():
    """A 2-worker LocalCluster (processes, one thread each) shared by the cluster tests."""
    pytest.importorskip("distributed")
    import logging

    from distributed import Client, LocalCluster

    # ":0": the scheduler's HTTP server takes any free port, not a fixed 8787 another run may hold.
    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0",
                           silence_logs=logging.ERROR)
    client = Client(cluster)
    yield client
    client.close()
    cluster.close()
