"""``hybridmech render | report``: watch an episode (and a run's predictions), read a run."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from hybridmech.cli.common import console, err_console, progress_bar


def register(app: typer.Typer) -> None:
    app.command("render")(render)
    app.command("report")(report)


def render(
    data: Annotated[Path, typer.Argument(metavar="DATA", help="A dataset written by hybridmech gen.")],
    episode: Annotated[int, typer.Option("--episode", "-e", help="Row of the dataset's episode table (0…E−1; see hybridmech info).")] = 0,
    out: Annotated[Path | None, typer.Option("--out", "-o", help="Video to write: *.mp4 or *.gif (default: episodeK.mp4).")] = None,
    run: Annotated[
        Path | None, typer.Option("--run", help="A training run: overlay its predicted end-effector path, the logged one and the error in mm.")
    ] = None,
    fps: Annotated[float, typer.Option("--fps", help="Frames per second of the video (the log is 1 kHz).")] = 30.0,
    seconds: Annotated[float | None, typer.Option("--seconds", help="Render only the first S seconds (default: the whole episode).")] = None,
    width: Annotated[int, typer.Option("--width", help="Frame width in pixels.")] = 640,
    height: Annotated[int, typer.Option("--height", help="Frame height in pixels.")] = 480,
):
    """Replay a logged episode headless, with the end-effector trace (and a run's predictions)."""
    from hybridmech.data import open_dataset
    from hybridmech.view.video import check_clip, check_output, load_run_predictor, replay

    check_clip(fps, seconds, width, height)  # before any work (the log's rate is checked once the data is open)
    out = check_output(out if out is not None else Path(f"episode{episode}.mp4"))
    predictor = load_run_predictor(run) if run is not None else None
    with open_dataset(data) as ds, progress_bar("render", "frames") as progress:
        clip = replay(ds, episode, out, fps=fps, seconds=seconds, width=width, height=height, predictor=predictor, on_progress=progress)
    if clip.note:
        err_console.print(f"note: {clip.note}", soft_wrap=True)
    console.print(
        f"wrote {clip.path}: {clip.frames} frames, {clip.width}×{clip.height} at {clip.fps:g} fps ({clip.render_fps:.0f} frames/s rendered)",
        soft_wrap=True,
    )
    if clip.errors_mm:
        console.print(
            f"end-effector error over the horizon, averaged over {len(clip.errors_mm)} frames: {sum(clip.errors_mm) / len(clip.errors_mm):.2f} mm"
        )
    if clip.episode and clip.episode["windows"]:
        e = clip.episode
        console.print(
            f"end-effector error of the episode (configuration {e['config']}'s own kinematics, all {e['windows']} windows, as eval computes it): mean {e['ee_mae_mm']:.3f} mm, RMSE {e['ee_rmse_mm']:.3f} mm",
            soft_wrap=True,
        )


def report(
    src: Annotated[Path, typer.Argument(metavar="RUN|BENCH_DIR", help="A training run or benchmark output directory.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="HTML file to write (self-contained: open it in any browser).")] = Path("report.html"),
    data: Annotated[Path | None, typer.Option("--data", help="Dataset for the replay clip (default: the run's config.json 'data').")] = None,
):
    """One self-contained HTML page: metric tables, plots and a short replay clip."""
    from hybridmech.view.report import build_report

    with progress_bar("clip", "frames") as progress:
        result = build_report(src, out, data=data, on_progress=progress)
    console.print(f"wrote {result.path} ({result.bytes / 1e6:.2f} MB): {result.tables} tables, {result.images} images", soft_wrap=True)
    console.print(f"clip: {result.clip}", soft_wrap=True)
