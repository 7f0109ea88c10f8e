"""The in-memory data path: every episode of a split decimated once, held as tensors on the
training device, and windows gathered by index.

At the training rate a whole split is small (the default dataset's training windows, physics
fields included, are ~20 MB at 100 Hz), so reading, decimating and normalizing once and then
indexing is all a step needs: one gather per field for a chunk of batches, no Python loop over
episodes, no copy through a DataLoader. ``WindowCache`` yields the same batches as ``windows.WindowStream`` (same
keys, shapes and values; in the same order when not shuffled) and has the same epoch interface
(``epoch``, ``skip_batches``, ``windows``, ``len``). ``windows_for`` picks it whenever the split
fits comfortably in memory, and the lazy ``WindowStream`` otherwise.

Shuffling is a permutation of all the epoch's windows, seeded by ``(seed, epoch)``, so an epoch
is reproducible and ``skip_batches`` resumes it in the middle.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from hybridmech.core import resources
from hybridmech.learn.windows import MODALITIES, Layout, WindowSpec, WindowStream, check_windows, read_episode, split_episodes

MEMORY_SHARE = 0.25  # the cache may take this share of the available memory ...
MEMORY_CAP = 8 << 30  # ... and at most this many bytes
CHUNK_BYTES = 16 << 20  # the batches one gather takes (``WindowCache.__iter__``)


class WindowCache:
    """Batches of windows of one split, gathered from tensors (module docstring)."""

    def __init__(
        self,
        layout: Layout,
        spec: WindowSpec,
        split: str,
        *,
        batch_size: int,
        shuffle: bool,
        seed: int = 0,
        fields: tuple[str, ...] = (),
        window_stride: int = 1,
        q_hist: bool = True,
        device: torch.device | str = "cpu",
    ):
        self.layout, self.spec, self.split = layout, spec, split
        self.batch_size, self.shuffle, self.seed, self.window_stride = batch_size, shuffle, seed, window_stride
        self.fields, self.q_hist, self.device = set(fields), q_hist, torch.device(device)
        self.epoch, self.skip_batches = 0, 0
        self.episodes, self.config_offsets = split_episodes(layout, spec, split)
        if not self.episodes:  # nothing to hold: say why in one line (numpy would say "need at least one array to stack")
            check_windows(layout, spec, (split,), "the in-memory data path")
        if self.device.type == "cpu":
            resources.keep_freed_memory()  # each chunk of batches reuses freed memory, not fresh pages
        self._build()

    def _build(self) -> None:
        J, T = self.layout.joints, self.spec.t_in
        frames: dict[str, list[np.ndarray]] = {}
        per_episode: dict[str, list[np.ndarray]] = {"mask": [], "dq_scale": [], "meta": [], "start": []}
        window_ends, window_episode, window_local = [], [], []
        offset = 0
        for e, (k, row, windows) in enumerate(self.episodes):
            src, norm = self.layout.sources[k], self.layout.normalizers[k].arrays()
            ep = read_episode(src, row, self.spec, self.fields)
            n, n_j = ep["q"].shape
            hist = np.stack([ep[m] for m in MODALITIES], -1)  # (n, J_k, 3)
            padded = {"x": np.zeros((n, J, 3), np.float32)}
            padded["x"][:, :n_j] = self.layout.normalizers[k].inputs(hist)
            for name in ("q", "qd", "q_exact") + (("cmd",) if "cmd" in ep else ()) + (("tau_bar",) if "tau_bar" in ep else ()):
                padded[name] = np.zeros((n, J), np.float32)
                padded[name][:, :n_j] = ep[name] if name != "cmd" else (ep["cmd"] - norm["cmd_mean"]) / norm["cmd_std"]
            if "time" in ep:
                padded["time"], padded["stencil_weight"] = ep["time"], ep["stencil_weight"]
            if "ee" in ep:
                padded["ee"], padded["ee_quat"] = ep["ee"], ep["ee_quat"]
                padded["anchors"] = np.zeros((n, J, 3), np.float32)
                padded["anchors"][:, :n_j] = ep["anchors"]
            for name, value in padded.items():
                frames.setdefault(name, []).append(value)
            mask = np.zeros(J, bool)
            mask[:n_j] = True
            dq_scale = np.ones(J, np.float32)
            dq_scale[:n_j] = norm["dq_scale"]
            per_episode["mask"].append(mask)
            per_episode["dq_scale"].append(dq_scale)
            per_episode["meta"].append(np.array([self.layout.slot(k), self.config_offsets[k] + int(src.episode_config[row]), e], np.int64))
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
        self.window_local = np.concatenate(window_local)  # the stride's phase test runs in numpy
        # per window, what it takes from its episode and its last input frame: one index_select
        # per table, where each would be a gather of its own (linear's step pays for every op)
        self.window_first = tensor(end - (T - 1))  # (N,) flat index of each window's first input frame
        self.window_meta = tensor(np.concatenate([episode_of["meta"][episode], (end - episode_of["start"][episode])[:, None]], 1))  # (N, 4)
        self.window_mask = tensor(episode_of["mask"][episode])  # (N, J)
        self.window_last = tensor(
            np.stack([flat["q"][end], flat.pop("qd")[end], episode_of["dq_scale"][episode]], 1)
        )  # (N, 3, J): q, qd at the last input frame; dq_scale
        if not self.q_hist:
            del flat["q"]  # the frames' raw angles serve q_hist only
        self.frames = {name: tensor(value) for name, value in flat.items()}
        self._views: dict[tuple[str, int, int], torch.Tensor] = {}

    @property
    def bytes(self) -> int:
        tables = [*self.frames.values(), self.window_first, self.window_meta, self.window_mask, self.window_last]
        return sum(t.numel() * t.element_size() for t in tables)

    def _phase(self) -> int:
        return self.epoch % self.window_stride if self.shuffle else 0

    def order(self) -> np.ndarray:
        """This epoch's window ids in stream order."""
        ids = np.flatnonzero(self.window_local % self.window_stride == self._phase())
        return np.random.default_rng([self.seed, self.epoch]).permutation(ids) if self.shuffle else ids

    @property
    def windows(self) -> int:
        return int(np.count_nonzero(self.window_local % self.window_stride == self._phase()))

    def __len__(self) -> int:
        return -(-self.windows // self.batch_size)

    def __iter__(self):
        """The epoch's batches from ``skip_batches`` on. They are gathered a chunk of ~CHUNK_BYTES
        at a time and handed out as its slices, so each key costs one ``index_select`` per chunk,
        not per batch. A batch's ~8 small gathers are ~0.2 ms of call overhead, ~6 % of
        ``linear``'s 3 ms step. Measured on ``linear``, alternated in one process: a step with
        its batch gathered alone costs 1.12× a step on a pre-gathered batch; with chunks of
        2/4/8/16/32 MB it costs 1.10/1.08/1.07/1.05/1.05×."""
        order = torch.from_numpy(self.order()).to(self.device)
        B, batches = self.batch_size, self.chunk_batches()
        for first in range(self.skip_batches, len(self), batches):
            chunk = {name: value.split(B) for name, value in self.gather(order[first * B : (first + batches) * B]).items()}
            for i in range(len(chunk["meta"])):
                yield {name: parts[i] for name, parts in chunk.items()}

    def chunk_batches(self) -> int:
        """How many batches one gather takes: ~CHUNK_BYTES of them, at least one."""
        if len(self.window_first) == 0:
            return 1
        one = self.gather(torch.zeros(1, dtype=torch.long, device=self.device))
        window_bytes = sum(t.numel() * t.element_size() for t in one.values())
        return max(1, CHUNK_BYTES // (window_bytes * self.batch_size))

    def runs(self, name: str, first: torch.Tensor, length: int, offset: int = 0) -> torch.Tensor:
        """Frames ``first + offset`` … ``first + offset + length − 1`` of field ``name`` for each
        window, (B, length, …). A window's frames are consecutive in memory, so the field seen as
        every run of ``length`` frames is a strided view (no copy) and a batch is one
        ``index_select`` of B rows from it: no table of every window's rows (t_in times the frames'
        memory) and, at the batch sizes of training, ~10 % faster than gathering from one. The
        view starts ``offset`` frames in, so every run of a window is indexed by its first input
        frame and a batch computes no index."""
        if (name, length, offset) not in self._views:
            frames = self.frames[name][offset:]
            shape, strides = (len(frames) - length + 1, length, *frames.shape[1:]), (frames.stride(0), *frames.stride())
            self._views[name, length, offset] = frames.as_strided(shape, strides)
        return torch.index_select(self._views[name, length, offset], 0, first)

    def gather(self, ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """The batch of windows ``ids`` (B,): the keys and shapes of ``windows.collate``."""
        T, H, runs = self.spec.t_in, self.spec.horizon, self.runs
        first = torch.index_select(self.window_first, 0, ids)  # (B,) each window's first input frame
        q_last, qd_last, dq_scale = torch.index_select(self.window_last, 0, ids).unbind(1)  # (B, J) each
        batch = {
            "x": runs("x", first, T),  # (B, T, J, 3)
            "q_last": q_last,
            "qd_last": qd_last,
            "mask": torch.index_select(self.window_mask, 0, ids),
            "dq_scale": dq_scale,
            "y": runs("q_exact", first, H, T),  # (B, H, J): the frames after the last input frame
            "meta": torch.index_select(self.window_meta, 0, ids),  # (B, 4)
        }
        if self.q_hist:
            batch["q_hist"] = runs("q", first, T)  # (B, T, J)
        if "cmd" in self.frames:
            batch["cmd"] = runs("cmd", first, H, T)  # the normalized reference angles of the future frames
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


def estimated_bytes(layout: Layout, spec: WindowSpec, split: str, fields: tuple[str, ...], q_hist: bool = True) -> int:
    """What a ``WindowCache`` of the split would hold, from the episode lengths alone."""
    J = layout.joints
    per_frame = J * (3 + 1 + q_hist) + (J if spec.track == "commanded" else 0)  # x, q_exact, q (+ cmd: the reference q_ref)
    if "physics" in fields:
        per_frame += J + 3  # tau_bar, time (float64), stencil_weight
    if "kinematics" in fields:
        per_frame += 3 + 4 + 3 * J
    per_window = 4 * 3 * J + J + 8 * 5  # q, qd at the last frame and dq_scale; mask; first frame and meta
    frames = windows = 0
    for src in layout.sources:
        n = (src.episode_length[src.rows(split, spec)] - 1) // src.decimation(spec.rate_hz) + 1
        n = n[n - spec.t_in - spec.horizon + 1 > 0]  # the cache holds the episodes with a window (split_episodes)
        frames += int(n.sum())
        windows += int((n - spec.t_in - spec.horizon + 1).sum())
    return 4 * per_frame * frames + per_window * windows


def available_memory() -> int:
    """Free memory in bytes; the free physical pages where the kernel does not say."""
    return resources.available_memory() or os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def fits_in_memory(layout: Layout, spec: WindowSpec, split: str, fields: tuple[str, ...], q_hist: bool = True) -> bool:
    return estimated_bytes(layout, spec, split, fields, q_hist) <= min(MEMORY_CAP, MEMORY_SHARE * available_memory())


def windows_for(
    layout: Layout, spec: WindowSpec, split: str, *, in_memory: str = "auto", device: torch.device | str = "cpu", group_episodes: int = 8, **options
) -> WindowCache | WindowStream:
    """The split's batches: cached in memory (``in_memory`` "always", or "auto" when it fits) or
    read lazily (``in_memory`` "never", or "auto" when it does not)."""
    fields = tuple(options.get("fields", ()))
    cached = in_memory == "always" or (in_memory == "auto" and fits_in_memory(layout, spec, split, fields, options.get("q_hist", True)))
    if cached:
        return WindowCache(layout, spec, split, device=device, **options)
    return WindowStream(layout, spec, split, group_episodes=group_episodes, **options)
