"""What the learning suites share: cached datasets and training runs, evaluation with per-episode
detail, the bootstrap over test episodes, the significance rule and plotting.

Caching. Datasets and run folders live in a *work* folder (``$HYBRIDMECH_BENCH_WORK``, else
``runs/bench-work``), never in the results folder. A dataset is named by a hash of everything that
makes it (dof, scenario); a trained run is a *cell* (``cells``), named by a hash of its resolved
training configuration, its data and the source code of ``hybridmech/learn`` that its model
depends on (``learn_code_hash``) — so ``bench all`` trains each cell once, the ``disturbance`` and
``physics`` suites reuse the ``ablation``'s, and any change of code or settings trains afresh.
"""

from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

# the paper's published numbers (the paper's §V, Figs. 3, 7 and 10); nothing else here is a
# hard-coded result: every number of ours is measured in the run
PAPER_FIG3 = {  # end-effector RMSE / MAE in mm on the paper's standard test set
    "lstm": (3.87, 2.95),
    "mamba": (2.58, 1.92),
    "transformer": (2.74, 2.08),
    "st": (2.18, 1.61),
    "st-dgcn": (1.78, 1.32),
    "full": (1.42, 1.06),
}
PAPER_FIG7_LATENCY_MS = {"transformer": 28.0, "st": 24.9, "st-dgcn": 22.5, "full": 18.7}  # at 100 input frames
PAPER_FIG10 = {"transformer": (12e6, 10.3), "st": (15e6, 11.8), "st-dgcn": (19e6, 15.4), "full": (20e6, 18.7)}  # (parameters, ms)

TRAINED = ("linear", "lstm", "mamba", "transformer", "st", "st-dgcn", "full")
TRIVIAL = ("zero-velocity", "constant-velocity", "reference")  # parameter-free: one cell per horizon and track


def work_dir() -> Path:
    path = Path(os.environ.get("HYBRIDMECH_BENCH_WORK", "runs/bench-work"))
    path.mkdir(parents=True, exist_ok=True)
    return path


def digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:12]


def learn_code_hash(model: str) -> str:
    """Hash of the learning code ``model``'s cells depend on: a cached cell is reused only by the
    code that made it. That is every file of ``hybridmech/learn`` but the modules of ``models/``
    that ``model``'s own module does not import (directly or through another), so editing one
    model family retrains that family's cells and no others."""
    from hybridmech.learn.models import MODELS

    return code_hash(Path(__file__).resolve().parents[1] / "learn", MODELS[model].__module__.rsplit(".", 1)[-1])


def code_hash(root: Path, module: str) -> str:
    """``learn_code_hash`` of the model defined in ``root/models/{module}.py``: of the code's
    meaning (its syntax tree without docstrings), so that comments, docstrings and formatting
    leave every cell where it is."""
    needed = _model_modules(root / "models", module)
    h = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        relative = path.relative_to(root)
        if relative.parts[0] == "models" and len(relative.parts) == 2 and relative.stem not in needed | {"__init__"}:
            continue
        h.update(relative.as_posix().encode())
        h.update(_meaning(path).encode())
    return h.hexdigest()[:12]


def _meaning(path: Path) -> str:
    """The syntax tree of a Python file without docstrings, line numbers or comments."""
    import ast

    tree = ast.parse(path.read_text(encoding="utf-8"))
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and body:
            first = body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                node.body = body[1:] or [ast.Pass()]
    return ast.dump(tree, include_attributes=False)


def _model_modules(folder: Path, name: str) -> set[str]:
    """``name`` and the modules of ``folder`` (a package of ``hybridmech.learn``) it imports, transitively."""
    import ast

    package = "hybridmech.learn." + folder.name + "."
    seen, todo = set(), [name]
    while todo:
        stem = todo.pop()
        if stem in seen or not (folder / f"{stem}.py").exists():
            continue
        seen.add(stem)
        for node in ast.walk(ast.parse((folder / f"{stem}.py").read_text())):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith(package):
                todo.append(node.module.removeprefix(package).split(".")[0])
    return seen


# ---------------------------------------------------------------------------------------------
# datasets


