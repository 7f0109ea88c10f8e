"""One writer per output for ``gen``: the lock of ``hybridmech.core.lock`` (an exclusive
``flock`` on ``OUT.lock`` for the whole run), taken as command "gen".

Two runs on the same ``--out`` would otherwise lay out, journal and rename the same partial
file at once; every other command that writes an output holds the same lock.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

from hybridmech.core.lock import exclusive as _exclusive
from hybridmech.core.lock import lock_path

__all__ = ["exclusive", "lock_path"]


@contextlib.contextmanager
def exclusive(out: Path, command: str = "gen"):
    """Hold the lock of ``out`` for the block; UserError naming the other process if a run
    holds it already."""
    with _exclusive(out, command):
        yield
