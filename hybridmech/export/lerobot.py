"""The LeRobot dataset v3.0 layout, written with pyarrow (``lerobot`` itself needs a newer Python
or an older torch than this project pins).

    FOLDER/
      data/chunk-000/file-000.parquet            one row per frame, every episode, in split order
      meta/info.json                             codebase_version "v3.0", fps, features, splits, paths
      meta/stats.json                            per feature: min, max, mean, std, count, q01…q99
      meta/tasks.parquet                         one task (index: its text; column task_index)
      meta/episodes/chunk-000/file-000.parquet   per episode: length, tasks, data file and row range,
                                                 its stats, and hybridmech's config / split / source row
      meta/hybridmech.json                       joint names, units, splits, every configuration's MJCF
      README.md                                  the dataset card the Hub shows (``card``)

Only the episodes of the split asked for are written (``--split``: LeRobot's loaders and training
factories read every episode of a root); they are ordered train, val, test, ood, so ``info.json``'s
``splits`` keep hybridmech's as LeRobot's "start:end" episode ranges. Data files are split at
``data_files_size_in_mb`` (100 MB) and chunk directories at ``chunks_size`` (1000 files), as LeRobot
writes them. Feature names follow what LeRobot's policies type by prefix: ``observation.*`` are
inputs (``observation.environment_state`` the one ACT and Diffusion require without images),
``action`` the only output; the applied command is ``observation.applied_command``.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np

from hybridmech.core import interrupt
from hybridmech.core.errors import UserError
from hybridmech.core.lock import exclusive
from hybridmech.export.card import card
from hybridmech.export.episodes import SPLIT_INDEX, SPLITS, Exported, Plan, _installed

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def feature_of(name: str) -> str:
    """The LeRobot feature of an extra channel: the applied command an input beside the state (a
    name starting with "action" would make LeRobot's policies predict it), the rest exact channels."""
    return "observation.applied_command" if name == "ctrl_applied" else f"observation.exact.{name}"


def _names(plan: Plan, name: str, width: int) -> list[str] | None:
    """Per-component names of channel ``name`` (``width`` components), where they are known."""
    if name == "ee_pos":
        return ["x", "y", "z"]
    if name == "ee_quat":
        return ["w", "x", "y", "z"]
    A, J = plan.actuator_joints, plan.joint_names
    joints = A if name == "ctrl_applied" or name.startswith(("q_ref", "qd_ref", "qdd_ref")) else J
    return [f"{name}.{j}" for j in joints] if width == len(joints) else None


def _features(plan: Plan, ds) -> dict[str, dict]:
    """``info.json`` features: name -> dtype, shape, names."""
    J = plan.joint_names
    feats = {
        "observation.state": {"dtype": "float32", "shape": [3 * len(J)], "names": [f"{m}.{j}" for m in ("q", "qd", "tau") for j in J]},
        "action": {"dtype": "float32", "shape": [len(plan.actuator_joints)], "names": [f"ctrl_cmd.{j}" for j in plan.actuator_joints]},
    }
    shapes = {c["name"]: c["shape"] for c in ds.schema}
    width = {name: int(np.prod(shapes[name], dtype=np.int64)) if shapes[name] else 1 for name in dict.fromkeys([*plan.extra, *plan.environment])}
    if plan.environment:
        names = []
        for c in plan.environment:
            parts = _names(plan, c, width[c]) or [f"{c}.{i}" for i in range(width[c])]
            names += [f"{c}.{p}" for p in parts] if c in ("ee_pos", "ee_quat") else parts
        feats["observation.environment_state"] = {"dtype": "float32", "shape": [len(names)], "names": names}
    for name in plan.extra:
        feats[feature_of(name)] = {
            "dtype": "uint8" if name == "dropped" else "float32",
            "shape": [width[name]],
            "names": _names(plan, name, width[name]),
        }
    feats |= {
        "config_index": {"dtype": "int64", "shape": [1], "names": None},
        "split_index": {"dtype": "int64", "shape": [1], "names": None},
        "bus_time": {"dtype": "float32", "shape": [1], "names": None},
        "timestamp": {"dtype": "float32", "shape": [1], "names": None},
        "frame_index": {"dtype": "int64", "shape": [1], "names": None},
        "episode_index": {"dtype": "int64", "shape": [1], "names": None},
        "index": {"dtype": "int64", "shape": [1], "names": None},
        "task_index": {"dtype": "int64", "shape": [1], "names": None},
    }
    return feats


def _stats(values: np.ndarray) -> dict[str, list]:
    v = np.asarray(values, np.float64).reshape(len(values), -1)
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": np.array([len(v)])}
    out |= {key: np.quantile(v, q, axis=0) for key, q in QUANTILES.items()}
    return {k: a.tolist() for k, a in out.items()}


def _columns(plan: Plan, ds, feats, row: int, episode: int, start: int) -> dict[str, np.ndarray]:
    ep = plan.episode(ds, row)
    n = len(ep["time"])
    cols = {"observation.state": ep["state"].astype(np.float32), "action": ep["action"].astype(np.float32)}
    if plan.environment:
        cols["observation.environment_state"] = ep["environment_state"].astype(np.float32)
    for name in plan.extra:
        cols[feature_of(name)] = ep[name].reshape(n, -1).astype(feats[feature_of(name)]["dtype"])
    cols |= {
        "config_index": np.full(n, plan.config_of(ds, row), np.int64),
        "split_index": np.full(n, SPLIT_INDEX[plan.splits[episode]], np.int64),
        "bus_time": ep["time"].astype(np.float32),  # the drives' sample times (cycle jitter accumulated)
        "timestamp": (np.arange(n) / plan.fps).astype(np.float32),  # the nominal grid LeRobot indexes frames (and video) by
        "frame_index": np.arange(n, dtype=np.int64),
        "episode_index": np.full(n, episode, np.int64),
        "index": np.arange(start, start + n, dtype=np.int64),
        "task_index": np.zeros(n, np.int64),
    }
    return cols


def _table(pa, cols: dict[str, np.ndarray]):
    arrays = {}
    for key, value in cols.items():
        if value.ndim == 2 and value.shape[1] == 1:  # shape (1,): a plain value, as LeRobot stores it
            arrays[key] = pa.array(value[:, 0])
        elif value.ndim == 2:  # a fixed-size list per frame, as LeRobot (datasets' Sequence with a length) stores vectors
            arrays[key] = pa.FixedSizeListArray.from_arrays(pa.array(value.reshape(-1)), value.shape[1])
        else:
            arrays[key] = pa.array(value)
    return pa.table(arrays)


def staging_path(folder: Path) -> Path:
    """Where an export of ``folder`` is written before it is renamed into place."""
    return folder.with_name(f".{folder.name}.partial")


def write(ds, plan: Plan, *, folder: Path, name: str | None, card_info: dict | None = None, on_progress=None) -> Exported:
    """Write the LeRobot folder ``folder``: into its hidden sibling (``staging_path``) first,
    renamed into place once complete, so an interrupted export leaves no half dataset under the
    name (and the next one, which removes what the interrupted one left, starts afresh)."""
    _installed("pyarrow", "LeRobot")
    _installed("pandas", "LeRobot")
    folder = Path(folder)
    if not folder.name or folder.name in (".", ".."):
        raise UserError(f"{folder}: give the export folder a name, e.g. --out {Path(folder) / 'dataset'}")
    if not folder.parent.is_dir():
        raise UserError(f"{folder}: folder {folder.parent} does not exist; create it or choose another --out")
    staging = staging_path(folder)
    with exclusive(folder, "export"):  # one writer per folder, before anything is removed or made
        if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
            raise UserError(f"{folder} already exists and is not an empty folder; choose another --out or delete it")
        shutil.rmtree(staging, ignore_errors=True)  # an interrupted export's
        try:
            exported = _write(ds, plan, staging, name or folder.name, card_info or {}, on_progress)
            interrupt.check()  # an interrupt that a library callback swallowed: never publish after it
            with interrupt.held():
                os.replace(staging, folder)  # onto nothing, or onto an empty folder
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    exported.path = folder
    return exported


def _write(ds, plan: Plan, folder: Path, name: str, card_info: dict, on_progress) -> Exported:
    pa = _installed("pyarrow", "LeRobot")
    pq = _installed("pyarrow.parquet", "LeRobot")
    pd = _installed("pandas", "LeRobot")
    folder.mkdir()
    task = f"follow the reference motion ({plan.metadata['title'] or plan.metadata['mechanism']})"
    feats = _features(plan, ds)
    episodes, frames, chunk, file, pending, pending_bytes, data_files = [], 0, 0, 0, [], 0, 0

    def flush():
        nonlocal chunk, file, pending, pending_bytes, data_files
        if not pending:
            return
        path = folder / DATA_PATH.format(chunk_index=chunk, file_index=file)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.concat_tables(pending), path)
        data_files += 1
        chunk, file = (chunk + 1, 0) if file == CHUNKS_SIZE - 1 else (chunk, file + 1)
        pending, pending_bytes = [], 0

    totals: dict[str, list[np.ndarray]] = {}
    for i, (row, split) in enumerate(zip(plan.rows, plan.splits, strict=True)):
        cols = _columns(plan, ds, feats, row, i, frames)
        n = len(cols["index"])
        table = _table(pa, cols)
        if pending and pending_bytes + table.nbytes > DATA_FILE_MB * 1024**2:
            flush()
        record = {
            "episode_index": i,
            "tasks": [task],
            "length": n,
            "data/chunk_index": chunk,
            "data/file_index": file,
            "dataset_from_index": frames,
            "dataset_to_index": frames + n,
        }
        record |= {f"stats/{key}/{stat}": value for key in feats for stat, value in _stats(cols[key]).items()}
        record |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
        record |= {
            "config_index": plan.config_of(ds, row),
            "split": split,
            "source_row": int(row),
            "source_episode": int(ds.episodes.index[row]),
            "family": ds.episodes.family[row],
        }
        episodes.append(record)
        pending.append(table)
        pending_bytes += table.nbytes
        for key, value in cols.items():
            totals.setdefault(key, []).append(value)
        frames += n
        if on_progress is not None:
            on_progress(i + 1, len(plan.rows))
    flush()
    meta = folder / "meta"
    (meta / "episodes" / "chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(episodes), folder / EPISODES_PATH.format(chunk_index=0, file_index=0))
    pd.DataFrame({"task_index": [0]}, index=pd.Index([task], name="task")).to_parquet(meta / "tasks.parquet")
    stats = {key: _stats(np.concatenate(parts)) for key, parts in totals.items()}
    (meta / "stats.json").write_text(json.dumps(stats, indent=2))
    ranges, start = {}, 0
    for split in SPLITS:
        count = plan.splits.count(split)
        if count:
            ranges[split] = f"{start}:{start + count}"
        start += count
    info = {
        "codebase_version": CODEBASE_VERSION,
        "robot_type": re.sub(r"[^A-Za-z0-9_]+", "_", plan.metadata["mechanism"] or "hybridmech"),
        "total_episodes": len(episodes),
        "total_frames": frames,
        "total_tasks": 1,
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": DATA_FILE_MB,
        "video_files_size_in_mb": 200,
        "fps": int(plan.fps) if float(plan.fps).is_integer() else plan.fps,
        "splits": ranges,
        "data_path": DATA_PATH,
        "video_path": None,
        "features": feats,
    }
    (meta / "info.json").write_text(json.dumps(info, indent=4))
    (meta / "hybridmech.json").write_text(json.dumps({"repo_id": name, **plan.metadata}, indent=2))
    (folder / "README.md").write_text(card(plan, info, name=name, **card_info))
    return Exported("lerobot", name, folder, len(episodes), frames, plan.fps)
