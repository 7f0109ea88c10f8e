"""Headless pictures of a mechanism (EGL when there is no display, see ``__init__``)."""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from hybridmech.errors import UserError


def default_camera(model: mujoco.MjModel) -> mujoco.MjvCamera:
    """A three-quarter view that frames the whole mechanism."""
    camera = mujoco.MjvCamera()
    camera.lookat[:] = model.stat.center
    camera.distance = 2.6 * model.stat.extent
    camera.azimuth, camera.elevation = 120.0, -18.0
    return camera


class Frames:
    """A reusable renderer for one model: ``frames.render(data) -> (H, W, 3) uint8``."""

    def __init__(self, model: mujoco.MjModel, *, width: int = 640, height: int = 480):
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except Exception as exc:  # no GL at all
            raise UserError(
                f"cannot render headless ({exc}); install an EGL or OSMesa driver (apt-get install libegl1 or libosmesa6) and set MUJOCO_GL"
            ) from exc
        self.camera = default_camera(model)
        self.option = mujoco.MjvOption()

    def render(self, data: mujoco.MjData) -> np.ndarray:
        self._renderer.update_scene(data, self.camera, self.option)
        return self._renderer.render()

    @property
    def scene(self) -> mujoco.MjvScene:
        return self._renderer.scene

    def close(self) -> None:
        self._renderer.close()


def save_png(image: np.ndarray, path: str | Path) -> None:
    import matplotlib.image

    path = Path(path)
    if path.parent and not path.parent.is_dir():
        raise UserError(f"{path}: folder {path.parent} does not exist")
    matplotlib.image.imsave(path, image)


def picture(mech, path: str | Path, *, width: int = 640, height: int = 480) -> None:
    """Render ``mech`` at its assembled home pose to a PNG."""
    frames = Frames(mech.model, width=width, height=height)
    try:
        save_png(frames.render(mech.new_data()), path)
    finally:
        frames.close()
