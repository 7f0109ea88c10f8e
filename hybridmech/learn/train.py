"""The training loop, nanoGPT-style: ``setup`` builds a ``Run`` (data, model, optimizer, run
folder), ``train_step`` is one optimizer step, ``train_epoch`` the batches of one epoch,
``validate`` the validation metrics in mm, ``end_epoch`` the bookkeeping and ``save_checkpoints``
the files; ``train`` strings them together, reports through ``Callbacks`` and returns a
``TrainResult``. Nothing here prints: the CLI renders the callbacks.

A run folder holds ``config.json`` (the resolved configuration), ``last.pt`` and ``best.pt``
(self-describing checkpoints, written atomically), ``metrics.jsonl`` (one line per epoch, rewritten
from the checkpoint's history so it never disagrees with it), ``steps.jsonl`` (the loss of every
step), ``summary.json`` and TensorBoard events when tensorboard is installed.

Determinism and resume: every source of randomness is either seeded from ``seed`` and the epoch
(the data plan) or the torch RNG, whose state is saved in each checkpoint together with the
optimizer, the LR schedule and the position in the epoch's batch plan. ``last.pt`` is also
written every ``checkpoint_every_s`` seconds mid-epoch, so a resume after a kill -9 restarts at
the batch after the last save and, on CPU, ends with the same weights as an uninterrupted run.

Under torchrun every rank runs the same loop on its share of each global batch; only rank 0
writes files and reports.
"""

from __future__ import annotations

import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from hybridmech.core.errors import UserError
from hybridmech.learn import checkpoint, distributed, evaluate, logging_choice
from hybridmech.learn.batches import Windows, loader, storage_for
from hybridmech.learn.models import build_model, count_parameters
from hybridmech.learn.physics_loss import PhysicsPrior
from hybridmech.learn.recipe import TrainConfig, load_recipe, model_config, override, resolve_device
from hybridmech.learn.resume import resume_config, resumed
from hybridmech.learn.windows import Files, Normalizer, WindowSpec, check_windows, open_files

__all__ = ["Callbacks", "Run", "RunInfo", "TrainConfig", "TrainResult", "load_recipe", "model_config", "override", "resolve_device", "resume_config", "train"]


def _ignore(*_args) -> None:
    return None


@dataclass
class RunInfo:
    """What a run is about to train, for ``Callbacks.on_start``."""

    model: str
    parameters: int
    train_windows: int
    val_windows: int
    device: str


@dataclass
class Callbacks:
    """How ``train`` reports (on rank 0 only); each is optional.

    ``on_start(RunInfo)``; ``on_epoch_start(epoch, epochs, batches, done)`` with the 1-based epoch
    and the batches of the epoch (``done`` of them already, after a resume); ``on_step(loss,
    samples_per_s)`` with the epoch's running mean loss; ``on_epoch(record, improved)`` with the
    epoch's line of ``metrics.jsonl``; ``on_stop(epoch, reason)`` when early stopping or the time
    budget ends the run."""

    on_start: Callable[[RunInfo], None] = _ignore
    on_epoch_start: Callable[[int, int, int, int], None] = _ignore
    on_step: Callable[[float, float], None] = _ignore
    on_epoch: Callable[[dict, bool], None] = _ignore
    on_stop: Callable[[int, str], None] = _ignore


@dataclass
class TrainResult:
    """The outcome of a run (also written to ``summary.json``)."""

    run: Path
    model: str
    parameters: int
    best_val_ee_rmse_mm: float
    best_epoch: int
    epochs: int
    minutes: float
    stopped: str | None = None  # why the run ended before its last epoch

    def summary(self) -> dict:
        return {**asdict(self), "run": str(self.run)}


