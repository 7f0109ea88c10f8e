"""``hybridmech train | eval``: train a trajectory predictor on datasets, evaluate it in mm."""

from __future__ import annotations

import contextlib
import os
import re
import shutil
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
from rich.table import Table

from hybridmech.cli.common import Device, Logger, ModelName, Precision, ProgressLines, Track, complete_shipped, console, err_console, shipped
from hybridmech.core import interrupt
from hybridmech.core.errors import UserError
from hybridmech.core.lock import exclusive


def register(app: typer.Typer) -> None:
    app.command("train")(train)
    app.command("eval")(evaluate)


def train(
    data: Annotated[
        list[Path], typer.Argument(metavar="DATA", help="Dataset(s) written by hybridmech gen; several files (e.g. dof6 and dof10) train one model.")
    ],
    model: Annotated[ModelName | None, typer.Option("--model", help="The predictor to train (default full; with --resume the run's).")] = None,
    recipe: Annotated[
        str | None,
        typer.Option(
            "--recipe",
            help=f"A recipe of training/ by name ({', '.join(shipped('training'))}) or a TOML path (default cpu-small; with --resume the run's).",
            autocompletion=complete_shipped("training"),
        ),
    ] = None,
    track: Annotated[
        Track | None,
        typer.Option("--track", help="forecast (past only) or commanded (plus the future reference angles q_ref); default: the recipe's."),
    ] = None,
    epochs: Annotated[int | None, typer.Option("--epochs", help="Epochs (default: the recipe's).")] = None,
    device: Annotated[Device | None, typer.Option("--device", help="Where to train (default: the recipe's, auto = cuda where available).")] = None,
    seed: Annotated[int | None, typer.Option("--seed", help="Seed (default: the recipe's, 0).")] = None,
    horizon: Annotated[int | None, typer.Option("--horizon", help="Predicted frames H (default: the recipe's, 10).")] = None,
    holdout_config: Annotated[
        list[int] | None,
        typer.Option("--holdout-config", help="Keep structural configuration K out of training (evaluate it with --split ood). Repeatable."),
    ] = None,
    max_minutes: Annotated[
        float | None,
        typer.Option("--max-minutes", help="Time budget: stop (validated and saved) once it is spent; 0 = none (default: the recipe's)."),
    ] = None,
    out: Annotated[Path | None, typer.Option("--out", help="Run folder (default: runs/MODEL).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --out from its last checkpoint.")] = False,
    logger: Annotated[
        Logger,
        typer.Option("--logger", help="Where to log scalars: tensorboard (the tensorboard extra), none, or auto = tensorboard where installed."),
    ] = "auto",
    precision: Annotated[
        Precision | None, typer.Option("--precision", help="bf16 autocast of the forward on CUDA, or fp32 (default: the recipe's, fp32).")
    ] = None,
    compile_model: Annotated[bool, typer.Option("--compile", help="torch.compile the model (helps on a GPU; on a CPU mostly compile time).")] = False,
):
    """Train a predictor; writes checkpoints, per-epoch metrics and the resolved config to the run folder."""

    from hybridmech.learn.model_config import check_name
    from hybridmech.learn.train import load_recipe, override, resolve_device, resume_config
    from hybridmech.learn.train import train as run_training

    given = {
        "epochs": epochs,
        "device": device,
        "seed": seed,
        "max_minutes": max_minutes,
        "precision": precision,
        "track": track,
        "horizon": horizon,
        "holdout_configs": list(holdout_config) if holdout_config else None,
        "compile": compile_model or None,
    }
    given = {k: v for k, v in given.items() if v is not None}  # the flags this command gives
    out = out or Path("runs") / (model or "full")
    if resume and recipe is None:  # the run's own configuration; a given flag that changes it is refused by train
        config = resume_config(out, **given, **({"model": check_name(model)} if model else {}), logger=logger)
    else:
        config = override(load_recipe(recipe or "cpu-small", check_name(model or "full")), logger=logger, **given)
    resolve_device(config.device)  # fail before reading any data
    lead = int(os.environ.get("RANK", "0")) == 0  # under torchrun only rank 0 reports
    # one writer per run folder (under torchrun its ranks are one writer: rank 0 holds the lock),
    # taken before the run folder is looked into for a run to refuse or continue
    lock = exclusive(out, "train", make_parents=True) if lead else contextlib.nullcontext()
    # no bar where stderr is not a terminal: a log gets the epoch lines, an error no blank line first
    with lock, Progress(*_COLUMNS, console=err_console, transient=True, disable=not (lead and err_console.is_terminal)) as bar:
        result = run_training(config, data, out, resume=resume, callbacks=_progress_callbacks(bar))
    if lead:
        console.print(
            f"best validation EE RMSE {result.best_val_ee_rmse_mm:.3f} mm at epoch {result.best_epoch}; run in {result.run} ({result.minutes:.1f} min)"
        )


