"""``hybridmech pack`` and ``gen --pack``: chunked, compressed files with the same values and
checksums, that verify passes, the loader reads, and that train to the same weights bit for bit."""

import shutil

import h5py
import numpy as np
import pytest
import torch

from hybridmech.data import open_dataset
from hybridmech.data.pack import is_packed
from hybridmech.learn.windows import Source, WindowSpec, read_episode
from tests.helpers.cli import assert_one_line_error, run_cli
from tests.helpers.gen import arrays


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    root = tmp_path_factory.mktemp("pack")
    plain, packed = root / "plain.h5", root / "packed.h5"
    proc = run_cli("gen", "--dof", "6", "--episodes", "5", "--duration", "2", "--workers", "1", "--out", plain)
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("pack", plain, "--out", packed)
    assert proc.returncode == 0, proc.stderr
    assert "smaller" in proc.stdout
    return plain, packed


def test_same_values_same_checksums_smaller_file(pair):
    plain, packed = pair
    assert not is_packed(plain) and is_packed(packed)
    assert packed.stat().st_size < 0.8 * plain.stat().st_size
    a, b = arrays(plain), arrays(packed)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    with h5py.File(plain) as f, h5py.File(packed) as g:
        assert np.array_equal(f["checksums/data"][:], g["checksums/data"][:])  # the CRCs carry over
        assert dict(f.attrs).keys() == dict(g.attrs).keys() and all(np.array_equal(f.attrs[k], g.attrs[k]) for k in f.attrs)
        assert f["configs/1/mjcf"][()] == g["configs/1/mjcf"][()]
        assert all(g["data"][k].compression == "gzip" and g["data"][k].shuffle for k in g["data"])
        assert g["complete"][()] == 1
    with open_dataset(packed) as ds:  # the metadata digest of the new layout checks on open
        assert ds.check_data() == 5 * len(ds.schema)


def test_verify_passes_and_the_loader_reads_both_forms(pair):
    plain, packed = pair
    proc = run_cli("verify", packed, "--episodes", "2", "--frames", "5")
    assert proc.returncode == 0, proc.stderr
    assert "all checks passed" in proc.stdout
    spec = WindowSpec(t_in=20, horizon=10, track="commanded")
    a, b = Source.open(plain), Source.open(packed)
    for row in range(5):
        x, y = read_episode(a, row, spec, {"kinematics", "physics"}), read_episode(b, row, spec, {"kinematics", "physics"})
        assert x.keys() == y.keys() and all(np.array_equal(x[k], y[k], equal_nan=True) for k in x)  # tau_bar has NaN at the episode ends


def test_training_on_the_packed_file_gives_the_same_weights(pair, tmp_path):
    weights = []
    for data in pair:
        run = tmp_path / data.stem
        proc = run_cli("train", data, "--model", "linear", "--epochs", "1", "--seed", "3", "--device", "cpu", "--out", run)
        assert proc.returncode == 0, proc.stderr
        weights.append(torch.load(run / "last.pt", weights_only=True)["state_dict"])
    assert weights[0].keys() == weights[1].keys()
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])


def test_in_place_repack_and_refusals(pair, tmp_path):
    plain, _ = pair
    copy = tmp_path / "copy.h5"
    shutil.copy(plain, copy)
    proc = run_cli("pack", copy, "--compression", "lzf")
    assert proc.returncode == 0, proc.stderr
    assert is_packed(copy) and not list(tmp_path.glob(".*packing"))
    with open_dataset(copy) as ds:
        assert ds.check_data() is not None
    assert_one_line_error(run_cli("pack", tmp_path / "missing.h5"), "no such dataset")
    assert_one_line_error(run_cli("pack", copy, "--compression", "lzf", "--level", "3"), "gzip only")
    damaged = tmp_path / "damaged.h5"
    shutil.copy(plain, damaged)
    with h5py.File(plain) as f:
        offset = f["data/q"].id.get_offset()
    with open(damaged, "r+b") as handle:  # flip bytes inside /data/q: the CRC of episode 0 no longer matches
        handle.seek(offset + 64)
        handle.write(b"\xff" * 8)
    assert_one_line_error(run_cli("pack", damaged, "--out", tmp_path / "never.h5"), "does not match its checksum")
    assert not (tmp_path / "never.h5").exists()


def test_gen_pack_packs_at_the_end(tmp_path):
    out = tmp_path / "g.h5"
    proc = run_cli("gen", "--dof", "6", "--episodes", "3", "--duration", "1.5", "--workers", "1", "--out", out, "--pack")
    assert proc.returncode == 0, proc.stderr
    assert "packed" in proc.stdout and is_packed(out)
    again = run_cli("gen", "--dof", "6", "--episodes", "3", "--duration", "1.5", "--workers", "1", "--out", out, "--pack")
    assert again.returncode == 0 and "already complete" in again.stdout and "packed already" in again.stdout
