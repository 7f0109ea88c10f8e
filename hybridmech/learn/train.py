"""The training loop: one readable function, a plain dataclass for its configuration.

A run folder holds ``config.json`` (the resolved configuration), ``last.pt`` and ``best.pt``
(self-describing checkpoints, written atomically), ``metrics.jsonl`` (one line per epoch, rewritten
from the checkpoint's history so it never disagrees with it) and TensorBoard events when
tensorboard is installed.

Determinism and resume: every source of randomness is either seeded from ``seed`` and the epoch
(the data plan) or the torch RNG, whose state is saved in each checkpoint together with the
optimizer, the LR schedule and the position in the epoch's batch plan. ``last.pt`` is also
written every ``checkpoint_every_s`` seconds mid-epoch, so ``--resume`` after a kill -9 restarts at
the batch after the last save and, on CPU, ends with the same weights as an uninterrupted run.
"""

from __future__ import annotations

import json
import math
import os
import time
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from hybridmech.core.errors import UserError
from hybridmech.core.lifetime import exit_with_parent
from hybridmech.learn import checkpoint, evaluate, physics
from hybridmech.learn.models import build_model, check_name, count_parameters
from hybridmech.learn.windows import Normalizer, WindowSpec, WindowStream, build_layout, loader


@dataclass
class TrainConfig:
    model: str = "full"
    model_args: dict = field(default_factory=dict)  # overrides of the model's defaults (recipe [models.NAME])
    epochs: int = 20
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    min_lr_fraction: float = 0.05  # cosine decay to this fraction of lr
    grad_clip: float = 1.0
    patience: int = 6  # early stopping: epochs without a better validation EE RMSE
    lambda_mse: float = 1.0  # λ1 of eq. 15
    lambda_phy: float = 0.5  # λ2 of eq. 15 (models with the physics loss only)
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda
    threads: int = 0  # torch.set_num_threads; 0 = torch's default
    workers: int = 0  # DataLoader worker processes
    group_episodes: int = 8  # shuffle buffer, in episodes (bounds memory)
    window_stride: int = 1  # train on every n-th window (val/test always use every window)
    checkpoint_every_s: float = 60.0  # mid-epoch last.pt
    max_minutes: float = 0.0  # time budget: the run stops (validated and saved) once it is spent (0 = none)
    spec: WindowSpec = field(default_factory=WindowSpec)


def load_recipe(name_or_path: str, model: str) -> TrainConfig:
    """A recipe of ``training/`` (or a TOML path) resolved for ``model``: [train] and [window]
    tables, then the model's [models.NAME] table (model arguments) and its [models.NAME.train]."""
    from hybridmech.core.resources import named_file

    path = named_file("training", name_or_path, ".toml")
    try:
        recipe = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise UserError(f"{path}: not valid TOML ({exc})") from None
    check_name(model)
    per_model = dict(recipe.get("models", {}).get(model, {}))
    train = {**recipe.get("train", {}), **per_model.pop("train", {})}
    window = {**recipe.get("window", {}), **per_model.pop("window", {})}
    known = {f.name for f in fields(TrainConfig)} - {"spec", "model", "model_args"}
    unknown = sorted(set(train) - known)
    if unknown:
        raise UserError(f"{path}: unknown [train] key {unknown[0]!r}; known keys are {', '.join(sorted(known))}")
    window_known = {f.name for f in fields(WindowSpec)}
    if set(window) - window_known:
        raise UserError(f"{path}: unknown [window] key {sorted(set(window) - window_known)[0]!r}; known keys are {', '.join(sorted(window_known))}")
    return TrainConfig(model=model, model_args=per_model, spec=WindowSpec(**window), **train)


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: CUDA is not available on this machine (torch sees no GPU); use --device cpu or auto")
    if name not in ("cpu", "cuda"):
        raise UserError(f"unknown device {name!r}; choose one of: auto, cpu, cuda")
    return torch.device(name)


def model_arguments(config: TrainConfig, layout) -> dict:
    spec = config.spec
    return {
        "joints": layout.joints,
        "t_in": spec.t_in,
        "horizon": spec.horizon,
        "rate_hz": spec.rate_hz,
        "commanded": spec.track == "commanded",
        "mjcf": [src.config_mjcf[0] for src in layout.sources],  # nominal geometry of each mechanism
        **config.model_args,
    }


