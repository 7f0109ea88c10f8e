"""Cells of the learning suites: one trained model and its evaluations, kept in the work folder
under a key of everything that makes it, so a rerun of the same command continues where an
interrupted one stopped.

A *cell* is (model, horizon, track, seed, learning rate, training episodes) on one training file
with the suite's ``Budget``. Its run folder is named by a hash of the resolved ``TrainConfig``,
the data file and the source of ``hybridmech/learn``; a finished cell (``summary.json`` and
``best.pt``) is reused, an interrupted one is resumed from its ``last.pt`` (training is
deterministic on CPU: one thread, fixed seed, so a resumed run ends where an uninterrupted one
would, up to the mid-epoch checkpoint), and every evaluation is cached beside it as an ``.npz``
named by the test file and the scoring settings.

Training rule, the same for every learned model (``Budget``): the recipe's model sizes and
optimizer; an *epoch* is every ``window_stride``-th training window (alternating phase), after
which the validation EE RMSE is measured; the run stops when it has not improved for
``patience`` epochs, the checkpoint kept is the best on validation, ``max_epochs`` and
``max_minutes`` are caps set high enough not to bind (``stopped`` records which rule ended it).
The learning rate of each model is chosen from ``lrs`` on validation (seed 0, one horizon).
"""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridmech.bench.common import TRIVIAL, digest, learn_code_hash, pool_map, work_dir

COST = {"full": 6, "mamba": 5, "st-dgcn": 4, "lstm": 3, "st": 3, "transformer": 2, "linear": 0}  # slow ones first: the pool ends together
STOPPED = {"early stopping on validation": "patience", None: "max_steps"}  # TrainResult.stopped -> summary.json's


@dataclass(frozen=True)
class Budget:
    """The training rule every learned model gets (module docstring)."""

    recipe: str = "cpu-small"
    batch_size: int = 128
    window_stride: int = 4  # an epoch: every 4th training window
    patience: int = 5  # epochs without a better validation EE RMSE
    max_epochs: int = 200  # a cap that should not bind
    max_minutes: float = 30.0  # a safety cap per run
    warmup_steps: int = 50
    threads: int = 1
    physics_rows: int = 32  # of each batch, for the physics loss (an unbiased subset; ~3x faster steps of `full`)
    lrs: tuple[float, ...] = (5e-4, 1e-3, 2e-3)  # the sweep, chosen on validation per model
    sweep_horizon: int = 25


@dataclass(frozen=True)
class Cell:
    model: str
    horizon: int
    seed: int
    lr: float
    track: str = "forecast"
    train_episodes: int = 0  # the first N training episodes only (0: all)
    lambda_phy: float | None = None  # λ2 of the physics loss (None: the recipe's)

    @classmethod
    def parse(cls, name: str) -> Cell:
        """The cell a ``name`` names (the inverse of ``name``)."""
        match = re.fullmatch(
            r"(?P<model>.+)-h(?P<h>\d+)-(?P<track>forecast|commanded)-s(?P<seed>\d+)-lr(?P<lr>[0-9.e+-]+?)(?:-e(?P<e>\d+))?(?:-phy(?P<phy>[0-9.e+-]+))?",
            name,
        )
        if match is None:
            from hybridmech.core.errors import UserError

            raise UserError(
                f"{name!r} is no cell name; they read MODEL-hH-TRACK-sSEED-lrLR[-eEPISODES][-phyLAMBDA], e.g. full-h50-forecast-s0-lr0.001"
            )
        g = match.groupdict()
        phy = None if g["phy"] is None else float(g["phy"])
        return cls(g["model"], int(g["h"]), int(g["seed"]), float(g["lr"]), g["track"], int(g["e"] or 0), phy)

    @property
    def name(self) -> str:
        scarce = f"-e{self.train_episodes}" if self.train_episodes else ""
        phy = "" if self.lambda_phy is None else f"-phy{self.lambda_phy:g}"
        return f"{self.model}-h{self.horizon}-{self.track}-s{self.seed}-lr{self.lr:g}{scarce}{phy}"


def train_config(cell: Cell, budget: Budget):
    from hybridmech.learn.train import load_recipe, override

    return override(
        load_recipe(budget.recipe, cell.model),
        horizon=cell.horizon,
        track=cell.track,
        train_episodes=cell.train_episodes,
        seed=cell.seed,
        lr=cell.lr,
        epochs=budget.max_epochs,
        window_stride=1 if cell.train_episodes else budget.window_stride,  # a scarce cell's epoch: all it has
        batch_size=budget.batch_size,
        warmup_steps=budget.warmup_steps,
        patience=budget.patience,
        max_minutes=budget.max_minutes,
        threads=budget.threads,
        physics_rows=budget.physics_rows,
        device="cpu",
        workers=0,
        logger="none",
        checkpoint_every_s=60.0,
        **({} if cell.lambda_phy is None else {"lambda_phy": cell.lambda_phy}),
    )


def cell_dir(cell: Cell, budget: Budget, data: Path) -> Path:
    config = train_config(cell, budget)
    key = digest({"config": dataclasses.asdict(config), "data": data.name, "code": learn_code_hash(cell.model)})
    return work_dir() / "runs" / f"{cell.name}-{key}"


