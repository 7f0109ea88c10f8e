"""Batches of training windows: one window index, one gather, two storage modes.

``split_episodes`` is the window index of a split (every episode with a window, and how many it
holds). ``Frames`` holds some episodes' decimated frames back to back, padded to the model's
joint axis and normalized, with a small table per window; ``Frames.gather`` turns window ids into
a ``Batch``, the one definition of what every model, loss and metric reads.

``Windows`` is an epoch of batches of one split. ``storage = "memory"`` builds one ``Frames`` of
the whole split on the training device, once (at the training rate a split is small: the
default dataset's training windows are ~20 MB at 100 Hz), and gathers a chunk of batches per
``index_select``. ``storage = "lazy"`` is for data larger than memory: episodes are shuffled,
taken ``group_episodes`` at a time, each group read into a ``Frames`` when the plan reaches it
and dropped after (a shuffle buffer of a few episodes, as in tf.data/WebDataset: memory bounded
by the group, one read per channel serving hundreds of windows). The lazy epoch's batches go to
the DataLoader workers in turn, and DataLoader returns them in plan order, so the batch
sequence does not depend on the number of workers. Both modes are seeded by ``(seed, epoch)``
and resume mid-epoch with ``skip_batches``, without reading what they skip; unshuffled, they give
the same batches in the same order.
"""

from __future__ import annotations

import os
from typing import TypedDict

import numpy as np
import torch

from hybridmech.core import resources
from hybridmech.core.errors import UserError
from hybridmech.learn.windows import MODALITIES, Files, WindowSpec, check_windows, read_episode, split_episodes

STORAGE = ("memory", "lazy")
MEMORY_SHARE = 0.25  # "auto" holds a split in memory when it takes at most this share of the free memory ...
MEMORY_CAP = 8 << 30  # ... and at most this many bytes
CHUNK_BYTES = 16 << 20  # the batches one gather of the memory path takes: a gather per batch costs ~5 % of linear's step


class Batch(TypedDict, total=False):
    """What ``Frames.gather`` returns and every model takes (B windows, T = t_in, H = horizon,
    J = the model's padded joints)."""

    x: torch.Tensor  # (B, T, J, 3) normalized measured angle, velocity, torque
    q_last: torch.Tensor  # (B, J) raw measured angle at the last input frame t
    qd_last: torch.Tensor  # (B, J) raw measured velocity at t
    mask: torch.Tensor  # (B, J) real (not padded) joints
    dq_scale: torch.Tensor  # (B, J) each joint's output scale (``Normalizer.dq_scale``)
    y: torch.Tensor  # (B, H, J) exact future angles [rad]
    meta: torch.Tensor  # (B, 4) file slot, global configuration, episode row in its file, t
    q_hist: torch.Tensor  # (B, T, J) raw measured angles (models with ``needs_q_hist``)
    cmd: torch.Tensor  # (B, H, J) commanded track: normalized reference angles q_ref of the future frames
    ref: torch.Tensor  # (B, H+1, J) commanded track: the raw reference q_ref [rad] at t and the future frames (0 on passive joints)
    actuated: torch.Tensor  # (B, J) commanded track: the joints a motor drives (the ones q_ref names)
    times: torch.Tensor  # (B, H+1) "physics": s since frame t, with the fieldbus jitter
    tau_bar: torch.Tensor  # (B, H, J) "physics": applied torque over each future frame's stencil
    stencil_weight: torch.Tensor  # (B, H) "physics": ρ of each future frame's stencil
    q_anchor: torch.Tensor  # (B, J) "physics": exact q(t)
    ee: torch.Tensor  # (B, H, 3) "kinematics": logged end-effector position [m]
    ee_quat: torch.Tensor  # (B, H, 4) "kinematics": its orientation
    anchors: torch.Tensor  # (B, H, J, 3) "kinematics": logged joint anchors [m]


