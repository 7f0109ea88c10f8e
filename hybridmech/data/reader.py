"""Reading a dataset: ``open_dataset`` validates a finished file and returns a ``Dataset``, whose
typed accessors (episode table, channels, configuration models, actuators, splits, statistics)
are what the rest of hybridmech reads; ``bulk`` is the per-process lazy reader of the training
loaders."""

from __future__ import annotations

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

    @property
    def format_minor(self) -> int:
        """The file's format minor version (0 for files written before minors existed)."""
        return int(self.attrs.get("format_minor", 0))

    @property
    def has_reference(self) -> bool:
        """Whether the file logs the reference motion (``q_ref``, ``qd_ref``, ``qdd_ref``: format minor 1)."""
        return all(name in self.file["data"] for name in REFERENCE_CHANNELS)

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

    def actuator_indices(self, model) -> np.ndarray:
        """(na,) the actuator of ``model`` (a configuration's) driving each logged actuated joint,
        in the order of the ``ctrl_cmd`` and ``ctrl_applied`` columns."""
        if "actuator_ids" in self.attrs:  # files that name the actuators (a tendon motor has no joint of its own)
            return np.array(json.loads(self.attrs["actuator_ids"]), dtype=int)
        by_joint = {model.joint(model.actuator_trnid[a, 0]).name: a for a in range(model.nu)}
        return np.array([by_joint[name] for name in json.loads(self.attrs["actuator_joints"])], dtype=int)

    @property
    def configs(self) -> int:
        return len(self.file["configs"])

    def episodes_per_config(self) -> np.ndarray:
        """(configs,) the number of written (valid) episodes of each structural configuration."""
        e = self.episodes
        return np.bincount(e.config[e.valid].astype(int), minlength=self.configs)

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
    hybridmech file of this format version (any minor: a file of an earlier minor lacks only the
    channels added since, see ``Dataset.has_reference``)."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"{path}: no such dataset")
    if not path.is_file():  # a folder, a FIFO or a device: opening a FIFO would block for ever
        raise UserError(f"{path}: not a regular file; give a dataset file written by hybridmech gen")
    if path.name.endswith(".partial"):
        raise UserError(f"{path}: incomplete dataset (a generation run in progress or interrupted); rerun the same gen command to finish it")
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


def bulk(path: str | os.PathLike) -> h5py.Group:
    """The ``/data`` group of a finished file, opened once per process and kept open: the
    training loaders' workers read windows through it. A handle never crosses a fork (h5py's
    must not): a forked child opens its own on first use."""
    key = str(path)
    pid, handle = _BULK.get(key, (None, None))
    if pid != os.getpid():
        handle = h5py.File(key, "r")
        _BULK[key] = (os.getpid(), handle)
    return handle["data"]


_BULK: dict[str, tuple[int, h5py.File]] = {}
