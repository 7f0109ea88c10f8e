"""Compact files: ``pack`` rewrites a finished dataset with chunked, compressed ``/data`` channels.

A generated file keeps every channel contiguous (the workers ``pwrite`` into storage laid out up
front, see ``writer``); a finished file no longer needs that. ``pack`` copies it object by
object: every group, attribute and small dataset as it is (``H5Ocopy``), every ``/data/<channel>``
into chunks of whole frames compressed with a filter every HDF5 reader has built in (deflate
after byte shuffle by default; h5py's ``lzf`` on request). Values are unchanged bit for bit, so
``/checksums/data`` (CRC-32 of each episode's raw bytes per channel) carries over as it is, and
every episode block is checked against it while it is copied: a damaged source is refused, never
packed. ``/checksums/meta`` covers the storage places of ``/data`` (see ``schema``), which
change, so it is recomputed over the new file; ``/complete`` is set last, and the file appears
under its name only when finished (written beside it, then renamed).

Readers need nothing new: h5py decompresses chunks transparently, and ``windows.read_episode``
reads an episode as before (a chunk holds whole frames, so a decimated read decompresses only the
chunks of that episode).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from hybridmech.core import interrupt
from hybridmech.core.errors import UserError
from hybridmech.core.lock import exclusive
from hybridmech.data.reader import open_dataset, read_block
from hybridmech.data.schema import metadata_digest

COMPRESSIONS = ("gzip", "lzf", "none")
CHUNK_BYTES = 1 << 18  # 256 KiB of one channel per chunk: large enough to compress, small enough for HDF5's 1 MiB chunk cache


@dataclass
class Packed:
    """What ``pack`` wrote."""

    path: Path
    bytes_before: int
    bytes_after: int
    compression: str
    level: int | None

    @property
    def ratio(self) -> float:
        """Size before ÷ size after."""
        return self.bytes_before / max(self.bytes_after, 1)


def is_packed(path: str | os.PathLike) -> bool:
    """Whether every ``/data`` channel of the file at ``path`` is chunked and filtered (a packed file)."""
    with h5py.File(path, "r") as f:
        channels = [f["data"][name] for name in f["data"]] if "data" in f else []
        return bool(channels) and all(c.chunks is not None and c.compression is not None for c in channels if c.shape[0])


def _filters(compression: str, level: int | None) -> dict:
    if compression == "gzip":
        return {"compression": "gzip", "compression_opts": 4 if level is None else level, "shuffle": True}
    if compression == "lzf":
        return {"compression": "lzf", "shuffle": True}
    return {}


def pack(
    src: str | os.PathLike, out: str | os.PathLike | None = None, *, compression: str = "gzip", level: int | None = None, on_progress=None
) -> Packed:
    """Rewrite finished dataset ``src`` compactly to ``out`` (default: in place). ``compression``
    is gzip (deflate, level 0–9, default 4), lzf (h5py's own filter: fast, other HDF5 tools need
    a plugin) or none (chunked only). ``on_progress(done, total)`` counts channels."""
    if compression not in COMPRESSIONS:
        raise UserError(f"unknown compression {compression!r}; choose one of: {', '.join(COMPRESSIONS)}")
    if level is not None and (compression != "gzip" or not 0 <= level <= 9):
        raise UserError("a compression level is for gzip only, from 0 (fastest) to 9 (smallest)")
    src = Path(src)
    out = Path(out) if out is not None else src
    if out.is_dir():
        raise UserError(f"{out} is a folder; give a file name such as {out / src.name}")
    if not out.parent.is_dir():
        raise UserError(f"{out}: folder {out.parent} does not exist; create it or choose another `out`")
    if out.name.endswith(".partial"):
        raise UserError(f"{out}: a name ending in .partial marks an unfinished file; choose another `out`")
    tmp = out.with_name(f".{out.name}.packing")
    before = src.stat().st_size if src.exists() else 0
    # one writer per output, before the temporary file is made (or another pack's is touched)
    with exclusive(out, "pack"), open_dataset(src) as ds:  # a one-line error for anything that is not a complete, undamaged file
        try:
            _copy(ds, tmp, _filters(compression, level), on_progress)
            interrupt.check()  # an interrupt that a library callback swallowed: never publish after it
            os.replace(tmp, out)
        except PermissionError:
            tmp.unlink(missing_ok=True)
            raise UserError(f"{out}: not writable; choose another `out`") from None
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
    return Packed(out, before, out.stat().st_size, compression, (4 if level is None else level) if compression == "gzip" else None)


def _copy(ds, tmp: Path, filters: dict, on_progress) -> None:
    source = ds._file  # the raw file: pack copies its objects as they are
    with h5py.File(tmp, "w", libver=("earliest", "v110"), track_order=True) as f:
        _copy_attrs(source, f)
        for name in source:
            if name == "data":
                continue
            source.copy(source[name], f, name=name)
        if "complete" in f:
            f["complete"][()] = 0  # until the copy is finished and checked
        data = f.create_group("data", track_order=True)
        _copy_attrs(source["data"], data)
        channels = list(source["data"])
        for i, name in enumerate(channels):
            _copy_channel(ds, name, data, filters)
            if on_progress is not None:
                on_progress(i + 1, len(channels))
        if "checksums" in f:
            f.flush()
            f["checksums"]["meta"][...] = np.frombuffer(metadata_digest(f), np.uint8)
        f.flush()
        if "complete" in f:
            f["complete"][()] = 1
        f.flush()
    with open(tmp, "rb+") as handle:
        os.fsync(handle.fileno())


def _copy_attrs(src, dst) -> None:
    for key in src.attrs:
        dst.attrs.create(key, src.attrs[key], dtype=src.attrs.get_id(key).dtype)


def _copy_channel(ds, name: str, group, filters: dict) -> None:
    """Copy ``/data/name`` into chunks of whole frames, every episode block checked as every reader
    checks it (``reader.read_block``)."""
    channel = ds._file["data"][name]
    frame_bytes = max(channel.dtype.itemsize * int(np.prod(channel.shape[1:], dtype=np.int64)), 1)
    rows = max(1, min(channel.shape[0], CHUNK_BYTES // frame_bytes))
    chunks = (rows, *channel.shape[1:]) if channel.shape[0] else None
    out = group.create_dataset(name, shape=channel.shape, dtype=channel.dtype, chunks=chunks, **(filters if chunks else {}))
    for key in channel.attrs:
        out.attrs.create(key, channel.attrs[key], dtype=channel.attrs.get_id(key).dtype)
    e = ds.episodes
    covered = 0
    for row in np.argsort(e.start, kind="stable"):
        s, n = int(e.start[row]), int(e.length[row])
        out[s : s + n] = read_block(ds.path, channel, name, int(row), s, n, int(e.index[row]), ds.checksums)
        covered = max(covered, s + n)
    if covered < channel.shape[0]:  # frames outside every episode (none in a finished file): copied as they are
        out[covered:] = channel[covered:]
