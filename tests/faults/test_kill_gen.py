"""Issue 7.1: SIGKILL and SIGINT of ``gen`` at many points, the final write included.

After every kill: the output is either absent (a ``*.partial`` that every reader refuses as
incomplete) or a finished file; the same command then completes it, skips the chunks the journal
had recorded (nothing written before the fault is lost), leaves nothing behind, and the file
equals an uninterrupted run's in every dataset and attribute.

Two families: exact points, reached by ``_inject.py`` inside the process (every step of the
write, including each step of the final one), and seeded random moments of the real CLI with
--workers 2 (process pool), where the signal comes from outside: SIGKILL of the main process
alone (what the OOM killer does), SIGKILL of the whole group, and SIGINT of the group (Ctrl-C).
"""

from __future__ import annotations

import os
import random
import re
import shutil
import signal
import time
from contextlib import chdir

import pytest

from tests.helpers.faults import (
    assert_clean_failure,
    assert_same_file,
    cli,
    gen_args,
    journal_entries,
    reap_group,
    run,
    start,
    write_scenario,
)

POINTS = [
    "after-create",
    "empty-journal",
    "before-journal:1",
    "before-journal:4",
    "cut-journal:3",
    "finalize:episodes/start",
    "finalize:stats/q/mean",
    "finalize:splits/train",
    "finalize:checksums/data",
    "finalize:checksums/meta",
    "finalize:complete",
    "before-rename",
    "after-rename",
]
FAST = {"after-create", "before-journal:4", "finalize:stats/q/mean", "finalize:complete", "after-rename"}


def check_after_kill(folder, proc, sig):
    """The state a kill leaves: readable or clearly refused, never a half file under OUT."""
    out, partial = folder / "data.h5", folder / "data.h5.partial"
    if sig == "INT":
        assert proc.returncode == 130, proc.stderr
        assert_clean_failure(proc, "interrupted", "rerun")
    else:
        assert proc.returncode == -signal.SIGKILL, proc.stderr
    if out.exists():
        return "finished"
    assert_clean_failure(cli("info", out), "no such dataset")
    if partial.exists():
        assert_clean_failure(cli("info", partial), "data.h5.partial", "incomplete")
        # renamed by hand, it is still refused unless its /complete byte was set
        copy = folder / "renamed.h5"
        shutil.copyfile(partial, copy)
        proc = cli("info", copy)
        if proc.returncode != 0:
            assert_clean_failure(proc, "renamed.h5", "incomplete")
        copy.unlink()
    return "partial"


def rerun_and_compare(folder, reference, skipped: int, workers: int = 1):
    if workers == 1:  # in this process: same command line, no interpreter start
        with chdir(folder):
            proc = cli(*gen_args())
    else:
        proc = run(gen_args(workers=workers), folder)
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    match = re.search(r"resumed (\d+) chunks", proc.stdout)
    if "already complete" not in proc.stdout:
        assert (int(match.group(1)) if match else 0) == skipped, f"{skipped} chunks were journaled before the kill: {proc.stdout}"
    assert sorted(p.name for p in folder.iterdir()) == ["data.h5", "s.toml"], "the rerun leaves nothing behind"
    assert_same_file(folder / "data.h5", reference)


# SIGKILL at every point; SIGINT (KeyboardInterrupt, so `finally` blocks run) where that differs
INTERRUPTS = {"after-create", "empty-journal", "before-journal:4", "finalize:stats/q/mean", "finalize:complete", "after-rename"}
CASES = [(p, "KILL") for p in POINTS] + [(p, "INT") for p in POINTS if p in INTERRUPTS]


@pytest.mark.parametrize("point,sig", [pytest.param(p, s, marks=[] if p in FAST and s == "KILL" else [pytest.mark.slow]) for p, s in CASES])
def test_kill_at_an_exact_point_then_resume(tmp_path, reference_kill, point, sig):
    write_scenario(tmp_path, "kill")
    proc = run(gen_args(), tmp_path, inject=(point, sig))
    state = check_after_kill(tmp_path, proc, sig)
    assert state == ("finished" if point == "after-rename" else "partial"), point
    skipped = journal_entries(tmp_path / "data.h5.partial.journal")
    if point.startswith(("before-journal", "cut-journal")):
        assert skipped == int(point.partition(":")[2]) - 1
    rerun_and_compare(tmp_path, reference_kill, skipped)