@dataclass
class Run:
    """Everything one training run holds; built by ``setup``."""

    config: TrainConfig
    data: list
    out: Path
    rank: int
    world: int
    device: torch.device
    files: Files
    model: torch.nn.Module
    net: torch.nn.Module  # what the step calls: the model itself or its DDP wrapper (same parameters)
    optimizer: torch.optim.Optimizer | None
    train_stream: Windows
    val_stream: Windows
    fks: list  # float64 kinematics of every configuration (validation in mm)
    epochs: int
    progress: dict  # what a checkpoint resumes from: epoch, batch, step, best, history, elapsed
    started: float = 0.0  # perf_counter at the start of the run's first session, resumes included
    last_save: float = 0.0
    prior: object = None  # prior.PhysicsPrior of models trained with the physics loss
    writer: object = None  # TensorBoard
    steps_log: object = None  # open steps.jsonl
    callbacks: Callbacks = field(default_factory=Callbacks)

    @property
    def lead(self) -> bool:
        return self.rank == 0  # only rank 0 writes checkpoints, metrics and logs

    @property
    def spec(self) -> WindowSpec:
        return self.config.spec

    @property
    def trainable(self) -> bool:
        return self.optimizer is not None

    @property
    def total_steps(self) -> int:
        return self.epochs * len(self.train_stream)

    @property
    def last_path(self) -> Path:
        return self.out / "last.pt"

    @property
    def best_path(self) -> Path:
        return self.out / "best.pt"

    def elapsed(self) -> float:
        return time.perf_counter() - self.started


@dataclass
class EpochStats:
    """The running sums of one epoch's training batches."""

    started: float
    seen: int = 0
    loss_sum: float = 0.0
    phy_sum: float = 0.0


def train(config: TrainConfig, data: list[str | Path], out: Path, resume: bool = False, callbacks: Callbacks | None = None) -> TrainResult:
    """Train ``config.model`` on ``data`` into run folder ``out`` (continue it with ``resume``)."""
    run = setup(config, data, out, resume)
    if run.lead and callbacks is not None:
        run.callbacks = callbacks
    try:
        run.callbacks.on_start(
            RunInfo(run.config.model, count_parameters(run.model), run.train_stream.windows, run.val_stream.windows, str(run.device))
        )
        run.started = time.perf_counter() - run.progress["elapsed_s"]
        run.last_save = time.perf_counter()
        while run.progress["epoch"] < run.epochs:
            stats = train_epoch(run)
            record, improved, stopped = end_epoch(run, stats, validate(run))
            save_checkpoints(run, improved)
            _log_scalars(run, record)
            run.callbacks.on_epoch(record, improved)
            if stopped:
                run.callbacks.on_stop(record["epoch"], run.progress.get("stopped", "stopped on rank 0"))
                break
    finally:
        if run.writer is not None:
            run.writer.close()
        if run.steps_log is not None:
            run.steps_log.close()
    return finish(run)


# ---------------------------------------------------------------------------------------------
# setup


def setup(config: TrainConfig, data: list[str | Path], out: Path, resume: bool) -> Run:
    """The run: resumed state, process group and device, seeds, data, model, optimizer, streams;
    then the run folder (created only once the data has been read and found usable)."""
    out = Path(out)
    config, data, state = resumed(config, data, out, resume)
    device = resolve_device(config.device)
    if device.type == "cuda":  # before the process group: NCCL binds each rank to the current device
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.cuda.set_device(device)
    rank, world = distributed.start()
    torch.set_num_threads(config.threads or len(os.sched_getaffinity(0)))
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)
    torch.manual_seed(_seed_for(config.seed, 64))
    np.random.seed(_seed_for(config.seed, 32))
    files = open_files(data, config.spec)
    check_windows(files, config.spec, ("train", "val"), "training")  # before the model and any stream are built (an empty one cannot be)
    if state is not None:  # the statistics this run was started with (identical unless the data changed)
        files.normalizers = [Normalizer(**n) for n in state["data"]["normalizers"]]
    model = build_model(config.model, model_config(config, joints=files.joints, mjcf=[src.config_mjcf[0] for src in files.sources])).to(device)
    trainable = count_parameters(model) > 0
    net = model
    if world > 1 and trainable:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay) if trainable else None
    train_stream, val_stream = _streams(config, files, data, model, device)
    progress = {"epoch": 0, "batch": 0, "step": 0, "best_val": float("inf"), "best_epoch": -1, "bad_epochs": 0, "history": [], "elapsed_s": 0.0}
    if state is not None:
        model.load_state_dict(state["state_dict"])
        if optimizer is not None and state.get("optimizer"):
            optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"]["torch"])
        progress = state["progress"]
    fks = evaluate.config_kinematics(files)
    epochs = config.epochs if trainable else 1
    if config.compile:
        net = torch.compile(net)
    run = Run(config, data, out, rank, world, device, files, model, net, optimizer, train_stream, val_stream, fks, epochs, progress)
    if model.uses_physics_loss:
        run.prior = PhysicsPrior(files, config.spec).to(device)
    _open_run_folder(run)
    return run


