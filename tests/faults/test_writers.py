"""One writer per output: every command that writes an output (gen, train, eval, pack, export to
LeRobot and Minari, render, report) holds the same ``OUT.lock`` as gen while it writes, taken
before it removes or creates anything. A second command on the same output is refused in one
line naming the first (its command and PID), and nothing of the first is touched: its files,
its temporary files and its lock file stay as they were.

The first writer is either this test process holding the lock with the library's own helper
(``hybridmech.core.lock.exclusive``, with a temporary file where that command keeps one) or a
real command held mid-write by ``_inject.py`` (``pack-wait``, ``train-wait``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from hybridmech.core.lock import exclusive, lock_path
from tests.helpers.faults import INJECT, ROOT, assert_clean_failure, gen_args, reap_group, run, snapshot, write_scenario

pytest.importorskip("minari")


def _setup(case: str, folder: Path, data: Path, run_dir: Path):
    """(command args, the output it writes, the temporary file a first writer keeps meanwhile)."""
    if case == "pack":
        shutil.copy(data, folder / "d.h5")
        return ["pack", "d.h5"], folder / "d.h5", folder / ".d.h5.packing"
    if case == "pack-out":
        return ["pack", data, "--out", "packed.h5"], folder / "packed.h5", folder / ".packed.h5.packing"
    if case == "lerobot":
        return ["export", data, "--to", "lerobot", "--out", "le"], folder / "le", folder / ".le.partial" / "meta" / "info.json"
    if case == "minari":
        where = folder / "root" / "hybridmech" / "x-v0"
        where.parent.mkdir(parents=True)
        return (
            ["export", data, "--to", "minari", "--out", "root", "--name", "hybridmech/x-v0"],
            where,
            where.with_name(".x-v0.partial") / "hybridmech" / "x-v0" / "data" / "main_data.hdf5",
        )
    if case == "render":
        return (
            ["render", data, "--out", "v.gif", "--fps", "10", "--seconds", "0.2", "--width", "32", "--height", "32"],
            folder / "v.gif",
            folder / ".v.partial.gif",
        )
    if case == "report":
        (folder / "src").mkdir()
        (folder / "src" / "metrics.json").write_text('{"a": 1}')
        return ["report", "src", "--out", "r.html"], folder / "r.html", folder / ".r.html.partial"
    if case == "gen":
        write_scenario(folder, "small")
        return gen_args("g.h5"), folder / "g.h5", folder / "g.h5.partial"
    if case == "train":
        return ["train", data, "--model", "zero-velocity", "--logger", "none", "--out", "R"], folder / "R", folder / "R" / "last.pt.tmp"
    if case == "eval":
        target = folder / "run"
        shutil.copytree(run_dir, target)
        return ["eval", "run"], target / "eval-test", target / ".eval-test.partial" / "metrics.json"
    raise AssertionError(case)


CASES = ["pack", "pack-out", "lerobot", "minari", "render", "report", "gen", "train", "eval"]


@pytest.mark.parametrize("case", CASES)
def test_a_second_writer_is_refused_and_touches_nothing(case, tmp_path, small_data, trained_run):
    args, out, temp = _setup(case, tmp_path, small_data, trained_run)
    holder = {"pack-out": "pack", "lerobot": "export", "minari": "export"}.get(case, case)
    temp.parent.mkdir(parents=True, exist_ok=True)
    temp.write_bytes(b"the first writer's bytes")
    with exclusive(out, holder):
        before = snapshot(tmp_path)
        proc = run(args, tmp_path)
        assert_clean_failure(proc, f"being written by another hybridmech {holder}", f"PID {os.getpid()}")
        assert snapshot(tmp_path) == before  # its temporary file and the lock file included
    assert not lock_path(out).exists()  # the holder removes it as it lets go


def test_the_refusal_names_both_commands(tmp_path, small_data):
    """gen writing d.h5 (here: holding its lock): ``pack d.h5`` is refused naming gen and itself;
    and gen on a file that pack is writing, the other way round."""
    shutil.copy(small_data, tmp_path / "d.h5")
    write_scenario(tmp_path, "small")
    before = snapshot(tmp_path)
    for holder, args, command in (("gen", ["pack", "d.h5"], "pack"), ("pack", gen_args("d.h5"), "gen")):
        with exclusive(tmp_path / "d.h5", holder):
            proc = run(args, tmp_path)
        assert_clean_failure(proc, f"another hybridmech {holder} (PID {os.getpid()})", f"this {command} did not start")
    assert snapshot(tmp_path) == before


def test_a_lock_file_left_by_a_killed_writer_is_taken_over(tmp_path, small_data):
    """The kernel drops a flock with its process: a stale OUT.lock does not refuse anyone."""
    shutil.copy(small_data, tmp_path / "d.h5")
    (tmp_path / "d.h5.lock").write_text("999999 pack\n")
    proc = run(["pack", "d.h5"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert not (tmp_path / "d.h5.lock").exists()


def _start_held(args, cwd: Path, point: str) -> subprocess.Popen:
    """``hybridmech ARGS`` through the injector, held at ``point`` until its go-file exists."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.Popen(
        [sys.executable, str(INJECT), point, "INT", "--", *map(str, args)],
        cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True,
    )  # fmt: skip


def _wait_until(condition, proc: subprocess.Popen, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline, "the first writer never got there"
        time.sleep(0.05)


def test_two_packs_of_one_file(tmp_path, small_data):
    """The first pack is mid-copy (its temporary file half written); the second is refused and
    leaves that file alone; the first then finishes a complete, packed, checked file."""
    from hybridmech.data import open_dataset
    from hybridmech.data.pack import is_packed

    shutil.copy(small_data, tmp_path / "d.h5")
    go = tmp_path / "go"
    first = _start_held(["pack", "d.h5"], tmp_path, f"pack-wait:{go}")
    try:
        _wait_until((tmp_path / "go.ready").exists, first)
        assert (tmp_path / ".d.h5.packing").stat().st_size > 0
        before = snapshot(tmp_path)
        second = run(["pack", "d.h5"], tmp_path)
        assert_clean_failure(second, "d.h5", f"being written by another hybridmech pack (PID {first.pid})")
        assert snapshot(tmp_path) == before
        go.touch()
        _, err = first.communicate(timeout=120)
        assert first.returncode == 0, err
    finally:
        reap_group(first.pid)
    assert is_packed(tmp_path / "d.h5")
    with open_dataset(tmp_path / "d.h5") as ds:
        ds.check_data()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.h5", "go", "go.ready"]


def test_two_trains_into_one_run_folder(tmp_path, small_data):
    """The first train has set up its run folder; a second ``train --out`` of the same folder a
    moment later is refused in one line, and the first finishes its run, checkpoints and all."""
    from hybridmech.learn import checkpoint

    go = tmp_path / "go"
    args = ["train", small_data, "--model", "zero-velocity", "--logger", "none", "--out", "R"]
    first = _start_held(args, tmp_path, f"train-wait:{go}")
    try:
        _wait_until((tmp_path / "go.ready").exists, first)
        assert (tmp_path / "R" / "config.json").exists()
        before = snapshot(tmp_path)
        second = run(args, tmp_path, timeout=300)
        assert_clean_failure(second, "R", f"being written by another hybridmech train (PID {first.pid})")
        assert snapshot(tmp_path) == before
        go.touch()
        _, err = first.communicate(timeout=300)
        assert first.returncode == 0, err
    finally:
        reap_group(first.pid)
    for name in ("best.pt", "last.pt"):
        checkpoint.load(tmp_path / "R" / name)
    assert not (tmp_path / "R.lock").exists()
