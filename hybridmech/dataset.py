"""The HDF5 dataset: layout, crash-safe writing, reading and validation.

The full layout is in ``docs/format.md``. In short: every per-frame channel of ``schema.py`` is
one contiguous dataset ``/data/<channel>`` of shape (E·K, ...), episode e holding frames
[e·K, (e+1)·K); ``/episodes/*`` is the episode table, ``/configs/<n>/`` the compiled model of
each structural configuration, ``/stats/<channel>/{mean,std,min,max}`` exact statistics over all
valid frames, ``/splits/<name>`` boolean masks over episodes.

Writing is designed so that a kill at any moment loses at most the episodes in flight:

- ``create`` lays out every object of the file up front, with its storage allocated, and
  closes it: the HDF5 metadata is never touched again.
- Workers write their episodes' bytes straight into that storage with ``os.pwrite``; a journal
  beside the file (``OUT.partial.journal``) records each finished chunk after its data is synced.
- ``finalize`` writes the episode table, statistics and splits the same way, then the
  checksums, then the one ``/complete`` byte, then renames ``OUT.partial`` to ``OUT``.

A file whose ``/complete`` byte is 0, or that is still named ``*.partial``, is refused by
``open_dataset`` as incomplete. ``/checksums`` guards a finished file against damage:
``meta`` (SHA-256 of everything but the bulk ``/data`` contents) is checked on every open,
``data`` (a CRC-32 per episode and channel, computed by the workers as they write) by
``Dataset.check_data`` (``hybridmech verify``).
"""

from __future__ import annotations

import hashlib
import json
import os
import zlib
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from hybridmech import __version__
from hybridmech.errors import UserError
from hybridmech.schema import CHANNELS, frame_shape

FORMAT = "hybridmech.dataset"
FORMAT_VERSION = 1
STATUS = {"pending": 0, "ok": 1, "diverged": 2}
REASON_BYTES = 240
FAMILY_BYTES = 32


@dataclass(frozen=True)
class Layout:
    """Where every channel's bytes live in a created file."""

    frames_per_episode: int
    episodes: int
    offsets: dict[str, int]  # dataset -> byte offset of its contiguous storage
    frame_bytes: dict[str, int]  # channel -> bytes per frame
    dtypes: dict[str, str]


def _dtype(channel: str) -> np.dtype:
    return np.dtype("u1") if channel == "dropped" else np.dtype("<f8")


def frame_bytes(mechanism) -> int:
    """Bytes of one logged frame of ``mechanism``, every channel."""
    sizes = {"joints": mechanism.model.njnt, "actuators": len(mechanism.actuated_dofs), "loops": len(mechanism.loops)}
    return sum(int(np.prod(frame_shape(c, **sizes), dtype=np.int64)) * _dtype(c.name).itemsize for c in CHANNELS)


def _allocated(group: h5py.Group, name: str, shape: tuple[int, ...], dtype) -> h5py.Dataset:
    """A contiguous dataset whose storage exists now (so its byte offset is fixed)."""
    dcpl = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
    dcpl.set_alloc_time(h5py.h5d.ALLOC_TIME_EARLY)
    dcpl.set_fill_time(h5py.h5d.FILL_TIME_NEVER)
    space = h5py.h5s.create_simple(shape if shape else (), shape if shape else ())
    tid = h5py.h5t.py_create(np.dtype(dtype), logical=True)
    return h5py.Dataset(h5py.h5d.create(group.id, name.encode(), tid, space, dcpl=dcpl))