def dataset(
    name: str,
    *,
    dof: int = 6,
    episodes: int,
    duration_s: float,
    seed: int,
    configurations: int = 1,
    variants=(),
    controller: str = "own",
    workers: int | None = None,
    repeated_configurations: bool = False,
) -> Path:
    """A generated dataset in the work folder, made once per distinct content; ``controller`` is
    the scenario's ``controller.model`` (whose model the feed-forward and gains use).
    ``repeated_configurations`` lets variants repeat a configuration (``gen`` refuses that; the
    disturbance suite's nominal twin means it)."""
    import dataclasses

    from hybridmech.core.errors import UserError
    from hybridmech.data import open_dataset
    from hybridmech.gen import generate
    from hybridmech.sim.scenario import Structure, load

    variants = tuple(tuple(v) for v in variants) if configurations > 1 else "auto"
    base = load()
    scenario = base.replace(
        episodes=episodes,
        duration_s=duration_s,
        seed=seed,
        structure=Structure(configurations=configurations, variants=variants),
        controller=dataclasses.replace(base.controller, model=controller),
    )
    from hybridmech import __version__
    from hybridmech.data.schema import FORMAT_MINOR, FORMAT_VERSION

    key = digest({"dof": dof, "scenario": scenario.to_json(), "version": __version__, "format": [FORMAT_VERSION, FORMAT_MINOR]})
    path = work_dir() / "data" / f"{name}-{key}.h5"
    if path.exists():
        try:
            with open_dataset(path):
                return path
        except UserError:
            path.unlink()
    path.parent.mkdir(parents=True, exist_ok=True)
    generate(
        dof=dof,
        model=None,
        scenario=scenario,
        out=path,
        workers=workers or os.cpu_count(),
        command=f"hybridmech bench (dataset {name})",
        repeated_configurations=repeated_configurations,
    )
    return path


def config_ids(path: Path) -> list[str]:
    from hybridmech.data import open_dataset

    with open_dataset(path) as ds:
        return [ds.config_attrs(k)["config_id"] for k in range(ds.configs)]


# ---------------------------------------------------------------------------------------------
# a process pool


def pool_map(fn, tasks: list, workers: int) -> list:
    """``fn`` over ``tasks`` in ``workers`` spawned processes (in order); in-process when workers ≤ 1."""
    if workers <= 1 or len(tasks) <= 1:
        return [fn(t) for t in tasks]
    with ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn")) as pool:
        return list(pool.map(fn, tasks))


# ---------------------------------------------------------------------------------------------
# evaluation with per-episode detail


@dataclass
class Detail:
    metrics: dict  # compute_metrics of hybridmech.learn.evaluate (definitions in its DEFINITIONS)
    e: np.ndarray  # (N, H) per-frame Euclidean end-effector error, mm
    joint_e: np.ndarray  # (N, H, J) per-joint anchor-position error, mm
    episode: np.ndarray  # (N,) episode row in its file
    config: np.ndarray  # (N,) structural configuration
    t: np.ndarray  # (N,) last input frame (decimated)
    ee_pred: np.ndarray  # (N, H, 3) m
    ee_true: np.ndarray  # (N, H, 3) m
    q_pred: np.ndarray  # (N, H, J)
    q_true: np.ndarray
    q_anchor: np.ndarray  # (N, J) exact q(t) (measured q(t) without physics fields)
    mask: np.ndarray  # (N, J)
    joint_names: list[str]
    rate_hz: float


