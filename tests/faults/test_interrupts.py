"""Ctrl-C (SIGINT) and SIGTERM during every writing command: exit 130 and 143 with one line,
the files that were there before byte for byte as they were, nothing half written that a
reader takes as complete, and the same command afterwards does its whole job (it resumes or
starts afresh: it never refuses what the interrupted one left).

The signals come from ``_inject.py`` at an exact point of each command (the process signals
itself, as the terminal or ``kill`` would), one of them from inside a ``__del__``, where Python
drops the KeyboardInterrupt after printing "Exception ignored" (what h5py's weakref callbacks
did to a Ctrl-C during ``pack``); and from outside, at a command held mid-write.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from tests.helpers.faults import INJECT, ROOT, assert_clean_failure, assert_same_file, gen_args, reap_group, run, snapshot, start, write_scenario

CODES = {"INT": 130, "TERM": 143}


def interrupted(proc, sig: str, *words) -> None:
    assert proc.returncode == CODES[sig], proc.stderr
    assert_clean_failure(proc, "interrupted", *words)
    assert "Exception ignored" not in proc.stderr


# ---------------------------------------------------------------------------------------------
# pack


@pytest.mark.parametrize(("point", "sig"), [("pack-swallowed:2", "INT"), ("pack-channel:3", "TERM"), ("pack-swallowed:1", "TERM")])
def test_pack_in_place(point, sig, tmp_path, small_data):
    from hybridmech.data import open_dataset
    from hybridmech.data.pack import is_packed

    shutil.copy(small_data, tmp_path / "d.h5")
    before = snapshot(tmp_path)
    interrupted(run(["pack", "d.h5"], tmp_path, inject=(point, sig)), sig)
    assert snapshot(tmp_path) == before  # the dataset as it was; no temporary file, no lock file
    proc = run(["pack", "d.h5"], tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert is_packed(tmp_path / "d.h5")
    with open_dataset(tmp_path / "d.h5") as ds:
        ds.check_data()


def test_pack_sigterm_from_outside(tmp_path, small_data):
    """``kill PID`` of a pack that is known to be mid-copy."""
    shutil.copy(small_data, tmp_path / "d.h5")
    before = snapshot(tmp_path)
    go = tmp_path / "go"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, str(INJECT), f"pack-wait:{go}", "INT", "--", "pack", "d.h5"],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "go.ready").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        assert (tmp_path / ".d.h5.packing").exists()
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        reap_group(proc.pid)
    interrupted(subprocess.CompletedProcess(proc.args, proc.returncode, out, err), "TERM")
    (tmp_path / "go.ready").unlink()
    assert snapshot(tmp_path) == before


# ---------------------------------------------------------------------------------------------
# export


@pytest.mark.parametrize(("point", "sig"), [("export-episode:2", "INT"), ("export-episode:3", "TERM"), ("export-episode:2", "KILL")])
def test_lerobot_export(point, sig, tmp_path, small_data):
    args = ["export", small_data, "--to", "lerobot", "--out", "le"]
    proc = run(args, tmp_path, inject=(point, sig))
    if sig == "KILL":
        assert proc.returncode == -9
    else:
        interrupted(proc, sig)
    assert not (tmp_path / "le").exists()  # nothing under the name: no half dataset to take as one
    if sig != "KILL":
        assert sorted(p.name for p in tmp_path.iterdir()) == []
    proc = run(args, tmp_path)  # afresh, whatever the interrupted one left
    assert proc.returncode == 0, proc.stderr
    info = json.loads((tmp_path / "le" / "meta" / "info.json").read_text())
    assert info["total_episodes"] == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["le"]


@pytest.mark.parametrize(
    ("point", "sig"), [("minari-created", "TERM"), ("minari-created", "INT"), ("export-episode:2", "KILL"), ("minari-created", "KILL")]
)
def test_minari_export(point, sig, tmp_path, small_data, monkeypatch):
    minari = pytest.importorskip("minari")
    root = tmp_path / "root"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    args = ["export", small_data, "--to", "minari", "--name", "hybridmech/d-v0"]
    proc = run(args, tmp_path, inject=(point, sig))
    if sig == "KILL":
        assert proc.returncode == -9
    else:
        interrupted(proc, sig)
    assert minari.list_local_datasets() == {}  # nothing Minari would take for a dataset
    with pytest.raises(FileNotFoundError):
        minari.load_dataset("hybridmech/d-v0")
    proc = run(args, tmp_path)
    assert proc.returncode == 0, proc.stderr
    data = minari.load_dataset("hybridmech/d-v0")
    assert len(data) == 4 and "hybridmech" in data.storage.metadata
    assert sorted(p.name for p in (root / "hybridmech").iterdir()) == ["d-v0", "namespace_metadata.json"]


# ---------------------------------------------------------------------------------------------
# render, report, eval


@pytest.mark.parametrize("sig", ["INT", "TERM"])
def test_render_keeps_the_video_there_was(sig, tmp_path, small_data):
    args = ["render", small_data, "--out", "v.gif", "--fps", "10", "--seconds", "0.5", "--width", "48", "--height", "32"]
    (tmp_path / "v.gif").write_bytes(b"an earlier video")
    before = snapshot(tmp_path)
    interrupted(run(args, tmp_path, inject=("render-frame:2", sig)), sig)
    assert snapshot(tmp_path) == before
    proc = run(args, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "v.gif").read_bytes()[:3] == b"GIF"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.gif"]


@pytest.mark.parametrize("sig", ["INT", "TERM"])
def test_report_keeps_the_page_there_was(sig, tmp_path):
    (tmp_path / "src").mkdir()
    for name in ("metrics.json", "summary.json"):
        (tmp_path / "src" / name).write_text(json.dumps({"ee_rmse_mm": 1.5, "name": name}))
    (tmp_path / "r.html").write_text("an earlier report")
    before = snapshot(tmp_path)
    args = ["report", "src", "--out", "r.html"]
    interrupted(run(args, tmp_path, inject=("report-table:1", sig)), sig)
    assert snapshot(tmp_path) == before
    proc = run(args, tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "summary.json" in (tmp_path / "r.html").read_text()


@pytest.mark.parametrize("sig", ["TERM"])  # Ctrl-C takes the same way out (the others test both)
def test_eval_keeps_the_metrics_there_were(sig, tmp_path, trained_run):
    shutil.copytree(trained_run, tmp_path / "run")
    before = snapshot(tmp_path)  # its eval-test of an earlier eval included
    interrupted(run(["eval", "run"], tmp_path, inject=("eval-plots", sig), timeout=300), sig)
    assert snapshot(tmp_path) == before  # neither new metrics beside old plots nor a staging folder
    proc = run(["eval", "run"], tmp_path, timeout=300)
    assert proc.returncode == 0, proc.stderr
    names = sorted(p.name for p in (tmp_path / "run" / "eval-test").iterdir())
    assert "metrics.json" in names and any(n.endswith(".png") for n in names)
    assert sorted(p.name for p in (tmp_path / "run").iterdir() if p.name.startswith(".") or p.suffix == ".lock") == []


# ---------------------------------------------------------------------------------------------
# gen and train: SIGTERM as Ctrl-C (tests/faults/test_kill_gen.py and test_train_faults.py
# have Ctrl-C itself)


def test_gen_sigterm_resumes_to_the_same_file(tmp_path, reference_kill):
    write_scenario(tmp_path, "kill")
    proc = run(gen_args(), tmp_path, inject=("before-journal:3", "TERM"))
    interrupted(proc, "TERM", "rerun the same command to resume")
    assert not (tmp_path / "data.h5").exists() and (tmp_path / "data.h5.partial").exists()
    proc = run(gen_args(), tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "resumed 2 chunks" in proc.stdout.replace("\n", " ")
    assert_same_file(tmp_path / "data.h5", reference_kill)


def test_gen_sigterm_of_the_main_process_stops_its_workers(tmp_path, reference_kill):
    """``kill PID`` of a --workers 2 run (the pool's workers get no signal of their own): 143,
    one line, no worker left running, and the rerun resumes to the uninterrupted run's file."""
    write_scenario(tmp_path, "kill")
    journal = tmp_path / "data.h5.partial.journal"
    proc = start(gen_args(workers=2), tmp_path)
    try:
        deadline = time.monotonic() + 120
        while proc.poll() is None and (not journal.exists() or len(journal.read_text().splitlines()) < 3):  # 2 chunks journaled
            assert time.monotonic() < deadline
            time.sleep(0.005)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        assert reap_group(proc.pid) == [], "worker processes outlived the terminated gen"
    if proc.returncode == 0:  # it finished first (a loaded machine): nothing left to check
        assert_same_file(tmp_path / "data.h5", reference_kill)
        return
    interrupted(subprocess.CompletedProcess(proc.args, proc.returncode, out, err), "TERM", "rerun the same command to resume")
    proc = run(gen_args(workers=2), tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert_same_file(tmp_path / "data.h5", reference_kill)


def test_train_sigterm_then_the_same_command_trains(tmp_path, small_data):
    """SIGTERM (``kill PID``) of a train mid-setup: 143, train's one line; the same command then
    trains the run afresh (no checkpoint was written to resume from)."""
    from hybridmech.learn import checkpoint

    go = tmp_path / "go"
    args = ["train", small_data, "--model", "zero-velocity", "--logger", "none", "--out", "R"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(
        [sys.executable, str(INJECT), f"train-wait:{go}", "INT", "--", *map(str, args)],
        cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, start_new_session=True,
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 300
        while not (tmp_path / "go.ready").exists():
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        reap_group(proc.pid)
    interrupted(subprocess.CompletedProcess(proc.args, proc.returncode, out, err), "TERM", "--resume")
    assert not (tmp_path / "R.lock").exists()
    again = run(args, tmp_path, timeout=300)
    assert again.returncode == 0, again.stderr
    checkpoint.load(tmp_path / "R" / "last.pt")