def _streams(config: TrainConfig, files: Files, data: list, model: torch.nn.Module, device: torch.device) -> tuple[Windows, Windows]:
    """The train and val batches, in memory on ``device`` when they fit (``batches.storage_for``),
    with what ``model`` reads: the physics fields for its loss, ``q_hist`` for its kinematics (a
    model that does not say gets it)."""
    spec, q_hist = config.spec, getattr(model, "needs_q_hist", True)

    def windows(split, fields, **options):
        storage = storage_for(files, spec, split, config.in_memory, fields, q_hist)
        return Windows(
            files, spec, split, storage=storage, device=device, group_episodes=config.group_episodes, fields=fields, q_hist=q_hist, **options
        )

    physics = ("physics",) if model.uses_physics_loss else ()
    train_stream = windows("train", physics, batch_size=config.batch_size, shuffle=True, seed=config.seed, window_stride=config.window_stride)
    val_stream = windows("val", ("kinematics",), batch_size=512, shuffle=False)
    if train_stream.windows == 0 or val_stream.windows == 0:
        raise UserError(
            f"{', '.join(map(str, data))}: the train or val split has no windows of {spec.t_in}+{spec.horizon} frames at {spec.rate_hz:g} Hz; generate longer or more episodes"
        )
    return train_stream, val_stream


def _open_run_folder(run: Run) -> None:
    """config.json, TensorBoard and steps.jsonl on rank 0, once every rank has checked the folder."""
    if run.world > 1:
        torch.distributed.barrier()  # every rank has checked the run folder before rank 0 writes to it
    if not run.lead:
        return
    run.out.mkdir(parents=True, exist_ok=True)
    config = {"data": [str(d) for d in run.data], **asdict(run.config)}
    (run.out / "config.json").write_text(json.dumps(config, indent=2))
    run.writer = logging_choice.writer(run.out, run.config.logger)
    if run.writer is not None and run.progress["step"] == 0:  # a resume keeps the hparams its start wrote
        logging_choice.write_hparams(run.writer, asdict(run.config), ("val_ee_rmse_mm", "val_ee_mae_mm", "train_loss"))
    run.steps_log = open(run.out / "steps.jsonl", "a")  # noqa: SIM115  per-step loss (DDP equivalence), closed by train()


# ---------------------------------------------------------------------------------------------
# one step, one epoch


def lr_at(step: int, total: int, config: TrainConfig) -> float:
    """Linear warmup over ``warmup_steps``, then cosine decay to ``min_lr_fraction``."""
    warmup = config.warmup_steps
    if step < warmup:
        return config.lr * (step + 1) / warmup
    progress = min(1.0, (step - warmup) / max(1, total - warmup))
    return config.lr * (config.min_lr_fraction + (1 - config.min_lr_fraction) * 0.5 * (1 + math.cos(math.pi * progress)))


def masked_mse(q_pred: torch.Tensor, batch: dict) -> torch.Tensor:
    """L_mse (eq. 14) in normalized units: the error of each joint over its output scale."""
    err = (q_pred - batch["y"]) / batch["dq_scale"].unsqueeze(1)  # (B, H, J)
    mask = batch["mask"].unsqueeze(1).expand_as(err)
    return (err[mask] ** 2).mean()


