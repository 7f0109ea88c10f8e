"""``learn.batches``: memory and lazy storage give the same batches, every window once per epoch,
resumes mid-epoch, batches independent of the number of workers, and the storage chosen from the
size of the data."""

import dataclasses

import numpy as np
import pytest
import torch

from hybridmech.core import resources
from hybridmech.learn import batches
from hybridmech.learn.batches import Windows, estimated_bytes, loader, storage_for
from hybridmech.learn.windows import WindowSpec, open_files

SPEC = WindowSpec(t_in=20, horizon=10)


@pytest.mark.parametrize(("track", "q_hist"), [("forecast", True), ("commanded", True), ("forecast", False)])
def test_memory_and_lazy_storage_give_the_same_batches(data6, data10, track, q_hist):
    """Unshuffled, both give the same batches key for key, value for value, physics and
    kinematics fields included, also for mixed-dof data (padded joints) and batches that span
    episode groups, and both leave out ``q_hist`` when asked (for the models that do not read it)."""
    spec = dataclasses.replace(SPEC, track=track)
    files = open_files([data6, data10], spec)
    options = {"batch_size": 64, "shuffle": False, "fields": ("physics", "kinematics"), "q_hist": q_hist}
    lazy = list(Windows(files, spec, "val", storage="lazy", group_episodes=1, **options))
    memory = list(Windows(files, spec, "val", storage="memory", **options))
    assert len(lazy) == len(memory) > 1
    assert ("q_hist" in memory[0]) == q_hist and ("cmd" in memory[0]) == (track == "commanded")
    for a, b in zip(lazy, memory, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True, msg=key)


@pytest.mark.parametrize("storage", ["memory", "lazy"])
def test_every_window_once_per_epoch_and_resume(data6, storage):
    files = open_files([data6], SPEC)

    def epoch(e, skip=0, stride=1):
        w = Windows(files, SPEC, "train", batch_size=50, shuffle=True, seed=3, window_stride=stride, storage=storage, group_episodes=3)
        w.epoch, w.skip_batches = e, skip
        return [b["meta"] for b in w], w

    metas, w = epoch(2)
    meta = torch.cat(metas).numpy()
    assert len(meta) == w.windows == len({(m[2], m[3]) for m in meta})  # each window exactly once
    assert len(metas) == len(w)
    resumed, _ = epoch(2, skip=5)
    assert len(resumed) == len(metas) - 5 and all(torch.equal(a, b) for a, b in zip(metas[5:], resumed, strict=True))
    other, _ = epoch(3)
    assert not torch.equal(other[0], metas[0])  # epochs are shuffled differently
    # a stride of 2 alternates the phase: two epochs together see every window once
    halves = [torch.cat(epoch(e, stride=2)[0]).numpy() for e in (0, 1)]
    together = {(m[2], m[3]) for h in halves for m in h}
    assert len(together) == sum(len(h) for h in halves) == w.windows


def test_lazy_batches_do_not_depend_on_workers(data6):
    files = open_files([data6], SPEC)

    def windows(skip=0):
        w = Windows(files, SPEC, "train", batch_size=50, shuffle=True, seed=3, group_episodes=3, storage="lazy")
        w.epoch, w.skip_batches = 2, skip
        return w

    inline = [b["meta"] for b in loader(windows(), 0)]
    parallel = [b["meta"] for b in loader(windows(), 2)]
    assert len(inline) == len(parallel) and all(torch.equal(a, b) for a, b in zip(inline, parallel, strict=True))
    resumed = [b["meta"] for b in loader(windows(skip=5), 2)]
    assert all(torch.equal(a, b) for a, b in zip(inline[5:], resumed, strict=True)) and len(resumed) == len(inline) - 5


def test_a_chunk_is_cut_into_the_epochs_batches(data6, monkeypatch):
    """The memory storage gathers several batches at once and hands out their slices: the batches
    are those of one gather per batch, across chunk boundaries, a short last chunk, and a resume
    in the middle of a chunk."""
    files = open_files([data6], SPEC)
    w = Windows(files, SPEC, "train", batch_size=50, shuffle=True, seed=3)
    one = sum(t.numel() * t.element_size() for t in w.frames.gather(torch.arange(50)).values())
    monkeypatch.setattr(batches, "CHUNK_BYTES", 3 * one)
    assert w._chunk_batches(w.frames) == 3 and len(w) % 3 != 0
    w.epoch = 1
    order = torch.from_numpy(np.random.default_rng([3, 1]).permutation(w.frames.ids()))
    expected = [w.frames.gather(order[b * 50 : (b + 1) * 50]) for b in range(len(w))]
    for skip in (0, 4):
        w.skip_batches = skip
        got = list(w)
        assert len(got) == len(w) - skip
        for a, b in zip(got, expected[skip:], strict=True):
            assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in b)


def test_mixed_dof_pads_joints_with_a_mask(data6, data10):
    files = open_files([data6, data10], SPEC)
    batch = next(iter(Windows(files, SPEC, "train", batch_size=128, shuffle=True, storage="lazy", group_episodes=20)))
    slot = batch["meta"][:, 0]
    assert set(slot.tolist()) == {0, 1}
    assert batch["x"].shape[2] == 10
    assert batch["mask"][slot == 0].sum(1).eq(6).all() and batch["mask"][slot == 1].all()
    assert batch["x"][slot == 0][:, :, 6:].abs().sum() == 0


def test_the_storage_is_chosen_from_the_size(data6, monkeypatch):
    files = open_files([data6], SPEC)
    physics = ("physics",)
    assert storage_for(files, SPEC, "train", "auto", physics) == "memory"  # a small split fits
    assert storage_for(files, SPEC, "train", "never", physics) == "lazy"
    estimate = estimated_bytes(files, SPEC, "train", physics)
    held = Windows(files, SPEC, "train", batch_size=32, shuffle=False, fields=physics).frames.bytes
    assert 0.8 * held <= estimate <= 1.25 * held  # the estimate is what memory storage really holds
    without_q_hist = Windows(files, SPEC, "train", batch_size=32, shuffle=False, fields=physics, q_hist=False).frames.bytes
    assert without_q_hist < held and 0.8 * without_q_hist <= estimated_bytes(files, SPEC, "train", physics, q_hist=False) <= 1.25 * without_q_hist
    monkeypatch.setattr(resources, "available_memory", lambda: 2 * estimate)  # a machine where it would not fit comfortably
    assert storage_for(files, SPEC, "train", "auto", physics) == "lazy"