def train_cell(task: tuple[Cell, Budget, Path]) -> dict:
    """Train ``cell`` (or reuse it, or resume it): its summary, with ``run`` and ``cached``."""
    cell, budget, data = task
    import torch

    torch.set_num_threads(budget.threads)
    from hybridmech.learn.train import train

    run = cell_dir(cell, budget, data)
    summary_path = run / "summary.json"
    if summary_path.exists() and (run / "best.pt").exists():
        return {**json.loads(summary_path.read_text()), "run": str(run), "cached": True}  # where it is now: a work folder may move
    resume = (run / "last.pt").exists()
    if run.exists() and not resume:  # killed before its first checkpoint: nothing to keep
        shutil.rmtree(run)
    started = time.perf_counter()
    result = train(None if resume else train_config(cell, budget), [] if resume else [data], run, resume=resume)
    summary = {**result.summary(), "train_s": time.perf_counter() - started, "resumed": resume}
    summary_path.write_text(json.dumps(summary, indent=2))
    return {**summary, "cached": False}


def train_cells(cells: list[Cell], budget: Budget, data: Path, workers: int) -> dict[Cell, dict]:
    """Every cell trained (or reused); parameter-free models once per (horizon, track)."""
    tasks = sorted({(c, budget, data) for c in cells}, key=lambda t: (-COST.get(t[0].model, 0), t[0].name))
    return dict(zip([t[0] for t in tasks], pool_map(train_cell, tasks, workers), strict=True))


def chosen_lrs(models: list[str], budget: Budget, data: Path, workers: int) -> dict[str, dict]:
    """The learning rate of each learned model: the best validation EE RMSE over ``budget.lrs``
    (seed 0, ``budget.sweep_horizon``, forecast track); {model: {"lr", "val_ee_rmse_mm": {lr: mm}}}."""
    learned = [m for m in models if m not in TRIVIAL]
    sweep = [Cell(m, budget.sweep_horizon, 0, lr) for m in learned for lr in budget.lrs]
    done = train_cells(sweep, budget, data, workers) if len(budget.lrs) > 1 else {}
    out = {m: {"lr": budget.lrs[0], "val_ee_rmse_mm": {}} for m in models}
    for m in learned:
        vals = {lr: done[Cell(m, budget.sweep_horizon, 0, lr)]["best_val_ee_rmse_mm"] for lr in budget.lrs} if done else {}
        out[m] = {"lr": min(vals, key=vals.get) if vals else budget.lrs[0], "val_ee_rmse_mm": vals}
    return out


def cell(model: str, horizon: int, seed: int, lrs: dict, track: str = "forecast", train_episodes: int = 0) -> Cell:
    """The cell of (model, horizon, seed, …) with its chosen learning rate; a parameter-free model
    has one cell per horizon and track (seed 0)."""
    if model in TRIVIAL:
        return Cell(model, horizon, 0, lrs[model]["lr"], track)
    return Cell(model, horizon, seed, lrs[model]["lr"], track, train_episodes)


def train_all(models: list[str], seeds: list[int], budget: Budget, data: Path, workers: int, horizon: int = 10) -> dict[tuple[str, int], Path]:
    """Run folders of every (model, seed) at ``horizon`` on the forecast track, at the chosen
    learning rates: the ablation's cells, so the disturbance and physics suites reuse them."""
    lrs = chosen_lrs(models, budget, data, workers)
    wanted = {(m, s): cell(m, horizon, s, lrs) for m in models for s in seeds}
    done = train_cells(list(wanted.values()), budget, data, workers)
    return {key: Path(done[c]["run"]) for key, c in wanted.items()}


# ---------------------------------------------------------------------------------------------
# evaluation, cached beside the run


def evaluate_cell(task: tuple[str, str, int]) -> dict:
    """Per-episode error sums of a run on a test file (every window whose input starts at or after
    frame ``skip_frames``), by-step errors and the orientation metric; cached in the run folder."""
    run, test, skip_frames = Path(task[0]), Path(task[1]), task[2]
    cache = run / f"eval-{test.stem}-skip{skip_frames}.npz"
    if cache.exists():
        with np.load(cache, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    import torch

    torch.set_num_threads(1)
    from hybridmech.bench.common import episode_sums, evaluate_detail

    d = evaluate_detail(run, [test], "all")
    t_in = json.loads((run / "config.json").read_text())["spec"]["t_in"]
    keep = d.t - t_in + 1 >= skip_frames
    e, episode = d.e[keep], d.episode[keep]
    episodes = np.unique(d.episode)
    out = {
        "sums": episode_sums(e, episode, episodes),
        "episodes": episodes,
        "by_step_sq": (e**2).mean(0),
        "by_step_abs": e.mean(0),
        "windows": np.array(len(e)),
        "orient_deg": np.array(d.metrics.get("ee_orient_rmse_deg", np.nan)),
    }
    tmp = cache.with_suffix(".tmp.npz")
    np.savez(tmp, **out)
    tmp.replace(cache)
    return out


def evaluate_cells(runs: list[Path], test: Path, skip_frames: int, workers: int) -> dict[Path, dict]:
    unique = sorted(set(runs))
    return dict(zip(unique, pool_map(evaluate_cell, [(str(r), str(test), skip_frames) for r in unique], workers), strict=True))
