"""The in-memory data path: every episode of a split decimated once, held as tensors on the
training device, and windows gathered by index.

At the training rate a whole split is small (the default dataset's training windows, physics
fields included, are ~20 MB at 100 Hz), so reading, decimating and normalizing once and then
indexing is all a step needs: one gather per field, no Python loop over episodes, no copy
through a DataLoader. ``WindowCache`` yields the same batches as ``windows.WindowStream`` (same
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
from hybridmech.learn.windows import MODALITIES, Layout, WindowSpec, WindowStream, read_episode, split_episodes

MEMORY_SHARE = 0.25  # the cache may take this share of the available memory ...
MEMORY_CAP = 8 << 30  # ... and at most this many bytes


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
        device: torch.device | str = "cpu",
        window_major: bool | None = None,
    ):
        self.layout, self.spec, self.split = layout, spec, split
        self.window_major = shuffle if window_major is None else window_major  # training batches: see _build
        self.batch_size, self.shuffle, self.seed, self.window_stride = batch_size, shuffle, seed, window_stride
        self.fields, self.device = set(fields), torch.device(device)
        self.epoch, self.skip_batches = 0, 0
        self.episodes, self.config_offsets = split_episodes(layout, spec, split)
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
            padded["x"][:, :n_j] = (hist - norm["mean"].T) / norm["std"].T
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
            per_episode["meta"].append(np.array([self.layout.slot(k), self.config_offsets[k] + int(src.episode_config[row]), e]))
            per_episode["start"].append(np.array(offset))
            local = np.arange(windows)
            window_local.append(local)
            window_ends.append(offset + T - 1 + local)
            window_episode.append(np.full(windows, e))
            offset += n
        tensor = lambda a: torch.from_numpy(np.ascontiguousarray(a)).to(self.device)  # noqa: E731
        self.frames = {name: tensor(np.concatenate(parts)) for name, parts in frames.items()}
        self.per_episode = {name: tensor(np.stack(parts)) for name, parts in per_episode.items()}
        self.window_end = tensor(np.concatenate(window_ends).astype(np.int64))
        self.window_episode = tensor(np.concatenate(window_episode).astype(np.int64))
        self.window_local = np.concatenate(window_local)  # the stride's phase test runs in numpy
        # training batches: every window's whole batch row stored contiguously (``table``), so a
        # batch is one index_select of B contiguous rows per key instead of B·T scattered frames
        # and a dozen small gathers, which cost the cheapest model (linear) a third of its step;
        # it takes about t_in times the frames' memory (``estimated_bytes`` counts it)
        self.table = self._gather_frames(torch.arange(len(self.window_end), device=self.device)) if self.window_major else {}

    @property
    def bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in (*self.frames.values(), *self.table.values()))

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
        order = torch.from_numpy(self.order()).to(self.device)
        for b in range(self.skip_batches, len(self)):
            yield self.gather(order[b * self.batch_size : (b + 1) * self.batch_size])

    def take(self, name: str, index: torch.Tensor) -> torch.Tensor:
        """Frames ``index`` (any shape) of field ``name``: one index_select on a 2-D view (3x faster
        on a CPU than advanced indexing, which pays per gathered row)."""
        frames = self.frames[name]
        rows = torch.index_select(frames.view(len(frames), -1), 0, index.reshape(-1))
        return rows.view(*index.shape, *frames.shape[1:])

    def gather(self, ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """The batch of windows ``ids`` (B,): the keys and shapes of ``windows.collate``."""
        if self.table:
            return {key: torch.index_select(rows, 0, ids) for key, rows in self.table.items()}
        return self._gather_frames(ids)

    def _gather_frames(self, ids: torch.Tensor) -> dict[str, torch.Tensor]:
        f, T, H, take = self.frames, self.spec.t_in, self.spec.horizon, self.take
        end = self.window_end[ids]  # (B,) flat frame index of each window's last input frame
        episode = self.window_episode[ids]
        past = end[:, None] + torch.arange(-T + 1, 1, device=self.device)  # (B, T)
        future = end[:, None] + torch.arange(1, H + 1, device=self.device)  # (B, H)
        meta = self.per_episode["meta"][episode]
        batch = {
            "x": take("x", past),  # (B, T, J, 3)
            "q_hist": take("q", past),  # (B, T, J)
            "q_last": take("q", end),
            "qd_last": take("qd", end),
            "mask": self.per_episode["mask"][episode],
            "dq_scale": self.per_episode["dq_scale"][episode],
            "y": take("q_exact", future),  # (B, H, J)
            "meta": torch.cat([meta, (end - self.per_episode["start"][episode])[:, None]], 1),  # (B, 4)
        }
        if "cmd" in f:
            batch["cmd"] = take("cmd", future)  # the normalized reference angles of the future frames
        if "time" in f:
            stencil = torch.cat([end[:, None], future], 1)  # (B, H+1)
            batch["times"] = (take("time", stencil) - take("time", end)[:, None]).float()
            batch["tau_bar"] = take("tau_bar", future)
            batch["stencil_weight"] = take("stencil_weight", future)
            batch["q_anchor"] = take("q_exact", end)
        if "ee" in f:
            batch["ee"] = take("ee", future)
            batch["ee_quat"] = take("ee_quat", future)
            batch["anchors"] = take("anchors", future)
        return batch


def estimated_bytes(layout: Layout, spec: WindowSpec, split: str, fields: tuple[str, ...], window_major: bool = False) -> int:
    """What a ``WindowCache`` of the split would hold, from the episode lengths alone."""
    J = layout.joints
    per_frame = J * (3 + 3) + (J if spec.track == "commanded" else 0)  # x, q, qd, q_exact (+ cmd: the reference q_ref)
    if "physics" in fields:
        per_frame += J + 3  # tau_bar, time (float64), stencil_weight
    if "kinematics" in fields:
        per_frame += 3 + 4 + 3 * J
    frames = windows = 0
    for src in layout.sources:
        rows = src.rows(split, spec)
        n = (src.episode_length[rows] - 1) // src.decimation(spec.rate_hz) + 1
        frames += int(n.sum())
        windows += int(np.maximum(n - spec.t_in - spec.horizon + 1, 0).sum())
    H = spec.horizon
    per_window = spec.t_in * J * 4 + 3 * H * J + 8 * J + 2 * H + 8 if window_major else 0  # a batch row of every window
    return 4 * (per_frame * frames + per_window * windows)


def available_memory() -> int:
    """Free memory in bytes; the free physical pages where the kernel does not say."""
    return resources.available_memory() or os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def fits_in_memory(layout: Layout, spec: WindowSpec, split: str, fields: tuple[str, ...], window_major: bool = False) -> bool:
    return estimated_bytes(layout, spec, split, fields, window_major) <= min(MEMORY_CAP, MEMORY_SHARE * available_memory())


def windows_for(
    layout: Layout, spec: WindowSpec, split: str, *, in_memory: str = "auto", device: torch.device | str = "cpu", group_episodes: int = 8, **options
) -> WindowCache | WindowStream:
    """The split's batches: cached in memory (``in_memory`` "always", or "auto" when it fits) or
    read lazily (``in_memory`` "never", or "auto" when it does not)."""
    fields = tuple(options.get("fields", ()))
    cached = in_memory == "always" or (in_memory == "auto" and fits_in_memory(layout, spec, split, fields, bool(options.get("shuffle"))))
    if cached:
        return WindowCache(layout, spec, split, device=device, **options)
    return WindowStream(layout, spec, split, group_episodes=group_episodes, **options)
