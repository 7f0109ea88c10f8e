"""``hybridmech.WindowDataset``: a map-style torch Dataset of windows, in DataLoader workers and
under DistributedSampler, equal window for window to the training stream."""

import re

import numpy as np
import pytest
import torch

import hybridmech
from hybridmech.core.errors import UserError
from hybridmech.learn.batches import Windows
from hybridmech.learn.models import build_model
from tests.helpers.cli import ROOT


@pytest.fixture(scope="module")
def train_set(data6):
    return hybridmech.WindowDataset(data6, split="train")


def test_items_are_windows_without_a_batch_axis(train_set):
    item = train_set[0]
    J = train_set.joints
    assert item["x"].shape == (40, J, 3) and item["y"].shape == (10, J) and item["q_last"].shape == (J,) and item["meta"].shape == (4,)
    assert all(isinstance(v, torch.Tensor) for v in item.values())
    assert torch.equal(train_set[-1]["x"], train_set[len(train_set) - 1]["x"])
    with pytest.raises(IndexError):
        train_set[len(train_set)]


def test_a_dataloader_with_workers_gives_batches_of_32(train_set):
    loader = torch.utils.data.DataLoader(train_set, batch_size=32, shuffle=True, num_workers=2)
    batches = list(loader)
    assert len(batches) == -(-len(train_set) // 32)
    for batch in batches[:-1]:
        assert all(v.shape[0] == 32 for v in batch.values()), {k: v.shape for k, v in batch.items()}
    assert sum(len(b["x"]) for b in batches) == len(train_set)
    seen = {tuple(m) for b in batches for m in b["meta"][:, 2:].tolist()}  # (episode row, end frame): every window once
    assert len(seen) == len(train_set)
    model = build_model("constant-velocity", horizon=10, rate_hz=100.0)  # hybridmech models take these batches as they are
    assert model(batches[0]).shape == (32, 10, train_set.joints)


def test_items_equal_the_training_stream_window_for_window(train_set):
    stream = Windows(train_set.files, train_set.spec, "train", batch_size=len(train_set), shuffle=False)
    assert stream.windows == len(train_set)
    (whole,) = list(stream)
    batch = hybridmech.collate_windows([train_set[i] for i in range(len(train_set))])
    assert set(batch) == set(whole)
    for key in whole:
        assert torch.equal(batch[key], whole[key]), key


def test_distributed_sampler_splits_the_windows(train_set):
    parts = []
    for rank in range(2):
        sampler = torch.utils.data.DistributedSampler(train_set, num_replicas=2, rank=rank, shuffle=True, seed=3)
        sampler.set_epoch(1)
        loader = torch.utils.data.DataLoader(train_set, batch_size=32, sampler=sampler, collate_fn=hybridmech.collate_windows)
        parts.append({tuple(m) for b in loader for m in b["meta"][:, 2:].tolist()})
    assert len(parts[0] | parts[1]) == len(train_set)
    assert len(parts[0] & parts[1]) <= 1  # DistributedSampler pads to an even count with a repeat


def test_other_splits_tracks_and_fields(data6, train_set):
    val = hybridmech.WindowDataset(data6, split="val", track="commanded", fields=("kinematics",), horizon=5, t_in=8)
    item = val[0]
    assert item["cmd"].shape == (5, val.joints) and item["ee"].shape == (5, 3)
    assert np.allclose(val.normalizer.mean, train_set.normalizer.mean)  # fit on train whatever split is read
    with pytest.raises(UserError, match="unknown split"):
        hybridmech.WindowDataset(data6, split="nope")
    with pytest.raises(UserError, match="unknown track"):
        hybridmech.WindowDataset(data6, track="nope")


def test_the_worked_example_in_docs_runs(data6, capsys):
    text = (ROOT / "docs" / "learning.md").read_text()
    code = re.search(r"<!-- example: WindowDataset -->\n```python\n(.*?)```", text, re.S)[1]
    exec(compile(code.replace('"data/dof6.h5"', repr(str(data6))), "learning.md", "exec"), {})
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 2 and all("val joint-angle RMSE [deg]" in line for line in lines)
    assert float(lines[-1].split()[-1]) < 5
