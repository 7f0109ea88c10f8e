"""What a run needs of the disk and of memory, checked before anything is simulated."""

from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path

from hybridmech.core.errors import UserError
from hybridmech.core.resources import available_memory
from hybridmech.gen.plan import chunk_size
from hybridmech.sim.channels import frame_bytes
from hybridmech.sim.chunk import chunk_memory
from hybridmech.sim.mechanism import Mechanism
from hybridmech.sim.scenario import Scenario


def no_space(exc: OSError) -> bool:
    """ENOSPC or EDQUOT, from os or from the HDF5 library (which puts errno in the message)."""
    text = str(exc)
    return exc.errno in (errno.ENOSPC, errno.EDQUOT) or "No space left" in text or "errno = 28," in text or "Disk quota exceeded" in text


def check_size(out: Path, scenario: Scenario, mech: Mechanism, workers: int | None, *, fresh: bool) -> None:
    """Refuse, before anything is simulated or written, a run whose data cannot fit on the disk
    (fresh runs) or whose chunk cannot fit in memory (an extra zero typed into a scenario
    should be a message, not a swapping machine or a run that dies hours later)."""
    frame = frame_bytes(mech)
    K = scenario.cycles
    if fresh:
        need, free = scenario.episodes * K * frame, shutil.disk_usage(out.parent).free
        if need > free:
            raise UserError(
                f"{out}: needs about {need / 1e6:,.1f} MB on disk, {free / 1e6:,.1f} MB are free in {out.parent.resolve()}; free space, or choose another `out`, fewer `episodes` or a shorter `duration_s`"
            )
    available = available_memory()
    episodes = min(chunk_size(scenario, mech), scenario.episodes)
    per_chunk = chunk_memory(episodes, K, mech)
    parallel = max(1, min(workers or os.cpu_count() or 1, -(-scenario.episodes // episodes)))
    if available and per_chunk * parallel > available:
        raise UserError(
            f"a chunk of {episodes} episodes × {scenario.duration_s:g} s needs about {per_chunk / 1e9:.1f} GB of memory "
            f"per worker ({parallel} workers), {available / 1e9:.1f} GB are available; use a shorter `duration_s` or fewer `workers`"
        )


def writable_bytes(path: Path) -> int:
    """Bytes a created (sparse) file still needs on disk to be written in full."""
    st = path.stat()
    return max(0, st.st_size - getattr(st, "st_blocks", 0) * 512)
