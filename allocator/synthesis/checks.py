"""Argument checks shared by the sampling routines (one wording for every one of them)."""

from __future__ import annotations

import numpy as np

from allocator.errors import AllocatorError


def check_seed(seed: object) -> int:
    """A non-negative integer seed, or one line saying what was found."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise AllocatorError(f"seed: found {seed!r}; allowed: a non-negative integer")
    return int(seed)


def check_samples(samples: object) -> int:
    """A positive integer sample count, or one line saying what was found."""
    if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
        raise AllocatorError(f"samples: found {samples!r}; allowed: a positive integer")
    return int(samples)
