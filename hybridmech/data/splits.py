"""Which episode rows a split names, the one rule training, evaluation and export share:
``train``/``val``/``test`` (the file's split masks, minus held-out configurations), ``ood`` (the
held-out configurations' episodes), ``config:K`` (every episode of configuration K), ``all``."""

from __future__ import annotations

import numpy as np

from hybridmech.core.errors import UserError

PARTS = ("train", "val", "test")  # the file's own split masks (/splits/<name>)
CHOICES = "train, val, test, ood (held-out configurations), config:K, all"


def split_rows(split: str, *, masks: dict[str, np.ndarray], config: np.ndarray, valid: np.ndarray, holdout, configs: int, where: str) -> np.ndarray:
    """Episode rows of ``split``: ``masks`` the train/val/test masks over the rows, ``config`` each
    row's configuration, ``valid`` the rows with data, ``holdout`` the held-out configurations,
    ``configs`` how many the file has, ``where`` the file (for messages)."""
    held = np.isin(config, list(holdout))
    if split in PARTS:
        mask = masks[split] & valid & ~held
    elif split == "ood":
        mask = held & valid
    elif split == "all":
        mask = valid
    elif split.startswith("config:") and split[7:].isdigit():
        k = int(split[7:])
        if k >= configs:
            raise UserError(f"{where}: split {split!r} names configuration {k}, but the file has {configs} (0…{configs - 1}); choose one of those")
        mask = (config == k) & valid
    else:
        raise UserError(f"unknown split {split!r}; choose one of: {CHOICES}")
    return np.flatnonzero(mask)


def part_of(row: int, *, masks: dict[str, np.ndarray], config: np.ndarray, holdout) -> str:
    """The one part an episode row belongs to: ``ood`` for a held-out configuration, else its
    train/val/test split (an episode never sits in two)."""
    if int(config[row]) in set(holdout):
        return "ood"
    return next(name for name in PARTS if masks[name][row])
