"""Issue 7.2 and 7.7: SIGKILL and SIGINT during training, and a loss that becomes non-finite.

After a kill the checkpoints that exist all load (they are written atomically: a kill during a
save leaves the previous file and a stray ``*.tmp``), and ``--resume`` continues to the same
weights and the same metrics as an uninterrupted run. A non-finite loss stops the run with one
line that names the epoch, the batch and the checkpoint kept, and that checkpoint is finite and
loadable.
"""

from __future__ import annotations

import json
import os
import random
import signal
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.helpers.faults import assert_clean_failure, reap_group, run, snapshot, start, write_scenario

torch = pytest.importorskip("torch")

RECIPE = """
[window]
t_in = 20
horizon = 10
rate_hz = 100.0

[train]
epochs = 6
batch_size = 64
lr = 2e-3
warmup_steps = 5
patience = 10
window_stride = 2
threads = 1
checkpoint_every_s = 0.0

[models.lstm]
d = 16
layers = 1
"""
# AdamW moves each weight by about lr per step whatever the gradient (weight decay off, no
# clipping): with this warmup the linear model's predictions overflow float32 in epoch 2, after
# epoch 1 has written best.pt and last.pt
EXPLODE = RECIPE.replace("lr = 2e-3", "lr = 1.25e19\nweight_decay = 0.0").replace("warmup_steps = 5", "warmup_steps = 1000\ngrad_clip = 0.0")


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("train-data")
    write_scenario(folder, "small", "episodes = 10\nduration_s = 3.0\nchunk_episodes = 5\n[motion]\nramp_s = 1.0\n")
    proc = run(["gen", "--dof", "6", "--scenario", "s.toml", "--workers", "1", "--out", "d.h5"], folder)
    assert proc.returncode == 0, proc.stderr
    (folder / "tiny.toml").write_text(RECIPE)
    (folder / "explode.toml").write_text(EXPLODE)
    return folder


def train_args(out: str, recipe: str = "tiny.toml", model: str = "lstm"):
    return ["train", "d.h5", "--model", model, "--recipe", recipe, "--out", out]