_COLUMNS = (
    TextColumn("{task.description}", style="bold", markup=False),
    BarColumn(),
    MofNCompleteColumn(),
    TextColumn("{task.fields[loss]}"),
    TextColumn("{task.fields[rate]}"),
    TimeElapsedColumn(),
)


def _progress_callbacks(bar: Progress):
    """The training callbacks that render a run: a bar per epoch on stderr, a line per epoch on stdout."""
    from hybridmech.learn.train import Callbacks

    task, total, done_steps, batches_now, label = None, 0, 0, 0, ""
    lines = None if err_console.is_terminal else ProgressLines("train: batches")  # a log gets a line every few seconds

    def on_start(info) -> None:
        console.print(
            f"{info.model}: {info.parameters:,} parameters, {info.train_windows:,} train / {info.val_windows:,} val windows, device {info.device}"
        )

    def on_epoch_start(epoch: int, epochs: int, batches: int, done: int) -> None:
        nonlocal task, total, done_steps, batches_now, label
        total, done_steps, batches_now, label = epochs, done, batches, f"epoch {epoch}/{epochs}"
        task = bar.add_task(label, total=batches, completed=done, loss="", rate="")

    def on_step(loss: float, rate: float) -> None:
        nonlocal done_steps
        done_steps += 1
        bar.update(task, advance=1, loss=f"loss {loss:.4g}", rate=f"{rate:,.0f} windows/s")
        if lines is not None:
            lines(done_steps, batches_now, f"{label}, loss {loss:.4g}, {rate:,.0f} windows/s")

    def on_epoch(record: dict, improved: bool) -> None:
        nonlocal task
        if task is not None:
            bar.remove_task(task)
            task = None
        console.print(
            f"epoch {record['epoch']}/{total}  loss {record['train_loss']:.4g}  val EE RMSE {record['val_ee_rmse_mm']:.3f} mm (MAE {record['val_ee_mae_mm']:.3f})"
            f"{'  *best*' if improved else ''}  {record['samples_per_s']:,.0f} windows/s  {record['epoch_s']:.0f} s"
        )

    def on_stop(epoch: int, reason: str) -> None:
        console.print(f"stopping after epoch {epoch}: {reason}")

    return Callbacks(on_start=on_start, on_epoch_start=on_epoch_start, on_step=on_step, on_epoch=on_epoch, on_stop=on_stop)


def _publish(staging: Path, out: Path) -> None:
    """Move every file written under ``staging`` to the same place under ``out`` (kept: files of
    ``out`` that eval did not write), with interrupts held over the moves."""
    interrupt.check()  # an interrupt that a library callback swallowed: never publish after it
    files = sorted(p for p in staging.rglob("*") if p.is_file())
    with interrupt.held():
        for path in files:
            target = out / path.relative_to(staging)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)


