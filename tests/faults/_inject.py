"""Run the ``hybridmech`` CLI with a signal delivered to itself at an exact point of ``gen``.

    python _inject.py POINT SIGNAL -- gen --dof 6 ...

SIGNAL is KILL or INT (INT raises KeyboardInterrupt at the next bytecode, as Ctrl-C does).
POINT (use --workers 1, so every step runs in this process):

    none                  no fault (the reference run)
    after-create          OUT.partial laid out, no journal yet
    empty-journal         the journal created but its header not written
    before-journal:N      chunk N's data written, its journal line not (N = 1, 2, …)
    cut-journal:N         half of chunk N's journal line written
    finalize:KEY          the final write, just before /KEY (episodes/start, stats/q/mean,
                          checksums/data, checksums/meta, complete, …)
    compaction:N          the final write of a run with diverged episodes: the N-th episode
                          copied into OUT.compact.partial
    before-rename         OUT.partial complete, not yet renamed
    after-rename          OUT in place, journal not yet removed
"""

from __future__ import annotations

import os
import signal
import sys


def fire(sig: int):
    os.kill(os.getpid(), sig)
    if sig == signal.SIGKILL:  # pragma: no cover  (never returns)
        os._exit(99)


def install(point: str, sig: int) -> None:
    from hybridmech.data import writer
    from hybridmech.gen import journal
    from hybridmech.gen import run as generate

    kind, _, arg = point.partition(":")
    if kind == "none":
        return
    if kind == "after-create":
        original = writer.create

        def create(path, **kw):
            layout = original(path, **kw)
            fire(sig)
            return layout

        writer.create = create
    elif kind == "empty-journal":

        def opener(path, mode="r", *a, **kw):
            handle = open(path, mode, *a, **kw)  # noqa: SIM115  (returned, as open() does)
            if str(path).endswith(".journal") and mode == "w":
                fire(sig)
            return handle

        journal.open = opener  # shadows the builtin in gen/journal.py only
    elif kind in ("before-journal", "cut-journal"):
        original, calls = journal.append, [0]

        def append(path, entry):
            calls[0] += 1
            if calls[0] == int(arg):
                if kind == "cut-journal":
                    import json

                    line = json.dumps(entry) + "\n"
                    with open(path, "a") as f:
                        f.write(line[: len(line) // 2])
                fire(sig)
            return original(path, entry)

        journal.append = append
    elif kind in ("finalize", "compaction"):
        array, episode, in_final = writer.RawWriter.array, writer.RawWriter.episode, [False, 0]
        finalize = writer.finalize

        def wrapped_finalize(*a, **kw):
            in_final[0] = True
            return finalize(*a, **kw)

        def array_(self, key, value):
            if kind == "finalize" and key == arg:
                fire(sig)
            return array(self, key, value)

        def episode_(self, slot, channels):
            if kind == "compaction" and in_final[0]:
                in_final[1] += 1
                if in_final[1] == int(arg):
                    fire(sig)
            return episode(self, slot, channels)

        writer.finalize = wrapped_finalize
        writer.RawWriter.array = array_
        writer.RawWriter.episode = episode_
    elif kind in ("before-rename", "after-rename"):
        replace = os.replace

        def replace_(src, dst):
            if kind == "before-rename":
                fire(sig)
            replace(src, dst)
            if kind == "after-rename":
                fire(sig)

        generate.os = type(os)("os_with_fault")
        generate.os.__dict__.update(os.__dict__)
        generate.os.replace = replace_
    else:
        raise SystemExit(f"unknown injection point {point!r}")


if __name__ == "__main__":
    point, name, dashes, *args = sys.argv[1:]
    assert dashes == "--", sys.argv
    install(point, {"KILL": signal.SIGKILL, "INT": signal.SIGINT}[name])
    sys.argv = ["hybridmech", *args]
    from hybridmech.cli import main

    main()