class Frames:
    """The frames of ``episodes`` ((file, row, windows) each) back to back on ``device``, and a
    table per window of what it takes from its episode and its last input frame."""

    def __init__(self, files: Files, spec: WindowSpec, episodes, *, fields=(), q_hist: bool = True, device="cpu"):
        self.spec, self.q_hist, self.device = spec, q_hist, torch.device(device)
        J, T, offsets = files.joints, spec.t_in, files.config_offsets
        frames: dict[str, list[np.ndarray]] = {}
        per_episode: dict[str, list[np.ndarray]] = {"mask": [], "dq_scale": [], "meta": [], "start": [], "actuated": []}
        window_ends, window_episode, window_local = [], [], []
        offset = 0
        for e, (k, row, windows) in enumerate(episodes):
            src, norm = files.sources[k], files.normalizers[k]
            for name, value in _padded(read_episode(src, row, spec, set(fields)), norm, J).items():
                frames.setdefault(name, []).append(value)
            n_j, n = src.joints, len(frames["q"][-1])
            per_episode["mask"].append(np.arange(J) < n_j)
            per_episode["actuated"].append(np.pad(np.asarray(src.actuated, bool), (0, J - n_j)))
            per_episode["dq_scale"].append(np.pad(norm.arrays()["dq_scale"], (0, J - n_j), constant_values=1))
            per_episode["meta"].append(np.array([files.slot(k), offsets[k] + int(src.episode_config[row]), row], np.int64))
            per_episode["start"].append(np.array(offset, np.int64))
            local = np.arange(windows)
            window_local.append(local)
            window_ends.append((offset + T - 1 + local).astype(np.int64))
            window_episode.append(np.full(windows, e))
            offset += n
        tensor = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(self.device)  # noqa: E731
        flat = {name: np.concatenate(parts) for name, parts in frames.items()}
        episode_of = {name: np.stack(parts) for name, parts in per_episode.items()}
        end, episode = np.concatenate(window_ends), np.concatenate(window_episode)
        self.window_local = np.concatenate(window_local)  # (N,) each window's index in its episode (the stride's phase)
        # one index_select per table, where each field would be a gather of its own (linear's step pays for every op)
        self.window_first = tensor(end - (T - 1))  # (N,) flat index of each window's first input frame
        self.window_meta = tensor(np.concatenate([episode_of["meta"][episode], (end - episode_of["start"][episode])[:, None]], 1))  # (N, 4)
        self.window_mask = tensor(episode_of["mask"][episode])  # (N, J)
        self.window_actuated = tensor(episode_of["actuated"][episode]) if spec.track == "commanded" else None  # (N, J)
        self.window_last = tensor(
            np.stack([flat["q"][end], flat.pop("qd")[end], episode_of["dq_scale"][episode]], 1)
        )  # (N, 3, J): q, qd at t; dq_scale
        if not q_hist:
            del flat["q"]  # the frames' raw angles serve q_hist only
        self.frames = {name: tensor(value) for name, value in flat.items()}
        self._views: dict[tuple[str, int, int], torch.Tensor] = {}

    @property
    def bytes(self) -> int:
        tables = [*self.frames.values(), self.window_first, self.window_meta, self.window_mask, self.window_last]
        tables += [self.window_actuated] if self.window_actuated is not None else []
        return sum(t.numel() * t.element_size() for t in tables)

    def ids(self, stride: int = 1, phase: int = 0) -> np.ndarray:
        """The windows of every ``stride``-th end frame from ``phase`` on, in episode order."""
        return np.flatnonzero(self.window_local % stride == phase)

    def runs(self, name: str, first: torch.Tensor, length: int, offset: int = 0) -> torch.Tensor:
        """Frames ``first + offset`` … ``first + offset + length − 1`` of field ``name`` for each
        window, (B, length, …): the field seen as every run of ``length`` frames is a strided view
        (no copy, no table of every window's rows), and a batch is one ``index_select`` of B rows."""
        if (name, length, offset) not in self._views:
            frames = self.frames[name][offset:]
            shape, strides = (len(frames) - length + 1, length, *frames.shape[1:]), (frames.stride(0), *frames.stride())
            self._views[name, length, offset] = frames.as_strided(shape, strides)
        return torch.index_select(self._views[name, length, offset], 0, first)

    def gather(self, ids: torch.Tensor) -> Batch:
        """The batch of windows ``ids`` (B,)."""
        T, H, runs = self.spec.t_in, self.spec.horizon, self.runs
        first = torch.index_select(self.window_first, 0, ids)  # (B,) each window's first input frame
        q_last, qd_last, dq_scale = torch.index_select(self.window_last, 0, ids).unbind(1)  # (B, J) each
        batch = Batch(
            x=runs("x", first, T),
            q_last=q_last,
            qd_last=qd_last,
            mask=torch.index_select(self.window_mask, 0, ids),
            dq_scale=dq_scale,
            y=runs("q_exact", first, H, T),  # the frames after the last input frame
            meta=torch.index_select(self.window_meta, 0, ids),
        )
        if self.q_hist:
            batch["q_hist"] = runs("q", first, T)
        if "cmd" in self.frames:
            batch["cmd"] = runs("cmd", first, H, T)
            batch["ref"] = runs("ref", first, H + 1, T - 1)  # the last input frame's reference and the future's
            batch["actuated"] = torch.index_select(self.window_actuated, 0, ids)
        if "time" in self.frames:
            stencil = runs("time", first, H + 1, T - 1)  # (B, H+1): the last input frame's time and the future's
            batch["times"] = (stencil - stencil[:, :1]).float()
            batch["tau_bar"] = runs("tau_bar", first, H, T)
            batch["stencil_weight"] = runs("stencil_weight", first, H, T)
            batch["q_anchor"] = runs("q_exact", first, 1, T - 1)[:, 0]
        if "ee" in self.frames:
            batch["ee"] = runs("ee", first, H, T)
            batch["ee_quat"] = runs("ee_quat", first, H, T)
            batch["anchors"] = runs("anchors", first, H, T)
        return batch


