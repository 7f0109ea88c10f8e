"""Reading a dataset: ``open_dataset`` validates a finished file and returns a ``Dataset``, whose
typed accessors (episode table, channels, configuration models, actuators, splits, statistics)
are what the rest of hybridmech reads; ``bulk_reader`` is the per-process lazy reader of the
training loaders. Both hand out numpy arrays and plain values, never an h5py object.

Every read of ``/data`` goes through ``read_block``: it reads whole episode rows of a channel and
compares each with its CRC-32 in ``/checksums/data`` (a zlib CRC runs at GB/s, so the check costs
next to nothing beside the read), and turns a chunk that HDF5 cannot decode (a damaged
compressed chunk of a packed file) into the same one-line error. ``Dataset.episode``,
``Dataset.channel`` (a ``CheckedChannel``) and ``Bulk.episode`` use it, so export, render,
report, info, training, evaluation and ``WindowDataset`` never use a changed value without a
word. Cached read handles are keyed by the file's identity (device, inode, mtime, size), not its
path: a file replaced at the same path is a new file."""

from __future__ import annotations

import contextlib
import json
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.data.schema import FORMAT, FORMAT_VERSION, REQUIRED_ATTRS, STATUS, h5_reason, metadata_digest
from hybridmech.sim.channels import REFERENCE_CHANNELS


@dataclass
class Episodes:
    index: np.ndarray
    config: np.ndarray
    seed: np.ndarray
    status: np.ndarray
    start: np.ndarray
    length: np.ndarray
    family: list[str]
    reason: list[str]

    @property
    def valid(self) -> np.ndarray:
        return self.status == STATUS["ok"]


