"""Windowed training data from hybridmech datasets, read lazily through the dataset layer.

A *window* ends at decimated frame ``t`` of one episode: the model sees the past ``t_in`` frames of
measured (angle, velocity, torque) per joint, frames ``t - t_in + 1 .. t``, and predicts the exact
joint angles of frames ``t + 1 .. t + horizon``. On the *commanded* track it also sees the
reference angles of those frames (``q_ref``: what a planner knows in advance; never the future
closed-loop command ``ctrl_cmd``, which is computed from future measurements). Frames are
decimated from the 1 kHz log to ``rate_hz`` (every ``cycle_rate / rate_hz``-th frame, the
instants the drives sampled); windows never cross an episode, so they never cross a split.

How reading works, and why it stays fast and bounded in memory:

- ``Source`` holds only a path and the file's metadata; every process (DataLoader workers
  included) opens its own read handle on first use (``hybridmech.data.reader.bulk``: a handle
  must not cross a fork).
- ``WindowStream`` is an ``IterableDataset`` of whole batches. Each epoch has a *plan*: episodes
  are shuffled (seeded by ``(seed, epoch)``), taken ``group_episodes`` at a time, and the windows of
  each group are shuffled and cut into batches (a shuffle buffer of a few episodes, as in
  tf.data/WebDataset). An episode is read with one contiguous read per channel, decimated and
  reduced to float32 in numpy, and kept only while its group is in use: memory is bounded by the
  group size, not by the dataset, and one read serves hundreds of windows.
- Batch ``b`` of the plan goes to worker ``b % workers`` and DataLoader returns batches in plan
  order, so the batch sequence does not depend on the number of workers, and ``skip_batches``
  resumes an epoch in the middle without reading what it skips.

Normalization (``Normalizer``) is fit on the training episodes only, per file (each file is one
mechanism; mixed-dof training pads J to the largest mechanism and carries a joint mask).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from hybridmech.core.errors import UserError
from hybridmech.data.reader import bulk_reader, file_identity
from hybridmech.data.splits import split_rows
from hybridmech.learn.checks import check_data, check_distinct_episodes, check_holdout

MODALITIES = ("q", "qd", "tau")  # the paper's three input modes: angle, velocity, torque
TRACKS = ("forecast", "commanded")
MIN_STD = 1e-8  # below this a channel is constant (passive-joint torque): it is centred, not scaled
MAX_FRAMES = 10**7  # t_in, horizon, train_episodes: at most this many (a day of frames at 100 Hz)
COMMANDED_INPUT = "q_ref"  # the channel the commanded track's ``cmd`` carries (``Normalizer.cmd_channel``)


@dataclass
class WindowSpec:
    """What one window holds; stored in every checkpoint."""

    t_in: int = 40  # input frames
    horizon: int = 10  # predicted frames (the paper uses 10, 25, 50)
    rate_hz: float = 100.0  # training rate (the log is 1 kHz)
    track: str = "forecast"  # "forecast" | "commanded"
    holdout_configs: list[int] = field(default_factory=list)  # structural configurations kept out of train/val/test ("ood" split)
    train_episodes: int = 0  # train on the first N training episodes of each file only (data-scarce studies); 0 = all

    def __post_init__(self):
        if self.track not in TRACKS:
            raise UserError(f"unknown track {self.track!r}; choose one of: {', '.join(TRACKS)}")
        for name, low, unit in (
            ("t_in", 2, " frames"),
            ("horizon", 3, " frames"),
            ("train_episodes", 0, ""),
        ):  # the physics residual differences 3 predicted frames
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise UserError(f"`{name}` must be an integer ≥ {low}{unit}, not {value!r}")
            if value > MAX_FRAMES:  # beyond any episode (and what a tensor dimension holds)
                raise UserError(f"`{name}` must be an integer from {low} to {MAX_FRAMES:,}{unit}, not {value!r}")
        if isinstance(self.rate_hz, bool) or not isinstance(self.rate_hz, int | float) or not 0 < self.rate_hz < float("inf"):
            raise UserError(f"`rate_hz` must be a finite number > 0, not {self.rate_hz!r}")
        held = self.holdout_configs
        if not isinstance(held, list | tuple) or any(isinstance(k, bool) or not isinstance(k, int) or k < 0 for k in held):
            raise UserError(f"`holdout_configs` must be configuration indices (integers ≥ 0), not {held!r}")


# ---------------------------------------------------------------------------------------------
# files


@dataclass
class Source:
    """One dataset file: its path and what a window needs to know about it (no open handle)."""

    path: str
    joint_names: list[str]
    actuated: list[bool]
    actuator_joints: list[str]
    cycle_s: float
    episode_start: np.ndarray
    episode_length: np.ndarray
    episode_config: np.ndarray
    splits: dict[str, np.ndarray]
    config_mjcf: list[str]
    fingerprint: str
    identity: tuple = ()  # (device, inode, mtime, size) of the file these metadata were read from (``reader.file_identity``)
    episode_seed: np.ndarray | None = None  # (E,) /episodes/seed: with the configuration's config_id, an episode's identity
    config_id: list[str] = field(default_factory=list)  # /configs/<k> config_id

    @property
    def joints(self) -> int:
        return len(self.joint_names)

    @classmethod
    def open(cls, path: str | Path) -> Source:
        from hybridmech.data import open_dataset

        with open_dataset(path) as ds:
            ok = ds.episodes.valid
            identity = file_identity(path)
            return cls(
                path=str(Path(path).resolve()),
                joint_names=list(ds.joint_names),
                actuated=[bool(a) for a in ds.actuated],
                actuator_joints=json.loads(ds.attrs["actuator_joints"]),
                cycle_s=float(ds.attrs["cycle_s"]),
                episode_start=ds.episodes.start.astype(np.int64),
                episode_length=np.where(ok, ds.episodes.length, 0).astype(np.int64),
                episode_config=ds.episodes.config.astype(np.int64),
                splits={name: ds.split(name) & ok for name in ("train", "val", "test")},
                config_mjcf=[ds.config_mjcf(k) for k in range(ds.configs)],
                fingerprint=str(ds.attrs.get("fingerprint", "")),
                identity=identity,
                episode_seed=ds.episodes.seed.astype(np.uint64),
                config_id=[_config_id(ds, k) for k in range(ds.configs)],
            )

    def decimation(self, rate_hz: float) -> int:
        factor = round(1.0 / (self.cycle_s * rate_hz))
        if factor < 1 or abs(factor * self.cycle_s * rate_hz - 1) > 1e-6:
            raise UserError(f"{self.path}: a training rate of {rate_hz:g} Hz does not divide the {1 / self.cycle_s:g} Hz log; choose a divisor of it")
        return factor

    def rows(self, split: str, spec: WindowSpec) -> np.ndarray:
        """``episodes_of`` under ``spec``: its held-out configurations, and on the train split only
        its first ``spec.train_episodes`` episodes where it sets that."""
        rows = self.episodes_of(split, spec.holdout_configs)
        return rows[: spec.train_episodes] if split == "train" and spec.train_episodes else rows

    def episodes_of(self, split: str, holdout: list[int]) -> np.ndarray:
        """Episode rows of a split: train/val/test (minus held-out configurations), ood (the held-out
        configurations), config:K (every episode of configuration K), all (``data.splits``)."""
        return split_rows(
            split,
            masks=self.splits,
            config=self.episode_config,
            valid=self.episode_length > 0,
            holdout=holdout,
            configs=len(self.config_mjcf),
            where=self.path,
        )


def _config_id(ds, k: int) -> str:
    """Configuration ``k``'s ``config_id`` (the hash of its compiled MJCF), computed from the stored
    MJCF where a file lacks the attribute."""
    stored = ds.file["configs"][str(k)].attrs.get("config_id")
    if stored:
        return str(stored)
    import hashlib

    return "mjcf:" + hashlib.sha256(ds.config_mjcf(k).encode()).hexdigest()[:16]


# ---------------------------------------------------------------------------------------------
# one episode, decimated


def read_episode(src: Source, row: int, spec: WindowSpec, fields: set[str]) -> dict[str, np.ndarray]:
    """Decimated arrays of one episode: ``q, qd, tau, q_exact`` (n, J) always; ``cmd`` (n, J) on the
    commanded track, the reference angle ``q_ref`` of each frame (0 on passive joints); with
    "physics": ``time`` (n,), ``tau_bar`` (n, J), the applied torque averaged over each frame's
    difference stencil, and ``stencil_weight`` (n,), the stencil's weight sum
    (``consistency.coarse_torque``, ``coarse_weight``); with "kinematics": ``ee`` (n, 3),
    ``ee_quat`` (n, 4) and ``anchors`` (n, J, 3)."""
    f = bulk_reader(src.path, src.identity or None)
    length = int(src.episode_length[row])
    step = src.decimation(spec.rate_hz)
    n = (length - 1) // step + 1
    # each channel's whole episode, checked against its CRC-32 (``reader.read_block``), then decimated
    decimated = lambda name: f.episode(name, row)[:length][::step][:n]  # noqa: E731  the frames s, s + step, …
    out = {name: decimated(name).astype(np.float32) for name in ("q", "qd", "tau", "q_exact")}
    if spec.track == "commanded":
        # the reference angle the controller tracked at each frame, sampled like q: known in
        # advance, unlike the closed-loop command (computed from the measurements it reacts to)
        if COMMANDED_INPUT not in f:
            raise UserError(
                f"{src.path}: no reference channel {COMMANDED_INPUT} (a file of dataset format 1.0); the commanded track needs it: regenerate the dataset with this version of hybridmech"
            )
        cmd = np.zeros((n, src.joints), np.float32)
        cmd[:, [src.joint_names.index(name) for name in src.actuator_joints]] = decimated(COMMANDED_INPUT)
        out["cmd"] = cmd
    if "physics" in fields:
        from hybridmech.learn.consistency import coarse_torque, coarse_weight

        raw = {name: f.episode(name, row)[:length] for name in ("time", "tau_exact")}
        out["time"] = raw["time"][::step][:n].astype(np.float64)
        out["tau_bar"] = coarse_torque(raw, step, n).astype(np.float32)
        out["stencil_weight"] = coarse_weight(raw, step, n).astype(np.float32)
    if "kinematics" in fields:
        out["ee"] = decimated("ee_pos").astype(np.float32)
        out["ee_quat"] = decimated("ee_quat").astype(np.float32)
        out["anchors"] = decimated("joint_pos").astype(np.float32)
    return out


# ---------------------------------------------------------------------------------------------
# normalization


@dataclass
class Normalizer:
    """Per-joint statistics of one file's training episodes (lists, so a checkpoint stays plain)."""

    mean: list[list[float]]  # (3, J) of q, qd, tau
    std: list[list[float]]  # (3, J); 1 where a channel is constant
    dq_scale: list[float]  # (J,) RMS of q_exact[t+H] − (q[t] + H·Δt·qd[t]) on train: the output scale of every learned model
    cmd_mean: list[float]  # (J,) of the commanded track's input, the reference angle q_ref (0 on passive joints)
    cmd_std: list[float]  # (J,); 1 where constant (passive joints, and every joint off the commanded track)
    # the channel cmd_mean/cmd_std describe: q_ref; a checkpoint without the field was fit on the
    # earlier commanded track's ctrl_cmd (``check_commanded`` refuses it on the commanded track)
    cmd_channel: str = "ctrl_cmd"

    @classmethod
    def fit(cls, src: Source, rows: np.ndarray, spec: WindowSpec) -> Normalizer:
        if len(rows) == 0:
            raise UserError(f"{src.path}: no training episodes (all held out?); generate more episodes or hold out fewer configurations")
        J, H = src.joints, spec.horizon
        total = np.zeros((3, J)), np.zeros((3, J))  # sum, sum of squares
        count, dq2, dq_count = 0, np.zeros(J), 0
        cmd_sum, cmd_sq = np.zeros(J), np.zeros(J)
        for row in rows:
            ep = read_episode(src, int(row), spec, set())
            x = np.stack([ep[m] for m in MODALITIES]).astype(np.float64)  # (3, n, J)
            total[0][:] += x.sum(1)
            total[1][:] += (x**2).sum(1)
            count += x.shape[1]
            # what constant-velocity extrapolation misses at the last horizon step: the part the models learn
            dq = ep["q_exact"][H:].astype(np.float64) - ep["q"][:-H] - ep["qd"][:-H] * (H / spec.rate_hz)
            dq2 += (dq**2).sum(0)
            dq_count += len(dq)
            if "cmd" in ep:
                cmd_sum += ep["cmd"].sum(0)
                cmd_sq += (ep["cmd"].astype(np.float64) ** 2).sum(0)
        mean = total[0] / count
        std = np.sqrt(np.maximum(total[1] / count - mean**2, 0))
        std = np.where(std < MIN_STD * (1 + np.abs(mean)), 1.0, std)  # zero-variance guard
        dq_scale = np.sqrt(dq2 / max(dq_count, 1))
        dq_scale = np.where(dq_scale < 1e-6, 1e-6, dq_scale)  # a joint that never moves (still finite)
        cmd_mean = cmd_sum / count
        cmd_std = np.sqrt(np.maximum(cmd_sq / count - cmd_mean**2, 0))
        cmd_std = np.where(cmd_std < MIN_STD * (1 + np.abs(cmd_mean)), 1.0, cmd_std)
        return cls(mean.tolist(), std.tolist(), dq_scale.tolist(), cmd_mean.tolist(), cmd_std.tolist(), COMMANDED_INPUT)

    def inputs(self, hist: np.ndarray) -> np.ndarray:
        """Angle, velocity and torque ``hist`` (..., J, 3) in the models' normalized units."""
        a = self.arrays()
        return (hist - a["mean"].T) / a["std"].T

    def arrays(self) -> dict[str, np.ndarray]:
        """The statistics as float32 arrays, made once: the loader asks for them per episode and
        batch, and converting the nested lists each time cost more than a small model's step."""
        if "_arrays" not in self.__dict__:
            self.__dict__["_arrays"] = {k: np.asarray(v, np.float32) for k, v in asdict(self).items() if k != "cmd_channel"}
        return self.__dict__["_arrays"]


