"""Replay a logged episode as a video: the mechanism at each frame's exact joint angles, the
end-effector trace so far, and, with a predictor, its predicted future end-effector path next to
the logged one and the error between them in mm.

Predicted angles become end-effector positions through the kinematics of the episode's own
structural configuration (the model compiled from the file's MJCF, as ``hybridmech eval`` does),
never the nominal one: on a perturbed configuration the nominal kinematics alone are millimetres
off at the true angles. With a ``hybridmech.load_predictor`` predictor the clip also carries the
episode's error over every window exactly as eval computes it (``Clip.episode``).

Frames are logged at 1 kHz; a clip samples them at ``fps`` by timestamp. MP4 goes through
imageio's bundled ffmpeg; GIF (``*.gif``, or when no MP4 encoder works) through Pillow. Output
is written to a hidden ``.NAME.partial.EXT`` beside the target and renamed when complete, so an
interrupted render never leaves a truncated video under the requested name.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import mujoco
import numpy as np

from hybridmech.core import interrupt
from hybridmech.core.errors import UserError
from hybridmech.core.lock import exclusive
from hybridmech.view.render import Frames, Marker, Path3, annotate

FORMATS = (".mp4", ".gif")
TRACE = (1.0, 0.55, 0.0, 1.0)  # orange: where the end effector has been
TRUTH = (0.1, 0.7, 0.25, 1.0)  # green: the logged future
PREDICTED = (0.85, 0.1, 0.6, 1.0)  # magenta: the predictor's future
MAX_TRACE_POINTS = 300  # enough for a smooth curve, few enough geoms to stay fast


@dataclass
class Clip:
    """What ``replay`` wrote."""

    path: Path
    frames: int
    width: int
    height: int
    fps: float
    render_s: float  # wall time of rendering + encoding
    note: str = ""  # why the format differs from the one asked for, or why no overlay was drawn
    errors_mm: list[float] = field(default_factory=list)  # per overlaid frame: mean EE error over the horizon
    episode: dict | None = None  # the whole episode's error as eval computes it (Predictor.episode_errors), when the predictor offers it

    @property
    def render_fps(self) -> float:
        return self.frames / max(self.render_s, 1e-9)


def check_output(out: Path) -> Path:
    """A one-line UserError unless ``out`` is a writable .mp4/.gif path."""
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise UserError(f"{out}: unknown video format {out.suffix or '(none)'}; name the output *.mp4 or *.gif")
    if out.is_dir():
        raise UserError(f"{out} is a folder; give a file name such as {out / 'episode.mp4'}")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.is_dir():
        raise UserError(f"{out}: folder {parent} does not exist; create it or choose another `out`")
    if not os.access(parent, os.W_OK) or (out.exists() and not os.access(out, os.W_OK)):
        raise UserError(f"{out}: not writable; choose another `out`")
    return out


MIN_FPS = 1.0  # a slower clip is a slide show: GIF delays and MP4 time bases stop at about a second a frame
MAX_SIZE = 8192  # px a side: what every GL driver renders offscreen, and 200 MB a frame already


def check_clip(fps: float, seconds: float | None, width: int, height: int, rate_hz: float | None = None) -> None:
    """A one-line UserError for a clip that cannot be rendered: ``fps`` not a number from
    ``MIN_FPS`` to the log's rate ``rate_hz`` (a video has no frames between the logged ones),
    ``seconds`` not a positive number, or a frame size outside 16…``MAX_SIZE`` px."""
    if not (math.isfinite(fps) and fps > 0):
        top = f" ({rate_hz:g} Hz)" if rate_hz else ""
        raise UserError(f"`fps` {fps:g} must be a positive number of frames per second, from {MIN_FPS:g} to the log's rate{top}")
    if fps < MIN_FPS:
        raise UserError(f"`fps` {fps:g} is too low: a video needs at least {MIN_FPS:g} frame per second")
    if rate_hz is not None and fps > rate_hz * (1 + 1e-9):
        raise UserError(
            f"`fps` {fps:g} is above the {rate_hz:g} Hz of the log: a video has no frames between the logged ones; choose at most {rate_hz:g}"
        )
    if seconds is not None and not (math.isfinite(seconds) and seconds > 0):
        raise UserError(f"`seconds` {seconds:g} must be a positive number of seconds (leave it out for the whole episode)")
    for name, n in (("width", width), ("height", height)):
        if not 16 <= n <= MAX_SIZE:
            raise UserError(f"frame {name} {n} px is too {'small' if n < 16 else 'large'}; use 16 to {MAX_SIZE}")


def load_run_predictor(run: Path):
    """The deployed predictor of a training run directory (``hybridmech.load_predictor``)."""
    run = Path(run)
    if not run.is_dir():
        raise UserError(f"{run}: no such run directory; give a directory written by hybridmech train")
    try:
        from hybridmech import load_predictor
    except ImportError:
        try:
            from hybridmech.learn import load_predictor
        except ImportError:
            raise UserError(
                f"{run}: loading a run needs hybridmech's training package (hybridmech.learn), which this installation lacks; reinstall hybridmech"
            ) from None
    return load_predictor(run)


def sample_frames(times: np.ndarray, fps: float, seconds: float | None) -> np.ndarray:
    """Indices of the logged frames nearest to a ``fps`` clock, from the episode start."""
    t = times - times[0]
    end = t[-1] if seconds is None else min(float(seconds), t[-1])
    targets = np.arange(0.0, end + 1e-9, 1.0 / fps)
    return np.clip(np.searchsorted(t, targets), 0, len(t) - 1)


def replay(
    ds, row: int, out: Path, *, fps: float = 30, seconds: float | None = None, width: int = 640, height: int = 480, predictor=None, on_progress=None
) -> Clip:
    """Render episode-table row ``row`` of dataset ``ds`` to ``out`` (.mp4 or .gif)."""
    rows = len(ds.episodes.index)
    if not 0 <= row < rows:
        raise UserError(f"`episode` {row} is out of range: {ds.path} has {rows} episodes (0…{rows - 1})")
    check_clip(fps, seconds, width, height, 1.0 / float(ds.attrs["cycle_s"]))
    out = check_output(out)
    width, height = _even(width), _even(height)  # H.264 in yuv420p needs even sizes
    config = int(ds.episodes.config[row])
    names = ["time", "q_exact", "ee_pos"] + (["q", "qd", "tau"] if predictor is not None else [])
    if _commanded(predictor):
        if not ds.has_reference:
            raise UserError(
                f"{ds.path} has no reference channel q_ref (dataset format 1.0), which a commanded-track run needs; regenerate the dataset with this version"
            )
        names.append("q_ref")
    ep = ds.episode(row, names)
    picks = sample_frames(ep["time"], fps, seconds)
    model = ds.config_model(config)
    data = mujoco.MjData(model)
    overlay = _Forecast(ds, ep, predictor, model) if predictor is not None else None
    caption = f"episode {row} · config {config}: {_perturbation_text(ds, config)}"
    stride = max(1, len(ep["time"]) // MAX_TRACE_POINTS)
    radius = 0.006 * model.stat.extent  # of the markers at the ends of the forecasts
    line = max(2.0, height / 120)  # px: visible at 240 px, not a smear at 1080
    with exclusive(out, "render"):  # one writer per video, before its partial file is made
        view = _View(model, ep["ee_pos"], width, height)
        writer = None
        started = time.perf_counter()
        errors = []
        try:
            writer, note = _open_writer(out, fps)
            for i, k in enumerate(picks):
                data.qpos[:] = ep["q_exact"][k]
                mujoco.mj_forward(model, data)
                trace = np.vstack([ep["ee_pos"][: k + 1 : stride], ep["ee_pos"][k]])
                items = [Path3(trace, TRACE, line)]
                text = [(caption, (20, 20, 20)), (f"t = {ep['time'][k] - ep['time'][0]:.2f} s", (20, 20, 20))]
                if overlay is not None:
                    extra, lines, err = overlay.at(int(k), line, radius)
                    items += extra
                    text += lines
                    if err is not None:
                        errors.append(err)
                writer.append(annotate(view.render(data, items), text))
                if on_progress is not None:
                    on_progress(i + 1, len(picks))
            interrupt.check()  # an interrupt that a library callback swallowed: never publish after it
            path = writer.close()
        except BaseException:
            if writer is not None:
                writer.abort()
            raise
        finally:
            view.close()
    if overlay is not None and not errors:
        short = f"episode too short for the predictor ({overlay.need_s:.2f} s of past and future needed): no overlay drawn"
        note = f"{note}; {short}" if note else short
    episode = None
    if overlay is not None and errors and hasattr(predictor, "episode_errors"):
        episode = predictor.episode_errors(ds.path, row)
    return Clip(path, len(picks), width, height, fps, time.perf_counter() - started, note, errors, episode)


def _even(n: int) -> int:
    if n < 16:
        raise UserError(f"frame size {n} px is too small; use at least 16")
    return int(n) // 2 * 2


class _View:
    """The whole mechanism, with a zoomed inset on the end effector's path in the lower right:
    the mechanism spans a metre, its end-effector path a few centimetres."""

    def __init__(self, model, ee_path: np.ndarray, width: int, height: int):
        self.main = Frames(model, width=width, height=height)
        self.zoom = Frames(model, width=_even(max(16, width * 3 // 8)), height=_even(max(16, height * 3 // 8)))
        self.zoom.camera.lookat[:] = (ee_path.min(axis=0) + ee_path.max(axis=0)) / 2
        self.zoom.camera.elevation = -50.0  # from above: the forearm hides less of the path
        self.zoom.camera.distance = max(1.6 * float(np.ptp(ee_path, axis=0).max()), 0.1 * model.stat.extent)  # 45° fovy: the path fills ~60%

    def render(self, data, items) -> np.ndarray:
        image = self.main.render(data, items).copy()
        small = self.zoom.render(data, items)
        h, w = small.shape[:2]
        image[-h - 4 :, -w - 4 :] = 255  # a white frame tells the inset from the scene
        image[-h - 2 : -2, -w - 2 : -2] = small
        return image

    def close(self) -> None:
        self.main.close()
        self.zoom.close()


def _perturbation_text(ds, config: int) -> str:
    records = ds.config_attrs(config)["perturbations"]
    return ", ".join(p["text"] for p in records) or "nominal"


class _Forecast:
    """The predictor's view of one episode: windows at its rate, its horizon, the logged truth."""

    def __init__(self, ds, ep, predictor, model):
        self.p, self.ep = predictor, ep
        self.fk_model, self.fk_data = model, mujoco.MjData(model)  # the episode's configuration
        self.ee_site = model.site("ee").id
        self.step = max(1, round(1.0 / (float(predictor.rate_hz) * float(ds.attrs["cycle_s"]))))  # logged frames per input frame
        t_in = getattr(predictor, "input_frames", None) or predictor.t_in  # the API's name, or hybridmech.learn's
        self.past = (int(t_in) - 1) * self.step
        self.future = int(predictor.horizon) * self.step
        self.need_s = (self.past + self.future) * float(ds.attrs["cycle_s"])
        self.joints = ep["q"].shape[1]
        self.checked = False
        self.reference = None
        if _commanded(predictor):  # joint-space reference angles (0 on passive joints)
            self.reference = np.zeros((len(ep["time"]), self.joints))
            self.reference[:, [list(ds.joint_names).index(name) for name in json.loads(ds.attrs["actuator_joints"])]] = ep["q_ref"]

    def at(self, k: int, line: float, radius: float):
        """Overlay geoms, text lines and mean error (mm) at logged frame ``k``."""
        if k < self.past or k + self.future >= len(self.ep["time"]):
            return [], [("prediction: needs more past/future frames here", (90, 90, 90))], None
        window = slice(k - self.past, k + 1, self.step)
        future_ref = None
        if self.reference is not None:  # the reference angles of the predicted frames, as in training
            future_ref = self.reference[k + self.step * np.arange(0, int(self.p.horizon) + 1)]  # the last input frame and the horizon
        q_pred = self._predict(self.ep["q"][window], self.ep["qd"][window], self.ep["tau"][window], future_ref)
        ee_pred = self.fk(q_pred)
        truth_idx = np.arange(k + self.step, k + self.future + 1, self.step)
        err = np.linalg.norm(ee_pred - self.ep["ee_pos"][truth_idx], axis=1) * 1e3
        now = self.ep["ee_pos"][k]
        truth = self.ep["ee_pos"][k : k + self.future + 1 : max(1, self.future // 60)]
        items = [
            Path3(np.vstack([truth, self.ep["ee_pos"][truth_idx[-1]]]), TRUTH, line),
            Path3(np.vstack([now, ee_pred]), PREDICTED, line),
            Marker(ee_pred[-1], PREDICTED, radius),
            Marker(self.ep["ee_pos"][truth_idx[-1]], TRUTH, radius),
        ]
        horizon_s = self.future * (self.ep["time"][1] - self.ep["time"][0]) if len(self.ep["time"]) > 1 else 0.0
        lines = [
            (f"predicted (magenta) vs logged (green), next {horizon_s:.2f} s", (150, 20, 110)),
            (f"EE error: mean {err.mean():.1f} mm, at horizon {err[-1]:.1f} mm", (150, 20, 110)),
        ]
        return items, lines, float(err.mean())

    def fk(self, q: np.ndarray) -> np.ndarray:
        """End-effector positions (H, 3) of joint angles (H, J) with the episode's configuration."""
        out = np.empty((len(q), 3))
        for h, row in enumerate(q):
            self.fk_data.qpos[:] = row
            mujoco.mj_kinematics(self.fk_model, self.fk_data)
            out[h] = self.fk_data.site_xpos[self.ee_site]
        return out

    def _predict(self, q, qd, tau, future_ref=None) -> np.ndarray:
        args = (q, qd, tau) if future_ref is None else (q, qd, tau, future_ref)
        if self.checked:
            return np.asarray(self.p.predict(*args), float)
        try:  # the first call tells whether the run fits this dataset at all
            out = np.asarray(self.p.predict(*args), float)
        except (ValueError, RuntimeError) as exc:
            raise UserError(
                f"the run's predictor cannot take this dataset's {self.joints}-joint windows ({str(exc).splitlines()[0][:120]}); use the dataset it was trained on"
            ) from None
        if out.shape != (int(self.p.horizon), self.joints):
            raise UserError(f"the run predicts {out.shape} joint angles but the dataset has {self.joints} joints; use the dataset it was trained on")
        self.checked = True
        return out


def _commanded(predictor) -> bool:
    """Whether ``predictor`` also takes the future reference angles (a run trained with `track` commanded)."""
    return getattr(getattr(predictor, "spec", None), "track", "forecast") == "commanded"


def _open_writer(out: Path, fps: float):
    """An MP4 writer when asked for and possible, else a GIF writer; and a note when it fell back."""
    if out.suffix.lower() == ".mp4":
        try:
            return _Mp4(out, fps), ""
        except (ImportError, RuntimeError, OSError, subprocess.SubprocessError) as exc:
            gif = out.with_suffix(".gif")
            return _Gif(check_output(gif), fps), f"no MP4 encoder ({str(exc).splitlines()[0][:100]}): wrote {gif.name} instead"
    return _Gif(out, fps), ""


def _partial(out: Path) -> Path:
    return out.with_name(f".{out.stem}.partial{out.suffix}")


class _Mp4:
    def __init__(self, out: Path, fps: float):
        import imageio.v2 as imageio
        import imageio_ffmpeg

        # imageio starts ffmpeg only at the first frame; ask it now, so a missing or H.264-less
        # ffmpeg falls back to GIF before anything is rendered.
        exe = imageio_ffmpeg.get_ffmpeg_exe()  # RuntimeError when there is none
        encoders = subprocess.run([exe, "-hide_banner", "-encoders"], capture_output=True, text=True, timeout=30).stdout
        if "libx264" not in encoders:
            raise RuntimeError(f"{exe} has no H.264 encoder (libx264)")
        self.out, self.tmp = out, _partial(out)
        self._w = imageio.get_writer(
            self.tmp,
            format="FFMPEG",
            mode="I",
            fps=fps,
            codec="libx264",
            pixelformat="yuv420p",
            quality=7,
            macro_block_size=2,
            ffmpeg_log_level="error",
        )

    def append(self, image: np.ndarray) -> None:
        self._w.append_data(image)

    def close(self) -> Path:
        self._w.close()
        os.replace(self.tmp, self.out)
        return self.out

    def abort(self) -> None:
        try:
            self._w.close()
        finally:
            self.tmp.unlink(missing_ok=True)


class _Gif:
    """Pillow GIF: each frame gets its own palette (local colour table) as it arrives, so memory
    holds one byte per pixel, and Pillow stores only the changed region of each frame."""

    def __init__(self, out: Path, fps: float):
        self.out, self.tmp, self.fps = out, _partial(out), fps
        self.frames = []

    def append(self, image: np.ndarray) -> None:
        from PIL import Image

        self.frames.append(Image.fromarray(image).quantize(colors=128, method=Image.Quantize.MEDIANCUT, dither=Image.Dither.NONE))

    def close(self) -> Path:
        first, *rest = self.frames
        try:
            first.save(self.tmp, format="GIF", save_all=True, append_images=rest, duration=round(1000 / self.fps), loop=0)
        except OSError as exc:
            self.abort()
            raise UserError(f"{self.out}: cannot write ({exc.strerror or exc}); choose another `out`") from None
        os.replace(self.tmp, self.out)
        return self.out

    def abort(self) -> None:
        self.tmp.unlink(missing_ok=True)