def evaluate_detail(run: Path, data: list[Path], split: str, *, physics: bool = False, window_stride: int = 1) -> Detail:
    """``hybridmech.learn.evaluate.evaluate_run`` without writing files, keeping per-window errors
    (for the bootstrap over episodes) and optionally every ``window_stride``-th window only."""
    import torch

    from hybridmech.learn import checkpoint, evaluate
    from hybridmech.learn.batches import Windows

    ckpt = checkpoint.load(run)
    spec = checkpoint.spec(ckpt)
    files = evaluate.eval_files(ckpt, [str(p) for p in data], spec)
    model = checkpoint.rebuild_model(ckpt)
    fields = ("kinematics", "physics") if physics else ("kinematics",)
    stream = Windows(files, spec, split, batch_size=512, shuffle=False, storage="lazy", fields=fields, window_stride=window_stride)
    pred = evaluate.run_model(model, stream, torch.device("cpu"), spec.rate_hz, with_physics=physics)
    fks = evaluate.config_kinematics(files)
    names = list(max(files.sources, key=lambda s: s.joints).joint_names)
    names += [f"pad{j}" for j in range(len(names), files.joints)]
    metrics, detail = evaluate.compute_metrics(pred, fks, names)
    rows = pred.meta[:, 2]  # each window's episode row
    anchor = pred.q_anchor if pred.q_anchor is not None else pred.q_last
    return Detail(
        metrics,
        detail["ee_error"],
        detail["joint_error"],
        rows,
        pred.meta[:, 1],
        pred.meta[:, 3],
        detail["ee_pred"],
        pred.ee_true,
        pred.q_pred,
        pred.q_true,
        anchor,
        pred.mask,
        names,
        spec.rate_hz,
    )


# ---------------------------------------------------------------------------------------------
# statistics


def episode_sums(e: np.ndarray, episode: np.ndarray, episodes: np.ndarray | None = None) -> np.ndarray:
    """Per episode (rows of ``episodes``, default the sorted unique ids): (Σe², Σe, count) over
    its windows and steps; (E, 3)."""
    ids = np.unique(episode) if episodes is None else episodes
    index = np.searchsorted(ids, episode)
    flat = e.reshape(len(e), -1)
    out = np.zeros((len(ids), 3))
    np.add.at(out[:, 0], index, (flat**2).sum(1))
    np.add.at(out[:, 1], index, flat.sum(1))
    np.add.at(out[:, 2], index, flat.shape[1])
    return out


def rmse_mae(sums: np.ndarray) -> tuple[float, float]:
    total = sums.sum(0)
    return float(np.sqrt(total[0] / total[2])), float(total[1] / total[2])


def resamples(n_episodes: int, n_boot: int, seed: int = 0) -> np.ndarray:
    """(n_boot, n_episodes) episode indices drawn with replacement (one draw shared by every model:
    a paired bootstrap)."""
    return np.random.default_rng(seed).integers(0, n_episodes, size=(n_boot, n_episodes))


def boot_stats(sums_per_seed: list[np.ndarray], draws: np.ndarray) -> dict:
    """Seed-mean RMSE and MAE, with their 95 % percentile bootstrap CI over test episodes.

    ``sums_per_seed``: one (E, 3) episode-sum array per seed, episodes in the same order. Each
    bootstrap draw resamples the episodes and recomputes every seed's RMSE/MAE; the statistic is
    their mean over seeds."""
    S = np.stack(sums_per_seed)  # (seeds, E, 3)
    per_seed = np.array([rmse_mae(s) for s in S])  # (seeds, 2)
    boot = S[:, draws].sum(2)  # (seeds, B, 3)
    rmse_b = np.sqrt(boot[..., 0] / boot[..., 2]).mean(0)
    mae_b = (boot[..., 1] / boot[..., 2]).mean(0)
    return {
        "rmse": float(per_seed[:, 0].mean()),
        "rmse_std": float(per_seed[:, 0].std(ddof=1)) if len(S) > 1 else 0.0,
        "rmse_ci": [float(np.percentile(rmse_b, 2.5)), float(np.percentile(rmse_b, 97.5))],
        "mae": float(per_seed[:, 1].mean()),
        "mae_std": float(per_seed[:, 1].std(ddof=1)) if len(S) > 1 else 0.0,
        "mae_ci": [float(np.percentile(mae_b, 2.5)), float(np.percentile(mae_b, 97.5))],
        "per_seed_rmse": per_seed[:, 0].tolist(),
        "per_seed_mae": per_seed[:, 1].tolist(),
        "_boot_rmse": rmse_b,
        "_boot_mae": mae_b,
    }