def check_commanded(normalizer: Normalizer, spec: WindowSpec, where: str) -> None:
    """A one-line UserError for a run of the commanded track trained before it fed ``q_ref`` (its
    model learned from future ``ctrl_cmd``, which this version no longer reads)."""
    if spec.track == "commanded" and normalizer.cmd_channel != COMMANDED_INPUT:
        raise UserError(
            f"{where}: this run was trained on the earlier commanded track (future {normalizer.cmd_channel}); the commanded track now takes the future reference {COMMANDED_INPUT}: retrain it with this version"
        )


# ---------------------------------------------------------------------------------------------
# batches


@dataclass
class Layout:
    """How the files map onto the padded joint axis of one model."""

    sources: list[Source]
    normalizers: list[Normalizer]
    slots: list[int] | None = None  # model slot (training file) of each source; None: the identity
    joints_override: int | None = None  # the model's padded J when evaluating on fewer files

    def slot(self, k: int) -> int:
        return k if self.slots is None else self.slots[k]

    @property
    def joints(self) -> int:
        return self.joints_override or max(s.joints for s in self.sources)


def collate(
    episodes: list[dict[str, np.ndarray]],
    which: np.ndarray,
    ends: np.ndarray,
    file_of: list[int],
    layout: Layout,
    spec: WindowSpec,
    meta: np.ndarray,
    *,
    q_hist: bool = True,
) -> dict[str, torch.Tensor]:
    """Gather the windows (episode ``which[i]`` of ``episodes``, ending at ``ends[i]``) into padded
    tensors. ``meta`` (B, 3) carries (file, global config, global episode) per window; ``q_hist``
    False leaves out the raw angles of the input frames, which only the models that compute
    kinematics from them read (``needs_q_hist``)."""
    B, J, T, H = len(which), layout.joints, spec.t_in, spec.horizon
    past = ends[:, None] + np.arange(-T + 1, 1)  # (B, T)
    future = ends[:, None] + np.arange(1, H + 1)  # (B, H)
    x = np.zeros((B, T, J, 3), np.float32)
    raw_last = np.zeros((B, J, 3), np.float32)
    angles = np.zeros((B, T, J), np.float32) if q_hist else None
    y = np.zeros((B, H, J), np.float32)
    mask = np.zeros((B, J), bool)
    dq_scale = np.ones((B, J), np.float32)
    cmd = np.zeros((B, H, J), np.float32) if spec.track == "commanded" else None
    physics = "tau_bar" in episodes[0]
    kinematic = "ee" in episodes[0]
    if physics:
        times = np.zeros((B, H + 1), np.float32)
        tau_bar = np.zeros((B, H, J), np.float32)
        stencil_weight = np.zeros((B, H), np.float32)
        q_anchor = np.zeros((B, J), np.float32)
    if kinematic:
        ee = np.zeros((B, H, 3), np.float32)
        ee_quat = np.zeros((B, H, 4), np.float32)
        anchors = np.zeros((B, H, J, 3), np.float32)
    for e in np.unique(which):
        rows = np.flatnonzero(which == e)
        ep, k = episodes[e], file_of[e]
        n_j = ep["q"].shape[1]
        norm = layout.normalizers[k].arrays()
        p, fu = past[rows], future[rows]
        if "x_normalized" in ep:  # normalized once per episode (``WindowStream._load_group``): the same values
            x[rows, :, :n_j] = ep["x_normalized"][p]
            raw_last[rows, :n_j] = np.stack([ep[m][ends[rows]] for m in MODALITIES], -1)
            if angles is not None:
                angles[rows, :, :n_j] = ep["q"][p]
        else:
            hist = np.stack([ep[m][p] for m in MODALITIES], -1)  # (b, T, J_k, 3)
            x[rows, :, :n_j] = layout.normalizers[k].inputs(hist)
            raw_last[rows, :n_j] = hist[:, -1]
            if angles is not None:
                angles[rows, :, :n_j] = hist[..., 0]
        y[rows, :, :n_j] = ep["q_exact"][fu]
        mask[rows, :n_j] = True
        dq_scale[rows, :n_j] = norm["dq_scale"]
        if cmd is not None:
            cmd[rows, :, :n_j] = (ep["cmd"][fu] - norm["cmd_mean"]) / norm["cmd_std"]
        if physics:
            t0 = ep["time"][ends[rows]]
            times[rows] = (ep["time"][np.concatenate([ends[rows, None], fu], 1)] - t0[:, None]).astype(np.float32)
            tau_bar[rows, :, :n_j] = ep["tau_bar"][fu]
            stencil_weight[rows] = ep["stencil_weight"][fu]
            q_anchor[rows, :n_j] = ep["q_exact"][ends[rows]]
        if kinematic:
            ee[rows] = ep["ee"][fu]
            ee_quat[rows] = ep["ee_quat"][fu]
            anchors[rows, :, :n_j] = ep["anchors"][fu]
    batch = {
        "x": torch.from_numpy(x),  # (B, T, J, 3) normalized angle, velocity, torque
        "q_last": torch.from_numpy(raw_last[..., 0].copy()),  # (B, J) raw measured angle at t
        "qd_last": torch.from_numpy(raw_last[..., 1].copy()),  # (B, J) raw measured velocity at t
        "mask": torch.from_numpy(mask),  # (B, J) real (not padded) joints
        "dq_scale": torch.from_numpy(dq_scale),  # (B, J)
        "y": torch.from_numpy(y),  # (B, H, J) exact future angles, rad
        "meta": torch.from_numpy(np.concatenate([meta, ends[:, None]], 1)),  # (B, 4) file, config, episode, t
    }
    if angles is not None:
        batch["q_hist"] = torch.from_numpy(angles)  # (B, T, J) raw measured angles (for forward kinematics)
    if cmd is not None:
        batch["cmd"] = torch.from_numpy(cmd)  # (B, H, J) normalized reference angles q_ref of the future frames
    if physics:
        batch |= {
            "times": torch.from_numpy(times),  # (B, H+1) s since frame t, with the fieldbus jitter
            "tau_bar": torch.from_numpy(tau_bar),  # (B, H, J) applied torque over each future frame's stencil
            "stencil_weight": torch.from_numpy(stencil_weight),  # (B, H) ρ of each future frame's stencil
            "q_anchor": torch.from_numpy(q_anchor),  # (B, J) exact q(t)
        }
    if kinematic:
        batch |= {"ee": torch.from_numpy(ee), "ee_quat": torch.from_numpy(ee_quat), "anchors": torch.from_numpy(anchors)}
    return batch


