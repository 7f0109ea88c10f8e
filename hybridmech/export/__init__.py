"""Export a hybridmech dataset to the formats the field shares (``hybridmech export``, the
``export`` extra): Minari (``minari``) and the LeRobot dataset v3.0 layout (``lerobot``).

Both get the same content (``episodes``), for the episodes of one split (``split``, default all):
per frame, decimated from the 1 kHz log to ``fps``, ``observation.state`` = measured q, q̇, τ;
``action`` = the command the controller sent (``ctrl_cmd``, averaged over the frame's interval);
the end-effector pose and the reference as the environment state; the exact channels as extra
features; per step its structural configuration and split, per episode where it came from; and
the MJCF of every configuration in the metadata. The mappings are in docs/format.md, "Exports".
"""

from __future__ import annotations

import os
import shlex
from pathlib import Path

from hybridmech.core.errors import UserError
from hybridmech.export.episodes import Exported

FORMATS = ("minari", "lerobot")

__all__ = ["FORMATS", "Exported", "export"]


def export(
    data: str | os.PathLike,
    to: str,
    *,
    out: str | os.PathLike | None = None,
    name: str | None = None,
    fps: float = 100.0,
    split: str = "all",
    holdout_configs=(),
    license: str = "apache-2.0",
    author: str = "hybridmech",
    author_email: str | None = None,
    code_permalink: str | None = None,
    on_progress=None,
) -> Exported:
    """Write the episodes of ``split`` (train, val, test, ood: the configurations ``holdout_configs``,
    config:K, all) of dataset ``data`` as a Minari dataset (``to="minari"``: id ``name``, under the
    datasets root ``out``) or a LeRobot v3.0 folder (``to="lerobot"``: the folder ``out``, with a
    dataset card under ``license``). ``author``, ``author_email`` and ``code_permalink`` go to
    Minari's metadata (defaults: the hybridmech version that wrote it)."""
    if to not in FORMATS:
        raise UserError(f"unknown export format {to!r}; choose one of: {', '.join(FORMATS)}")
    from hybridmech.data import open_dataset
    from hybridmech.export.card import check_license
    from hybridmech.export.episodes import Plan

    if to == "lerobot":
        check_license(license)
    with open_dataset(data) as ds:
        plan = Plan.of(ds, fps, split, holdout_configs)
        suffix = "" if split == "all" else f"-{split.replace(':', '')}"  # one dataset per split side by side
        if to == "minari":
            from hybridmech.export.minari import write

            about = {"author": author, "author_email": author_email, "code_permalink": code_permalink}
            return write(ds, plan, name=name, root=Path(out) if out is not None else None, suffix=suffix, about=about, on_progress=on_progress)
        from hybridmech.export.lerobot import write

        folder = Path(out) if out is not None else Path(Path(data).name.removesuffix(".h5") + suffix)
        args = ["hybridmech", "export", str(data), "--to", to, "--out", str(folder), "--fps", f"{float(fps):g}", "--split", split]
        args += [a for k in holdout_configs for a in ("--holdout-config", str(k))] + (["--name", name] if name else []) + ["--license", license]
        card_info = {"license": license, "command": shlex.join(args), "source_command": str(ds.attrs.get("command", ""))}
        return write(ds, plan, folder=folder, name=name, card_info=card_info, on_progress=on_progress)
