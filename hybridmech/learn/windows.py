"""What a training window is, and the files it comes from: ``WindowSpec``, ``Source``, ``read_episode``,
``Normalizer`` and ``Files`` (the files of one model), opened by ``open_files``.

A *window* ends at decimated frame ``t`` of one episode: the model sees the past ``t_in`` frames of
measured (angle, velocity, torque) per joint, frames ``t - t_in + 1 .. t``, and predicts the exact
joint angles of frames ``t + 1 .. t + horizon``. On the *commanded* track it also sees the
reference angles of those frames (``q_ref``: what a planner knows in advance; never the future
closed-loop command ``ctrl_cmd``, which is computed from future measurements). Frames are
decimated from the 1 kHz log to ``rate_hz`` (every ``cycle_rate / rate_hz``-th frame, the
instants the drives sampled); windows never cross an episode, so they never cross a split.

Every process (DataLoader workers included) opens its own read handle on first use
(``hybridmech.data.reader.bulk``: a handle must not cross a fork); ``Source`` holds only a path
and the file's metadata. An episode is read with one contiguous read per channel, checked
against its CRC-32, decimated and reduced to float32 in numpy (``read_episode``). How episodes
become batches is ``hybridmech.learn.batches``.

Normalization (``Normalizer``) is fit on the training episodes only, per file (each file is one
mechanism; mixed-dof training pads J to the largest mechanism and carries a joint mask).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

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
    stored = ds.config_attrs(k).get("config_id")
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
    (``residual.coarse_torque``, ``coarse_weight``); with "kinematics": ``ee`` (n, 3),
    ``ee_quat`` (n, 4) and ``anchors`` (n, J, 3)."""
    f = bulk_reader(src.path, src.identity or None)
    length = int(src.episode_length[row])
    step = src.decimation(spec.rate_hz)
    n = (length - 1) // step + 1
    # the frames s, s + step, … of each channel (its whole episode checked against its CRC-32 on first read)
    decimated = lambda name: f.episode(name, row, step)  # noqa: E731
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
        from hybridmech.learn.residual import coarse_torque, coarse_weight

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
    dq_scale: list[float]  # (J,) RMS on train of what ``baseline_motion`` misses at t+H: the output scale of every learned model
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
            if "cmd" in ep:  # on the commanded track the actuated joints' baseline is the reference's motion
                act = np.asarray(src.actuated, bool)
                dq[:, act] = ep["q_exact"][H:, act].astype(np.float64) - ep["q"][:-H, act] - (ep["cmd"][H:, act] - ep["cmd"][:-H, act])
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


@dataclass
class Files:
    """The files one model reads, mapped onto its padded joint axis."""

    sources: list[Source]
    normalizers: list[Normalizer]
    slots: list[int] | None = None  # model slot (training file) of each source; None: the identity
    joints_override: int | None = None  # the model's padded J when evaluating on fewer files

    def slot(self, k: int) -> int:
        return k if self.slots is None else self.slots[k]

    @property
    def joints(self) -> int:
        return self.joints_override or max(s.joints for s in self.sources)

    @property
    def config_offsets(self) -> list[int]:
        """The global index of each file's first configuration (``Batch.meta[:, 1]``)."""
        return np.cumsum([0] + [len(s.config_mjcf) for s in self.sources[:-1]]).tolist()


def open_files(paths: list[str | Path], spec: WindowSpec) -> Files:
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
    return Files(sources, normalizers)


def split_episodes(files: Files, spec: WindowSpec, split: str) -> list[tuple[int, int, int]]:
    """The window index of a split: (file, row, windows) of every episode that holds a window."""
    episodes = []
    for k, src in enumerate(files.sources):
        step = src.decimation(spec.rate_hz)
        for row in src.rows(split, spec):
            windows = (int(src.episode_length[row]) - 1) // step + 1 - spec.t_in - spec.horizon + 1
            if windows > 0:
                episodes.append((k, int(row), windows))
    return episodes


def check_windows(files: Files, spec: WindowSpec, splits: tuple[str, ...], what: str) -> None:
    """A one-line UserError, before any work starts, when a split that ``what`` needs holds no
    window of ``t_in + horizon`` frames (a file of one or two episodes has no val or test split; a
    holdout can take a split's every episode; a horizon can outgrow the episodes)."""
    for split in splits:
        if split_episodes(files, spec, split):
            continue
        rows = [len(src.rows(split, spec)) for src in files.sources]
        names = ", ".join(src.path for src in files.sources)
        frames = spec.t_in + spec.horizon
        if sum(rows) == 0:
            held = f" once configurations {', '.join(map(str, spec.holdout_configs))} are held out" if spec.holdout_configs else ""
            why = f"has no episodes{held}" + ("" if spec.holdout_configs else " (val and test get episodes in files of 3 or more)")
            fix = "generate more episodes" + (" or hold out fewer configurations" if spec.holdout_configs else "")
        else:
            longest = max(
                (int(src.episode_length[r]) - 1) // src.decimation(spec.rate_hz) + 1 for src in files.sources for r in src.rows(split, spec)
            )
            why = f"has {sum(rows)} episode(s), the longest {longest} frames at {spec.rate_hz:g} Hz: none holds a window of t_in + horizon = {frames} frames"
            fix = "lower `horizon` (or t_in), or generate longer episodes"
        raise UserError(f"{names}: the {split} split {why}, and {what} needs one; {fix}")