def train_step(run: Run, batch: dict) -> tuple[float, float, int]:
    """One optimizer step on this rank's share of a global batch: (loss, physics loss, rows)."""
    config, progress, world = run.config, run.progress, run.world
    batch = {k: v.to(run.device, non_blocking=True) for k, v in batch.items()}  # a no-op for the in-memory path
    global_rows = len(batch["q_last"])
    if world > 1:  # this rank's share of the global batch: rows rank, rank + world, …
        batch = {k: v[run.rank :: world] for k, v in batch.items()}
    for group in run.optimizer.param_groups:
        group["lr"] = lr_at(progress["step"], run.total_steps, config)
    with _autocast(run):
        correction = run.net(batch)
    q_pred = batch["q_last"].unsqueeze(1) + correction.float()  # the losses in float32 whatever the precision
    loss = config.lambda_mse * masked_mse(q_pred, batch)
    loss_phy = None
    if run.prior is not None:
        rows = slice(0, config.physics_rows or None)  # the physics loss is the step's costliest part: an unbiased subset
        residual, loop = run.prior.terms(q_pred[rows], {k: v[rows] for k, v in batch.items()}, one_config=True)
        loss_phy = residual + config.lambda_loop * loop
        loss = loss + config.lambda_phy * loss_phy
    if not torch.isfinite(loss):
        kept = f"{run.last_path} keeps the last good state" if run.last_path.exists() else "no checkpoint was written yet"
        raise UserError(
            f"training diverged: the loss became {loss.item()} at epoch {progress['epoch'] + 1}, batch {progress['batch'] + 1}; {kept} (lower lr in the recipe and retrain, or `resume`)"
        )
    run.optimizer.zero_grad(set_to_none=True)
    # DDP averages gradients over ranks; weighting by this rank's share of the rows makes that
    # average the gradient of the global batch's mean loss, as on one process
    (loss * (len(q_pred) * world / global_rows)).backward()
    if config.grad_clip:
        torch.nn.utils.clip_grad_norm_(run.model.parameters(), config.grad_clip)
    run.optimizer.step()
    progress["step"] += 1
    progress["batch"] += 1
    step_loss = loss.detach() * (len(q_pred) / global_rows)
    if world > 1:
        torch.distributed.all_reduce(step_loss)
    if run.steps_log is not None:  # flushed per step: a kill loses at most the step in flight
        run.steps_log.write(json.dumps({"step": progress["step"], "loss": step_loss.item()}) + "\n")
        run.steps_log.flush()
    if run.writer is not None:
        run.writer.add_scalar("train/step_loss", step_loss.item(), progress["step"])
    return loss.item(), loss_phy.item() if loss_phy is not None else 0.0, len(q_pred)


def train_epoch(run: Run) -> EpochStats:
    """The epoch's remaining batches; stops early when the time budget is spent, and writes
    ``last.pt`` every ``checkpoint_every_s`` seconds."""
    config, progress = run.config, run.progress
    epoch = progress["epoch"]
    run.train_stream.epoch, run.train_stream.skip_batches = epoch, progress["batch"]
    run.model.train()
    stats = EpochStats(started=time.perf_counter())
    run.callbacks.on_epoch_start(epoch + 1, run.epochs, len(run.train_stream), progress["batch"])
    for batch in loader(run.train_stream, config.workers, pin_memory=run.device.type == "cuda") if run.trainable else []:
        loss, loss_phy, n = train_step(run, batch)
        stats.seen += n
        stats.loss_sum += loss * n
        stats.phy_sum += loss_phy * n
        run.callbacks.on_step(stats.loss_sum / stats.seen, stats.seen / max(time.perf_counter() - stats.started, 1e-9))
        if distributed.agree(config.max_minutes and run.elapsed() > 60 * config.max_minutes, run.world, run.device):
            break  # the time budget ends the run mid-epoch: validate what we have and stop
        if run.lead and time.perf_counter() - run.last_save > config.checkpoint_every_s:
            progress["elapsed_s"] = run.elapsed()
            checkpoint.save(run.last_path, payload(run))
            run.last_save = time.perf_counter()
    return stats


# ---------------------------------------------------------------------------------------------
# validation, bookkeeping, checkpoints


def validate(run: Run) -> dict:
    """Validation metrics: end-effector RMSE and MAE in mm, joint-angle MSE in rad²."""
    pred = evaluate.run_model(run.model, run.val_stream, run.device, run.spec.rate_hz)
    err = evaluate.ee_error_mm(pred, run.fks)
    mask = np.broadcast_to(pred.mask[:, None], pred.q_pred.shape)
    return {
        "val_ee_rmse_mm": float(np.sqrt((err**2).mean())),
        "val_ee_mae_mm": float(err.mean()),
        "val_angle_mse_rad2": float(np.mean(((pred.q_pred - pred.q_true) ** 2)[mask])),
    }


