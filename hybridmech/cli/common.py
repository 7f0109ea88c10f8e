"""Options and helpers shared by the command modules.

What the CLI prints is what it means: both consoles have rich markup off, so brackets in
messages, paths and table cells (``length [m]``, ``hybridmech[cluster]``) print as they are;
styles are given explicitly (``rich.text.Text``, or ``markup=True`` on one print).
"""

from __future__ import annotations

import json
import math
import os
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Literal

import typer
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from hybridmech.learn.model_config import NAMES as MODEL_NAMES

console = Console(width=max(100, Console().width), markup=False)
err_console = Console(stderr=True, markup=False)

# the library's names of settings (in its messages, as `name`) → the flags that set them
FLAGS = {
    "dof": "--dof", "model": "--mjcf", "out": "--out", "episodes": "--episodes", "duration_s": "--duration",
    "seed": "--seed", "workers": "--workers", "backend": "--backend", "address": "--address", "data": "--data",
    "episode": "--episode", "fps": "--fps", "seconds": "--seconds", "track": "--track", "device": "--device",
    "max_minutes": "--max-minutes", "recipe": "--recipe", "resume": "--resume", "epochs": "--epochs", "horizon": "--horizon",
    "logger": "--logger", "holdout_configs": "--holdout-config", "allow_changed_data": "--allow-changed-data",
    "split": "--split", "license": "--license",
}  # fmt: skip

# The choices of the enumerated flags, spelled out here (or read from torch-free registries) so
# that the CLI starts without importing torch; tests/cli/test_help.py checks each against its
# registry (learn.windows.TRACKS, learn.recipe.resolve_device, gen.run.RUNNERS,
# learn.logging_choice.LOGGERS).
ModelName = Literal[MODEL_NAMES]
Track = Literal["forecast", "commanded"]
Device = Literal["auto", "cpu", "cuda"]
Backend = Literal["local", "ray"]
Logger = Literal["auto", "tensorboard", "none"]
Precision = Literal["fp32", "bf16"]

Dof = Annotated[int | None, typer.Option("--dof", help="Built-in mechanism with N joints (6–10).")]
Mjcf = Annotated[Path | None, typer.Option("--mjcf", help="Your own MJCF (hinge/slide joints) instead of --dof.")]
MjcfAlias = Annotated[Path | None, typer.Option("--model", hidden=True, help="The former name of --mjcf.")]  # --model names a predictor now
NOTICES: list[str] = []  # one-line notices, printed once the command has succeeded (an error stays one line)
Perturb = Annotated[
    list[str] | None,
    typer.Option("--perturb", "-p", help="Structural edit, e.g. link:coupler=1.05, range:elbow_p=0.5, payload=0.5, or a TOML file. Repeatable."),
]

JsonFlag = Annotated[bool, typer.Option("--json", help="Print the result as one JSON object on stdout (progress and errors stay on stderr).")]


def shipped(folder: str) -> list[str]:
    """The names of the TOML files shipped in ``folder`` (generators, training, benchmarks)."""
    from hybridmech.core.resources import data_dir

    try:
        return sorted(p.stem for p in data_dir(folder).glob("*.toml"))
    except FileNotFoundError:  # pragma: no cover  (a broken installation: the command says so)
        return []


def complete_shipped(folder: str, *extra: str):
    """A shell-completion callback offering the names shipped in ``folder`` (and ``extra``)."""

    def complete(incomplete: str) -> list[str]:
        return [name for name in [*shipped(folder), *extra] if name.startswith(incomplete)]

    return complete


def pick_mechanism(dof, model, alias=None):
    """--dof and --mjcf (or its former name --model, with a notice) are exclusive; neither means
    the built-in 6-joint mechanism."""
    from hybridmech.core.errors import UserError

    if alias is not None:
        if model is not None:
            raise UserError("give the MJCF once, as --mjcf PATH.xml (--model is its former name)")
        model = alias
        NOTICES.append("hybridmech: note: --model PATH.xml is now --mjcf PATH.xml (--model names a predictor)")
    if dof is not None and model is not None:
        raise UserError("give either --dof N or --mjcf PATH.xml, not both")
    if dof is None and model is None:
        dof = 6
    return dof, model


# how often a command whose stderr is not a terminal (a log file, a pipe) prints a progress line
PROGRESS_EVERY_S = float(os.environ.get("HYBRIDMECH_PROGRESS_EVERY_S", "5"))


class ProgressLines:
    """Progress as plain lines on stderr, one every ``every_s`` seconds, for runs whose output goes
    to a log: ``lines(done, total, text)``. No line at the end: the run's summary (or its one-line
    error) says how it ended, and a run shorter than ``every_s`` prints only that."""

    def __init__(self, label: str, every_s: float = PROGRESS_EVERY_S):
        self.label, self.every_s = label, every_s
        self.started = self.last = time.perf_counter()

    def __call__(self, done: int, total: int, text: str = "") -> None:
        now = time.perf_counter()
        if now - self.last < self.every_s:
            return
        self.last = now
        elapsed = int(now - self.started)
        err_console.print(
            f"{self.label} {done}/{total}{f', {text}' if text else ''}, {elapsed // 60}:{elapsed % 60:02d} elapsed", soft_wrap=True, highlight=False
        )


@contextmanager
def progress_bar(label: str, unit: str = ""):
    """A transient bar on stderr where stderr is a terminal; elsewhere (a log, a pipe) no bar, so
    an error message gets no blank line where it was, and ``ProgressLines`` ("LABEL: UNIT 3/8,
    0:05 elapsed") instead. Yields the ``on_progress(done, total)`` callback."""
    lines = None if err_console.is_terminal else ProgressLines(f"{label}: {unit}" if unit else label)
    with Progress(
        TextColumn(label, style="bold", markup=False),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn(unit, markup=False),
        TimeElapsedColumn(),
        console=err_console,
        transient=True,
        disable=not err_console.is_terminal,
    ) as bar:
        task = bar.add_task(label, total=None)

        def on_progress(done: int, total: int) -> None:
            bar.update(task, completed=done, total=total)
            if lines:
                lines(done, total)

        yield on_progress


def print_json(value) -> None:
    """``value`` as one JSON object on stdout (what ``--json`` prints): numpy numbers as numbers,
    paths as strings, a non-finite float (an unbounded limit) as null, so any JSON parser reads it."""
    print(json.dumps(_plain(value), allow_nan=False, ensure_ascii=False), flush=True)


def _plain(value):
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "tolist"):  # a numpy scalar or array
        return _plain(value.tolist())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