def create(path: Path, *, mechanism, configs, scenario, episodes: int, command: str, attrs: dict | None = None) -> Layout:
    """Lay out the whole file at ``path`` (normally ``OUT.partial``) and close it."""
    import mujoco

    K = scenario.cycles
    joints, actuators, loops = mechanism.model.njnt, len(mechanism.actuated_dofs), len(mechanism.loops)
    sizes = {"joints": joints, "actuators": actuators, "loops": loops}
    offsets, frame_bytes, dtypes = {}, {}, {}
    with h5py.File(path, "w", libver=("earliest", "v110"), track_order=True) as f:
        f.attrs.update(
            {
                "format": FORMAT,
                "format_version": FORMAT_VERSION,
                "hybridmech_version": __version__,
                "mujoco_version": mujoco.__version__,
                "numpy_version": np.__version__,
                "h5py_version": h5py.__version__,
                "command": command,
                "mechanism": mechanism.source,
                "title": mechanism.info.title,
                "mobility": mechanism.mobility,
                "joint_names": json.dumps(mechanism.joint_names),
                "joint_kinds": json.dumps([j.kind for j in mechanism.joints]),
                "actuated": json.dumps([j.actuated for j in mechanism.joints]),
                "joint_loops": json.dumps([j.loop for j in mechanism.joints]),
                "actuator_joints": json.dumps([mechanism.joint_names[d] for d in mechanism.actuated_dofs]),
                "loops": json.dumps(list(mechanism.loops)),
                "frames_per_episode": K,
                "cycle_s": scenario.fieldbus.cycle_s,
                "scenario": scenario.to_json(),
                "units": "SI: s, m, rad, kg, N, N·m; per-channel units in /schema",
                "diverged": 0,
                "diverged_episodes": "[]",
                **(attrs or {}),
            }
        )
        schema = [
            {"name": c.name, "shape": list(frame_shape(c, **sizes)), "symbols": list(c.shape), "unit": c.unit, "description": c.description}
            for c in CHANNELS
        ]
        f.create_dataset("schema", data=json.dumps(schema, ensure_ascii=False))
        _allocated(f, "complete", (), "u1")
        data = f.create_group("data")
        for c in CHANNELS:
            shape = frame_shape(c, **sizes)
            ds = _allocated(data, c.name, (episodes * K, *shape), _dtype(c.name))
            ds.attrs["unit"], ds.attrs["description"] = c.unit, c.description
            offsets[f"data/{c.name}"] = ds.id.get_offset()
            frame_bytes[c.name] = int(np.prod(shape, dtype=int)) * _dtype(c.name).itemsize
            dtypes[c.name] = _dtype(c.name).str
        table = f.create_group("episodes")
        for name, dtype in (
            ("index", "<i8"),
            ("config", "<i8"),
            ("seed", "<u8"),
            ("status", "u1"),
            ("start", "<i8"),
            ("length", "<i8"),
            ("family", f"S{FAMILY_BYTES}"),
            ("reason", f"S{REASON_BYTES}"),
        ):
            offsets[f"episodes/{name}"] = _allocated(table, name, (episodes,), dtype).id.get_offset()
            dtypes[f"episodes/{name}"] = np.dtype(dtype).str
        table.attrs["status_codes"] = json.dumps(STATUS)
        cfg_group = f.create_group("configs")
        for k, mech in enumerate(configs):
            g = cfg_group.create_group(str(k))
            g.attrs["config_id"] = mech.config_id
            g.attrs["perturbations"] = json.dumps([p.as_record() for p in mech.perturbations])
            g.attrs["link_lengths"] = json.dumps(mech.link_lengths())
            g.create_dataset("mjcf", data=mech.xml)
            g.create_dataset("mjb", data=np.frombuffer(_mjb(mech.model), dtype="u1"))
            g.create_dataset("home", data=mech.home)
        stats = f.create_group("stats")
        from hybridmech.simulate import STATS_CHANNELS

        for name in STATS_CHANNELS:
            c = next(c for c in CHANNELS if c.name == name)
            shape = frame_shape(c, **sizes)
            g = stats.create_group(name)
            for what in ("mean", "std", "min", "max"):
                offsets[f"stats/{name}/{what}"] = _allocated(g, what, shape, "<f8").id.get_offset()
        splits = f.create_group("splits")
        for name in ("train", "val", "test"):
            offsets[f"splits/{name}"] = _allocated(splits, name, (episodes,), "u1").id.get_offset()
            dtypes[f"splits/{name}"] = "|u1"
        splits.attrs["definition"] = "episode-level masks over /episodes rows (valid episodes only), 8:1:1 by a seeded permutation"
        checks = f.create_group("checksums")
        crc = _allocated(checks, "data", (episodes, len(CHANNELS)), "<u4")
        crc.attrs["channels"] = json.dumps([c.name for c in CHANNELS])
        crc.attrs["definition"] = "zlib CRC-32 of the bytes of each episode row (e) of each /data channel (column, in the order of 'channels')"
        offsets["checksums/data"], dtypes["checksums/data"] = crc.id.get_offset(), "<u4"
        meta = _allocated(checks, "meta", (32,), "u1")
        meta.attrs["definition"] = "SHA-256 of every attribute and dataset outside /data (and of /data's shapes and storage), see docs/format.md"
        offsets["checksums/meta"], dtypes["checksums/meta"] = meta.id.get_offset(), "|u1"
        offsets["complete"] = f["complete"].id.get_offset()
        dtypes["complete"] = "|u1"
    return Layout(K, episodes, offsets, frame_bytes, dtypes)


