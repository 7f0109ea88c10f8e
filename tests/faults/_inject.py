"""Run the ``hybridmech`` CLI with a signal delivered to itself at an exact point of ``gen``.

    python _inject.py POINT SIGNAL -- gen --dof 6 ...

SIGNAL is KILL, INT or TERM (INT raises KeyboardInterrupt at the next bytecode, as Ctrl-C does;
TERM what ``kill PID`` sends). POINT (use --workers 1, so every step runs in this process):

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

and of the other writing commands (tests/faults/test_interrupts.py):

    pack-channel:N        pack: /data channel N copied into the temporary file (N = 1, 2, …)
    pack-swallowed:N      the same, the signal landing inside a __del__ (where Python prints
                          "Exception ignored" and drops the KeyboardInterrupt): as a signal
                          that arrives while h5py releases an object does
    export-episode:N      export (both formats): episode N read (N = 1, 2, …)
    minari-created        export --to minari: Minari's dataset written, hybridmech's metadata not yet
    render-frame:N        render: frame N drawn (N = 1, 2, …)
    report-table:N        report: the N-th table file read
    eval-plots            eval: metrics.json written, the plots not yet

and two that send nothing but hold the command at a point until the file PATH exists (the
signal is unused; the command makes PATH.ready when it gets there): the test then acts on a
command that is known to be mid-write:

    pack-wait:PATH        pack: the first /data channel copied into the temporary file
    train-wait:PATH       train: the run folder set up, the first epoch about to start
"""

from __future__ import annotations

import os
import signal
import sys


def fire(sig: int):
    os.kill(os.getpid(), sig)
    if sig == signal.SIGKILL:  # pragma: no cover  (never returns)
        os._exit(99)


class _FireOnDelete:
    """Delivers the signal from inside ``__del__``: the handler runs there, its exception is
    "ignored" by Python (sys.unraisablehook), as one raised in h5py's weakref callbacks is."""

    def __init__(self, sig: int):
        self.sig = sig

    def __del__(self):
        os.kill(os.getpid(), self.sig)
        for _ in range(10000):  # the handler runs at one of these bytecodes, still inside __del__
            pass


def _nth(calls: list[int], n: int) -> bool:
    calls[0] += 1
    return calls[0] == n


def wait_for(path: str, timeout_s: float = 120.0) -> None:
    """Say it is there (PATH.ready), then wait for PATH."""
    import time

    open(f"{path}.ready", "w").close()
    deadline = time.monotonic() + timeout_s
    while not os.path.exists(path) and time.monotonic() < deadline:
        time.sleep(0.02)


def _after_call(owner, name: str, n: int, then) -> None:
    """Wrap ``owner.name`` so that ``then(args)`` runs right after its ``n``-th call returns."""
    original, calls = getattr(owner, name), [0]

    def wrapped(*a, **kw):
        out = original(*a, **kw)
        if _nth(calls, n):
            then(a)
        return out

    setattr(owner, name, wrapped)


def install_other(kind: str, arg: str, sig: int) -> bool:
    """The points of the commands other than gen; False for a point that is not one of them."""

    def signal(_args):
        fire(sig)

    def swallowed(_args):
        victim = _FireOnDelete(sig)
        del victim

    def flush_and_wait(args):
        args[2].file.flush()  # the temporary file as far as it is written, on disk
        wait_for(arg)

    if kind == "pack-wait":
        from hybridmech.data import pack

        _after_call(pack, "_copy_channel", 1, flush_and_wait)
    elif kind == "train-wait":
        from hybridmech.learn import train

        calls, epoch = [0], train.train_epoch

        def train_epoch(*a, **kw):
            if _nth(calls, 1):
                wait_for(arg)
            return epoch(*a, **kw)

        train.train_epoch = train_epoch
    elif kind in ("pack-channel", "pack-swallowed"):
        from hybridmech.data import pack

        _after_call(pack, "_copy_channel", int(arg), swallowed if kind == "pack-swallowed" else signal)
    elif kind == "export-episode":
        from hybridmech.export.episodes import Plan

        _after_call(Plan, "episode", int(arg), signal)
    elif kind == "minari-created":
        import minari

        _after_call(minari, "create_dataset_from_buffers", 1, signal)
    elif kind == "render-frame":
        from hybridmech.view import video

        _after_call(video, "annotate", int(arg), signal)
    elif kind == "report-table":
        from hybridmech.view import report

        _after_call(report, "_table_section", int(arg), signal)
    elif kind == "eval-plots":
        from hybridmech.view import evaluation

        def plots(*a, **kw):
            fire(sig)

        evaluation.write_plots = plots
    else:
        return False
    return True


def install(point: str, sig: int) -> None:
    from hybridmech.data import writer
    from hybridmech.gen import journal
    from hybridmech.gen import run as generate

    kind, _, arg = point.partition(":")
    if kind == "none" or install_other(kind, arg, sig):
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
    install(point, {"KILL": signal.SIGKILL, "INT": signal.SIGINT, "TERM": signal.SIGTERM}[name])
    sys.argv = ["hybridmech", *args]
    from hybridmech.cli import main

    main()