@pytest.fixture(scope="module")
def reference(data) -> Path:
    proc = run(train_args("whole"), data, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return data / "whole"


def load_all(run_dir: Path) -> dict:
    """Every checkpoint of the run: loads, rebuilds its model, finite weights."""
    from hybridmech.learn import checkpoint

    found = {}
    for path in sorted(run_dir.glob("*.pt")):
        ckpt = checkpoint.load(path)
        checkpoint.rebuild_model(ckpt)
        assert all(torch.isfinite(w).all() for w in ckpt["state_dict"].values()), path
        found[path.name] = ckpt
    return found


def history(run_dir: Path):
    return [(h["epoch"], h["step"], h["val_ee_rmse_mm"]) for h in map(json.loads, (run_dir / "metrics.jsonl").read_text().splitlines())]


def progress_of(path: Path):
    try:
        return torch.load(path, weights_only=True)["progress"]
    except Exception:  # not there yet, or being replaced
        return None


@pytest.mark.slow
@pytest.mark.parametrize("sig,moment", [("KILL", "mid-epoch"), ("KILL", "during-save"), ("INT", "mid-epoch")])
def test_kill_during_training_then_resume(data, reference, sig, moment):
    rng = random.Random(f"{sig}-{moment}")
    target = rng.randint(8, 40)  # a step of epochs 1–5 (about 9 steps an epoch)
    out = data / f"killed-{sig}-{moment}"
    proc = start(train_args(out.name), data)
    last, tmp = out / "last.pt", out / "last.pt.tmp"
    try:
        deadline = time.time() + 120
        while time.time() < deadline and proc.poll() is None:
            p = progress_of(last) if last.exists() else None
            if p and p["step"] >= target and (moment != "during-save" or tmp.exists()):
                os.kill(proc.pid, signal.SIGKILL if sig == "KILL" else signal.SIGINT)
                break
            time.sleep(0.003)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stderr = proc.stderr.read()
    proc.stdout.close()
    proc.stderr.close()
    reap_group(proc.pid)
    assert proc.returncode != 0, "the run finished before it could be interrupted"
    if sig == "INT":
        assert proc.returncode == 130 and "Traceback" not in stderr, stderr
        lines = [line for line in stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and "interrupted" in lines[0] and "--resume" in lines[0], stderr
    saved = load_all(out)
    assert "last.pt" in saved
    print(f"{sig} {moment} at step ≥ {target}: last.pt at step {saved['last.pt']['progress']['step']}, stray tmp: {tmp.exists()}")
    resumed = run(["train", "d.h5", "--out", out.name, "--resume"], data, timeout=300)
    assert resumed.returncode == 0, resumed.stderr
    a, b = torch.load(reference / "last.pt", weights_only=True)["state_dict"], torch.load(last, weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), "resumed weights differ from the uninterrupted run's"
    assert history(out) == history(reference)
    load_all(out)
    assert not tmp.exists()


def test_loss_becoming_non_finite_stops_and_keeps_the_last_good_checkpoint(data):
    out = data / "explode"
    proc = run(train_args(out.name, "explode.toml", "linear"), data, timeout=300)
    line = assert_clean_failure(proc, "training diverged", "epoch 2", "last.pt")
    saved = load_all(out)  # finite, loadable
    assert set(saved) == {"best.pt", "last.pt"}
    batch = int(line.split("batch ")[1].split(";")[0])
    last = saved["last.pt"]["progress"]
    assert (last["epoch"], last["batch"]) == (1, batch - 1), "last.pt is the state just before the bad batch"
    assert [h[0] for h in history(out)] == [1]
    # --resume continues from there, and being deterministic meets the same batch again
    again = run(["train", "d.h5", "--out", out.name, "--resume"], data, timeout=300)
    assert assert_clean_failure(again, "training diverged") == line
    load_all(out)


def test_nan_in_the_data_is_refused_before_training_with_one_line(data, tmp_path):
    """A dataset edited to hold a NaN: its checksums catch it in verify, and training, which
    checks what it reads (``reader.read_block``), refuses it before the first step, naming the
    file, the channel and the episode; no run folder is made."""
    bad = data / "nan.h5"
    bad.write_bytes((data / "d.h5").read_bytes())
    with h5py.File(bad, "r+") as f:
        f["data/q"][1000, 1] = np.nan
    assert_clean_failure(run(["verify", "nan.h5"], data), "nan.h5", "/data/q", "checksum")
    proc = run(["train", "nan.h5", "--model", "lstm", "--recipe", "tiny.toml", "--out", "nan-run"], data, timeout=300)
    assert_clean_failure(proc, "nan.h5", "/data/q", "episode row", "checksum")
    assert not (data / "nan-run").exists()


def test_train_on_a_corrupt_dataset_writes_nothing(data, tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_bytes((data / "d.h5").read_bytes()[:4096])
    before = snapshot(tmp_path)
    proc = run(["train", bad, "--model", "lstm", "--recipe", data / "tiny.toml", "--out", tmp_path / "r"], tmp_path, timeout=300)
    assert_clean_failure(proc, "bad.h5", "truncated")
    assert snapshot(tmp_path) == before


class _CtrlCWhilePickled:
    """Sends this process SIGINT from inside torch.save: a Ctrl-C in the middle of a record."""

    def __reduce__(self):
        os.kill(os.getpid(), signal.SIGINT)
        return (int, (7,))


def test_ctrl_c_inside_a_checkpoint_save_lands_after_the_file_is_complete(tmp_path):
    from hybridmech.learn import checkpoint

    path = tmp_path / "last.pt"
    checkpoint.save(path, {"step": 1})
    with pytest.raises(KeyboardInterrupt):
        checkpoint.save(path, {"step": 2, "weights": torch.zeros(4096), "probe": _CtrlCWhilePickled()})
    saved = torch.load(path, weights_only=False)  # the new file, whole: the interrupt came after it
    assert saved["step"] == 2 and saved["probe"] == 7 and saved["weights"].shape == (4096,)
    assert not (tmp_path / "last.pt.tmp").exists()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