def bootstrap_ci(
    values: np.ndarray, weights: np.ndarray | None = None, n_boot: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, float]:
    """Percentile CI of a (weighted) mean over independent units (episodes)."""
    values = np.asarray(values, float)
    weights = np.ones_like(values) if weights is None else np.asarray(weights, float)
    draws = resamples(len(values), n_boot, seed)
    means = (values[draws] * weights[draws]).sum(1) / weights[draws].sum(1)
    alpha = (1 - level) / 2
    return float(np.quantile(means, alpha)), float(np.quantile(means, 1 - alpha))


def paired_difference(sums_a: list[np.ndarray], sums_b: list[np.ndarray], n_boot: int = 2000, seed: int = 0) -> dict:
    """RMSE of a − RMSE of b (mm), paired over seeds × test episodes, with a 95 % bootstrap CI.

    ``sums_a``/``sums_b``: one (E, 3) episode-sum array per seed (``episode_sums``), seed i of a
    paired with seed i of b and episodes in the same order; a parameter-free model's single array
    pairs with every seed. Each draw resamples the seeds and the episodes, the same for a and b,
    and takes the mean over the drawn seeds of the per-seed difference, so what a and b share
    (the hard episodes, the seed's data order) cancels. ``resolved``: the CI excludes 0; ``p``:
    the two-sided bootstrap p-value of "no difference" (at least one draw in ``n_boot``)."""
    A, B = np.stack(sums_a), np.stack(sums_b)  # (seeds or 1, E, 3)
    seeds = max(len(A), len(B))
    A, B = np.broadcast_to(A, (seeds, *A.shape[1:])), np.broadcast_to(B, (seeds, *B.shape[1:]))
    rng = np.random.default_rng(seed)
    seed_draws = rng.integers(0, seeds, size=(n_boot, seeds))
    episode_draws = rng.integers(0, A.shape[1], size=(n_boot, A.shape[1]))

    def rmse(S):  # (B, seeds, E, 3) -> (B, seeds)
        total = S.sum(2)
        return np.sqrt(total[..., 0] / total[..., 2])

    def picked(S):  # (seeds, E, 3) -> (B, seeds, E, 3): the drawn seeds, each over the drawn episodes
        index = np.broadcast_to(episode_draws[:, None, :, None], (n_boot, seeds, S.shape[1], 3))
        return np.take_along_axis(S[seed_draws], index, axis=2)

    boot = (rmse(picked(A)) - rmse(picked(B))).mean(1)
    point = float(np.mean([rmse_mae(a)[0] - rmse_mae(b)[0] for a, b in zip(A, B, strict=True)]))
    ci = [float(np.percentile(boot, 2.5)), float(np.percentile(boot, 97.5))]
    p = min(1.0, 2 * max(min(np.mean(boot <= 0), np.mean(boot >= 0)), 1 / n_boot))
    return {"diff_mm": point, "ci": ci, "resolved": bool(ci[0] > 0 or ci[1] < 0), "p": float(p)}


def holm(p_values: list[float]) -> list[float]:
    """Holm's step-down adjustment of a family of p-values (in their order): each test resolved at
    level α when its adjusted p ≤ α controls the chance of any false claim in the family at α."""
    order = np.argsort(p_values, kind="stable")
    adjusted, running = [0.0] * len(p_values), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p_values) - rank) * p_values[i]))  # monotone in rank
        adjusted[i] = running
    return adjusted


def significant_best(estimates: dict[str, float], cis: dict[str, tuple[float, float]]) -> str | None:
    """The best (lowest) entry, if its 95 % CI excludes the runner-up's estimate; else None.

    This is the table's significance rule: a mark only where the best model's CI lies wholly below
    the runner-up's value."""
    if len(estimates) < 2:
        return None
    order = sorted(estimates, key=estimates.get)
    best, runner_up = order[0], order[1]
    return best if cis[best][1] < estimates[runner_up] else None


def fmt_ci(ci) -> str:
    return f"[{ci[0]:.3f}, {ci[1]:.3f}]"


def clean(obj):
    """JSON-ready copy: drop keys starting with '_' (bootstrap arrays), numpy to lists."""
    if isinstance(obj, dict):
        return {k: clean(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, list | tuple):
        return [clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.floating | np.integer):
        return obj.item()
    return obj


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
