"""Data-parallel training under torchrun (SPEC §11): two CPU processes over gloo."""

import json
import subprocess
import sys

import numpy as np
import pytest

from hybridmech.gen import generate
from hybridmech.sim.scenario import load

RECIPE = """
description = "tiny DDP equivalence check"
[window]
t_in = 40
horizon = 10
rate_hz = 100.0
[train]
epochs = 1
batch_size = 16
lr = 1e-3
[models.lstm]
d = 16
layers = 1
"""


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    data = root / "d.h5"
    generate(dof=6, model=None, scenario=load().replace(episodes=6, duration_s=3.0, chunk_episodes=6), out=data, workers=1)
    recipe = root / "tiny.toml"
    recipe.write_text(RECIPE)
    return root, data, recipe


def _losses(run):
    return np.array([json.loads(line)["loss"] for line in (run / "steps.jsonl").read_text().splitlines()])


@pytest.mark.slow
def test_two_gloo_processes_match_one_process_on_the_first_20_steps(small):
    root, data, recipe = small
    args = ["-m", "hybridmech", "train", str(data), "--model", "lstm", "--recipe", str(recipe), "--seed", "0"]
    single = subprocess.run([sys.executable, *args, "--out", str(root / "single")], capture_output=True, text=True, timeout=600)
    assert single.returncode == 0, single.stderr
    ddp = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517", *args, "--out", str(root / "ddp")],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert ddp.returncode == 0, ddp.stderr
    a, b = _losses(root / "single"), _losses(root / "ddp")
    assert len(a) == len(b) >= 20
    # same global batches, gradients averaged over ranks: equal up to float32 reduction order
    np.testing.assert_allclose(b[:20], a[:20], rtol=1e-5)
    assert ddp.stdout.count("best validation EE RMSE") == 1, "only rank 0 reports"
    assert (root / "ddp" / "last.pt").exists() and (root / "ddp" / "metrics.jsonl").exists()


def _torchrun(port: int, *args) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", str(port), "-m", "hybridmech", *map(str, args)]


@pytest.mark.slow
def test_a_killed_ddp_run_resumes_to_the_uninterrupted_weights(small):
    """kill -9 of torchrun and both ranks mid-epoch, then the same command with --resume: the
    weights and the validation history equal those of a DDP run that was never interrupted."""
    import os
    import signal
    import time

    import torch

    root, data, recipe = small
    resumable = root / "resumable.toml"
    resumable.write_text(RECIPE.replace("epochs = 1", "epochs = 2\ncheckpoint_every_s = 0.0\nthreads = 1"))
    args = ["train", data, "--model", "lstm", "--recipe", resumable, "--seed", "0"]
    whole = subprocess.run(_torchrun(29521, *args, "--out", root / "ddp-whole"), capture_output=True, text=True, timeout=600)
    assert whole.returncode == 0, whole.stderr
    steps = len((root / "ddp-whole" / "steps.jsonl").read_text().splitlines())

    out = root / "ddp-killed"
    proc = subprocess.Popen(_torchrun(29522, *args, "--out", out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.time() + 300
        while time.time() < deadline and proc.poll() is None:
            try:
                step = torch.load(out / "last.pt", weights_only=True)["progress"]["step"]
            except Exception:  # not written yet, or being replaced
                step = 0
            if step >= steps // 3:  # in the first epoch, after a few checkpoints
                os.killpg(proc.pid, signal.SIGKILL)
                break
            time.sleep(0.01)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, "the run finished before it could be killed"
    time.sleep(1.5)  # the ranks notice their agent is gone (they poll every 0.5 s) and leave
    killed_at = torch.load(out / "last.pt", weights_only=True)["progress"]["step"]
    print(f"DDP run killed with last.pt at step {killed_at} of {steps}")
    assert 0 < killed_at < steps

    resumed = subprocess.run(_torchrun(29523, "train", data, "--out", out, "--resume"), capture_output=True, text=True, timeout=600)
    assert resumed.returncode == 0, resumed.stderr
    a = torch.load(root / "ddp-whole" / "last.pt", weights_only=True)["state_dict"]
    b = torch.load(out / "last.pt", weights_only=True)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a), "resumed DDP weights differ from the uninterrupted run's"
    history = [
        [(h["epoch"], h["step"], h["val_ee_rmse_mm"]) for h in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())]
        for run in (root / "ddp-whole", out)
    ]
    assert history[0] == history[1]