@pytest.mark.parametrize("seed", range(6))
def test_kill_the_real_cli_at_seeded_random_moments(tmp_path, reference_kill, seed):
    """--workers 2 (a process pool), killed from outside at a moment drawn from ``seed``: after
    n journaled chunks plus a random delay, or a random time after start. SIGKILL of the main
    process alone must not leave its workers running."""
    rng = random.Random(seed)
    how = ["KILL-main", "KILL-group", "INT-group"][seed % 3]
    write_scenario(tmp_path, "kill")
    journal = tmp_path / "data.h5.partial.journal"
    proc = start(gen_args(workers=2), tmp_path)
    try:
        def journaled(lines: int) -> float:  # seconds until the journal holds ``lines`` lines
            t0, deadline = time.time(), time.time() + 60
            while time.time() < deadline and proc.poll() is None and (not journal.exists() or len(journal.read_text().splitlines()) < lines):
                time.sleep(0.002)
            return time.time() - t0

        if rng.random() < 0.7:
            lines = rng.randint(1, 7)  # 1: the header only … 7: six of the eight chunks
            delay = rng.uniform(0, 0.05)
            moment = f"{lines - 1} chunks journaled + {delay * 1e3:.0f} ms"
            journaled(lines)
            time.sleep(delay)
        else:  # a moment of the first chunk, once the run has begun: the whole run is still ahead
            delay = rng.uniform(0, 0.15)  # the eight chunks and the final write take ~0.3 s here
            moment = f"{delay:.2f} s after the journal's header"
            journaled(1)
            time.sleep(delay)
        landed = proc.poll() is None
        if landed:
            sig = signal.SIGINT if how.startswith("INT") else signal.SIGKILL
            if how.endswith("group"):
                os.killpg(proc.pid, sig)
            else:
                os.kill(proc.pid, sig)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stderr = proc.stderr.read()
    proc.stdout.close()
    proc.stderr.close()
    assert reap_group(proc.pid) == [], "worker processes outlived the killed gen"
    print(f"{how} at {moment}: exit {proc.returncode}, {journal_entries(journal)} chunks journaled, out exists: {(tmp_path / 'data.h5').exists()}")
    assert landed and proc.returncode != 0, f"the run ended before the signal ({moment}): no kill was tested"
    assert "Traceback" not in stderr, stderr
    if how.startswith("INT"):
        assert proc.returncode == 130, stderr
        assert [line for line in stderr.splitlines() if line.strip()] == ["hybridmech: error: interrupted; rerun the same command to resume"], stderr
    out, partial = tmp_path / "data.h5", tmp_path / "data.h5.partial"
    if not out.exists() and partial.exists():
        assert_clean_failure(cli("info", partial), "incomplete")
    rerun_and_compare(tmp_path, reference_kill, journal_entries(journal), workers=2)


@pytest.mark.slow
def test_kill_during_compaction_of_a_run_with_diverged_episodes(tmp_path):
    """When episodes diverge, the final write copies the good ones into OUT.compact.partial;
    a kill in the middle of that copy resumes to the same file as an uninterrupted run."""
    extra = "[controller]\nbandwidth_hz = 20.0\ndamping_ratio = 0.0\n[fieldbus]\nlatency_cycles = 3\n"  # 3 of 8 survive
    ref = tmp_path / "ref"
    ref.mkdir()
    write_scenario(ref, "kill", extra)
    proc = run(gen_args(), ref)
    assert proc.returncode == 0, proc.stderr
    match = re.search(r"(\d+) written, (\d+) diverged", proc.stdout)
    assert match and int(match.group(1)) >= 2 and int(match.group(2)) >= 1, proc.stdout
    for sig in ("KILL", "INT"):
        folder = tmp_path / sig
        folder.mkdir()
        write_scenario(folder, "kill", extra)
        proc = run(gen_args(), folder, inject=("compaction:2", sig))
        assert check_after_kill(folder, proc, sig) == "partial"
        assert not (folder / "data.h5.compact.partial").exists() or sig == "KILL"
        rerun_and_compare(folder, ref / "data.h5", journal_entries(folder / "data.h5.partial.journal"))
