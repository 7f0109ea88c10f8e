"""Continuing a run: what its ``last.pt`` says it was, checked against what the caller gives.

What may differ between a run and its resume is where and how it runs (``RESUME_MAY_DIFFER``),
never what it computes; the data files must be the ones it read (their fingerprints).
"""

from __future__ import annotations

import dataclasses
from dataclasses import asdict
from pathlib import Path

from hybridmech.core.errors import UserError
from hybridmech.learn import checkpoint
from hybridmech.learn.recipe import TrainConfig, override
from hybridmech.learn.windows import Source

# what may change between a run and its resume: where and how it runs, not what it computes
RESUME_MAY_DIFFER = ("device", "threads", "workers", "logger", "in_memory", "compile", "checkpoint_every_s")


def resumed(config: TrainConfig | None, data: list, out: Path, resume: bool) -> tuple[TrainConfig, list, dict | None]:
    """(config, data, checkpoint): a resumed run's own, from its ``last.pt``, once what the caller
    gives (``config``, ``data``; None and [] mean "the run's own") is checked against it and the
    data files are found unchanged (their fingerprints)."""
    last = out / "last.pt"
    if not resume:
        if last.exists():
            raise UserError(f"{out} already holds a run; continue it with `resume`, or choose another `out`")
        return config, data, None
    if not last.exists():
        raise UserError(f"{out}: nothing to resume (no last.pt); start the run without `resume`")
    state = checkpoint.load(last)
    saved, files = checkpoint.train_config(state), state["data"]["files"]
    paths = [f["path"] for f in files]
    if data and [str(Path(d).resolve()) for d in data] != paths:
        raise UserError(f"`resume`: {out} was trained on {', '.join(paths)}, not {', '.join(map(str, data))}; give the same data or start a new run")
    if config is not None:
        mine, theirs = asdict(config), asdict(saved)
        for key in mine:
            if key not in RESUME_MAY_DIFFER and mine[key] != theirs.get(key):
                raise UserError(
                    f"`resume`: {out} was started with {key} = {theirs.get(key)!r}, this run gives {mine[key]!r}; leave it out to continue, or start a new run"
                )
        saved = dataclasses.replace(saved, **{k: getattr(config, k) for k in RESUME_MAY_DIFFER})
    for f in files:
        now = Source.open(f["path"]).fingerprint if Path(f["path"]).exists() else None
        if now != f["fingerprint"]:
            what = "is gone" if now is None else "has changed (another fingerprint: regenerated or replaced)"
            raise UserError(f"`resume`: {f['path']}, the data {out} was trained on, {what}; restore it or start a new run")
    return saved, paths, state


def resume_config(out: Path, **given) -> TrainConfig:
    """The configuration the run in ``out`` was started with, with ``given`` settings on top (the
    CLI's flags given next to ``--resume``; ``train`` then refuses those that change the run)."""
    last = Path(out) / "last.pt"
    if not last.exists():
        raise UserError(f"{out}: nothing to resume (no last.pt); start the run without `resume`")
    state = checkpoint.load(last)
    return override(checkpoint.train_config(state), **given)
