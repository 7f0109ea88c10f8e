"""One writer per output: an exclusive ``flock`` on ``OUT.lock`` while a command writes ``OUT``.

Every command that writes an output holds it for the whole of its work (``gen``, ``train``,
``eval``, ``pack``, ``export``, ``render``, ``report``), taken before it removes or creates
anything, so a second command on the same output is refused in one line and touches nothing of
the first's, its temporary files included. ``OUT`` is a file or a folder; the lock is its
sibling, so a command that replaces ``OUT`` whole (a rename into place) keeps it.

The lock file holds the PID and the command of its holder, so the second command can say whom
it waits for; the holder removes it when it is done. A killed holder leaves the file behind, but
not the lock: the kernel drops a ``flock`` with its process, and the next command takes it over.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from pathlib import Path

from hybridmech.core.errors import UserError

GEN_ADVICE = "wait for it to finish (rerun then resumes or finds it done), or stop it"


def refusal(out: Path, holder: str, pid: str, command: str, elsewhere: str = "another `out`") -> str:
    """What the second writer is told: the output, the command and PID that hold it, what to do."""
    if holder == command == "gen":  # the same run, most likely: rerunning it resumes it
        return f"{out} is being written by another hybridmech gen ({pid}); {GEN_ADVICE}"
    return f"{out} is being written by another hybridmech {holder} ({pid}); this {command} did not start: wait for that {holder} to finish (or stop it) and rerun, or choose {elsewhere}"


def lock_path(out: Path) -> Path:
    out = Path(out)
    return out.with_name(out.name + ".lock")


@contextlib.contextmanager
def exclusive(out: Path, command: str = "gen", *, make_parents: bool = False, elsewhere: str = "another `out`"):
    """Hold the lock of ``out`` for the block, as command ``command``; UserError naming the other
    command and its process if one holds it already (and suggesting ``elsewhere`` to write to).
    ``make_parents`` creates ``out``'s missing folders first (and removes those of them still
    empty afterwards)."""
    out = Path(out)
    path = lock_path(out)
    made = _make_parents(path.parent) if make_parents else []
    try:
        with _held(out, path, command, elsewhere):
            yield
    finally:
        for folder in reversed(made):
            with contextlib.suppress(OSError):
                folder.rmdir()  # only an empty one: what the command wrote there stays


@contextlib.contextmanager
def _held(out: Path, path: Path, command: str, elsewhere: str):
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            pid, holder = _holder(fd, command)
            os.close(fd)
            raise UserError(refusal(out, holder, pid, command, elsewhere)) from None
        except BaseException:
            os.close(fd)
            raise
        # the holder before us removes the file as it lets go: a lock on a removed file guards nothing
        if _same_file(fd, path):
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {command}\n".encode(), 0)
        yield
    finally:
        with contextlib.suppress(OSError):
            path.unlink()  # while still held: a command that opened it meanwhile sees it gone and retries
        os.close(fd)


def _make_parents(folder: Path) -> list[Path]:
    """Create ``folder`` and its missing parents; the ones created, outermost first."""
    missing = []
    while not folder.exists() and folder != folder.parent:
        missing.append(folder)
        folder = folder.parent
    missing.reverse()
    made = []
    for f in missing:
        try:
            f.mkdir()
        except FileExistsError:
            continue  # made meanwhile (by another command), or a file there: the open says which
        made.append(f)
    return made


def _holder(fd: int, command: str) -> tuple[str, str]:
    """("PID n", its command) of the process holding the lock; it writes them right after taking
    the lock, so a command that meets it that early waits a moment for them. A lock file of an
    older version holds the PID alone: its holder is taken to run ``command``."""
    text = ""
    for _ in range(50):
        try:
            text = os.pread(fd, 256, 0).decode(errors="replace").strip()
        except OSError:
            break
        pid, _, name = text.partition(" ")
        if pid.isdigit():
            return f"PID {pid}", name.strip() or command
        time.sleep(0.01)
    return "PID unknown", command


def _same_file(fd: int, path: Path) -> bool:
    try:
        return os.stat(path).st_ino == os.fstat(fd).st_ino
    except FileNotFoundError:
        return False
