"""Regenerate the README gallery in docs/img/: a picture of each built-in mechanism at its
assembled home pose, and one short replay GIF of a generated episode. All are real renders.

    .venv/bin/python tools/make_gallery.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import hybridmech  # noqa: F401  (headless GL before mujoco loads)
from hybridmech.data import open_dataset
from hybridmech.gen import generate
from hybridmech.sim.family import DOFS
from hybridmech.sim.mechanism import build
from hybridmech.sim.scenario import load, validate
from hybridmech.view.render import picture
from hybridmech.view.video import replay

OUT = Path(__file__).resolve().parents[1] / "docs" / "img"
PICTURE = {"width": 480, "height": 360}
REPLAY = {"dof": 8, "episode": 0, "seconds": 4.0, "fps": 12, "width": 360, "height": 270}  # two loops; < 1 MB
BUDGET = 2_000_000  # bytes, all images together


def main() -> int:
    OUT.mkdir(parents=True, exist_ok=True)
    for dof in DOFS:
        path = OUT / f"dof{dof}.png"
        picture(build(dof=dof), path, **PICTURE)
        print(f"{path.name}: {path.stat().st_size / 1e3:.0f} kB")
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(tmp) / "gallery.h5"
        scenario = validate(load().replace(episodes=2, duration_s=REPLAY["seconds"], seed=7), "gallery")
        generate(dof=REPLAY["dof"], model=None, scenario=scenario, out=data, workers=1)
        with open_dataset(data) as ds:
            clip = replay(
                ds,
                REPLAY["episode"],
                OUT / f"replay_dof{REPLAY['dof']}.gif",
                fps=REPLAY["fps"],
                seconds=REPLAY["seconds"],
                width=REPLAY["width"],
                height=REPLAY["height"],
            )
    print(f"{clip.path.name}: {clip.frames} frames, {clip.path.stat().st_size / 1e3:.0f} kB ({clip.render_fps:.0f} frames/s)")
    total = sum(p.stat().st_size for p in OUT.iterdir() if p.suffix in (".png", ".gif"))
    print(f"docs/img: {total / 1e6:.2f} MB")
    if total > BUDGET:
        print(f"over the {BUDGET / 1e6:.0f} MB budget: lower the sizes in {Path(__file__).name}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
