"""Issue 7.3: damaged, edited and foreign files handed to every command that reads a dataset.

Each gives one line naming the file and the problem, a non-zero exit and no traceback, and
writes nothing (the folder, the bad file included, is byte for byte what it was). A damaged
file is never accepted as if it were intact: a command may only succeed when what the file
holds is unchanged (a flipped byte in unused HDF5 slack changes nothing).
"""

from __future__ import annotations

import random
import shutil
from contextlib import chdir
from pathlib import Path

import h5py
import numpy as np
import pytest

from tests.helpers.faults import assert_clean_failure, cli, contents, gen_args, run, snapshot, write_scenario

READERS = {
    "info": lambda f: ["info", f],
    "verify": lambda f: ["verify", f, "--episodes", "1", "--frames", "5"],
    "render": lambda f: ["render", f, "--out", "clip.gif", "--seconds", "0.05", "--width", "64", "--height", "48"],
}


def regions(path: Path) -> dict[str, list[tuple[int, int]]]:
    """Byte ranges of the file: the bulk /data storage, the other datasets' storage, and the
    rest (superblock, object headers, heaps, B-trees, slack)."""
    found = {"data": [], "datasets": []}
    with h5py.File(path, "r") as f:

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset) and obj.id.get_offset() is not None:
                found["data" if name.startswith("data/") else "datasets"].append((obj.id.get_offset(), obj.id.get_storage_size()))

        f.visititems(visit)
    covered = np.zeros(path.stat().st_size, bool)
    for start, size in found["data"] + found["datasets"]:
        covered[start : start + size] = True
    found["metadata"] = [(int(i), 1) for i in np.flatnonzero(~covered)]
    return found


def damaged(folder: Path, source: Path, how) -> Path:
    bad = folder / "bad.h5"
    shutil.copyfile(source, bad)
    how(bad)
    return bad


def check_refused_or_unchanged(folder: Path, bad: Path, original: Path, commands=READERS, *words):
    """Run every reader; each either fails cleanly naming the file (and ``words``) and writes
    nothing, or succeeds on a file whose contents are those of ``original``. Returns the
    readers that failed."""
    failed = []
    for name, args in commands.items():
        before = snapshot(folder)
        with chdir(folder):
            proc = cli(*args(bad.name))
        if proc.returncode == 0:
            assert _same_contents(bad, original), f"{name} accepted a changed file"
            (folder / "clip.gif").unlink(missing_ok=True)  # what render writes on success
        else:
            assert_clean_failure(proc, bad.name, *words)
            failed.append(name)
        assert snapshot(folder) == before, f"{name} wrote into the folder, or changed the file"
    return failed


def _same_contents(a: Path, b: Path) -> bool:
    try:
        x, y = contents(a), contents(b)
    except Exception:
        return False
    return x.keys() == y.keys() and all(np.asarray(x[k]).tobytes() == np.asarray(y[k]).tobytes() for k in x)


