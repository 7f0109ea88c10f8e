"""Self-describing checkpoints: a checkpoint alone rebuilds its model, its data files and its
normalization. Written atomically (tmp + fsync + os.replace): a kill leaves the old file or the
new one, never half of one.

A checkpoint holds each setting once: ``config`` is the run's ``TrainConfig`` (the model's name
and recipe fields, the window spec), ``data`` its files (joint names, configurations' MJCF) and
normalizers; ``model_config`` joins the two into the model's config."""

from __future__ import annotations

import contextlib
import os
import signal
import threading
from pathlib import Path

import torch

from hybridmech.core.errors import UserError

FORMAT = "hybridmech.checkpoint"
VERSION = 2  # 2: the training config stored once (1 kept the spec and the model arguments beside it)


def save(path: Path, payload: dict) -> None:
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with _ctrl_c_after():
        with open(tmp, "wb") as f:
            torch.save({"format": FORMAT, "version": VERSION, **payload}, f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)


@contextlib.contextmanager
def _ctrl_c_after():
    """Hold a Ctrl-C that arrives inside the block until the block is done.

    Interrupted mid-record, torch's zip writer raises a second error on its way out
    ("unexpected pos …") that hides the KeyboardInterrupt; the user would see a traceback instead
    of "interrupted; add --resume". A save takes milliseconds, so finishing it first costs
    nothing. Only the main thread can own signal handlers; elsewhere the block runs as is.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    held: list[int] = []
    signals = (signal.SIGINT, signal.SIGTERM)  # SIGTERM too: the CLI raises for it as for Ctrl-C (core.interrupt)
    previous = {s: signal.getsignal(s) for s in signals}
    for s in signals:
        if callable(previous[s]):
            signal.signal(s, lambda signum, frame: held.append(signum))
    try:
        yield
    finally:
        for s in signals:
            if callable(previous[s]):
                signal.signal(s, previous[s])
    for s in dict.fromkeys(held):
        previous[s](s, None)  # Python's default SIGINT handler raises KeyboardInterrupt, the CLI's SIGTERM one Terminated


def load(path: Path, map_location="cpu") -> dict:
    """Load and validate; a one-line UserError for anything that is not a complete checkpoint."""
    path = Path(path)
    if path.is_dir():
        for name in ("best.pt", "last.pt"):
            if (path / name).is_file():
                path = path / name
                break
        else:
            raise UserError(f"{path}: no checkpoint (best.pt or last.pt) in this run folder; train it first with hybridmech train")
    if not path.is_file():
        raise UserError(f"{path}: no such checkpoint or run folder")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # torch raises many types for truncated or foreign files
        reason = str(exc).strip().splitlines()[0][:120] if str(exc).strip() else type(exc).__name__
        raise UserError(f"{path}: corrupt or unreadable checkpoint ({reason}); use the run's other checkpoint (best.pt/last.pt) or retrain") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise UserError(f"{path}: not a hybridmech checkpoint")
    if ckpt.get("version") != VERSION:
        raise UserError(f"{path}: checkpoint version {ckpt.get('version')}, this hybridmech reads version {VERSION}; retrain with this version")
    for key in ("config", "state_dict", "data"):
        if key not in ckpt:
            raise UserError(f"{path}: corrupt checkpoint: {key!r} is missing; retrain")
    ckpt["path"] = str(path)
    return ckpt


def train_config(ckpt: dict):
    """The run's ``TrainConfig``."""
    from hybridmech.learn.recipe import TrainConfig
    from hybridmech.learn.windows import WindowSpec

    saved = dict(ckpt["config"])
    return TrainConfig(spec=WindowSpec(**saved.pop("spec")), **saved)


def spec(ckpt: dict):
    """The run's ``WindowSpec``."""
    from hybridmech.learn.windows import WindowSpec

    return WindowSpec(**ckpt["config"]["spec"])


def model_name(ckpt: dict) -> str:
    return ckpt["config"]["model"]


def model_config(ckpt: dict):
    """The model's config: the run's recipe fields and spec, its training files' joints and nominal MJCF."""
    from hybridmech.learn.recipe import model_config

    files = ckpt["data"]["files"]
    return model_config(train_config(ckpt), joints=max(len(f["joint_names"]) for f in files), mjcf=[f["config_mjcf"][0] for f in files])


def rebuild_model(ckpt: dict):
    """The model of a checkpoint, with its weights, in eval mode."""
    from hybridmech.learn.models import build_model

    name = model_name(ckpt)
    model = build_model(name, model_config(ckpt))
    try:
        model.load_state_dict(ckpt["state_dict"])
    except RuntimeError as exc:
        raise UserError(
            f"{ckpt.get('path', 'checkpoint')}: weights do not fit model {name} ({str(exc).splitlines()[0][:120]}); the checkpoint is corrupt"
        ) from None
    return model.eval()
