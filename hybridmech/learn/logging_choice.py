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


def write_hparams(writer, config: dict, metrics: tuple[str, ...]) -> None:
    """The run's configuration as TensorBoard hparams (nested keys joined with "."; lists as
    text), in the run's own event file, linked to the ``metrics`` it logs as scalars."""
    from torch.utils.tensorboard.summary import hparams

    def flat(table: dict, head: str = "") -> dict:
        out = {}
        for key, value in table.items():
            name = f"{head}{key}"
            if isinstance(value, dict):
                out |= flat(value, f"{name}.")
            else:
                out[name] = value if isinstance(value, bool | int | float | str) else str(value)
        return out

    for summary in hparams(flat(config), dict.fromkeys(metrics, 0.0)):
        writer.file_writer.add_summary(summary)
