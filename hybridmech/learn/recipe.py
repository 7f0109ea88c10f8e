"""A training run's configuration: ``TrainConfig`` and the recipes of ``training/`` that fill it.

A recipe is TOML: a [window] table (``WindowSpec`` fields), a [train] table (``TrainConfig``
fields) and one [models.NAME] table per model, holding that model's constructor arguments and
optionally its own [models.NAME.train] and [models.NAME.window] overrides. Every table is read
strictly (``hybridmech.core.config``): an unknown key or a value of the wrong type is refused in
one line that names it and lists the valid keys, so a misspelt ``layerz = 1`` never trains a
different model without a word.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import torch

from hybridmech.core.config import from_table, read_toml
from hybridmech.core.errors import UserError
from hybridmech.core.resources import named_file
from hybridmech.learn.models import MODELS, arguments_table, check_name, recipe_arguments
from hybridmech.learn.windows import WindowSpec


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


RECIPE_KEYS = ("description", "window", "train", "models")
NOT_IN_TRAIN = ("model", "model_args", "spec")  # TrainConfig fields a [train] table does not set


def load_recipe(name_or_path: str, model: str) -> TrainConfig:
    """A recipe of ``training/`` (or a TOML path) resolved for ``model``: [train] and [window]
    tables, then the model's [models.NAME] table (model arguments) and its [models.NAME.train]
    and [models.NAME.window]. Every table of the recipe is checked, not only ``model``'s."""
    path = named_file("training", name_or_path, ".toml")
    check_name(model)
    recipe = read_toml(path)
    unknown = sorted(set(recipe) - set(RECIPE_KEYS))
    if unknown:
        raise UserError(f"{path}: unknown key {unknown[0]!r}; known keys are {', '.join(RECIPE_KEYS)}")
    models = recipe.get("models", {})
    if not isinstance(models, dict):
        raise UserError(f"{path}: [models] must be a table of [models.NAME] tables")
    tables = {}
    for name, table in models.items():
        if name not in MODELS:
            raise UserError(f"{path}: [models.{name}] names no model; choose one of: {', '.join(MODELS)}")
        tables[name] = _model_tables(path, name, table)
    args, train, window = tables.get(model, ({}, {}, {}))
    spec = _strict(WindowSpec, [(recipe.get("window", {}), f"{path} [window]"), (window, f"{path} [models.{model}.window]")])
    config = _strict(TrainConfig, [(recipe.get("train", {}), f"{path} [train]"), (train, f"{path} [models.{model}.train]")])
    return dataclasses.replace(config, model=model, model_args=args, spec=spec)


def _model_tables(path, name: str, table) -> tuple[dict, dict, dict]:
    """(model arguments, [train] overrides, [window] overrides) of one [models.NAME] table, checked."""
    head = f"{path} [models.{name}"
    where = f"{head}]"
    if not isinstance(table, dict):
        raise UserError(f"{where}: must be a table")
    args = dict(table)
    train, window = args.pop("train", {}), args.pop("window", {})
    if args and not recipe_arguments(name):
        raise UserError(f"{where}: unknown key {sorted(args)[0]!r}; model {name} takes no arguments")
    checked = from_table(arguments_table(name), args, where)
    from_table(TrainConfig, _train_keys(train, f"{head}.train]"), f"{head}.train]")
    from_table(WindowSpec, window, f"{head}.window]")
    return {key: getattr(checked, key) for key in args}, train, window


def _train_keys(table, where: str):
    """``table`` itself, once it is known not to set a field that no [train] table sets."""
    reserved = sorted(set(table) & set(NOT_IN_TRAIN)) if isinstance(table, dict) else []
    if reserved:
        known = [f.name for f in dataclasses.fields(TrainConfig) if f.name not in NOT_IN_TRAIN]
        raise UserError(f"{where}: unknown key {reserved[0]!r}; known keys are {', '.join(known)}")
    return table


def _strict(cls: type, tables: list[tuple[dict, str]]):
    """``cls`` from tables merged in order (later keys win), each checked on its own first."""
    merged: dict = {}
    for table, where in tables:
        from_table(cls, _train_keys(table, where) if cls is TrainConfig else table, where)
        merged |= table
    return from_table(cls, merged, tables[-1][1])


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("`device` cuda: CUDA is not available on this machine (torch sees no GPU); set `device` to cpu or auto")
    if name not in ("cpu", "cuda"):
        raise UserError(f"unknown `device` {name!r}; choose one of: auto, cpu, cuda")
    return torch.device(name)


def model_arguments(config: TrainConfig, layout) -> dict:
    """Every argument a model may take: what the data decides (``models.DATA_ARGUMENTS``; each
    constructor takes the ones it needs) and the recipe's [models.NAME] table."""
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
