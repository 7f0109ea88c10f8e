"""Headless pictures of a mechanism (EGL when there is no display, see ``__init__``).

``Frames`` renders one model from a fixed three-quarter camera; ``Path3`` polylines and
``Marker`` spheres are drawn into the same 3-D scene (so the links occlude them like real
objects), and ``annotate`` writes text onto a finished frame.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from hybridmech.core.errors import UserError

_IDENTITY = np.eye(3).ravel()


def default_camera(model: mujoco.MjModel) -> mujoco.MjvCamera:
    """A three-quarter view that frames the whole mechanism."""
    camera = mujoco.MjvCamera()
    camera.lookat[:] = model.stat.center
    camera.distance = 1.7 * model.stat.extent  # close enough that a 10 cm end-effector path reads
    camera.azimuth, camera.elevation = 120.0, -18.0
    return camera


@dataclass(frozen=True)
class Path3:
    """A polyline in world coordinates, drawn as GL lines (a capsule per segment would cost
    ~0.1 ms each in software GL; lines cost almost nothing)."""

    points: np.ndarray  # (N, 3) m
    rgba: tuple[float, float, float, float]
    width: float  # px


@dataclass(frozen=True)
class Marker:
    """A sphere in world coordinates (the tip of a trajectory, a target)."""

    pos: np.ndarray  # (3,) m
    rgba: tuple[float, float, float, float]
    radius: float  # m


def _late_egl() -> None:
    """MuJoCo picks its GL backend when it is first imported. A program (or a test session) that
    imported mujoco before hybridmech got GLFW, which needs a display; when ``__init__`` chose EGL
    for lack of one, switch the renderer's context class to EGL too."""
    try:
        from mujoco.rendering.classic import gl_context

        if os.environ.get("MUJOCO_GL") == "egl" and gl_context._MUJOCO_GL != "egl":
            from mujoco.egl import GLContext

            gl_context.GLContext, gl_context._MUJOCO_GL = GLContext, "egl"
    except (ImportError, AttributeError):  # another MuJoCo layout: Renderer reports what is missing
        pass


class Frames:
    """A reusable renderer for one model: ``frames.render(data) -> (H, W, 3) uint8``."""

    def __init__(self, model: mujoco.MjModel, *, width: int = 640, height: int = 480):
        _late_egl()
        # The offscreen buffer is sized by the model (640×480 by default); grow it, a visual-only
        # setting, so any frame size works.
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, height)
        try:
            self._renderer = mujoco.Renderer(model, height, width)
        except Exception as exc:  # no GL at all
            raise UserError(
                f"cannot render headless ({exc}); install an EGL or OSMesa driver (apt-get install libegl1 or libosmesa6) and set MUJOCO_GL"
            ) from exc
        self.camera = default_camera(model)
        self.option = mujoco.MjvOption()
        self.width, self.height = width, height

    def render(self, data: mujoco.MjData, overlays=()) -> np.ndarray:
        """The frame of ``data``'s state, with ``Path3``/``Marker`` overlays drawn into the scene."""
        self._renderer.update_scene(data, self.camera, self.option)
        for item in overlays:
            if isinstance(item, Marker):
                self._add(mujoco.mjtGeom.mjGEOM_SPHERE, item.rgba, size=np.full(3, item.radius), pos=np.asarray(item.pos, float))
            else:
                points = np.asarray(item.points, float)
                for a, b in zip(points[:-1], points[1:], strict=True):
                    if np.linalg.norm(b - a) > 1e-9:  # a zero-length connector has no direction
                        geom = self._add(mujoco.mjtGeom.mjGEOM_LINE, item.rgba)
                        if geom is not None:
                            mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_LINE, item.width, a, b)
        return self._renderer.render()

    def _add(self, kind, rgba, *, size=None, pos=None):
        scene = self._renderer.scene
        if scene.ngeom >= scene.maxgeom:  # a full scene drops the rest of the overlay, not the frame
            return None
        geom = scene.geoms[scene.ngeom]
        size = np.zeros(3) if size is None else size
        pos = np.zeros(3) if pos is None else pos
        mujoco.mjv_initGeom(geom, kind, size, pos, _IDENTITY, np.asarray(rgba, np.float32))
        geom.category = mujoco.mjtCatBit.mjCAT_DECOR
        scene.ngeom += 1
        return geom

    @property
    def scene(self) -> mujoco.MjvScene:
        return self._renderer.scene

    def close(self) -> None:
        self._renderer.close()


def annotate(image: np.ndarray, lines, *, corner: str = "top-left") -> np.ndarray:
    """``image`` with text lines written on a translucent box; ``lines`` are ``(text, rgb)``."""
    from PIL import Image, ImageDraw

    size = max(10, image.shape[0] // 30)  # legible at 240 px, not shouting at 720 px
    font = _font(size)
    picture = Image.fromarray(image).convert("RGBA")
    layer = Image.new("RGBA", picture.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(layer)
    pad, step = size // 2, int(size * 1.25)
    width = max((draw.textlength(text, font=font) for text, _ in lines), default=0)
    x = pad if corner.endswith("left") else int(picture.width - width - 3 * pad)
    y = pad if corner.startswith("top") else picture.height - step * len(lines) - 3 * pad
    draw.rectangle((x, y, x + width + 2 * pad, y + step * len(lines) + pad), fill=(255, 255, 255, 170))
    for i, (text, rgb) in enumerate(lines):
        draw.text((x + pad, y + pad // 2 + i * step), text, font=font, fill=(*rgb, 255))
    return np.asarray(Image.alpha_composite(picture, layer).convert("RGB"))


@functools.cache
def _font(size: int):
    from PIL import ImageFont

    return ImageFont.load_default(size=size)  # Pillow's bundled font: no system fonts needed


def save_png(image: np.ndarray, path: str | Path) -> None:
    from PIL import Image

    path = Path(path)
    if path.parent and not path.parent.is_dir():
        raise UserError(f"{path}: folder {path.parent} does not exist")
    try:
        Image.fromarray(image).save(path, format="PNG", optimize=True)
    except OSError as exc:
        raise UserError(f"{path}: cannot write ({exc.strerror or exc}); choose a writable path") from None


def picture(mech, path: str | Path, *, width: int = 640, height: int = 480) -> None:
    """Render ``mech`` at its assembled home pose to a PNG."""
    frames = Frames(mech.model, width=width, height=height)
    try:
        save_png(frames.render(mech.new_data()), path)
    finally:
        frames.close()