@pytest.mark.parametrize("where", [0, 7, 100, 2048, "last-metadata", "mid-data", "end-1"])
def test_truncated(tmp_path, small_data, where):
    size = small_data.stat().st_size
    offset = {"last-metadata": regions(small_data)["data"][0][0] - 1, "mid-data": size // 2, "end-1": size - 1}.get(where, where)
    bad = damaged(tmp_path, small_data, lambda p: p.write_bytes(p.read_bytes()[:offset]))
    failed = check_refused_or_unchanged(tmp_path, bad, small_data)
    assert failed == list(READERS), "a truncated file was read"


@pytest.mark.parametrize("region", ["superblock", "metadata", "datasets", "data"])
def test_flipped_bytes(tmp_path, small_data, region):
    """Seeded single-bit flips and whole-byte flips in each region of the file."""
    rng = random.Random(f"flip-{region}")
    spans = regions(small_data)
    spans["superblock"] = [(0, 96)]
    original = small_data.read_bytes()
    refused = 0
    flips = {"metadata": 12, "superblock": 8}.get(region, 5)  # about half the metadata bytes are unused slack
    for k in range(flips):
        start, size = rng.choice(spans[region])
        offset = start + rng.randrange(size)
        mask = 0xFF if k % 2 else 1 << rng.randrange(8)
        blob = bytearray(original)
        blob[offset] ^= mask
        bad = damaged(tmp_path, small_data, lambda p, blob=blob: p.write_bytes(bytes(blob)))
        commands = READERS if region != "data" else {"verify": READERS["verify"]}
        refused += bool(check_refused_or_unchanged(tmp_path, bad, small_data, commands))
    assert refused >= (flips if region in ("datasets", "data") else 1), f"only {refused} of {flips} flips were noticed"


def _del(path):
    def edit(p):
        with h5py.File(p, "r+") as f:
            del f[path]

    return edit


def _del_attr(name):
    def edit(p):
        with h5py.File(p, "r+") as f:
            del f.attrs[name]

    return edit


def _set_attr(name, value):
    def edit(p):
        with h5py.File(p, "r+") as f:
            f.attrs[name] = value

    return edit


def _poke(path, index, delta):
    def edit(p):
        with h5py.File(p, "r+") as f:
            f[path][index] = f[path][index] + delta

    return edit


def _incomplete(p):
    with h5py.File(p, "r+") as f:
        f["complete"][()] = 0


def _shorter_q(p):
    with h5py.File(p, "r+") as f:
        q = f["data/q"][:-5]
        del f["data/q"]
        f["data"].create_dataset("q", data=q)


EDITS = {
    "no /data/q": (_del("data/q"), ["/data/q", "missing"]),
    "no /episodes/start": (_del("episodes/start"), ["corrupt"]),
    "no /stats": (_del("stats"), ["/stats", "missing"]),
    "no /configs/0/mjcf": (_del("configs/0/mjcf"), ["corrupt"]),
    "no /checksums/meta": (_del("checksums/meta"), ["corrupt"]),
    "no attribute joint_names": (_del_attr("joint_names"), ["joint_names", "missing"]),
    "no attribute format": (_del_attr("format"), ["not a hybridmech dataset"]),
    "no attribute format_version": (_del_attr("format_version"), ["format version"]),
    "format_version 2": (_set_attr("format_version", 2), ["format version 2", "reads version 1"]),
    "format_version 0": (_set_attr("format_version", 0), ["format version 0"]),
    "format_version text": (_set_attr("format_version", "one"), ["corrupt"]),
    "cycle_s edited": (_set_attr("cycle_s", 0.002), ["checksum"]),
    "stats edited": (_poke("stats/q/mean", 0, 1.0), ["checksum"]),
    "episode table edited": (_poke("episodes/config", 0, 1), ["checksum"]),
    "q shortened": (_shorter_q, ["/data/q", "frames"]),
    "complete = 0": (_incomplete, ["incomplete"]),
}


@pytest.mark.parametrize("edit", list(EDITS))
def test_edited_with_h5py(tmp_path, small_data, edit):
    how, words = EDITS[edit]
    bad = damaged(tmp_path, small_data, how)
    failed = check_refused_or_unchanged(tmp_path, bad, small_data, READERS, *words)
    assert failed == list(READERS)


def test_a_data_value_edited_is_caught_by_verify(tmp_path, small_data):
    """The bulk data is not hashed on every open (that would read the whole file); verify
    checks every byte of it against the per-episode CRC-32s."""
    bad = damaged(tmp_path, small_data, _poke("data/qd_exact", (1500, 2), 1e-9))
    with chdir(tmp_path):
        assert cli("info", bad.name).returncode == 0
        assert_clean_failure(cli(*READERS["verify"](bad.name)), "bad.h5", "/data/qd_exact", "episode row 1", "checksum")


@pytest.mark.parametrize("kind", ["missing", "empty", "text", "directory", "other-hdf5", "partial-name", "bare-hybridmech-attr"])
def test_not_a_dataset(tmp_path, small_data, kind):
    name = {"directory": "bad.h5", "partial-name": "bad.h5.partial"}.get(kind, "bad.h5")
    bad = tmp_path / name
    if kind == "empty":
        bad.write_bytes(b"")
    elif kind == "text":
        bad.write_text("episode,q\n0,1.0\n")
    elif kind == "directory":
        bad.mkdir()
    elif kind == "other-hdf5":
        with h5py.File(bad, "w") as f:
            f["x"] = np.arange(3)
    elif kind == "partial-name":
        shutil.copyfile(small_data, bad)
    elif kind == "bare-hybridmech-attr":
        with h5py.File(bad, "w") as f:
            f.attrs["format"], f.attrs["format_version"] = "hybridmech.dataset", 1
            f["complete"] = np.uint8(1)
    words = {"missing": ["no such dataset"], "partial-name": ["incomplete"], "other-hdf5": ["not a hybridmech dataset"]}.get(kind, [])
    for command, args in READERS.items():
        before = snapshot(tmp_path)
        with chdir(tmp_path):
            proc = cli(*args(name))
        assert snapshot(tmp_path) == before, command
        assert_clean_failure(proc, name, *words)


def test_gen_refuses_to_touch_a_damaged_output(tmp_path, small_data):
    """gen pointed at a damaged file of the same name: refused, the file left as it is."""
    write_scenario(tmp_path, "small")
    bad = tmp_path / "data.h5"
    raw = small_data.read_bytes()
    bad.write_bytes(raw[: len(raw) // 2])
    before = snapshot(tmp_path)
    with chdir(tmp_path):
        proc = cli(*gen_args())
    assert_clean_failure(proc, "data.h5", "already exists", "not a usable dataset")
    assert snapshot(tmp_path) == before


def test_gen_refuses_a_damaged_partial(tmp_path, small_data):
    """A resumable run whose OUT.partial was damaged (here: truncated) is refused, not finished
    into a broken file."""
    write_scenario(tmp_path, "kill")
    proc = run(gen_args(), tmp_path, inject=("before-journal:3", "KILL"))
    assert proc.returncode == -9
    partial = tmp_path / "data.h5.partial"
    partial.write_bytes(partial.read_bytes()[:4096])
    before = snapshot(tmp_path)
    # the killed run's lock file (its flock died with it): the refusing run takes it over and removes it
    before.pop("data.h5.lock", None)
    with chdir(tmp_path):
        proc = cli(*gen_args())
    assert_clean_failure(proc, "data.h5.partial", "damaged", "delete it")
    assert snapshot(tmp_path) == before


def test_end_to_end_one_line_from_a_fresh_process(tmp_path, small_data):
    """The same as users see it: a subprocess, stderr exactly one line."""
    bad = damaged(tmp_path, small_data, lambda p: p.write_bytes(p.read_bytes()[: p.stat().st_size // 3]))
    for command in ("info", "verify"):
        before = snapshot(tmp_path)
        assert_clean_failure(run([command, bad.name], tmp_path), "bad.h5", "truncated")
        assert snapshot(tmp_path) == before
