"""Writing a dataset: the layout laid out up front, then crash-safe pwrites into it.

The full layout is in ``docs/format.md``. In short: every per-frame channel of ``sim/channels.py`` is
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
``data.reader.open_dataset`` as incomplete. ``/checksums`` guards a finished file against damage:
``meta`` (SHA-256 of everything but the bulk ``/data`` contents) is checked on every open,
``data`` (a CRC-32 per episode and channel, computed by the workers as they write) by
``Dataset.check_data`` (``hybridmech verify``).
"""

from __future__ import annotations

import json
import os
import zlib
from pathlib import Path

import h5py
import numpy as np

from hybridmech import __version__
from hybridmech.data.schema import FAMILY_BYTES, FORMAT, FORMAT_MINOR, FORMAT_VERSION, REASON_BYTES, STATUS, Layout, h5_reason, metadata_digest
from hybridmech.sim.channels import CHANNELS, frame_shape
from hybridmech.sim.channels import dtype as _dtype
from hybridmech.sim.episodes import SPLIT_STREAM, seed_sequence, stored_seed
from hybridmech.sim.native import fieldbus
from hybridmech.sim.stats import STATS_CHANNELS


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

    K = scenario.cycles
    joints, actuators, loops = mechanism.model.njnt, len(mechanism.actuated_dofs), len(mechanism.loops)
    sizes = {"joints": joints, "actuators": actuators, "loops": loops}
    offsets, frame_bytes, dtypes = {}, {}, {}
    with h5py.File(path, "w", libver=("earliest", "v110"), track_order=True) as f:
        f.attrs.update(_file_attrs(mechanism, scenario, command, attrs or {}))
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


def _file_attrs(mechanism, scenario, command: str, attrs: dict) -> dict:
    """The root attributes of a new file: versions, the command, the mechanism and the scenario."""
    import mujoco

    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "format_minor": FORMAT_MINOR,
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
        # the actuator of the stored model behind each ctrl column, and its moment arm on that
        # joint (a tendon motor drives one joint of its tendon: docs/format.md)
        "actuator_ids": json.dumps([int(a) for a in mechanism.actuator_of_dof]),
        "actuator_gears": json.dumps([float(g) for g in mechanism.gear]),
        "physics_timestep_s": scenario.fieldbus.cycle_s / scenario.fieldbus.substeps,
        "loops": json.dumps(list(mechanism.loops)),
        "frames_per_episode": scenario.cycles,
        "cycle_s": scenario.fieldbus.cycle_s,
        "scenario": scenario.to_json(),
        "units": "SI: s, m, rad, kg, N, N·m; per-channel units in /schema",
        "diverged": 0,
        "diverged_episodes": "[]",
        **attrs,
    }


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
# resuming and finishing a run


def resumable(partial: Path, layout: Layout) -> str | None:
    """Why ``partial`` cannot take the rest of its run (None if it can)."""
    try:
        with h5py.File(partial, "r") as f:
            for key, offset in layout.offsets.items():
                if key in f and f[key].id.get_offset() != offset:
                    return f"/{key} is not where the journal put it"
    except (OSError, KeyError, RuntimeError, ValueError) as exc:  # what h5py raises on damaged files
        return h5_reason(exc)
    return None


def compact_path(partial: Path) -> Path:
    """Where ``finalize`` builds the copy of a run's file without its diverged episodes."""
    return partial.with_name(partial.name.replace(".partial", ".compact.partial"))


def finalize(partial: Path, layout: Layout, *, scenario, configs, tasks, results, stats: dict, attrs: dict, command: str) -> Path:
    """Write the episode table, statistics, splits, checksums and the complete flag of the file
    whose bulk data the workers wrote; returns the finished file (``partial`` itself, or a
    compacted copy when episodes diverged).

    ``tasks`` and ``results`` are every episode's (``sim.episodes.EpisodeTask``; a dict with
    ``status``, ``reason`` and, for "ok", ``crc32``), ``stats`` each STATS_CHANNELS channel's
    pooled statistics over the valid ones (count, mean, m2, min, max), ``attrs`` the root
    attributes of the run (its fingerprint)."""
    try:
        return _write_final(partial, layout, scenario, configs, tasks, results, stats, attrs, command)
    except BaseException:
        # a compacted copy is rebuilt from ``partial`` by the rerun: do not leave it taking space
        compact_path(partial).unlink(missing_ok=True)
        raise


