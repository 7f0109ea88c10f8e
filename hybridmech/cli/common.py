"""Options and helpers shared by the command modules."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console

console = Console(width=max(100, Console().width))

# the library's names of settings (in its messages, as `name`) → the flags that set them
FLAGS = {
    "dof": "--dof", "model": "--model", "out": "--out", "episodes": "--episodes", "duration_s": "--duration",
    "seed": "--seed", "workers": "--workers", "backend": "--backend", "address": "--address", "data": "--data",
    "episode": "--episode", "fps": "--fps", "seconds": "--seconds", "track": "--track", "device": "--device",
    "max_minutes": "--max-minutes", "recipe": "--recipe", "resume": "--resume", "epochs": "--epochs", "horizon": "--horizon",
}  # fmt: skip
err_console = Console(stderr=True)

Dof = Annotated[int | None, typer.Option("--dof", help="Built-in mechanism with N joints (6–10).")]
ModelPath = Annotated[Path | None, typer.Option("--model", help="Your own MJCF (hinge/slide joints) instead of --dof.")]
Perturb = Annotated[
    list[str] | None,
    typer.Option("--perturb", "-p", help="Structural edit, e.g. link:coupler=1.05, range:elbow_p=0.5, payload=0.5, or a TOML file. Repeatable."),
]


def pick_mechanism(dof, model):
    """--dof and --model are exclusive; neither means the built-in 6-joint mechanism."""
    from hybridmech.core.errors import UserError

    if dof is not None and model is not None:
        raise UserError("give either --dof N or --model PATH.xml, not both")
    if dof is None and model is None:
        dof = 6
    return dof, model
