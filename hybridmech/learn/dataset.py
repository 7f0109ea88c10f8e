"""``hybridmech.WindowDataset``: the windows of a dataset as a conventional map-style torch Dataset.

    ds = hybridmech.WindowDataset("data/dof6.h5", split="train", t_in=40, horizon=10)
    item = ds[0]                 # a dict of tensors of one window (no batch axis)
    loader = torch.utils.data.DataLoader(ds, batch_size=32, shuffle=True, num_workers=2, collate_fn=collate_windows)
    batch = next(iter(loader))   # the same keys, each with a leading axis of 32

Item ``i`` is one window (see ``hybridmech.learn.windows``): ``x`` (T, J, 3) normalized measured
angle, velocity and torque; ``q_hist`` (T, J), ``q_last`` (J,), ``qd_last`` (J,) raw measured
angles and velocities; ``y`` (H, J) the exact future angles [rad]; ``mask`` (J,), ``dq_scale``
(J,) and ``meta`` (4,) = (file, configuration, episode row, end frame). On the commanded track
``cmd`` (H, J), the normalized reference angles ``q_ref`` of the predicted frames (0 on passive
joints; the file must log ``q_ref``: dataset format 1.1); with ``fields=("kinematics",)`` ``ee`` (H, 3) and ``anchors`` (H, J, 3); with
``"physics"`` what the physics loss needs (``batches.Batch`` lists every key). Batches of
``collate_windows`` are exactly the batches training takes, so a hybridmech model or
``Predictor.predict`` accepts them as they are.

Normalization is fit on the file's training episodes whatever ``split`` is read, so train, val and
test items are scaled alike. Item ``i`` is window ``i`` of the training path's own index
(``windows.split_episodes``), gathered by its own ``batches.Frames``: one episode's frames are
read on first use (through ``hybridmech.data.reader.bulk``, which opens one HDF5 handle per
process, so DataLoader workers never share one across a fork) and the episodes that process used
last stay in memory, up to ``cache_mb`` (256 MB; an 8 s episode of 6 joints at 100 Hz is ~80 kB,
so most splits fit whole). Any sampler works: ``shuffle=True``, ``DistributedSampler`` (each rank
reads only the episodes of its own indices), a subset.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from hybridmech.core.errors import UserError
from hybridmech.learn.batches import Frames
from hybridmech.learn.windows import Files, WindowSpec, open_files, split_episodes


def collate_windows(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
    """Stack items of ``WindowDataset`` into one batch: every tensor gets a leading batch axis."""
    if not items:
        raise UserError("collate_windows needs at least one item")
    return {key: torch.stack([item[key] for item in items]) for key in items[0]}


def _whole(name: str, value) -> int:
    """``value`` as an int when it is a whole number (numpy integers and 40.0 included); other
    values go on as they are, for ``WindowSpec`` to refuse in one line."""
    if isinstance(value, np.integer) or (isinstance(value, float) and value.is_integer()):
        return int(value)
    return value


class WindowDataset(torch.utils.data.Dataset):
    """Every window of one split of one (or several) hybridmech datasets, one item per window."""

    def __init__(
        self,
        path: str | os.PathLike | Sequence[str | os.PathLike],
        split: str = "train",
        *,
        t_in: int = 40,
        horizon: int = 10,
        rate_hz: float = 100,
        track: str = "forecast",
        holdout_configs: Sequence[int] = (),
        fields: Sequence[str] = (),
        cache_mb: float = 256,
        files: Files | None = None,
    ):
        super().__init__()
        unknown = set(fields) - {"kinematics", "physics"}
        if unknown:
            raise UserError(f"unknown fields {', '.join(sorted(unknown))}; choose from: kinematics, physics")
        if isinstance(cache_mb, bool) or not isinstance(cache_mb, int | float) or not 0 <= cache_mb < float("inf"):
            raise UserError(f"`cache_mb` must be a finite number of megabytes ≥ 0, not {cache_mb!r}")
        self.spec = WindowSpec(
            t_in=_whole("t_in", t_in),
            horizon=_whole("horizon", horizon),
            rate_hz=float(rate_hz) if isinstance(rate_hz, int | float | np.number) and not isinstance(rate_hz, bool) else rate_hz,
            track=track,
            holdout_configs=list(holdout_configs),
        )
        paths = [path] if isinstance(path, str | os.PathLike) else list(path)
        self.files = files if files is not None else open_files([Path(p) for p in paths], self.spec)  # normalizers fit on train
        self.split, self.fields, self.cache_bytes = split, tuple(sorted(fields)), max(0.0, float(cache_mb)) * 2**20
        self.episodes = split_episodes(self.files, self.spec, split)
        self.first = np.cumsum([0] + [w for *_, w in self.episodes])  # (E+1,) index of each episode's first window
        self._cache: OrderedDict[int, Frames] = OrderedDict()
        self._cached_bytes, self._pid = 0, os.getpid()

    @property
    def normalizer(self):
        """The training statistics of the (first) file, as ``Normalizer``."""
        return self.files.normalizers[0]

    @property
    def joints(self) -> int:
        return self.files.joints

    def __len__(self) -> int:
        return int(self.first[-1])

    def _frames(self, e: int) -> Frames:
        if self._pid != os.getpid():  # a forked worker starts its own cache (the parent's is a copy anyway)
            self._cache, self._cached_bytes, self._pid = OrderedDict(), 0, os.getpid()
        if e in self._cache:
            self._cache.move_to_end(e)
            return self._cache[e]
        frames = self._cache[e] = Frames(self.files, self.spec, [self.episodes[e]], fields=self.fields)
        self._cached_bytes += frames.bytes
        while len(self._cache) > 1 and self._cached_bytes > self.cache_bytes:  # least recently used first; the newest stays
            self._cached_bytes -= self._cache.popitem(last=False)[1].bytes
        return frames

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        n = len(self)
        if not -n <= int(i) < n:
            raise IndexError(f"window {i} is out of range: this {self.split} split has {n} windows")
        i = int(i) % n
        e = int(np.searchsorted(self.first, i, side="right")) - 1
        batch = self._frames(e).gather(torch.tensor([i - int(self.first[e])]))
        return {key: value[0] for key, value in batch.items()}

    @staticmethod
    def collate(items: Sequence[dict[str, torch.Tensor]]) -> dict[str, torch.Tensor]:
        """``collate_windows``: the DataLoader's ``collate_fn`` (torch's default collate gives the same)."""
        return collate_windows(items)
