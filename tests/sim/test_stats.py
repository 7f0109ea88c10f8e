"""The file's exact statistics are folded block by block (``sim.stats.partial_stats`` of each
block, ``merge_stats`` across blocks): they must equal numpy's over all frames at once."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from hybridmech.sim.stats import merge_stats, partial_stats, pool_stats


def _blockwise(x: np.ndarray, cuts: list[int]) -> dict:
    edges = [0, *sorted(set(c for c in cuts if 0 < c < x.shape[1])), x.shape[1]]
    return merge_stats([partial_stats(x[:, a:b]) for a, b in zip(edges[:-1], edges[1:], strict=True)])


def test_min_and_max_are_the_values_themselves_not_shifted_back():
    # (x − first) + first is not x: 1e-17 − 1 + 1 == 0
    x = np.array([[[1.0], [1e-17], [3.0]]])
    s = partial_stats(x)
    assert s["min"][0, 0] == 1e-17 and s["max"][0, 0] == 3.0


values = st.floats(min_value=-1e6, max_value=1e6, allow_nan=False, allow_subnormal=False)


@settings(max_examples=60, deadline=None)
@given(
    arrays(np.float64, st.tuples(st.integers(1, 3), st.integers(1, 40), st.integers(1, 3)), elements=values), st.lists(st.integers(0, 40), max_size=4)
)
def test_blocks_merge_to_the_statistics_of_the_whole(x, cuts):
    total = _blockwise(x, cuts)
    assert total["count"] == x.shape[1]
    assert np.array_equal(total["min"], x.min(axis=1)) and np.array_equal(total["max"], x.max(axis=1))
    scale = np.abs(x).max(axis=1) + 1e-300
    np.testing.assert_allclose(total["mean"], x.mean(axis=1), rtol=0, atol=1e-12 * scale.max())
    np.testing.assert_allclose(np.sqrt(total["m2"] / total["count"]), x.std(axis=1), rtol=0, atol=1e-6 * scale.max())


def test_the_block_is_left_as_it_was():
    # a (E, B, 1) block transposes to a contiguous array: the very memory of the caller's block
    x = np.arange(12.0).reshape(2, 6, 1) + 5.0
    before = x.copy()
    partial_stats(x)
    assert np.array_equal(x, before)


@settings(max_examples=60, deadline=None)
@given(st.lists(arrays(np.float64, st.tuples(st.integers(1, 30), st.just(2)), elements=values), min_size=1, max_size=6))
def test_episodes_pool_to_the_statistics_of_all_their_frames(episodes):
    # the file's statistics pool every episode's at once (data.writer.finalize)
    parts = [partial_stats(e[None]) for e in episodes]
    total = pool_stats(*(np.array([p[key] if key == "count" else p[key][0] for p in parts]) for key in ("count", "mean", "m2", "min", "max")))
    frames = np.concatenate(episodes)
    assert total["count"] == len(frames)
    assert np.array_equal(total["min"], frames.min(axis=0)) and np.array_equal(total["max"], frames.max(axis=0))
    scale = np.abs(frames).max(axis=0) + 1e-300
    np.testing.assert_allclose(total["mean"], frames.mean(axis=0), rtol=0, atol=1e-12 * scale.max())
    np.testing.assert_allclose(np.sqrt(total["m2"] / total["count"]), frames.std(axis=0), rtol=0, atol=1e-6 * scale.max())
