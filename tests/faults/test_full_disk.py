"""Issue 7.6: generating into a folder that runs out of space.

A small tmpfs is mounted for the test (CI runs as root; elsewhere the test is skipped, saying
why). Running out of space is a one-line error with no traceback; what was in the folder before
is intact; and once space is freed the same command resumes and finishes the file.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from hybridmech.data import open_dataset
from tests.helpers.faults import assert_clean_failure, assert_same_file, gen_args, journal_entries, reap_group, run, start, write_scenario


@pytest.fixture
def small_disk(tmp_path, request):
    """A tmpfs of ``request.param`` MiB at tmp_path/disk (unmounted afterwards)."""
    disk = tmp_path / "disk"
    disk.mkdir()
    if not shutil.which("mount"):
        pytest.skip("full-disk test: no mount command on this machine")
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={request.param}m", "tmpfs", str(disk)], capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"full-disk test: cannot mount a tmpfs here (needs root / CAP_SYS_ADMIN): {proc.stderr.strip()}")
    try:
        yield disk
    finally:
        if subprocess.run(["umount", str(disk)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.mark.parametrize("small_disk", [8], indirect=True)
def test_not_enough_space_is_refused_up_front(small_disk, small_data):
    """4.5 MB of earlier data on an 8 MiB disk, and a run that needs 4.5 MB more: refused before
    any simulation, with the sizes; the folder is exactly as it was."""
    earlier = small_disk / "earlier.h5"
    shutil.copyfile(small_data, earlier)
    write_scenario(small_disk, "small")
    before = {p.name: digest(p) for p in small_disk.iterdir()}
    proc = run(gen_args(), small_disk)
    line = assert_clean_failure(proc, "data.h5", "needs", "MB are free")
    assert "Traceback" not in proc.stdout
    assert {p.name: digest(p) for p in small_disk.iterdir()} == before, line
    with open_dataset(earlier) as ds:
        ds.check_data()


@pytest.mark.parametrize("small_disk", [24], indirect=True)
def test_running_out_of_space_mid_run_then_resuming(small_disk, small_data, reference_kill):
    """The disk fills up while gen runs (another file takes the space once gen has started):
    one line, exit 2; the earlier file is intact; the chunks finished before are kept, and after
    the space is freed the same command resumes them into the same file as an uninterrupted run."""
    earlier = small_disk / "earlier.h5"
    shutil.copyfile(small_data, earlier)
    kept = digest(earlier)
    write_scenario(small_disk, "kill")
    journal = small_disk / "data.h5.partial.journal"
    proc = start(gen_args(workers=2), small_disk)
    try:
        deadline = time.time() + 60
        while time.time() < deadline and proc.poll() is None and (not journal.exists() or len(journal.read_text().splitlines()) < 3):
            time.sleep(0.002)  # two chunks are on disk
        assert proc.poll() is None, "gen finished (or failed) before the disk could be filled"
        os.killpg(proc.pid, signal.SIGSTOP)  # hold the whole run while the disk fills up
        filler = small_disk / "filler.bin"
        free = shutil.disk_usage(small_disk).free
        # a worker's pwrite handed to the kernel just before the stop may still take blocks: the
        # filler then meets a full disk itself, which is the state it is there to make
        with contextlib.suppress(OSError), open(filler, "wb") as f:
            f.write(b"\0" * max(0, free - 64 * 1024))
        os.killpg(proc.pid, signal.SIGCONT)
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    stdout, stderr = proc.stdout.read(), proc.stderr.read()
    proc.stdout.close()
    proc.stderr.close()
    assert reap_group(proc.pid) == []
    assert proc.returncode == 2, stdout + stderr
    assert "Traceback" not in stdout + stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "no space left on device" in lines[0] and "data.h5" in lines[0], stderr
    assert digest(earlier) == kept
    with open_dataset(earlier) as ds:
        ds.check_data()
    assert not (small_disk / "data.h5").exists()
    journaled = journal_entries(journal)
    assert journaled >= 2
    print(f"full disk: {lines[0]!r}, {journaled} chunks kept")
    filler.unlink()
    rerun = run(gen_args(workers=2), small_disk)
    assert rerun.returncode == 0, rerun.stderr
    assert (f"resumed {journaled} chunks" in rerun.stdout) if journaled else ("resumed" not in rerun.stdout), rerun.stdout
    assert_same_file(small_disk / "data.h5", reference_kill)
    assert digest(earlier) == kept
    assert sorted(p.name for p in small_disk.iterdir()) == ["data.h5", "earlier.h5", "s.toml"]
