"""The in-memory data path gives exactly the lazy path's batches, visits every window once per
epoch, resumes mid-epoch, and is chosen from the size of the data."""

import dataclasses

import numpy as np
import pytest
import torch

from hybridmech.learn import cache
from hybridmech.learn.cache import WindowCache, windows_for
from hybridmech.learn.windows import WindowSpec, WindowStream, build_layout

SPEC = WindowSpec(t_in=20, horizon=10)


@pytest.mark.parametrize(("track", "q_hist"), [("forecast", True), ("commanded", True), ("forecast", False)])
def test_cached_batches_equal_the_lazy_ones(data6, data10, track, q_hist):
    """Unshuffled, both paths give the same batches key for key, value for value, physics and
    kinematics fields included, also for mixed-dof data (padded joints), and both leave out
    ``q_hist`` when asked (for the models that do not read it)."""
    spec = dataclasses.replace(SPEC, track=track)
    layout = build_layout([data6, data10], spec)
    fields = ("physics", "kinematics")
    lazy = list(WindowStream(layout, spec, "val", batch_size=64, shuffle=False, fields=fields, q_hist=q_hist))
    cached = list(WindowCache(layout, spec, "val", batch_size=64, shuffle=False, fields=fields, q_hist=q_hist))
    assert len(lazy) == len(cached) > 1
    assert ("q_hist" in cached[0]) == q_hist
    for a, b in zip(lazy, cached, strict=True):
        assert a.keys() == b.keys()
        for key in a:
            assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
            torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, equal_nan=True, msg=key)


def test_every_window_once_per_epoch_and_resume(data6):
    layout = build_layout([data6], SPEC)

    def epoch(e, skip=0, stride=1):
        c = WindowCache(layout, SPEC, "train", batch_size=50, shuffle=True, seed=3, window_stride=stride)
        c.epoch, c.skip_batches = e, skip
        return [b["meta"] for b in c], c

    batches, c = epoch(2)
    meta = torch.cat(batches).numpy()
    assert len(meta) == c.windows == len({(m[2], m[3]) for m in meta})  # each window exactly once
    assert len(batches) == len(c)
    resumed, _ = epoch(2, skip=5)
    assert len(resumed) == len(batches) - 5 and all(torch.equal(a, b) for a, b in zip(batches[5:], resumed, strict=True))
    other, _ = epoch(3)
    assert not torch.equal(other[0], batches[0])  # epochs are shuffled differently
    # a stride of 2 alternates the phase: two epochs together see every window once
    halves = [torch.cat(epoch(e, stride=2)[0]).numpy() for e in (0, 1)]
    together = {(m[2], m[3]) for h in halves for m in h}
    assert len(together) == sum(len(h) for h in halves) == c.windows


def test_a_chunk_is_cut_into_the_epochs_batches(data6, monkeypatch):
    """The cache gathers several batches at once and hands out their slices: the batches are
    those of one gather per batch, across chunk boundaries, a short last chunk, and a resume in
    the middle of a chunk."""
    layout = build_layout([data6], SPEC)
    c = WindowCache(layout, SPEC, "train", batch_size=50, shuffle=True, seed=3)
    one = sum(t.numel() * t.element_size() for t in c.gather(torch.arange(50)).values())
    monkeypatch.setattr(cache, "CHUNK_BYTES", 3 * one)
    assert c.chunk_batches() == 3 and len(c) % 3 != 0
    c.epoch = 1
    order = torch.from_numpy(c.order())
    expected = [c.gather(order[b * 50 : (b + 1) * 50]) for b in range(len(c))]
    for skip in (0, 4):
        c.skip_batches = skip
        batches = list(c)
        assert len(batches) == len(c) - skip
        for got, want in zip(batches, expected[skip:], strict=True):
            assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in want)


def test_the_path_is_chosen_from_the_size(data6, monkeypatch):
    layout = build_layout([data6], SPEC)
    options = {"batch_size": 32, "shuffle": False, "fields": ("physics",)}
    assert isinstance(windows_for(layout, SPEC, "train", **options), WindowCache)  # a small split fits
    assert isinstance(windows_for(layout, SPEC, "train", in_memory="never", **options), WindowStream)
    estimate = cache.estimated_bytes(layout, SPEC, "train", ("physics",))
    held = WindowCache(layout, SPEC, "train", batch_size=32, shuffle=False, fields=("physics",)).bytes
    assert 0.8 * held <= estimate <= 1.25 * held  # the estimate is what the cache really holds
    without_q_hist = WindowCache(layout, SPEC, "train", batch_size=32, shuffle=False, fields=("physics",), q_hist=False).bytes
    assert (
        without_q_hist < held
        and 0.8 * without_q_hist <= cache.estimated_bytes(layout, SPEC, "train", ("physics",), q_hist=False) <= 1.25 * without_q_hist
    )
    monkeypatch.setattr(cache, "available_memory", lambda: 2 * estimate)  # a machine where it would not fit comfortably
    assert isinstance(windows_for(layout, SPEC, "train", **options), WindowStream)
    assert np.isfinite(estimate)
