"""Data are checked where they are read (issue: checksums on read).

Every command and API that reads ``/data`` compares what it reads with the per-channel CRC-32s
of ``/checksums/data`` (``hybridmech.data.reader.read_block``, the one place ``verify`` uses too):
one changed value is refused by ``train``, ``eval``, ``export``, ``render``, ``info`` and
``WindowDataset``, in one line naming the file, the channel and the episode, with nothing written.
A damaged compressed chunk of a packed file (HDF5's filter fails) is refused the same way.
"""

from __future__ import annotations

import shutil
from contextlib import chdir
from pathlib import Path

import h5py
import numpy as np
import pytest

from hybridmech.core.errors import UserError
from tests.helpers.faults import assert_clean_failure, cli, snapshot

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

SPEC = {"t_in": 20, "horizon": 10}


def rows_of(path: Path) -> dict[str, int]:
    with h5py.File(path) as f:
        return {name: int(np.flatnonzero(f["splits"][name][:])[0]) for name in ("train", "test")}


def poke(path: Path, channel: str, row: int, delta: float = 1e-9) -> None:
    """One value of episode row ``row`` of ``/data/channel`` changed by ``delta``, as h5py edits it."""
    with h5py.File(path, "r+") as f:
        frame = int(f["episodes/start"][row]) + 17
        f["data"][channel][frame, 1] = f["data"][channel][frame, 1] + delta


@pytest.fixture(scope="module")
def run_on_small(small_data, tmp_path_factory) -> Path:
    from hybridmech.learn.recipe import TrainConfig
    from hybridmech.learn.train import train
    from hybridmech.learn.windows import WindowSpec

    out = tmp_path_factory.mktemp("runs") / "run"
    train(TrainConfig(model="linear", epochs=1, batch_size=64, threads=1, logger="none", device="cpu", spec=WindowSpec(**SPEC)), [small_data], out)
    return out


@pytest.fixture
def edited(tmp_path, small_data) -> Path:
    """A copy of the small file with one value of /data/q changed in a training episode and one
    of /data/q_exact in the test episode."""
    bad = tmp_path / "bad.h5"
    shutil.copyfile(small_data, bad)
    rows = rows_of(bad)
    poke(bad, "q", rows["train"])
    poke(bad, "q_exact", rows["test"])
    return bad


def test_verify_and_every_reader_refuse_one_changed_value(edited, run_on_small, tmp_path):
    rows = rows_of(edited)
    commands = {
        "verify": (["verify", edited.name, "--episodes", "1", "--frames", "5"], None),
        "info": (["info", edited.name], "/data/q "),
        "train": (["train", edited.name, "--model", "linear", "--epochs", "1", "--out", "run"], "/data/q "),
        "export": (["export", edited.name, "--to", "lerobot", "--out", "exported"], None),
        "render": (
            ["render", edited.name, "--episode", str(rows["test"]), "--out", "clip.gif", "--seconds", "0.05", "--width", "64", "--height", "48"],
            "/data/q_exact",
        ),
        "eval": (["eval", str(run_on_small), "--data", edited.name, "--out", "evaluated"], None),
    }
    for name, (args, channel) in commands.items():
        before = snapshot(tmp_path)
        with chdir(tmp_path):
            proc = cli(*args)
        line = assert_clean_failure(proc, "bad.h5", "does not match its checksum", "episode row")
        if channel is not None:
            assert channel in line + " ", (name, line)
        assert snapshot(tmp_path) == before, f"{name} wrote something"


def test_the_api_refuses_one_changed_value(edited):
    import hybridmech
    from hybridmech.data import open_dataset

    rows = rows_of(edited)
    with pytest.raises(UserError, match=r"bad.h5: corrupt dataset: /data/q of episode row .* checksum"):
        hybridmech.WindowDataset(edited, **SPEC)  # the normalizer reads the training episodes
    with open_dataset(edited) as ds:
        with pytest.raises(UserError, match="/data/q_exact .*checksum"):
            ds.episode(rows["test"])
        with pytest.raises(UserError, match="/data/q .*checksum"):
            ds.channel("q")[:]
        with pytest.raises(UserError, match="/data/q .*checksum"):
            ds.channel("q")[int(ds.episodes.start[rows["train"]]) + 17, 1]
        ds.channel("q")[int(ds.episodes.start[rows["test"]]) :][:10]  # an undamaged episode reads
        assert ds.channel("qd")[5:9, 2].shape == (4,) and len(ds.channel("qd")) == ds.channel("qd").shape[0]


