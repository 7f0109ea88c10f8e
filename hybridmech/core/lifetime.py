"""Worker processes that leave with their parent.

A pool worker blocks on a queue nobody closes when its parent is SIGKILLed, and a torchrun rank
trains on when its agent is: both would outlive the run, keep the cores and, for training, keep
writing checkpoints into the run folder. ``exit_with_parent`` watches the parent from a daemon
thread and ends the process within half a second of the parent's death.
"""

from __future__ import annotations

import os
import threading
import time


def exit_with_parent(parent: int | None = None) -> None:
    parent = os.getppid() if parent is None else parent

    def watch():
        while alive(parent):
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="parent-watch", daemon=True).start()


def alive(pid: int) -> bool:
    if os.path.isdir("/proc/self"):  # Linux: a zombie (killed, not yet reaped) is dead too
        try:
            with open(f"/proc/{pid}/stat") as f:
                return f.read().rpartition(")")[2].split()[0] != "Z"
        except FileNotFoundError:
            return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True