class Dataset:
    """A complete, validated hybridmech file (``open_dataset``). Reads lazily through h5py."""

    def __init__(self, path: Path, handle: h5py.File):
        self.path, self._file = path, handle  # h5py stays behind this door: every accessor returns numpy arrays and plain values
        a = handle.attrs
        self.attrs = dict(a)
        self.joint_names = json.loads(a["joint_names"])
        self.actuated = np.array(json.loads(a["actuated"]), bool)
        self.loops = json.loads(a["loops"])
        self.frames_per_episode = int(a["frames_per_episode"])
        self.schema = json.loads(handle["schema"][()])
        t = handle["episodes"]
        self.episodes = Episodes(
            t["index"][:],
            t["config"][:],
            t["seed"][:],
            t["status"][:],
            t["start"][:],
            t["length"][:],
            [s.decode() for s in t["family"][:]],
            [s.decode() for s in t["reason"][:]],
        )

    @property
    def joints(self) -> int:
        return len(self.joint_names)

    @property
    def format_minor(self) -> int:
        """The file's format minor version (0 for files written before minors existed)."""
        return int(self.attrs.get("format_minor", 0))

    @property
    def has_reference(self) -> bool:
        """Whether the file logs the reference motion (``q_ref``, ``qd_ref``, ``qdd_ref``: format minor 1)."""
        return all(name in self._file["data"] for name in REFERENCE_CHANNELS)

    def channel(self, name: str) -> CheckedChannel:
        """``/data/name`` as an h5py-like dataset whose reads are checked against the stored
        CRC-32s (``CheckedChannel``)."""
        return CheckedChannel(self, name)

    @property
    def checksums(self) -> Checksums:
        """The file's ``/checksums/data`` table (read once)."""
        if "_checksums" not in self.__dict__:
            self.__dict__["_checksums"] = Checksums.of(self._file)
        return self.__dict__["_checksums"]

    def read(self, name: str, row: int) -> np.ndarray:
        """Channel ``name`` of episode table row ``row``, (K, ...), checked (``read_block``)."""
        e = self.episodes
        return read_block(self.path, self._file["data"][name], name, row, int(e.start[row]), int(e.length[row]), int(e.index[row]), self.checksums)

    def episode(self, row: int, names=None) -> dict[str, np.ndarray]:
        """Every (or the named) channel of episode table row ``row``, (K, ...) arrays, each
        checked against its CRC-32."""
        names = names or [c["name"] for c in self.schema]
        return {name: self.read(name, row) for name in names}

    def split(self, name: str) -> np.ndarray:
        return self._file["splits"][name][:].astype(bool)

    def config_mjcf(self, k: int) -> str:
        value = self._file["configs"][str(k)]["mjcf"][()]
        return value.decode() if isinstance(value, bytes) else value

    def config_attrs(self, k: int) -> dict:
        """Configuration ``k``'s attributes as plain values: ``config_id``, and ``perturbations``
        and ``link_lengths`` parsed from their JSON (absent keys are left out)."""
        attrs = self._file["configs"][str(k)].attrs
        out = {key: str(attrs[key]) for key in ("config_id",) if key in attrs}
        return out | {key: json.loads(attrs[key]) for key in ("perturbations", "link_lengths") if key in attrs}

    def config_home(self, k: int) -> np.ndarray:
        """(nq,) configuration ``k``'s assembled home pose."""
        return self._file["configs"][str(k)]["home"][:]

    def config_model(self, k: int, *, source: str = "mjcf"):
        """The compiled model of configuration ``k``, rebuilt from the file alone.

        ``source="mjcf"`` compiles the stored MJCF text (numbers printed in decimal: the model
        agrees to ~1e-16 relative); ``"mjb"`` loads MuJoCo's binary copy, bit-identical to the
        model that generated the data. MJCF that names mesh files falls back to the binary.
        """
        import tempfile

        import mujoco

        if source == "mjcf":
            try:
                return mujoco.MjModel.from_xml_string(self.config_mjcf(k))
            except ValueError:
                pass
        with tempfile.NamedTemporaryFile(suffix=".mjb") as tmp:
            tmp.write(self._file["configs"][str(k)]["mjb"][:].tobytes())
            tmp.flush()
            return mujoco.MjModel.from_binary_path(tmp.name)

    def actuator_indices(self, model) -> np.ndarray:
        """(na,) the actuator of ``model`` (a configuration's) driving each logged actuated joint,
        in the order of the ``ctrl_cmd`` and ``ctrl_applied`` columns."""
        if "actuator_ids" in self.attrs:  # files that name the actuators (a tendon motor has no joint of its own)
            return np.array(json.loads(self.attrs["actuator_ids"]), dtype=int)
        by_joint = {model.joint(model.actuator_trnid[a, 0]).name: a for a in range(model.nu)}
        return np.array([by_joint[name] for name in json.loads(self.attrs["actuator_joints"])], dtype=int)

    @property
    def configs(self) -> int:
        return len(self._file["configs"])

    def episodes_per_config(self) -> np.ndarray:
        """(configs,) the number of written (valid) episodes of each structural configuration."""
        e = self.episodes
        return np.bincount(e.config[e.valid].astype(int), minlength=self.configs)

    def check_data(self, on_progress=None) -> int | None:
        """Compare every episode of every /data channel with its stored CRC-32 (reads the whole
        file, one episode of one channel at a time). Returns the number of checked
        (episode, channel) pairs, None for a file written before checksums; raises a one-line
        UserError naming the first damaged channel and episode."""
        if "checksums" not in self._file:
            return None
        names = list(self.checksums.columns)
        e = self.episodes
        for c, name in enumerate(names):
            for row in range(len(e.index)):
                self.read(name, row)
            if on_progress:
                on_progress(c + 1, len(names))
        return len(names) * len(e.index)

    def stats(self, channel: str) -> dict[str, np.ndarray]:
        g = self._file["stats"][channel]
        return {k: g[k][()] for k in ("mean", "std", "min", "max")}

    def close(self) -> None:
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_dataset(path: str | Path) -> Dataset:
    """Open and validate a dataset; a one-line UserError for anything that is not a complete
    hybridmech file of this format version (any minor: a file of an earlier minor lacks only the
    channels added since, see ``Dataset.has_reference``)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such dataset")
    if not path.is_file():  # a folder, a FIFO or a device: opening a FIFO would block for ever
        raise UserError(f"{path}: not a regular file; give a dataset file written by hybridmech gen")
    if path.name.endswith(".partial"):
        raise UserError(f"{path}: incomplete dataset (a generation run in progress or interrupted); rerun the same gen command to finish it")
    with contextlib.suppress(OSError):
        forget_stale(file_identity(path))
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise UserError(f"{path}: not a readable HDF5 file ({h5_reason(exc)}); it may be truncated or corrupt: regenerate it") from None
    try:
        if handle.attrs.get("format") != FORMAT:
            raise UserError(f"{path}: not a hybridmech dataset (no format attribute {FORMAT!r})")
        version = int(handle.attrs.get("format_version", -1))
        if version != FORMAT_VERSION:
            raise UserError(
                f"{path}: dataset format version {version}, this hybridmech reads version {FORMAT_VERSION}; regenerate it or use a matching hybridmech"
            )
        if "complete" not in handle or int(handle["complete"][()]) != 1:
            raise UserError(f"{path}: incomplete dataset (its generation did not finish); rerun the gen command that made it")
        for required in ("schema", "episodes", "data", "configs", "stats", "splits"):
            if required not in handle:
                raise UserError(f"{path}: corrupt dataset: /{required} is missing; regenerate it")
        for required in REQUIRED_ATTRS:
            if required not in handle.attrs:
                raise UserError(f"{path}: corrupt dataset: root attribute {required!r} is missing; regenerate it")
        dataset = Dataset(path, handle)
        expected = len(dataset.episodes.index) * dataset.frames_per_episode
        for column in dataset.schema:
            if column["name"] not in handle["data"]:
                raise UserError(f"{path}: corrupt dataset: /data/{column['name']} is missing; regenerate it")
            if handle["data"][column["name"]].shape[0] != expected:
                raise UserError(
                    f"{path}: corrupt dataset: /data/{column['name']} has {handle['data'][column['name']].shape[0]} frames, expected {expected}"
                )
        # files written before checksums have none
        if "checksums" in handle and handle["checksums"]["meta"][:].tobytes() != metadata_digest(handle):
            raise UserError(
                f"{path}: corrupt dataset: its metadata does not match the checksum written with it (damaged, or edited after generation: "
                "annotations belong in attributes named user.* or under the /user group); regenerate it"
            )
        return dataset
    except UserError:
        handle.close()
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError, IndexError, json.JSONDecodeError) as exc:
        # what h5py and the decoders raise on damaged metadata ("incorrect metadata checksum" is
        # a RuntimeError, a bad object header a KeyError, a bad heap an OSError)
        handle.close()
        raise UserError(f"{path}: corrupt dataset ({h5_reason(exc)}); regenerate it") from None


@dataclass
class Checksums:
    """``/checksums/data``: the CRC-32 of every (episode row, channel) block; ``None`` stored for
    a file written before checksums."""

    stored: np.ndarray | None
    columns: dict[str, int]

    @classmethod
    def of(cls, handle: h5py.File) -> Checksums:
        if "checksums" not in handle or "data" not in handle["checksums"]:
            return cls(None, {})
        table = handle["checksums"]["data"]
        return cls(table[:], {name: c for c, name in enumerate(json.loads(table.attrs["channels"]))})


def read_block(path, channel: h5py.Dataset, name: str, row: int, start: int, length: int, episode: int, sums: Checksums) -> np.ndarray:
    """Frames ``start : start + length`` of ``channel`` (``/data/name``), the whole of episode
    table row ``row``, compared with its stored CRC-32: the one check every reader of ``/data``
    goes through (``verify`` and ``check_data`` too). A one-line UserError naming the file, the
    channel and the episode when the bytes differ or HDF5 cannot decode them."""
    where = f"{path}: corrupt dataset: /data/{name} of episode row {row} (episode {episode})"
    try:
        block = channel[start : start + length]
    except (OSError, RuntimeError, ValueError, KeyError) as exc:  # a damaged compressed chunk: the filter fails
        raise UserError(f"{where} cannot be read: a damaged chunk ({h5_reason(exc)}); regenerate it") from None
    column = sums.columns.get(name)
    if sums.stored is not None and column is not None:
        block = np.ascontiguousarray(block)
        if zlib.crc32(block) != int(sums.stored[row, column]):
            raise UserError(f"{where} does not match its checksum; the file is damaged or was edited: regenerate it")
    return block


class CheckedChannel:
    """``/data/name`` of a ``Dataset`` read like an h5py dataset (``channel[a:b]``,
    ``channel[:, j]``, ``channel[frames]``, ``shape``, ``dtype``, ``len``), every read rounded out to
    the whole episode rows it touches and checked (``read_block``)."""

    def __init__(self, ds: Dataset, name: str):
        self._ds, self._name, self._h5 = ds, name, ds._file["data"][name]

    @property
    def shape(self) -> tuple[int, ...]:
        return self._h5.shape

    @property
    def dtype(self) -> np.dtype:
        return self._h5.dtype

    @property
    def ndim(self) -> int:
        return self._h5.ndim

    def __len__(self) -> int:
        return len(self._h5)

    def __array__(self, dtype=None, copy=None):
        value = self[()]
        return value if dtype is None else value.astype(dtype)

    def __getitem__(self, key):
        h5, frames = self._h5, self._h5.shape[0]
        parts = key if isinstance(key, tuple) else (key,)
        first, rest = (parts[0], parts[1:]) if parts and parts[0] is not Ellipsis else (slice(None), parts)
        if isinstance(first, slice):
            lo, hi, step = first.indices(frames)
            touched = range(lo, hi, step)
            if len(touched) == 0:
                return h5[key]
            lo, hi = min(touched[0], touched[-1]), max(touched[0], touched[-1]) + 1
        elif isinstance(first, int | np.integer):
            index = int(first) + (frames if int(first) < 0 else 0)
            lo, hi = index, index + 1
        else:
            index = np.asarray(first)
            if index.dtype == bool:
                index = np.flatnonzero(index)
            if index.size == 0:
                return h5[key]
            index = np.where(index < 0, index + frames, index)
            lo, hi = int(index.min()), int(index.max()) + 1
        if lo < 0 or hi > frames:
            return h5[key]  # h5py's own IndexError
        e, sums = self._ds.episodes, self._ds.checksums
        rows = np.flatnonzero((e.start < hi) & (e.start + e.length > lo))
        rows = rows[np.argsort(e.start[rows], kind="stable")]
        base = int(e.start[rows[0]]) if len(rows) else lo
        end = int((e.start[rows] + e.length[rows]).max()) if len(rows) else hi
        if len(rows) == 0 or base > lo or end < hi:  # frames outside every episode (none in a finished file)
            return h5[key]
        blocks = [read_block(self._ds.path, h5, self._name, int(r), int(e.start[r]), int(e.length[r]), int(e.index[r]), sums) for r in rows]
        whole = np.concatenate(blocks) if len(blocks) > 1 else blocks[0]
        if isinstance(first, slice):
            head, tail = touched[0] - base, touched[-1] - base
            local = slice(head, tail + 1, touched.step) if touched.step > 0 else slice(head, tail - 1 if tail > 0 else None, touched.step)
        elif isinstance(first, int | np.integer):
            local = lo - base
        else:
            local = index - base
        return whole[(local, *rest)]


def file_identity(path: str | os.PathLike) -> tuple[int, int, int, int]:
    """(device, inode, mtime in ns, size): what tells a file apart from one replaced at its path."""
    st = os.stat(path)
    return (st.st_dev, st.st_ino, st.st_mtime_ns, st.st_size)


class Bulk:
    """A finished file's read handle in this process, with its episode table and checksums."""

    def __init__(self, path: str, handle: h5py.File):
        self.path, self._file, self._data = path, handle, handle["data"]
        t = handle["episodes"]
        self.start, self.length, self.index = t["start"][:], t["length"][:], t["index"][:]
        self.checksums = Checksums.of(handle)
        self.verified: set[tuple[str, int]] = set()  # (channel, row) blocks this process has checked
        self._channels: dict[str, h5py.Dataset] = {}

    def __contains__(self, name: str) -> bool:
        return name in self._data

    def check(self, name: str, row: int) -> None:
        """Check channel ``name`` of episode table row ``row`` against its CRC-32 unless this process
        already has (a one-line UserError when it does not match)."""
        if (name, row) not in self.verified:
            self.episode(name, row)

    def episode(self, name: str, row: int, step: int = 1) -> np.ndarray:
        """Every ``step``-th frame of channel ``name`` of episode table row ``row``, from its first.
        The whole block is read and checked (``read_block``) the first time this process reads
        it: the handle is of this very file (``file_identity``), which a finished dataset never
        changes, so a block that matched once (the normalizer's read of a training episode; the
        lazy loader's epochs) is read again unchecked, and only the frames asked for."""
        start, length = int(self.start[row]), int(self.length[row])
        if (name, row) in self.verified:
            try:
                return self._channel(name)[start : start + length : step]
            except (OSError, RuntimeError, ValueError, KeyError):
                self.verified.discard((name, row))  # the damage is named by the checked read below
        block = read_block(self.path, self._channel(name), name, row, start, length, int(self.index[row]), self.checksums)
        self.verified.add((name, row))
        return block[::step]

    def _channel(self, name: str) -> h5py.Dataset:
        """``/data/name``, looked up once (a group lookup costs more than a small read)."""
        if name not in self._channels:
            self._channels[name] = self._data[name]
        return self._channels[name]