def evaluate(
    run: Annotated[Path, typer.Argument(metavar="RUN", help="A run folder (or a checkpoint .pt) written by hybridmech train.")],
    data: Annotated[
        list[Path] | None, typer.Option("--data", help="Dataset(s) to evaluate on (default: the ones it was trained on). Repeatable.")
    ] = None,
    split: Annotated[str, typer.Option("--split", help="test, val, train, ood (held-out configurations), config:K or all.")] = "test",
    out: Annotated[Path | None, typer.Option("--out", help="Folder for metrics.json and plots (default: RUN/eval-SPLIT).")] = None,
    device: Annotated[Device, typer.Option("--device", help="Where to evaluate (auto = cuda where available, as train).")] = "auto",
    allow_changed_data: Annotated[
        bool,
        typer.Option(
            "--allow-changed-data",
            help="Evaluate even when a dataset the run was trained on has changed since (regenerated or replaced at its path: its test split may hold training episodes).",
        ),
    ] = False,
):
    """Metrics in physical units (printed with their definitions), metrics JSON and PNG plots."""
    from hybridmech.learn.evaluate import DEFINITIONS, evaluate_run
    from hybridmech.learn.train import resolve_device
    from hybridmech.view import evaluation

    dev = resolve_device(device)
    if not run.exists():
        raise UserError(f"{run}: no such checkpoint or run folder")
    # RUN/eval-SPLIT (config:K → eval-config-K; no split becomes a path elsewhere), also for a
    # checkpoint file RUN/NAME.pt (the folder that holds it)
    out = out or (run if run.is_dir() else run.parent) / f"eval-{re.sub(r'[^A-Za-z0-9_-]', '-', split)}"
    with exclusive(out, "eval", make_parents=True), Progress(
        SpinnerColumn(), TextColumn(f"evaluating on {split}", markup=False), TimeElapsedColumn(), console=err_console, transient=True,
        disable=not err_console.is_terminal,
    ):  # fmt: skip
        # written whole into a hidden sibling, then moved into place: an interrupted eval leaves
        # the folder as it was, never new metrics beside old plots
        staging = out.with_name(f".{out.name}.partial")
        shutil.rmtree(staging, ignore_errors=True)  # an interrupted eval's
        try:
            m = evaluate_run(run, [str(d) for d in data] if data else None, split, staging, str(dev), evaluation.write_plots, allow_changed_data)
            _publish(staging, out)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        m["out"] = str(out)
    table = Table(
        "metric",
        "value",
        "definition",
        title=f"{m['model']} on {split} ({m['windows']:,} windows, H = {m['horizon']} at {m['rate_hz']:g} Hz, {m['track']} track)",
    )
    fmt = lambda v: f"{v:,}" if isinstance(v, int) else f"{v:.4g}"  # noqa: E731
    for key in (
        "ee_rmse_mm",
        "ee_mae_mm",
        "ee_rmse_final_mm",
        "ee_orient_rmse_deg",
        "ee_orient_mae_deg",
        "loop_violation_mm",
        "loop_violation_max_mm",
        "loop_violation_true_mm",
        "smoothness_hf_ratio",
        "physics_residual",
        "physics_residual_true",
        "parameters",
        "latency_ms",
    ):
        if key in m:
            table.add_row(key, fmt(m[key]), DEFINITIONS[key])
    table.add_row("ee_rmse_by_step_mm", " ".join(f"{v:.3g}" for v in m["ee_rmse_by_step_mm"]), DEFINITIONS["ee_rmse_by_step_mm"])
    console.print(table)
    joints = Table(
        "joint", "position RMSE [mm]", "position MAE [mm]", "angle RMSE [deg]", "angle MAE [deg]", title="per joint (all windows and horizon steps)"
    )
    for name in m["joint_pos_rmse_mm"]:
        joints.add_row(
            name,
            f"{m['joint_pos_rmse_mm'][name]:.3f}",
            f"{m['joint_pos_mae_mm'][name]:.3f}",
            f"{m['joint_angle_rmse_deg'][name]:.4f}",
            f"{m['joint_angle_mae_deg'][name]:.4f}",
        )
    console.print(joints)
    console.print(f"metrics and plots in {m['out']}")