def split_episodes(layout: Layout, spec: WindowSpec, split: str) -> tuple[list[tuple[int, int, int]], list[int]]:
    """(file, row, windows) of every episode of the split that holds a window, and the global
    index of each file's first configuration."""
    episodes, config_offsets, config_offset = [], [], 0
    for k, src in enumerate(layout.sources):
        config_offsets.append(config_offset)
        config_offset += len(src.config_mjcf)
        step = src.decimation(spec.rate_hz)
        for row in src.rows(split, spec):
            n = (int(src.episode_length[row]) - 1) // step + 1
            windows = n - spec.t_in - spec.horizon + 1
            if windows > 0:
                episodes.append((k, int(row), windows))
    return episodes, config_offsets


class WindowStream(torch.utils.data.IterableDataset):
    """Batches of windows of one split of several files (see the module docstring)."""

    def __init__(
        self,
        layout: Layout,
        spec: WindowSpec,
        split: str,
        *,
        batch_size: int,
        shuffle: bool,
        seed: int = 0,
        group_episodes: int = 8,
        fields: tuple[str, ...] = (),
        window_stride: int = 1,
        q_hist: bool = True,
    ):
        super().__init__()
        self.layout, self.spec, self.split = layout, spec, split
        self.batch_size, self.shuffle, self.seed, self.group_episodes = batch_size, shuffle, seed, group_episodes
        self.fields, self.window_stride, self.q_hist = set(fields), window_stride, q_hist
        self.epoch, self.skip_batches = 0, 0
        self.episodes, self.config_offsets = split_episodes(layout, spec, split)

    @property
    def windows(self) -> int:
        return sum(len(range(self._phase(), w, self.window_stride)) for *_, w in self.episodes)

    def _phase(self) -> int:
        """First window of each episode this epoch: strided training sees every window over ``stride`` epochs."""
        return self.epoch % self.window_stride if self.shuffle else 0

    def plan(self) -> list[list[tuple[int, np.ndarray]]]:
        """This epoch's batches: per batch, a list of (group, window indices within the group).
        Groups are lists of episode indices; see ``groups``."""
        groups = self.groups()
        rng = np.random.default_rng([self.seed, self.epoch])
        order = []  # (group, local window) in stream order
        for g, members in enumerate(groups):
            count = sum(len(range(self._phase(), self.episodes[e][2], self.window_stride)) for e in members)
            local = rng.permutation(count) if self.shuffle else np.arange(count)
            order.append(np.stack([np.full(count, g), local], 1))
        stream = np.concatenate(order) if order else np.zeros((0, 2), int)
        batches = []
        for start in range(0, len(stream), self.batch_size):  # the last batch is kept: no window is ever dropped
            chunk = stream[start : start + self.batch_size]
            batches.append([(int(g), chunk[chunk[:, 0] == g, 1]) for g in np.unique(chunk[:, 0])])
        return batches

    def groups(self) -> list[list[int]]:
        order = np.random.default_rng([self.seed, self.epoch, 1]).permutation(len(self.episodes)) if self.shuffle else np.arange(len(self.episodes))
        return [order[i : i + self.group_episodes].tolist() for i in range(0, len(order), self.group_episodes)]

    def __len__(self) -> int:
        return -(-self.windows // self.batch_size)

    def _load_group(self, members: list[int]):
        """The group's episodes (with their inputs normalized once, ``x_normalized``), files, (member,
        end frame) of its windows this epoch, and (file, global config, global episode) of each
        member."""
        episodes, file_of, index, meta = [], [], [], []
        for i, e in enumerate(members):
            k, row, windows = self.episodes[e]
            ep = read_episode(self.layout.sources[k], row, self.spec, self.fields)
            ep["x_normalized"] = self.layout.normalizers[k].inputs(np.stack([ep[m] for m in MODALITIES], -1))  # (n, J_k, 3): once, not per batch
            episodes.append(ep)
            file_of.append(k)
            ends = np.arange(self._phase(), windows, self.window_stride) + self.spec.t_in - 1
            index.append(np.stack([np.full(len(ends), i), ends], 1))
            meta.append((self.layout.slot(k), self.config_offsets[k] + int(self.layout.sources[k].episode_config[row]), e))
        return episodes, file_of, np.concatenate(index), np.asarray(meta, np.int64)

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        groups = self.groups()
        cache: dict[int, tuple] = {}
        for b, parts in enumerate(self.plan()):
            if b < self.skip_batches or b % workers != worker:
                continue
            needed = {g for g, _ in parts}
            for g in [g for g in cache if g not in needed]:  # memory: the groups of this batch only (a batch may span several small ones)
                del cache[g]
            pieces = []
            for g, local in parts:
                if g not in cache:
                    cache[g] = self._load_group(groups[g])
                pieces.append((g, local, cache[g][2]))
            yield self._collate(pieces, cache)

    def _collate(self, pieces, cache):
        episodes, file_of, which, ends, meta = [], [], [], [], []
        for g, local, index in pieces:
            eps, fof, _, members_meta = cache[g]
            base = len(episodes)
            episodes += eps
            file_of += fof
            which.append(index[local, 0] + base)
            ends.append(index[local, 1])
            meta.append(members_meta[index[local, 0]])
        return collate(
            episodes, np.concatenate(which), np.concatenate(ends), file_of, self.layout, self.spec, np.concatenate(meta), q_hist=self.q_hist
        )


def loader(stream, workers: int = 0, pin_memory: bool = False):
    """What a training epoch iterates: a DataLoader over a lazy stream of whole batches (the stream
    batches itself; ``pin_memory`` for non-blocking copies to a GPU), or the in-memory cache itself."""
    if not isinstance(stream, WindowStream):
        return stream  # cache.WindowCache: its batches already live on the training device
    return torch.utils.data.DataLoader(
        stream, batch_size=None, num_workers=workers, persistent_workers=False, prefetch_factor=4 if workers else None, pin_memory=pin_memory
    )


def build_layout(paths: list[str | Path], spec: WindowSpec) -> Layout:
    """Open the files, fit one normalizer per file on its training episodes."""
    if not paths:
        raise UserError("give at least one dataset")
    resolved = [Path(p).resolve() for p in paths]
    twice = sorted({str(p) for p in resolved if resolved.count(p) > 1})
    if twice:
        raise UserError(f"{twice[0]} is given twice; give each dataset once (a file given twice would count its windows twice)")
    sources = [Source.open(p) for p in paths]
    check_holdout(sources, spec)
    check_distinct_episodes(sources, spec)
    normalizers = [Normalizer.fit(src, src.rows("train", spec), spec) for src in sources]  # reads (and checks) the training episodes
    check_data(sources, spec)  # and the others
    return Layout(sources, normalizers)


def check_windows(layout: Layout, spec: WindowSpec, splits: tuple[str, ...], what: str) -> None:
    """A one-line UserError, before any work starts, when a split that ``what`` needs holds no
    window of ``t_in + horizon`` frames (a file of one or two episodes has no val or test split; a
    holdout can take a split's every episode; a horizon can outgrow the episodes)."""
    for split in splits:
        episodes, _ = split_episodes(layout, spec, split)
        if episodes:
            continue
        rows = [len(src.rows(split, spec)) for src in layout.sources]
        names = ", ".join(src.path for src in layout.sources)
        frames = spec.t_in + spec.horizon
        if sum(rows) == 0:
            held = f" once configurations {', '.join(map(str, spec.holdout_configs))} are held out" if spec.holdout_configs else ""
            why = f"has no episodes{held}" + ("" if spec.holdout_configs else " (val and test get episodes in files of 3 or more)")
            fix = "generate more episodes" + (" or hold out fewer configurations" if spec.holdout_configs else "")
        else:
            longest = max(
                (int(src.episode_length[r]) - 1) // src.decimation(spec.rate_hz) + 1 for src in layout.sources for r in src.rows(split, spec)
            )
            why = f"has {sum(rows)} episode(s), the longest {longest} frames at {spec.rate_hz:g} Hz: none holds a window of t_in + horizon = {frames} frames"
            fix = "lower `horizon` (or t_in), or generate longer episodes"
        raise UserError(f"{names}: the {split} split {why}, and {what} needs one; {fix}")