def _write_final(partial, layout, scenario, configs, tasks, results, stats, attrs, command) -> Path:
    valid = [i for i, r in enumerate(results) if r["status"] == "ok"]
    target, target_layout = partial, layout
    if len(valid) < len(results):
        rejected = [
            {"episode": tasks[i].index, "config": tasks[i].config, "family": tasks[i].family, "reason": results[i]["reason"]}
            for i in range(len(results))
            if i not in set(valid)
        ]
        target = compact_path(partial)
        target_layout = create(
            target,
            mechanism=configs[0],
            configs=configs,
            scenario=scenario,
            episodes=len(valid),
            command=command,
            attrs={**attrs, "diverged": len(rejected), "diverged_episodes": json.dumps(rejected)},
        )
        source = h5py.File(partial, "r")
        writer = RawWriter(target, target_layout)
        try:
            K = scenario.cycles
            for slot, i in enumerate(valid):
                writer.episode(slot, {name: source["data"][name][i * K : (i + 1) * K] for name in source["data"]})
        finally:
            source.close()
            writer.close()
        tasks, results = [tasks[i] for i in valid], [results[i] for i in valid]
    K = scenario.cycles
    writer = RawWriter(target, target_layout)
    try:
        rows = len(tasks)
        writer.array("episodes/index", np.array([t.index for t in tasks]))
        writer.array("episodes/config", np.array([t.config for t in tasks]))
        writer.array(
            "episodes/seed",
            np.array([stored_seed(scenario.seed, t.index) for t in tasks], dtype=np.uint64),
        )
        writer.array("episodes/status", np.array([STATUS[r["status"]] for r in results], dtype=np.uint8))
        writer.array("episodes/start", np.arange(rows) * K)
        writer.array("episodes/length", np.full(rows, K))
        writer.array("episodes/family", np.array([t.family.encode() for t in tasks], dtype=f"S{FAMILY_BYTES}"))
        writer.array("episodes/reason", np.array([r["reason"].encode()[:REASON_BYTES] for r in results], dtype=f"S{REASON_BYTES}"))
        if rows:
            for name in STATS_CHANNELS:
                total = stats[name]
                for what, value in (
                    ("mean", total["mean"]),
                    ("std", np.sqrt(total["m2"] / total["count"])),
                    ("min", total["min"]),
                    ("max", total["max"]),
                ):
                    writer.array(f"stats/{name}/{what}", np.asarray(value, dtype=float))
        for name, mask in split_masks(rows, scenario.seed).items():
            writer.array(f"splits/{name}", mask.astype(np.uint8))
        writer.array("checksums/data", _data_crcs(target, results, rows, K))
        if "checksums/meta" in target_layout.offsets:
            with h5py.File(target, "r") as f:  # reads the bytes just pwritten (same page cache)
                digest = metadata_digest(f)
            writer.array("checksums/meta", np.frombuffer(digest, np.uint8))
        writer.array("complete", np.ones((), np.uint8))  # last: pwrites reach the file in order
    finally:
        writer.close()
    return target


def _data_crcs(target: Path, results, rows: int, K: int) -> np.ndarray:
    """The (rows, channels) CRC-32 table; episodes whose worker sent none (a journal written
    before checksums existed) are read back from ``target``."""
    table = np.zeros((rows, len(CHANNELS)), np.uint32)
    missing = [row for row, r in enumerate(results) if "crc32" not in r]
    for row, r in enumerate(results):
        if "crc32" in r:
            table[row] = r["crc32"]
    if missing:
        with h5py.File(target, "r") as f:
            for row in missing:
                table[row] = [zlib.crc32(np.ascontiguousarray(f["data"][c.name][row * K : (row + 1) * K]).tobytes()) for c in CHANNELS]
    return table


def split_masks(rows: int, seed: int) -> dict[str, np.ndarray]:
    """8:1:1 episode masks from a seeded permutation; val and test get one episode each as soon
    as there are three."""
    order = np.random.default_rng(seed_sequence(seed, SPLIT_STREAM)).permutation(rows)
    n_val = n_test = max(1 if rows >= 3 else 0, int(round(rows * 0.1)))
    masks = {name: np.zeros(rows, bool) for name in ("train", "val", "test")}
    masks["test"][order[:n_test]] = True
    masks["val"][order[n_test : n_test + n_val]] = True
    masks["train"][order[n_test + n_val :]] = True
    return masks