def lr_at(step: int, total: int, config: TrainConfig) -> float:
    """Linear warmup, then cosine decay to ``min_lr_fraction``."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    progress = min(1.0, (step - config.warmup_steps) / max(1, total - config.warmup_steps))
    return config.lr * (config.min_lr_fraction + (1 - config.min_lr_fraction) * 0.5 * (1 + math.cos(math.pi * progress)))


def masked_mse(q_pred: torch.Tensor, batch: dict) -> torch.Tensor:
    """L_mse (eq. 14) in normalized units: the error of each joint over its output scale."""
    err = (q_pred - batch["y"]) / batch["dq_scale"].unsqueeze(1)  # (B, H, J)
    mask = batch["mask"].unsqueeze(1).expand_as(err)
    return (err[mask] ** 2).mean()


def train(config: TrainConfig, data: list[str | Path], out: Path, resume: bool = False, console=None, progress=None) -> dict:
    """Train ``config.model`` on ``data`` into run folder ``out``; returns the final summary."""
    out = Path(out)
    last_path, best_path = out / "last.pt", out / "best.pt"
    state = None
    if resume:
        if not last_path.exists():
            raise UserError(f"{out}: nothing to resume (no last.pt); start the run without --resume")
        state = checkpoint.load(last_path)
        config = _config_from(state["config"])
        data = [f["path"] for f in state["data"]["files"]]
    elif last_path.exists():
        raise UserError(f"{out} already holds a run; pass --resume to continue it, or choose another --out")
    rank, world = _distributed()
    device = resolve_device(config.device)
    if world > 1 and device.type == "cuda":
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
    lead = rank == 0  # only rank 0 writes checkpoints, metrics and logs
    if config.threads:
        torch.set_num_threads(config.threads)
    if device.type == "cpu":
        torch.use_deterministic_algorithms(True, warn_only=True)
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    spec = config.spec
    layout = build_layout(data, spec)
    if state is not None:  # the statistics this run was started with (identical unless the data changed)
        layout.normalizers = [Normalizer(**n) for n in state["data"]["normalizers"]]
    args = model_arguments(config, layout) if state is None else state["model"]["args"]
    model = build_model(config.model, **args).to(device)
    trainable = count_parameters(model) > 0
    net = model  # what the step calls: model itself, or its DDP wrapper (same parameters)
    if world > 1 and trainable:
        net = torch.nn.parallel.DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None)
    optimizer = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay) if trainable else None
    fields_needed = ("physics",) if model.uses_physics_loss else ()
    train_stream = WindowStream(
        layout,
        spec,
        "train",
        batch_size=config.batch_size,
        shuffle=True,
        seed=config.seed,
        group_episodes=config.group_episodes,
        fields=fields_needed,
        window_stride=config.window_stride,
    )
    val_stream = WindowStream(layout, spec, "val", batch_size=512, shuffle=False, group_episodes=config.group_episodes, fields=("kinematics",))
    if train_stream.windows == 0 or val_stream.windows == 0:
        raise UserError(
            f"{', '.join(map(str, data))}: the train or val split has no windows of {spec.t_in}+{spec.horizon} frames at {spec.rate_hz:g} Hz; generate longer or more episodes"
        )
    fks = evaluate.config_kinematics(layout)
    epochs = config.epochs if trainable else 1
    total_steps = epochs * len(train_stream)

    progress_state = {"epoch": 0, "batch": 0, "step": 0, "best_val": float("inf"), "best_epoch": -1, "bad_epochs": 0, "history": [], "elapsed_s": 0.0}
    if state is not None:
        model.load_state_dict(state["state_dict"])
        if optimizer is not None and state.get("optimizer"):
            optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["rng"]["torch"])
        progress_state = state["progress"]

    def payload() -> dict:
        return {
            "model": {"name": config.model, "args": args},
            "state_dict": model.state_dict(),
            "spec": asdict(spec),
            "data": {
                "files": [
                    {"path": s.path, "fingerprint": s.fingerprint, "joint_names": s.joint_names, "actuated": s.actuated, "config_mjcf": s.config_mjcf}
                    for s in layout.sources
                ],
                "normalizers": [asdict(n) for n in layout.normalizers],
            },
            "config": _config_json(config),
            "progress": progress_state,
            "optimizer": optimizer.state_dict() if optimizer is not None else None,
            "rng": {"torch": torch.get_rng_state()},
        }

    # the run folder appears only once the data has been read and found usable
    if world > 1:
        torch.distributed.barrier()  # every rank has checked the run folder before rank 0 writes to it
    if lead:
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.json").write_text(
            json.dumps(
                {
                    "model": config.model,
                    "model_args_resolved": {k: v for k, v in args.items() if k != "mjcf"},
                    "data": [str(d) for d in data],
                    **_config_json(config),
                },
                indent=2,
            )
        )
    writer = _tensorboard(out) if lead else None
    say = (console.print if console is not None else print) if lead else (lambda *a, **k: None)
    steps_log = open(out / "steps.jsonl", "a") if lead else None  # noqa: SIM115  per-step loss (DDP equivalence), closed below
    say(
        f"{config.model}: {count_parameters(model):,} parameters, {train_stream.windows:,} train / {val_stream.windows:,} val windows, device {device}"
    )
    started = time.perf_counter() - progress_state["elapsed_s"]
    last_save = time.perf_counter()

    while progress_state["epoch"] < epochs:
        epoch = progress_state["epoch"]
        train_stream.epoch, train_stream.skip_batches = epoch, progress_state["batch"]
        model.train()
        seen, loss_sum, phy_sum, batches, epoch_start = 0, 0.0, 0.0, 0, time.perf_counter()
        task = (
            progress.add_task(f"epoch {epoch + 1}/{epochs}", total=len(train_stream), completed=progress_state["batch"], loss="", rate="")
            if progress is not None
            else None
        )
        for batch in loader(train_stream, config.workers) if trainable else []:
            batch = {k: v.to(device, non_blocking=True) for k, v in batch.items()}
            global_rows = len(batch["q_last"])
            if world > 1:  # this rank's share of the global batch: rows rank, rank + world, …
                batch = {k: v[rank::world] for k, v in batch.items()}
            for group in optimizer.param_groups:
                group["lr"] = lr_at(progress_state["step"], total_steps, config)
            q_pred = batch["q_last"].unsqueeze(1) + net(batch)
            loss_mse = masked_mse(q_pred, batch)
            loss = config.lambda_mse * loss_mse
            loss_phy = physics.physics_loss(q_pred, batch, spec.rate_hz) if model.uses_physics_loss else None
            if loss_phy is not None:
                loss = loss + config.lambda_phy * loss_phy
            if not torch.isfinite(loss):
                kept = f"{last_path} keeps the last good state" if last_path.exists() else "no checkpoint was written yet"
                raise UserError(
                    f"training diverged: the loss became {loss.item()} at epoch {epoch + 1}, batch {progress_state['batch'] + 1}; {kept} (lower lr in the recipe and retrain, or --resume)"
                )
            optimizer.zero_grad(set_to_none=True)
            # DDP averages gradients over ranks; weighting by this rank's share of the rows makes
            # that average the gradient of the global batch's mean loss, as on one process
            (loss * (len(q_pred) * world / global_rows)).backward()
            if config.grad_clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            optimizer.step()
            progress_state["step"] += 1
            progress_state["batch"] += 1
            step_loss = loss.detach() * (len(q_pred) / global_rows)
            if world > 1:
                torch.distributed.all_reduce(step_loss)
            if steps_log is not None:
                steps_log.write(json.dumps({"step": progress_state["step"], "loss": step_loss.item()}) + "\n")
            n = len(q_pred)
            seen, batches = seen + n, batches + 1
            loss_sum += loss.item() * n
            phy_sum += (loss_phy.item() if loss_phy is not None else 0.0) * n
            if task is not None:
                rate = seen / max(time.perf_counter() - epoch_start, 1e-9)
                progress.update(task, advance=1, loss=f"loss {loss_sum / seen:.4g}", rate=f"{rate:,.0f} samples/s")
            if _agree(config.max_minutes and time.perf_counter() - started > 60 * config.max_minutes, world):
                break  # the time budget ends the run mid-epoch: validate what we have and stop
            if lead and time.perf_counter() - last_save > config.checkpoint_every_s:
                progress_state["elapsed_s"] = time.perf_counter() - started
                checkpoint.save(last_path, payload())
                last_save = time.perf_counter()
        if task is not None:
            progress.remove_task(task)
        # ---- end of epoch: validate in mm, keep the best, decide on early stopping
        pred = evaluate.run_model(model, val_stream, device, spec.rate_hz)
        val_e = evaluate.ee_error_mm(pred, fks)
        val_rmse, val_mae = float(np.sqrt((val_e**2).mean())), float(val_e.mean())
        val_mse = float(np.mean(((pred.q_pred - pred.q_true) ** 2)[np.broadcast_to(pred.mask[:, None], pred.q_pred.shape)]))
        epoch_s = time.perf_counter() - epoch_start
        record = {
            "epoch": epoch + 1,
            "step": progress_state["step"],
            "train_loss": loss_sum / max(seen, 1),
            "train_phy": phy_sum / max(seen, 1) if model.uses_physics_loss else None,
            "val_ee_rmse_mm": val_rmse,
            "val_ee_mae_mm": val_mae,
            "val_angle_mse_rad2": val_mse,
            "lr": lr_at(max(progress_state["step"] - 1, 0), total_steps, config),
            "samples_per_s": seen / max(epoch_s, 1e-9),
            "epoch_s": epoch_s,
        }
        improved = val_rmse < progress_state["best_val"]
        if improved:
            progress_state |= {"best_val": val_rmse, "best_epoch": epoch + 1, "bad_epochs": 0}
        else:
            progress_state["bad_epochs"] += 1
        progress_state["history"].append(record)
        progress_state["epoch"], progress_state["batch"] = epoch + 1, 0
        progress_state["elapsed_s"] = time.perf_counter() - started
        stop = progress_state["bad_epochs"] >= config.patience
        over_budget = bool(config.max_minutes) and progress_state["elapsed_s"] > 60 * config.max_minutes
        if stop or over_budget:
            progress_state["stopped"] = "early stopping on validation" if stop else f"time budget of {config.max_minutes:g} min"
        over_budget = _agree(over_budget, world)
        if lead:
            if improved:  # best before last: a kill between the two redoes this epoch from the previous last.pt
                checkpoint.save(best_path, payload())
            checkpoint.save(last_path, payload())
            _write_jsonl(out / "metrics.jsonl", progress_state["history"])
        last_save = time.perf_counter()
        if writer is not None:
            for key, value in record.items():
                if isinstance(value, int | float) and key != "epoch":
                    writer.add_scalar(key, value, epoch + 1)
        say(
            f"epoch {epoch + 1}/{epochs}  loss {record['train_loss']:.4g}  val EE RMSE {val_rmse:.3f} mm (MAE {val_mae:.3f})"
            f"{'  *best*' if improved else ''}  {record['samples_per_s']:,.0f} samples/s  {epoch_s:.0f} s"
        )
        if stop or over_budget:
            say(f"stopping after epoch {epoch + 1}: {progress_state['stopped']}")
            break
    if writer is not None:
        writer.close()
    if steps_log is not None:
        steps_log.close()
    summary = {
        "run": str(out),
        "model": config.model,
        "parameters": count_parameters(model),
        "best_val_ee_rmse_mm": progress_state["best_val"],
        "best_epoch": progress_state["best_epoch"],
        "epochs": progress_state["epoch"],
        "minutes": progress_state["elapsed_s"] / 60,
    }
    if lead:
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    if world > 1:
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()
    return summary


def _distributed() -> tuple[int, int]:
    """(rank, world size) under torchrun; starts the process group (gloo on CPU, NCCL on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return 0, 1
    if not torch.distributed.is_initialized():
        exit_with_parent()  # a SIGKILLed torchrun does not take its ranks along: they would train on and write checkpoints
        torch.distributed.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return torch.distributed.get_rank(), world


def _agree(flag: bool, world: int) -> bool:
    """Rank 0's decision on every rank (time budgets differ by a few ms between processes)."""
    if world <= 1:
        return bool(flag)
    value = torch.tensor([1.0 if flag else 0.0])
    torch.distributed.broadcast(value, 0)
    return bool(value.item())


def _config_json(config: TrainConfig) -> dict:
    return asdict(config)


def _config_from(saved: dict) -> TrainConfig:
    saved = dict(saved)
    spec = WindowSpec(**saved.pop("spec"))
    return TrainConfig(spec=spec, **saved)


def _write_jsonl(path: Path, history: list[dict]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in history))
    os.replace(tmp, path)


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(out / "tensorboard"))
