"""The training step keeps every tensor on the model's device: the rank agreement, the data path
and the losses. On a CPU-only machine the CUDA case is skipped; where a GPU is present it trains
``full`` for a few steps in bf16 on it."""

import contextlib
import dataclasses

import pytest
import torch

from hybridmech.learn import distributed
from hybridmech.learn.recipe import load_recipe
from hybridmech.learn.train import setup, train_step


def test_the_agreement_tensor_is_created_on_the_training_device(monkeypatch):
    """NCCL broadcasts CUDA tensors only: ``distributed.agree`` must not hand it a CPU tensor."""
    seen = []
    monkeypatch.setattr(torch.distributed, "broadcast", lambda tensor, src: seen.append(tensor.device))
    for device in ("cpu", "meta"):
        with contextlib.suppress(NotImplementedError, RuntimeError):  # .item() of a meta tensor: the device is what is checked
            distributed.agree(True, 2, torch.device(device))
    assert seen == [torch.device("cpu"), torch.device("meta")]


def _run(data, tmp_path, device: str, precision: str = "fp32"):
    config = load_recipe("cpu-small", "full")
    config = dataclasses.replace(config, device=device, precision=precision, batch_size=32, epochs=1)
    return setup(config, [data], tmp_path / f"run-{device}", resume=False)


def test_batches_and_losses_follow_the_model(data6, tmp_path):
    run = _run(data6, tmp_path, "cpu")
    batch = next(iter(run.train_stream))
    devices = {v.device for v in batch.values()} | {p.device for p in run.model.parameters()} | {b.device for b in run.prior.buffers()}
    assert devices == {run.device}
    loss, physics, rows = train_step(run, batch)
    assert rows == 32 and physics > 0 and torch.isfinite(torch.tensor([loss, physics])).all()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU")
@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_full_trains_on_cuda(data6, tmp_path, precision):
    run = _run(data6, tmp_path, "cuda", precision)
    assert run.device.type == "cuda" and run.train_stream.storage == "memory"
    batches = iter(run.train_stream)
    first = train_step(run, next(batches))[0]
    for _ in range(5):
        last = train_step(run, next(batches))[0]
    batch = next(batches)
    assert {v.device.type for v in batch.values()} == {"cuda"}
    assert all(p.device.type == "cuda" for p in run.model.parameters())
    assert torch.isfinite(torch.tensor([first, last])).all()
