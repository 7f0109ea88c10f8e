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

Episodes are ordered train, then val, then test, so ``info.json``'s ``splits`` keep hybridmech's
as LeRobot's "start:end" episode ranges. Data files are split at ``data_files_size_in_mb`` (100 MB)
and chunk directories at ``chunks_size`` (1000 files), as LeRobot writes them.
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
from hybridmech.export.episodes import Exported, Plan, _installed

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
INDEX_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")


def _features(plan: Plan, ds) -> dict[str, dict]:
    """``info.json`` features: name -> dtype, shape, names."""
    J = plan.joint_names
    feats = {
        "observation.state": {"dtype": "float32", "shape": [3 * len(J)], "names": [f"{m}.{j}" for m in ("q", "qd", "tau") for j in J]},
        "action": {"dtype": "float32", "shape": [len(plan.actuator_joints)], "names": [f"ctrl_cmd.{j}" for j in plan.actuator_joints]},
    }
    shapes = {c["name"]: c["shape"] for c in ds.schema}
    for name in plan.extra:
        width = int(np.prod(shapes[name], dtype=np.int64)) if shapes[name] else 1
        names = (
            [f"{name}.{j}" for j in (plan.actuator_joints if name == "ctrl_applied" else J)]
            if width in (len(J), len(plan.actuator_joints)) and name not in ("ee_pos", "ee_quat")
            else None
        )
        if name == "ee_pos":
            names = ["x", "y", "z"]
        elif name == "ee_quat":
            names = ["w", "x", "y", "z"]
        feats[f"observation.exact.{name}" if name != "ctrl_applied" else "action.applied"] = {
            "dtype": "uint8" if name == "dropped" else "float32",
            "shape": [width],
            "names": names,
        }
    feats["config_index"] = {"dtype": "int64", "shape": [1], "names": None}
    feats |= {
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
    for name in plan.extra:
        key = f"observation.exact.{name}" if name != "ctrl_applied" else "action.applied"
        cols[key] = ep[name].reshape(n, -1).astype(feats[key]["dtype"])
    cols |= {
        "config_index": np.full(n, plan.config_of(ds, row), np.int64),
        "timestamp": ep["time"].astype(np.float32),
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


def write(ds, plan: Plan, *, folder: Path, name: str | None, on_progress=None) -> Exported:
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
            exported = _write(ds, plan, staging, name or folder.name, on_progress)
            interrupt.check()  # an interrupt that a library callback swallowed: never publish after it
            with interrupt.held():
                os.replace(staging, folder)  # onto nothing, or onto an empty folder
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
    exported.path = folder
    return exported


def _write(ds, plan: Plan, folder: Path, name: str, on_progress) -> Exported:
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
    for split in ("train", "val", "test"):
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
    return Exported("lerobot", name, folder, len(episodes), frames, plan.fps)
