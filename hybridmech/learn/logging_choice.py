"""Which logger a training run writes to: ``auto`` (TensorBoard where it is installed, else
none), ``tensorboard`` (a one-line error where it is missing) or ``none``.

The choice is ``TrainConfig.logger``; ``check`` refuses an unknown or missing one before any
data is read (the config's own check, and ``hybridmech train --logger``); ``writer`` is what the
training loop asks for its TensorBoard writer, None for no logging.
"""

from __future__ import annotations

from pathlib import Path

from hybridmech.core.errors import UserError

LOGGERS = ("auto", "tensorboard", "none")


def _summary_writer():
    """torch's SummaryWriter class, or None where the tensorboard package is missing."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter


def check(logger: str) -> str:
    """``logger`` resolved (tensorboard or none), or a one-line error when it is unknown or missing."""
    if logger not in LOGGERS:
        raise UserError(f"unknown `logger` {logger!r}; choose one of: {', '.join(LOGGERS)}")
    if logger == "tensorboard" and _summary_writer() is None:
        raise UserError("`logger` tensorboard: the tensorboard package is not installed; pip install 'hybridmech[tensorboard]', or choose none")
    if logger == "auto":
        return "tensorboard" if _summary_writer() is not None else "none"
    return logger


def writer(out: Path, logger: str):
    """A TensorBoard SummaryWriter into ``out/tensorboard``, or None when the run logs nothing."""
    if check(logger) == "none":
        return None
    return _summary_writer()(str(Path(out) / "tensorboard"))