def bulk_reader(path: str | os.PathLike, identity: tuple | None = None) -> Bulk:
    """The ``Bulk`` reader of a finished file, opened once per process and kept open: the
    training loaders' workers read windows through it. Keyed by the file's identity
    (``file_identity``), not its path, so a file replaced at the same path is opened anew; with
    ``identity`` (what the caller read the file's metadata from) a file that is no longer that
    one is refused in one line instead of read with the old file's episode table. A handle
    never crosses a fork (h5py's must not): a forked child opens its own on first use."""
    path = str(path)
    try:
        now = file_identity(path)
    except OSError:
        raise UserError(f"{path}: the dataset is gone (deleted or moved while it was in use); restore it and rerun") from None
    if identity is not None and tuple(identity) != now:
        key = (path, tuple(identity))
        pid, reader = _BULK.get(key, (None, None))
        if pid == os.getpid():
            return reader  # still open on the file the caller read: its data match its metadata
        raise UserError(f"{path} changed since it was opened (replaced or regenerated while in use); rerun to read the file as it is now")
    key = (path, now)
    pid, reader = _BULK.get(key, (None, None))
    if pid != os.getpid():
        forget_stale(now)
        try:
            handle = h5py.File(path, "r")
        except OSError as exc:
            raise UserError(f"{path}: not a readable HDF5 file ({h5_reason(exc)}); it may be truncated or corrupt: regenerate it") from None
        if file_identity(path) != now:  # replaced between the stat and the open
            handle.close()
            raise UserError(f"{path} changed while it was being opened (replaced or regenerated); rerun")
        reader = Bulk(path, handle)
        _BULK[key] = (os.getpid(), reader)
    return reader


def forget_stale(now: tuple) -> None:
    """Close this process's handles on the file ``now`` (an identity) names that were opened
    before it was rewritten in place (same device and inode, another mtime or size): HDF5 would
    otherwise hand a new open of it the old handle's cached state."""
    for key, (pid, reader) in list(_BULK.items()):
        if key[1][:2] == now[:2] and key[1] != now:
            if pid == os.getpid():
                with contextlib.suppress(Exception):
                    reader._file.close()
            del _BULK[key]


_BULK: dict[tuple[str, tuple], tuple[int, Bulk]] = {}