def _mjb(model) -> bytes:
    import mujoco

    buffer = np.zeros(mujoco.mj_sizeModel(model), dtype=np.uint8)
    mujoco.mj_saveModel(model, None, buffer)
    return buffer.tobytes()


class RawWriter:
    """pwrite-based writer of a created file's storage (see the module docstring)."""

    def __init__(self, path: Path, layout: Layout):
        self.fd = os.open(path, os.O_WRONLY)
        self.layout = layout

    def episode(self, slot: int, channels: dict[str, np.ndarray]) -> dict[str, int]:
        """Write one episode's channels into row ``slot``; returns each channel's CRC-32."""
        crcs = np.zeros((1, len(CHANNELS)), np.uint32)
        self.block(np.zeros(1, int), np.array([slot]), 0, {name: value[None] for name, value in channels.items()}, crcs)
        return {c.name: int(crc) for c, crc in zip(CHANNELS, crcs[0], strict=True)}

    def block(self, rows: np.ndarray, slots: np.ndarray, start: int, channels: dict[str, np.ndarray], crcs: np.ndarray) -> None:
        """Write frames [start, start + B) of episodes into file rows ``slots`` (r): every
        channel, ``channels[name]`` (r, B, ...). Each channel's CRC-32 is carried on in ``crcs``
        (n, len(CHANNELS)) uint32, row ``rows[e]`` for episode e (zlib.crc32(b"") is 0)."""
        from hybridmech import fieldbus  # the C writer; it imports MuJoCo, which readers need not

        K = self.layout.frames_per_episode
        columns = []
        for c in CHANNELS:
            value = channels[c.name]
            dtype = self.layout.dtypes[c.name]
            if value.dtype != dtype or (len(value) and not value[0].flags.c_contiguous):  # each row's frames in one piece
                value = np.ascontiguousarray(value, dtype=dtype)
            columns.append((value, self.layout.offsets.get(f"data/{c.name}") or 0))
        out = fieldbus.sink(self.fd, columns, K)
        if out is not None:
            fieldbus.write_block(out, rows, slots, start, columns[0][0].shape[1], crcs)
            return
        for e, (row, slot) in enumerate(zip(rows, slots, strict=True)):  # the same in Python
            for c, (value, offset) in enumerate(columns):
                if self.layout.frame_bytes[CHANNELS[c].name]:  # e.g. loop_gap of a mechanism without loops has none
                    crcs[row, c] = zlib.crc32(memoryview(value[e]).cast("B"), int(crcs[row, c]))
                    self._pwrite(value[e], offset + (slot * K + start) * self.layout.frame_bytes[CHANNELS[c].name])

    def target(self) -> tuple[int, list[int]]:
        """For ``fieldbus.sink``: the file, and each channel's offset in it (schema order)."""
        return self.fd, [self.layout.offsets.get(f"data/{c.name}") or 0 for c in CHANNELS]

    def array(self, key: str, value: np.ndarray) -> None:
        """The whole of a pre-allocated dataset (``episodes/status``, ``stats/q/mean``, …)."""
        if self.layout.offsets.get(key) is None:  # zero-size dataset: no storage (or a layout from before checksums)
            return
        self._pwrite(np.ascontiguousarray(value, dtype=self.layout.dtypes.get(key, "<f8")), self.layout.offsets[key])

    def _pwrite(self, value: np.ndarray, offset: int) -> None:
        view = memoryview(value).cast("B")
        while view:
            written = os.pwrite(self.fd, view, offset)
            view, offset = view[written:], offset + written

    def sync(self) -> None:
        os.fsync(self.fd)

    def close(self) -> None:
        os.close(self.fd)


