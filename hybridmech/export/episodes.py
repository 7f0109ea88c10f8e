"""What an export holds, whatever the format: the episodes of the split asked for, in split order,
each decimated to one frame rate, and the dataset's metadata (``Plan``)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.data.splits import split_rows

FORMAT_VERSION = 2  # of the exports' layout; 2: --split, observation.environment_state, observation.applied_command, per-step config and split
SPLITS = ("train", "val", "test", "ood")  # the parts an exported episode is labelled with, in export order
SPLIT_INDEX = {name: i for i, name in enumerate(SPLITS)}  # per step, as integers: both libraries keep per-step arrays, not strings
CHOICES = ("all", *SPLITS)  # what --split takes (config:K as well, as `eval --split` does)
# what a policy needs of the world beyond the joints: where the end effector is, and the motion it is to follow
ENVIRONMENT = ("ee_pos", "ee_quat", "q_ref", "qd_ref")
# the exact channels (and any reference channel a file carries) exported next to the measured state
EXTRA = ("q_exact", "qd_exact", "qdd_exact", "tau_exact", "ctrl_applied", "ee_pos", "ee_quat", "dropped")
REFERENCE_PREFIXES = ("q_ref", "qd_ref", "qdd_ref", "ref_", "reference")
AVERAGED = ("ctrl_cmd", "ctrl_applied")  # commands held over an interval: averaged over the frame's interval, not sampled


def _installed(module: str, what: str):
    """A one-line error naming the extra when an export's package is missing."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise UserError(f"exporting to {what} needs {module}: pip install 'hybridmech[export]'") from None


@dataclass
class Exported:
    """What an export wrote."""

    format: str
    name: str
    path: Path
    episodes: int
    frames: int
    fps: float


