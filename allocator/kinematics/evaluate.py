"""Batch evaluation of CasADi Functions on numpy arrays.

Items are rows: every input is either one vector (shared by all items) or an array with
one row per item; outputs come back with one row per item (matrix outputs flattened
column-major). The compiled path (:class:`allocator.compiled.BatchFunction`) generates
C once per Function; without a working C compiler it falls back to CasADi's VM itself,
with one warning.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from allocator.compiled import BatchFunction

# id(fun) → (fun, compiled). Holding ``fun`` keeps its id from being reused by a later
# Function while the entry exists.
_CACHE: dict[int, tuple[ca.Function, BatchFunction]] = {}


def compiled(fun: ca.Function) -> BatchFunction:
    """The (cached) compiled batch evaluator of ``fun``."""
    entry = _CACHE.get(id(fun))
    if entry is None or entry[0] is not fun:
        entry = (fun, BatchFunction(fun))
        _CACHE[id(fun)] = entry
    return entry[1]


def evaluate_batch(fun: ca.Function, *inputs: np.ndarray) -> tuple[np.ndarray, ...]:
    """Evaluate ``fun`` on a batch (items as rows); see the module docstring."""
    arrays = [np.asarray(x, dtype=float) for x in inputs]
    return tuple(np.asarray(o) for o in compiled(fun)(*arrays))