# ---------------------------------------------------------------------------------------------
# reading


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
        self.path, self.file = path, handle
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

    def channel(self, name: str) -> h5py.Dataset:
        return self.file["data"][name]

    def episode(self, row: int, names=None) -> dict[str, np.ndarray]:
        """Every (or the named) channel of episode table row ``row``, (K, ...) arrays."""
        s, n = int(self.episodes.start[row]), int(self.episodes.length[row])
        names = names or [c["name"] for c in self.schema]
        return {name: self.file["data"][name][s : s + n] for name in names}

    def split(self, name: str) -> np.ndarray:
        return self.file["splits"][name][:].astype(bool)

    def config_mjcf(self, k: int) -> str:
        value = self.file["configs"][str(k)]["mjcf"][()]
        return value.decode() if isinstance(value, bytes) else value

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
            tmp.write(self.file["configs"][str(k)]["mjb"][:].tobytes())
            tmp.flush()
            return mujoco.MjModel.from_binary_path(tmp.name)

    @property
    def configs(self) -> int:
        return len(self.file["configs"])

    def check_data(self, on_progress=None) -> int | None:
        """Compare every episode of every /data channel with its stored CRC-32 (reads the whole
        file, one episode of one channel at a time). Returns the number of checked
        (episode, channel) pairs, None for a file written before checksums; raises a one-line
        UserError naming the first damaged channel and episode."""
        if "checksums" not in self.file:
            return None
        table = self.file["checksums"]["data"]
        stored, names = table[:], json.loads(table.attrs["channels"])
        e = self.episodes
        for c, name in enumerate(names):
            channel = self.file["data"][name]
            for row in range(len(e.index)):
                s, n = int(e.start[row]), int(e.length[row])
                if zlib.crc32(np.ascontiguousarray(channel[s : s + n]).tobytes()) != stored[row, c]:
                    raise UserError(
                        f"{self.path}: corrupt dataset: /data/{name} of episode row {row} (episode {int(e.index[row])}) does not match its checksum; regenerate it"
                    )
            if on_progress:
                on_progress(c + 1, len(names))
        return len(names) * len(e.index)

    def stats(self, channel: str) -> dict[str, np.ndarray]:
        g = self.file["stats"][channel]
        return {k: g[k][()] for k in ("mean", "std", "min", "max")}

    def close(self) -> None:
        self.file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def open_dataset(path: str | Path) -> Dataset:
    """Open and validate a dataset; a one-line UserError for anything that is not a complete
    hybridmech file of this format version."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such dataset")
    if path.name.endswith(".partial"):
        raise UserError(f"{path}: incomplete dataset (a generation run in progress or interrupted); rerun the same gen command to finish it")
    try:
        handle = h5py.File(path, "r")
    except OSError as exc:
        raise UserError(f"{path}: not a readable HDF5 file ({_h5_reason(exc)}); it may be truncated or corrupt: regenerate it") from None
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
                f"{path}: corrupt dataset: its metadata does not match the checksum written with it (damaged, or edited after generation); regenerate it"
            )
        return dataset
    except UserError:
        handle.close()
        raise
    except (OSError, KeyError, ValueError, TypeError, RuntimeError, IndexError, json.JSONDecodeError) as exc:
        # what h5py and the decoders raise on damaged metadata ("incorrect metadata checksum" is
        # a RuntimeError, a bad object header a KeyError, a bad heap an OSError)
        handle.close()
        raise UserError(f"{path}: corrupt dataset ({_h5_reason(exc)}); regenerate it") from None


REQUIRED_ATTRS = ("format", "format_version", "frames_per_episode", "cycle_s", "joint_names", "actuated", "loops", "scenario")


def metadata_digest(handle: h5py.File) -> bytes:
    """SHA-256 over every group, attribute and dataset of the file in name order: names, shapes,
    dtypes and values, except the bulk contents of ``/data`` (their shapes and storage places
    count; their bytes have ``/checksums/data``), ``/checksums/meta`` itself and ``/complete``.
    Reading everything also makes h5py parse every object header now, so damage surfaces when
    the file is opened rather than in the middle of a command."""
    h = hashlib.sha256()

    def feed(*parts):
        for part in parts:
            b = part if isinstance(part, bytes) else str(part).encode()
            h.update(len(b).to_bytes(8, "little") + b)

    def value(v) -> bytes:
        if isinstance(v, str):
            return v.encode()
        if isinstance(v, bytes):
            return v
        v = np.asarray(v)
        return repr(v.tolist()).encode() if v.dtype.kind == "O" else v.dtype.str.encode() + v.tobytes()

    def walk(group, path):
        for key in sorted(group.attrs):
            feed("A", key, value(group.attrs[key]))
        for name in sorted(group):
            obj, where = group[name], f"{path}/{name}"
            if isinstance(obj, h5py.Group):
                feed("G", where)
                walk(obj, where)
                continue
            feed("D", where, obj.shape, obj.dtype.str)
            for key in sorted(obj.attrs):
                feed("A", key, value(obj.attrs[key]))
            if where.startswith("/data/"):
                feed(obj.id.get_offset(), obj.id.get_storage_size())
            elif where not in ("/complete", "/checksums/meta"):
                feed(value(obj[()]))

    walk(handle, "")
    return h.digest()


def _h5_reason(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return text[0][:160] if text else type(exc).__name__