@dataclass
class Plan:
    """The rows to export (train, then val, then test, then ood), their splits, the decimation, the metadata."""

    rows: list[int]
    splits: list[str]
    step: int
    fps: float
    joint_names: list[str]
    actuator_joints: list[str]
    extra: list[str]
    metadata: dict = field(default_factory=dict)
    split: str = "all"
    holdout: list[int] = field(default_factory=list)
    environment: list[str] = field(default_factory=list)  # the channels of observation.environment_state, in order

    @classmethod
    def of(cls, ds, fps: float, split: str = "all", holdout=()) -> Plan:
        cycle = float(ds.attrs["cycle_s"])
        fps = float(fps)
        if not (math.isfinite(fps) and fps > 0):
            raise UserError(f"`fps` {fps:g} must be a positive number, a divisor of the {1 / cycle:g} Hz log (e.g. 1000, 500, 100, 50)")
        ratio = 1.0 / (cycle * fps)  # logged frames per exported frame
        step = round(ratio) if math.isfinite(ratio) else 0
        if step < 1 or abs(step * cycle * fps - 1) > 1e-6:
            raise UserError(f"an export at {fps:g} fps does not divide the {1 / cycle:g} Hz log; choose a divisor of it (e.g. 1000, 500, 100, 50)")
        rows, splits = _rows(ds, split, [int(k) for k in holdout])
        lengths = np.asarray(ds.episodes.length)[rows]
        shortest = int(lengths.min())
        if (shortest - 1) // step + 1 < 2:  # one frame: no step between frames, no action, no rate
            rate, need = 1.0 / cycle, 1.0 / (cycle * max(shortest - 1, 1))
            lowest = next((d for d in range(math.ceil(need - 1e-9), int(rate) + 1) if rate % d == 0), None) if rate.is_integer() else None
            raise UserError(
                f"an export at {fps:g} fps leaves a single frame of the shortest episode ({shortest} logged frames, {(shortest - 1) * cycle:g} s); "
                f"choose a higher `fps`, a divisor of the {rate:g} Hz log" + (f" (at least {lowest})" if lowest else "")
            )
        channels = [c["name"] for c in ds.schema]
        extra = [c for c in EXTRA if c in channels] + [c for c in channels if c.startswith(REFERENCE_PREFIXES)]
        configs = []
        for k in range(ds.configs):
            attrs = ds.config_attrs(k)
            configs.append(
                {
                    "config": k,
                    "config_id": attrs.get("config_id", ""),
                    "perturbations": attrs.get("perturbations", []),
                    "mjcf": ds.config_mjcf(k),
                }
            )
        units = {c["name"]: c["unit"] for c in ds.schema}
        metadata = {
            "source": str(Path(ds.path).resolve()),
            "format": "hybridmech.dataset export",
            "mechanism": str(ds.attrs.get("mechanism", "")),
            "title": str(ds.attrs.get("title", "")),
            "joint_names": list(ds.joint_names),
            "actuator_joints": json.loads(ds.attrs["actuator_joints"]),
            "log_rate_hz": 1.0 / cycle,
            "fps": float(fps),
            "decimation": step,
            "observation.state": "measured q (J), qd (J), tau (J), in that order",
            "observation.environment_state": ", ".join(c for c in ENVIRONMENT if c in channels) + " (in that order)",
            "action": "ctrl_cmd (A): the command the controller sent, mean over the frame's interval",
            "units": {k: units[k] for k in ["q", "qd", "tau", "ctrl_cmd", *extra] if k in units},
            "export_format_version": FORMAT_VERSION,
            "split": split,
            "holdout_configs": sorted({int(k) for k in holdout}),
            "split_index": SPLIT_INDEX,
            "splits": {name: [i for i, s in enumerate(splits) if s == name] for name in SPLITS if name in splits},
            "configs": configs,
            "fingerprint": str(ds.attrs.get("fingerprint", "")),
        }
        environment = [c for c in ENVIRONMENT if c in channels]
        return cls(
            rows,
            splits,
            step,
            float(fps),
            list(ds.joint_names),
            metadata["actuator_joints"],
            extra,
            metadata,
            split,
            metadata["holdout_configs"],
            environment,
        )

    def episode(self, ds, row: int) -> dict[str, np.ndarray]:
        """Episode table row ``row`` at the export rate: ``time`` (n,), ``state`` (n, 3J),
        ``action`` (n, A) and every extra channel (n, …); frame i holds logged frame i·step,
        commands their mean over logged frames [i·step, (i+1)·step)."""
        raw = ds.episode(row, ["time", "q", "qd", "tau", "ctrl_cmd", *dict.fromkeys([*self.extra, *self.environment])])
        length = len(raw["time"])
        n = (length - 1) // self.step + 1
        out = {"time": raw["time"][:: self.step] - raw["time"][0]}
        out["state"] = np.concatenate([raw[c][:: self.step] for c in ("q", "qd", "tau")], axis=1)
        for name in dict.fromkeys(["ctrl_cmd", *self.extra, *self.environment]):
            values = raw[name]
            if name in AVERAGED:
                edges = np.minimum(np.arange(n + 1) * self.step, length)
                sums = np.concatenate([np.zeros((1, *values.shape[1:])), np.cumsum(values, axis=0)])
                values = (sums[edges[1:]] - sums[edges[:-1]]) / (edges[1:] - edges[:-1]).reshape(-1, *[1] * (values.ndim - 1))
            else:
                values = values[:: self.step]
            out["action" if name == "ctrl_cmd" else name] = values
        out["environment_state"] = np.concatenate([out[c].reshape(n, -1) for c in self.environment], axis=1)
        return out

    def config_of(self, ds, row: int) -> int:
        return int(ds.episodes.config[row])


def _rows(ds, split: str, holdout: list[int]) -> tuple[list[int], list[str]]:
    """The rows of ``split`` (``data.splits``: train/val/test minus the held-out configurations,
    ood, config:K, all), grouped train, val, test, ood, and the part each belongs to."""
    if split == "ood" and not holdout:
        raise UserError("`split` ood is the episodes of held-out configurations: name them with --holdout-config K (repeatable)")
    for k in holdout:
        if not 0 <= k < ds.configs:
            raise UserError(f"`holdout_configs` {k} is out of range: {ds.path} has configurations 0…{ds.configs - 1}; hold out one of those")
    ok = np.asarray(ds.episodes.valid, bool)
    masks = {name: ds.split(name) & ok for name in SPLITS[:3]}
    where = str(ds.path)
    config = np.asarray(ds.episodes.config)
    chosen = set(split_rows(split, masks=masks, config=config, valid=ok, holdout=holdout, configs=ds.configs, where=where).tolist())
    rows, splits = [], []
    for name in SPLITS:
        part = (
            split_rows(name, masks=masks, config=config, valid=ok, holdout=holdout, configs=ds.configs, where=where)
            if name != "ood" or holdout
            else []
        )
        members = [int(r) for r in part if int(r) in chosen]
        rows += members
        splits += [name] * len(members)
    if not rows:
        raise UserError(f"{ds.path}: split {split!r} has no episodes to export" + (f" (held out: {holdout})" if holdout else ""))
    return rows, splits