def end_epoch(run: Run, stats: EpochStats, val: dict) -> tuple[dict, bool, bool]:
    """The epoch's metrics record, whether it improved on the best, and whether the run stops
    (early stopping on validation, or the time budget; rank 0 decides for every rank)."""
    config, progress = run.config, run.progress
    epoch_s = time.perf_counter() - stats.started
    record = {
        "epoch": progress["epoch"] + 1,
        "step": progress["step"],
        "train_loss": stats.loss_sum / max(stats.seen, 1),
        "train_phy": stats.phy_sum / max(stats.seen, 1) if run.model.uses_physics_loss else None,
        **val,
        "lr": lr_at(max(progress["step"] - 1, 0), run.total_steps, config),
        "samples_per_s": stats.seen / max(epoch_s, 1e-9),
        "epoch_s": epoch_s,
    }
    improved = val["val_ee_rmse_mm"] < progress["best_val"]
    if improved:
        progress |= {"best_val": val["val_ee_rmse_mm"], "best_epoch": record["epoch"], "bad_epochs": 0}
    else:
        progress["bad_epochs"] += 1
    progress["history"].append(record)
    progress["epoch"], progress["batch"] = record["epoch"], 0
    progress["elapsed_s"] = run.elapsed()
    stop = progress["bad_epochs"] >= config.patience
    over_budget = bool(config.max_minutes) and progress["elapsed_s"] > 60 * config.max_minutes
    if stop or over_budget:
        progress["stopped"] = "early stopping on validation" if stop else f"time budget of {config.max_minutes:g} min"
    over_budget = distributed.agree(over_budget, run.world, run.device)
    return record, improved, stop or over_budget


def payload(run: Run) -> dict:
    """A self-describing checkpoint of the run as it stands."""
    return {
        "config": asdict(run.config),
        "state_dict": run.model.state_dict(),
        "data": {
            "files": [
                {"path": s.path, "fingerprint": s.fingerprint, "joint_names": s.joint_names, "actuated": s.actuated, "config_mjcf": s.config_mjcf}
                for s in run.files.sources
            ],
            "normalizers": [asdict(n) for n in run.files.normalizers],
        },
        "progress": run.progress,
        "optimizer": run.optimizer.state_dict() if run.optimizer is not None else None,
        "rng": {"torch": torch.get_rng_state()},
    }


def save_checkpoints(run: Run, improved: bool) -> None:
    """End of an epoch on rank 0: best.pt (when it improved), last.pt, metrics.jsonl."""
    if run.lead:
        if improved:  # best before last: a kill between the two redoes this epoch from the previous last.pt
            checkpoint.save(run.best_path, payload(run))
        checkpoint.save(run.last_path, payload(run))
        _write_jsonl(run.out / "metrics.jsonl", run.progress["history"])
    run.last_save = time.perf_counter()


def finish(run: Run) -> TrainResult:
    """summary.json on rank 0; every rank leaves the process group together."""
    progress = run.progress
    result = TrainResult(
        run=run.out,
        model=run.config.model,
        parameters=count_parameters(run.model),
        best_val_ee_rmse_mm=progress["best_val"],
        best_epoch=progress["best_epoch"],
        epochs=progress["epoch"],
        minutes=progress["elapsed_s"] / 60,
        stopped=progress.get("stopped"),
    )
    if run.lead:
        (run.out / "summary.json").write_text(json.dumps(result.summary(), indent=2))
    if run.world > 1:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return result


# ---------------------------------------------------------------------------------------------
# helpers


def _seed_for(seed: int, bits: int) -> int:
    """``seed`` for a generator that takes ``bits``-bit seeds: the seed itself where it fits (so
    every seed gen takes trains, and those that fit train as they always did), else a
    ``bits``-bit state drawn from ``SeedSequence(seed)``."""
    if seed < 1 << bits:
        return seed
    return int(np.random.SeedSequence(seed).generate_state(1, np.uint32 if bits == 32 else np.uint64)[0])


def _autocast(run: Run):
    """bf16 autocast of the forward on CUDA with ``precision = "bf16"``; otherwise nothing."""
    enabled = run.config.precision == "bf16" and run.device.type == "cuda"
    return torch.autocast(device_type=run.device.type, dtype=torch.bfloat16, enabled=enabled)


def _log_scalars(run: Run, record: dict) -> None:
    if run.writer is not None:
        for key, value in record.items():
            if isinstance(value, int | float) and key != "epoch":
                run.writer.add_scalar(key, value, record["epoch"])


def _write_jsonl(path: Path, history: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in history))
    os.replace(tmp, path)
