"""Data-parallel training under torchrun (SPEC §11): two CPU processes over gloo."""

import json
import subprocess
import sys

import numpy as np
import pytest

from hybridmech.generate import generate
from hybridmech.scenario import load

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