def _padded(ep: dict[str, np.ndarray], norm, J: int) -> dict[str, np.ndarray]:
    """One decimated episode's per-frame arrays as ``Frames`` holds them: joints padded to ``J``,
    inputs and reference normalized."""
    n, n_j = ep["q"].shape
    a = norm.arrays()
    pad = lambda v: v if n_j == J else np.pad(v, [(0, 0), (0, J - n_j)] + [(0, 0)] * (v.ndim - 2))  # noqa: E731  joints are axis 1
    out = {"x": pad(norm.inputs(np.stack([ep[m] for m in MODALITIES], -1)))}  # (n, J, 3)
    for name in ("q", "qd", "q_exact", "tau_bar"):
        if name in ep:
            out[name] = pad(ep[name])
    if "cmd" in ep:
        out["cmd"] = pad((ep["cmd"] - a["cmd_mean"]) / a["cmd_std"])
        out["ref"] = pad(ep["cmd"])
    if "time" in ep:
        out["time"], out["stencil_weight"] = ep["time"], ep["stencil_weight"]
    if "ee" in ep:
        out["ee"], out["ee_quat"], out["anchors"] = ep["ee"], ep["ee_quat"], pad(ep["anchors"])
    return out


class Windows(torch.utils.data.IterableDataset):
    """The batches of one epoch of one split (module docstring); ``epoch`` and ``skip_batches``
    say which epoch and where in it."""

    def __init__(
        self,
        files: Files,
        spec: WindowSpec,
        split: str,
        *,
        batch_size: int,
        shuffle: bool,
        seed: int = 0,
        storage: str = "memory",
        group_episodes: int = 8,
        fields: tuple[str, ...] = (),
        window_stride: int = 1,
        q_hist: bool = True,
        device: torch.device | str = "cpu",
    ):
        super().__init__()
        if storage not in STORAGE:
            raise UserError(f"unknown storage {storage!r}; choose one of: {', '.join(STORAGE)}")
        self.files, self.spec, self.split, self.storage = files, spec, split, storage
        self.batch_size, self.shuffle, self.seed, self.group_episodes = batch_size, shuffle, seed, group_episodes
        self.options = {"fields": tuple(fields), "q_hist": q_hist}
        self.window_stride, self.epoch, self.skip_batches = window_stride, 0, 0
        self.episodes = split_episodes(files, spec, split)
        self.frames = None
        if storage == "lazy" or torch.device(device).type == "cpu":
            resources.keep_freed_memory()  # each chunk of batches (or episode group) reuses freed memory, not fresh pages
        if storage == "memory":
            if not self.episodes:  # nothing to hold: say why in one line (numpy would say "need at least one array to stack")
                check_windows(files, spec, (split,), "the in-memory data path")
            self.frames = Frames(files, spec, self.episodes, device=device, **self.options)

    def _phase(self) -> int:
        """First window of each episode this epoch: strided training sees every window over ``stride`` epochs."""
        return self.epoch % self.window_stride if self.shuffle else 0

    @property
    def windows(self) -> int:
        return sum(len(range(self._phase(), w, self.window_stride)) for *_, w in self.episodes)

    def __len__(self) -> int:
        return -(-self.windows // self.batch_size)

    def __iter__(self):
        return self._memory() if self.storage == "memory" else self._lazy()

    def _memory(self):
        """Gathered a chunk of ~CHUNK_BYTES at a time and handed out as its slices: each key
        costs one ``index_select`` per chunk, not per batch."""
        ids = self.frames.ids(self.window_stride, self._phase())
        order = np.random.default_rng([self.seed, self.epoch]).permutation(ids) if self.shuffle else ids
        order = torch.from_numpy(order).to(self.frames.device)
        B, batches = self.batch_size, self._chunk_batches(self.frames)
        for first in range(self.skip_batches, len(self), batches):
            chunk = {name: value.split(B) for name, value in self.frames.gather(order[first * B : (first + batches) * B]).items()}
            for i in range(len(chunk["meta"])):
                yield {name: parts[i] for name, parts in chunk.items()}

    def _chunk_batches(self, frames: Frames) -> int:
        """How many batches one gather takes: ~CHUNK_BYTES of them, at least one."""
        if len(frames.window_first) == 0:
            return 1
        one = frames.gather(torch.zeros(1, dtype=torch.long, device=frames.device))
        return max(1, CHUNK_BYTES // (sum(t.numel() * t.element_size() for t in one.values()) * self.batch_size))

    def groups(self) -> list[list[int]]:
        """The lazy epoch's groups of episode indices (shuffled with the epoch's seed)."""
        n = len(self.episodes)
        order = np.random.default_rng([self.seed, self.epoch, 1]).permutation(n) if self.shuffle else np.arange(n)
        return [order[i : i + self.group_episodes].tolist() for i in range(0, n, self.group_episodes)]

    def plan(self) -> list[list[tuple[int, np.ndarray]]]:
        """The lazy epoch's batches: per batch, (group, positions among the group's windows of
        this epoch) of each group it takes windows from."""
        rng = np.random.default_rng([self.seed, self.epoch])
        order = []  # (group, position) in stream order
        for g, members in enumerate(self.groups()):
            count = sum(len(range(self._phase(), self.episodes[e][2], self.window_stride)) for e in members)
            order.append(np.stack([np.full(count, g), rng.permutation(count) if self.shuffle else np.arange(count)], 1))
        stream = np.concatenate(order) if order else np.zeros((0, 2), int)
        batches = []
        for start in range(0, len(stream), self.batch_size):  # the last batch is kept: no window is ever dropped
            chunk = stream[start : start + self.batch_size]
            batches.append([(int(g), chunk[chunk[:, 0] == g, 1]) for g in np.unique(chunk[:, 0])])
        return batches

    def _lazy(self):
        """This worker's batches of the plan, a group read when the plan reaches it; a run of
        batches of one group is gathered at once (up to ~CHUNK_BYTES) and handed out in slices."""
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        groups, held = self.groups(), {}

        def frames_of(g):
            if g not in held:
                frames = Frames(self.files, self.spec, [self.episodes[e] for e in groups[g]], **self.options)
                held[g] = frames, frames.ids(self.window_stride, self._phase())
            return held[g]

        # DataLoader takes the workers in turn from worker 0
        mine = [parts for b, parts in enumerate(self.plan()) if b >= self.skip_batches and (b - self.skip_batches) % workers == worker]
        i, per_chunk = 0, None
        while i < len(mine):
            needed = {g for g, _ in mine[i]}
            for g in [g for g in held if g not in needed]:  # memory: the groups in use only
                del held[g]
            if len(mine[i]) > 1:  # a batch across groups
                pieces = [frames_of(g)[0].gather(torch.from_numpy(frames_of(g)[1][positions])) for g, positions in mine[i]]
                yield {key: torch.cat([p[key] for p in pieces]) for key in pieces[0]}
                i += 1
                continue
            g = mine[i][0][0]
            frames, ids = frames_of(g)
            per_chunk = per_chunk or self._chunk_batches(frames)
            run = [mine[i][0][1]]
            while i + len(run) < len(mine) and len(run) < per_chunk and len(mine[i + len(run)]) == 1 and mine[i + len(run)][0][0] == g:
                run.append(mine[i + len(run)][0][1])
            chunk = frames.gather(torch.from_numpy(ids[np.concatenate(run)]))
            sizes = [len(positions) for positions in run]
            parts = {key: value.split(sizes) for key, value in chunk.items()}
            for k in range(len(run)):
                yield {key: value[k] for key, value in parts.items()}
            i += len(run)


def loader(windows: Windows, workers: int = 0, pin_memory: bool = False):
    """What a training epoch iterates: the batches themselves (in memory, already on the training
    device; or lazy, read in this process), or a DataLoader over the lazy ones when ``workers``
    read them or ``pin_memory`` is asked (they batch themselves; pinned for non-blocking copies
    to a GPU)."""
    if windows.storage == "memory" or (workers == 0 and not pin_memory):
        return windows  # a DataLoader in the same process would only add its per-batch overhead
    return torch.utils.data.DataLoader(
        windows, batch_size=None, num_workers=workers, persistent_workers=False, prefetch_factor=4 if workers else None, pin_memory=pin_memory
    )


def estimated_bytes(files: Files, spec: WindowSpec, split: str, fields: tuple[str, ...], q_hist: bool = True) -> int:
    """What the memory storage of the split would hold, from the episode lengths alone."""
    J = files.joints
    per_frame = J * (3 + 1 + q_hist) + (2 * J if spec.track == "commanded" else 0)  # x, q_exact, q (+ the reference q_ref, normalized and raw)
    if "physics" in fields:
        per_frame += J + 3  # tau_bar, time (float64), stencil_weight
    if "kinematics" in fields:
        per_frame += 3 + 4 + 3 * J
    per_window = 4 * 3 * J + J + 8 * 5  # q, qd at the last frame and dq_scale; mask; first frame and meta
    episodes = split_episodes(files, spec, split)
    windows = sum(w for *_, w in episodes)
    frames = windows + len(episodes) * (spec.t_in + spec.horizon - 1)
    return 4 * per_frame * frames + per_window * windows


def storage_for(files: Files, spec: WindowSpec, split: str, in_memory: str, fields: tuple[str, ...] = (), q_hist: bool = True) -> str:
    """The storage ``in_memory`` asks for: "always" memory, "never" lazy, "auto" memory when the
    split takes at most ``MEMORY_SHARE`` of the free memory (and ``MEMORY_CAP``)."""
    if in_memory == "auto":
        free = resources.available_memory() or os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
        return "memory" if estimated_bytes(files, spec, split, fields, q_hist) <= min(MEMORY_CAP, MEMORY_SHARE * free) else "lazy"
    return "memory" if in_memory == "always" else "lazy"
