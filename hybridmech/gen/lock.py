"""One writer per output: an exclusive ``flock`` on ``OUT.lock`` for the whole of a ``gen`` run.

Two runs on the same ``--out`` would otherwise lay out, journal and rename the same partial
file at once. The lock file holds the PID of its holder, so the second run can say whom it
waits for; the holder removes it when it is done. A killed holder leaves the file behind, but
not the lock: the kernel drops a ``flock`` with its process, and the next run takes it over.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from pathlib import Path

from hybridmech.core.errors import UserError


def lock_path(out: Path) -> Path:
    return out.with_name(out.name + ".lock")


@contextlib.contextmanager
def exclusive(out: Path):
    """Hold the lock of ``out`` for the block; UserError naming the other process if a run
    holds it already."""
    path = lock_path(out)
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(fd)
            os.close(fd)
            raise UserError(
                f"{out} is being written by another hybridmech gen ({holder}); wait for it to finish (rerun then resumes or finds it done), or stop it"
            ) from None
        except BaseException:
            os.close(fd)
            raise
        # the holder before us removes the file as it lets go: a lock on a removed file guards nothing
        if _same_file(fd, path):
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        with contextlib.suppress(OSError):
            path.unlink()  # while still held: a run that opened it meanwhile sees it gone and retries
        os.close(fd)


def _holder(fd: int) -> str:
    """The "PID n" of the run holding the lock; it writes its PID right after taking the lock, so
    a run that meets it that early waits a moment for it."""
    text = ""
    for _ in range(50):
        try:
            text = os.pread(fd, 64, 0).decode(errors="replace").strip()
        except OSError:
            break
        if text.isdigit():
            return f"PID {text}"
        time.sleep(0.01)
    return "PID unknown"


def _same_file(fd: int, path: Path) -> bool:
    try:
        return os.stat(path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False
