"""Scratch arrays reused across chunks of a worker.

Fresh memory costs a page fault per 4 KiB on first touch, which on a VM costs more than the
simulation step whose data it holds; a worker's chunks therefore write into the same pages.
"""

from __future__ import annotations

import numpy as np

_POOL: dict[str, np.ndarray] = {}


def scratch(name: str, shape: tuple[int, ...]) -> np.ndarray:
    """An uninitialized (shape) float64 array, the same memory for the same ``name`` each time
    (grown when a larger one is asked for): its earlier contents are the caller's to overwrite."""
    size = int(np.prod(shape))
    pooled = _POOL.get(name)
    if pooled is None or pooled.size < size:
        pooled = _POOL[name] = np.empty(size)
    return pooled[:size].reshape(shape)
