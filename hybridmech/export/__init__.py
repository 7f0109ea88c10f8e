"""Export a hybridmech dataset to the formats the field shares (``hybridmech export``, the
``export`` extra): Minari (``minari``) and the LeRobot dataset v3.0 layout (``lerobot``).

Both get the same content (``episodes``): per frame, decimated from the 1 kHz log to ``fps``,
``observation.state`` = measured q, q̇, τ; ``action`` = the command the controller sent
(``ctrl_cmd``, averaged over the frame's interval); the exact channels as extra features; per
episode its structural configuration, its split and where it came from; and the MJCF of every
configuration in the metadata. The mappings are in docs/format.md, "Exports".
"""

from __future__ import annotations

import os
from pathlib import Path

from hybridmech.core.errors import UserError
from hybridmech.export.episodes import Exported

FORMATS = ("minari", "lerobot")

__all__ = ["FORMATS", "Exported", "export"]


def export(
    data: str | os.PathLike, to: str, *, out: str | os.PathLike | None = None, name: str | None = None, fps: float = 100.0, on_progress=None
) -> Exported:
    """Write dataset ``data`` as a Minari dataset (``to="minari"``: id ``name``, under the datasets
    root ``out``) or a LeRobot v3.0 folder (``to="lerobot"``: the folder ``out``)."""
    if to not in FORMATS:
        raise UserError(f"unknown export format {to!r}; choose one of: {', '.join(FORMATS)}")
    from hybridmech.data import open_dataset
    from hybridmech.export.episodes import Plan

    with open_dataset(data) as ds:
        plan = Plan.of(ds, fps)
        if to == "minari":
            from hybridmech.export.minari import write

            return write(ds, plan, name=name, root=Path(out) if out is not None else None, on_progress=on_progress)
        from hybridmech.export.lerobot import write

        return write(ds, plan, folder=Path(out) if out is not None else Path(Path(data).name.removesuffix(".h5")), name=name, on_progress=on_progress)