@pytest.mark.parametrize("split", ["train", "val", "test"])
def test_training_and_evaluation_check_every_episode_they_window(small_data, run_on_small, tmp_path, split):
    """A changed value in an episode of any split is refused by train, eval and WindowDataset,
    whichever split they read (one pass over the windowed channels at start-up)."""
    import hybridmech

    bad = tmp_path / "bad.h5"
    shutil.copyfile(small_data, bad)
    with h5py.File(bad) as f:
        row = int(np.flatnonzero(f["splits"][split][:])[0])
    poke(bad, "qd", row)
    words = ("bad.h5", "/data/qd ", f"episode row {row} ", "checksum")
    with chdir(tmp_path):
        assert_clean_failure(cli("train", bad.name, "--model", "linear", "--epochs", "1", "--out", "run"), *words)
        assert_clean_failure(cli("eval", str(run_on_small), "--data", bad.name, "--out", "evaluated"), *words)
    assert not (tmp_path / "run").exists() and not (tmp_path / "evaluated").exists()
    for read in ("train", "test"):
        with pytest.raises(UserError, match=f"bad.h5: corrupt dataset: /data/qd of episode row {row} "):
            hybridmech.WindowDataset(bad, split=read, **SPEC)


def test_a_checked_channel_reads_what_h5py_reads(small_data):
    """The checked reads of ``Dataset.channel`` give h5py's values for every kind of index."""
    from hybridmech.data import open_dataset

    with open_dataset(small_data) as ds, h5py.File(small_data) as raw:
        checked, plain = ds.channel("q"), raw["data/q"]
        n = plain.shape[0]
        for key in [slice(None), slice(3, 1500), slice(990, 2010, 7), 5, -1, (slice(10, 20), 2), (Ellipsis, 1), np.array([3, 1200, 3999]), ()]:
            expected = plain[key] if not isinstance(key, np.ndarray) else plain[np.sort(key)]
            assert np.array_equal(np.asarray(checked[key]), expected), key
        assert np.array_equal(checked[n - 5 :], plain[n - 5 :])
        assert np.array_equal(np.asarray(checked), plain[()])


def corrupt_chunk(packed: Path, bad: Path, channel: str = "q") -> None:
    shutil.copyfile(packed, bad)
    with h5py.File(bad) as f:
        chunk = f["data"][channel].id.get_chunk_info(0)
    blob = bytearray(bad.read_bytes())
    for offset in range(chunk.byte_offset + 16, chunk.byte_offset + 64):
        blob[offset] ^= 0xFF
    bad.write_bytes(bytes(blob))


def test_a_damaged_compressed_chunk_is_named_in_one_line(small_data, tmp_path):
    import hybridmech

    with chdir(tmp_path):
        assert cli("pack", small_data, "--out", "packed.h5").returncode == 0
        corrupt_chunk(tmp_path / "packed.h5", tmp_path / "bad.h5")
        for args in (
            ["info", "bad.h5"],
            ["verify", "bad.h5", "--episodes", "1", "--frames", "5"],
            ["train", "bad.h5", "--model", "linear", "--epochs", "1", "--out", "run"],
            ["export", "bad.h5", "--to", "lerobot", "--out", "exported"],
        ):
            before = snapshot(tmp_path)
            assert_clean_failure(cli(*args), "bad.h5", "/data/q ", "episode row", "damaged")
            assert snapshot(tmp_path) == before, args
    with pytest.raises(UserError, match="bad.h5: corrupt dataset: /data/q of episode row .*damaged"):
        hybridmech.WindowDataset(tmp_path / "bad.h5", **SPEC)
