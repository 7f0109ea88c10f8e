"""``hybridmech render``: real headless renders of a real dataset, read back from the files."""

import os
import subprocess
import sys

import imageio.v2 as imageio
import numpy as np
import pytest
from PIL import Image

from hybridmech.data import open_dataset
from hybridmech.view.video import replay
from tests.helpers.cli import ROOT, assert_one_line_error, run_cli
from tests.helpers.predictors import ConstantVelocity


def gif_frames(path):
    with Image.open(path) as im:
        frames = []
        for i in range(im.n_frames):
            im.seek(i)
            frames.append(np.asarray(im.convert("RGB")))
        return frames


def mask(frame, rgb, tol=60):
    """Pixels within ``tol`` of an overlay colour (GL shading and palettes shift it a little)."""
    return np.abs(frame.astype(int) - np.array(rgb)).max(axis=-1) < tol


ORANGE, MAGENTA = (255, 140, 0), (217, 26, 153)


def test_gif_headless_with_a_growing_trace(small_data, tmp_path):
    out = tmp_path / "ep.gif"
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "MUJOCO_GL", "PYOPENGL_PLATFORM")}  # as on CI: no display at all
    cmd = [
        sys.executable,
        "-m",
        "hybridmech",
        "render",
        small_data,
        "--episode",
        "1",
        "--out",
        out,
        "--fps",
        "10",
        "--width",
        "160",
        "--height",
        "120",
    ]
    proc = subprocess.run(list(map(str, cmd)), capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout and "15 frames" in proc.stdout
    frames = gif_frames(out)
    assert len(frames) == 15 and frames[0].shape == (120, 160, 3)  # t = 0, 0.1, … 1.4 s of a 1.5 s episode
    trace = [mask(f, ORANGE).sum() for f in frames]
    assert trace[-1] > trace[1] + 20, trace  # the end-effector trace grows as the episode plays
    assert np.abs(frames[-1].astype(int) - frames[0]).sum() > 0  # and the mechanism moves


def test_mp4_frames_and_size(small_data, tmp_path):
    out = tmp_path / "ep.mp4"
    proc = run_cli("render", small_data, "--episode", "2", "--out", out, "--fps", "20", "--seconds", "0.5", "--width", "192", "--height", "144")
    assert proc.returncode == 0, proc.stderr
    reader = imageio.get_reader(out)
    frames = [f for f in reader]
    reader.close()
    assert len(frames) == 11 and frames[0].shape == (144, 192, 3)
    assert mask(frames[-1], ORANGE).sum() > mask(frames[0], ORANGE).sum()
    assert not list(tmp_path.glob(".*partial*"))  # the partial file was renamed into place


def test_prediction_overlay_draws_paths_and_errors(small_data, tmp_path):
    with open_dataset(small_data) as ds:
        predictor = ConstantVelocity(ds.config_model(int(ds.episodes.config[0])), input_frames=10, horizon=10)
        clip = replay(ds, 0, tmp_path / "p.gif", fps=10, width=240, height=180, predictor=predictor)
    assert clip.frames == 15 and clip.note == ""
    # 0.09 s of past and 0.1 s of future needed: t = 0.1 … 1.3 s are overlaid, t = 0 and 1.4 s not
    assert len(clip.errors_mm) == 13
    assert all(0 < e < 50 for e in clip.errors_mm), clip.errors_mm  # constant velocity over 0.1 s: millimetres
    frames = gif_frames(clip.path)
    assert mask(frames[8], MAGENTA, tol=70).sum() > 0  # the predicted path (and its text) are drawn
    assert mask(frames[0], MAGENTA, tol=70).sum() == 0  # not before the predictor has its window


def test_render_run_overlay_cli(small_data, tmp_path):
    run = tmp_path / "run"
    trained = run_cli("train", small_data, "--model", "constant-velocity", "--out", run)
    assert trained.returncode == 0, trained.stderr
    out = tmp_path / "run.gif"
    proc = run_cli("render", small_data, "--episode", "0", "--out", out, "--run", run, "--fps", "10", "--width", "160", "--height", "120")
    assert proc.returncode == 0, proc.stderr
    assert "mm" in proc.stdout and out.stat().st_size > 0


def test_render_run_overlay_of_a_commanded_track_run(small_data, tmp_path):
    """A run trained on the commanded track also needs the future reference angles: render gives
    it the logged q_ref of the predicted frames, as in training, and draws its forecast."""
    run = tmp_path / "run"
    trained = run_cli("train", small_data, "--model", "linear", "--track", "commanded", "--epochs", "1", "--out", run)
    assert trained.returncode == 0, trained.stderr
    out = tmp_path / "commanded.gif"
    proc = run_cli("render", small_data, "--episode", "0", "--out", out, "--run", run, "--fps", "10", "--width", "160", "--height", "120")
    assert proc.returncode == 0, proc.stderr
    assert "mm" in proc.stdout and out.stat().st_size > 0


@pytest.mark.parametrize(
    "args,words",
    [
        (["--episode", "7"], ["--episode 7", "out of range", "3 episodes"]),
        (["--out", "missing/dir/ep.mp4"], ["folder", "does not exist"]),
        (["--out", "ep.avi"], [".avi", "mp4", "gif"]),
        (["--run", "no/such/run"], ["no such run"]),
        (["--fps", "0"], ["positive"]),
    ],
)
def test_bad_input_is_one_line(small_data, tmp_path, args, words):
    assert_one_line_error(run_cli("render", small_data, *args, cwd=tmp_path), *words)


def test_output_that_is_a_folder_and_missing_data(small_data, tmp_path):
    assert_one_line_error(run_cli("render", small_data, "--out", tmp_path), "folder")
    assert_one_line_error(run_cli("render", tmp_path / "none.h5"), "no such dataset")


def test_mp4_falls_back_to_gif_without_an_encoder(small_data, tmp_path):
    env = {**os.environ, "IMAGEIO_FFMPEG_EXE": str(tmp_path / "no-ffmpeg")}
    cmd = [
        sys.executable,
        "-m",
        "hybridmech",
        "render",
        small_data,
        "--out",
        tmp_path / "ep.mp4",
        "--fps",
        "5",
        "--seconds",
        "0.4",
        "--width",
        "64",
        "--height",
        "48",
    ]
    proc = subprocess.run(list(map(str, cmd)), capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "no MP4 encoder" in proc.stderr and not (tmp_path / "ep.mp4").exists()
    assert len(gif_frames(tmp_path / "ep.gif")) == 3
