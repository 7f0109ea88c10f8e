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
    ):
        self.layout, self.spec, self.split = layout, spec, split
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
        # what a window takes from its episode, per window: one index_select each, not two
        episode = self.window_episode
        self.window_meta = torch.cat([self.per_episode["meta"][episode], (self.window_end - self.per_episode["start"][episode])[:, None]], 1)  # (N, 4)
        self.window_mask, self.window_dq_scale = self.per_episode["mask"][episode], self.per_episode["dq_scale"][episode]  # (N, J)
        self._views: dict[tuple[str, int], torch.Tensor] = {}

    @property
    def bytes(self) -> int:
        return sum(t.numel() * t.element_size() for t in self.frames.values())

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

    def runs(self, name: str, first: torch.Tensor, length: int) -> torch.Tensor:
        """Frames first … first + length − 1 of field ``name`` for every window, (B, length, …).
        A window's frames are consecutive in memory, so the field seen as every run of ``length``
        frames is a strided view (no copy) and a batch is one ``index_select`` of B rows from it:
        no table of every window's rows (t_in times the frames' memory) and, at the batch sizes of
        training, ~10 % faster than gathering from one (``linear``'s step pays for every copy)."""
        if (name, length) not in self._views:
            frames = self.frames[name]
            shape, strides = (len(frames) - length + 1, length, *frames.shape[1:]), (frames.stride(0), *frames.stride())
            self._views[name, length] = frames.as_strided(shape, strides)
        return torch.index_select(self._views[name, length], 0, first)

    def gather(self, ids: torch.Tensor) -> dict[str, torch.Tensor]:
        """The batch of windows ``ids`` (B,): the keys and shapes of ``windows.collate``."""
        f, T, H, runs = self.frames, self.spec.t_in, self.spec.horizon, self.runs
        end = torch.index_select(self.window_end, 0, ids)  # (B,) flat frame index of each window's last input frame
        past, future = end - (T - 1), end + 1  # the first frame of the history and of the future
        batch = {
            "x": runs("x", past, T),  # (B, T, J, 3)
            "q_hist": runs("q", past, T),  # (B, T, J)
            "q_last": torch.index_select(f["q"], 0, end),
            "qd_last": torch.index_select(f["qd"], 0, end),
            "mask": torch.index_select(self.window_mask, 0, ids),
            "dq_scale": torch.index_select(self.window_dq_scale, 0, ids),
            "y": runs("q_exact", future, H),  # (B, H, J)
            "meta": torch.index_select(self.window_meta, 0, ids),  # (B, 4)
        }
        if "cmd" in f:
            batch["cmd"] = runs("cmd", future, H)  # the normalized reference angles of the future frames
        if "time" in f:
            stencil = runs("time", end, H + 1)  # (B, H+1): the last input frame's time and the future's
            batch["times"] = (stencil - stencil[:, :1]).float()
            batch["tau_bar"] = runs("tau_bar", future, H)
            batch["stencil_weight"] = runs("stencil_weight", future, H)
            batch["q_anchor"] = torch.index_select(f["q_exact"], 0, end)
        if "ee" in f:
            batch["ee"] = runs("ee", future, H)
            batch["ee_quat"] = runs("ee_quat", future, H)
            batch["anchors"] = runs("anchors", future, H)
        return batch


def estimated_bytes(layout: Layout, spec: WindowSpec, split: str, fields: tuple[str, ...]) -> int:
    """What a ``WindowCache`` of the split would hold, from the episode lengths alone."""
    J = layout.joints
    per_frame = J * (3 + 3) + (J if spec.track == "commanded" else 0)  # x, q, qd, q_exact (+ cmd: the reference q_ref)
    if "physics" in fields:
        per_frame += J + 3  # tau_bar, time (float64), stencil_weight
    if "kinematics" in fields:
        per_frame += 3 + 4 + 3 * J
    frames = sum(int(((src.episode_length[src.rows(split, spec)] - 1) // src.decimation(spec.rate_hz) + 1).sum()) for src in layout.sources)
    return 4 * per_frame * frames


def available_memory() -> int:
    """Free memory in bytes; the free physical pages where the kernel does not say."""
    return resources.available_memory() or os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")


def fits_in_memory(layout: Layout, spec: WindowSpec, split: str, fields: tuple[str, ...]) -> bool:
    return estimated_bytes(layout, spec, split, fields) <= min(MEMORY_CAP, MEMORY_SHARE * available_memory())


def windows_for(
    layout: Layout, spec: WindowSpec, split: str, *, in_memory: str = "auto", device: torch.device | str = "cpu", group_episodes: int = 8, **options
) -> WindowCache | WindowStream:
    """The split's batches: cached in memory (``in_memory`` "always", or "auto" when it fits) or
    read lazily (``in_memory`` "never", or "auto" when it does not)."""
    fields = tuple(options.get("fields", ()))
    cached = in_memory == "always" or (in_memory == "auto" and fits_in_memory(layout, spec, split, fields))
    if cached:
        return WindowCache(layout, spec, split, device=device, **options)
    return WindowStream(layout, spec, split, group_episodes=group_episodes, **options)
