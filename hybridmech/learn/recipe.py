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
import math
import typing
from dataclasses import dataclass, field

import torch

from hybridmech.core.config import from_table, read_toml
from hybridmech.core.errors import UserError
from hybridmech.core.resources import named_file
from hybridmech.learn import model_config as registry
from hybridmech.learn.model_config import ModelConfig, check_name
from hybridmech.learn.windows import WindowSpec


@dataclass
class TrainConfig:
    model: str = "full"
    model_args: dict = field(default_factory=dict)  # the model's recipe fields (``model_config``; recipe [models.NAME] over the defaults)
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
    physics_rows: int = 0  # score the physics loss on the batch's first N rows only (a random subset: batches are shuffled); 0 = all
    lambda_loop: float = 1.0  # weight of the loop-closure term of the physics loss (physics_loss.py), in the MSE's units
    device: str = "auto"  # auto | cpu | cuda
    precision: str = "fp32"  # fp32 | bf16 (bf16 autocast on CUDA only)
    compile: bool = False  # torch.compile the model's forward
    logger: str = "auto"  # auto (TensorBoard where installed) | tensorboard | none
    threads: int = 0  # torch intra-op threads; 0 = every core this process may run on
    workers: int = 0  # DataLoader worker processes (lazy data path only)
    in_memory: str = "auto"  # auto | always | never: hold the decimated splits as tensors (cache.py); auto when they fit
    group_episodes: int = 8  # shuffle buffer of the lazy path, in episodes (bounds memory)
    window_stride: int = 1  # train on every n-th window (val/test always use every window)
    checkpoint_every_s: float = 60.0  # mid-epoch last.pt
    max_minutes: float = 0.0  # time budget: the run stops (validated and saved) once it is spent (0 = none)
    spec: WindowSpec = field(default_factory=WindowSpec)

    def __post_init__(self):
        """Every number in range and every choice known, before any work starts (types are the
        TOML loader's job)."""
        at_least = {
            "epochs": 1,
            "batch_size": 1,
            "window_stride": 1,
            "group_episodes": 1,
            "patience": 1,
            "warmup_steps": 0,
            "physics_rows": 0,
            "threads": 0,
            "workers": 0,
            "seed": 0,  # any seed gen takes (train._seed_for)
        }
        at_most = {"threads": MAX_THREADS, "workers": MAX_WORKERS, "batch_size": 1 << 24, "group_episodes": 1 << 20, "window_stride": 10**7}
        for name, low in at_least.items():
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise UserError(f"`{name}` must be an integer ≥ {low}, not {value!r}")
            if name in at_most and value > at_most[name]:
                raise UserError(f"`{name}` must be an integer from {low} to {at_most[name]}, not {value!r}")
        positive = ("lr",)
        non_negative = (
            "checkpoint_every_s",
            "weight_decay",
            "grad_clip",
            "lambda_mse",
            "lambda_phy",
            "lambda_loop",
            "max_minutes",
            "min_lr_fraction",
        )
        for name in positive + non_negative:
            value = getattr(self, name)
            if (
                not isinstance(value, int | float)
                or isinstance(value, bool)
                or not math.isfinite(value)
                or value < 0
                or (name in positive and value == 0)
            ):
                bound = "> 0" if name in positive else "≥ 0"
                raise UserError(f"`{name}` must be a finite number {bound}, not {value!r}")
        if self.min_lr_fraction > 1:
            raise UserError(f"`min_lr_fraction` is the share of lr the schedule decays to: a number from 0 to 1, not {self.min_lr_fraction!r}")
        for name, choices in {"precision": PRECISIONS, "in_memory": IN_MEMORY, "device": DEVICES}.items():
            if getattr(self, name) not in choices:
                raise UserError(f"unknown `{name}` {getattr(self, name)!r}; choose one of: {', '.join(choices)}")
        from hybridmech.learn.logging_choice import check

        check(self.logger)


MAX_THREADS = 1024  # torch intra-op threads: far above any machine's cores, far below what overflows
MAX_WORKERS = 256  # DataLoader worker processes
PRECISIONS = ("fp32", "bf16")
IN_MEMORY = ("auto", "always", "never")
DEVICES = ("auto", "cpu", "cuda")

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
        if name not in registry.NAMES:
            raise UserError(f"{path}: [models.{name}] names no model; choose one of: {', '.join(registry.NAMES)}")
        tables[name] = _model_tables(path, name, table)
    args, train, window = tables.get(model, ({}, {}, {}))
    spec = _strict(WindowSpec, [(recipe.get("window", {}), f"{path} [window]"), (window, f"{path} [models.{model}.window]")])
    config = _strict(TrainConfig, [(recipe.get("train", {}), f"{path} [train]"), (train, f"{path} [models.{model}.train]")])
    return dataclasses.replace(config, model=model, model_args=registry.recipe_defaults(model) | args, spec=spec)


def _model_tables(path, name: str, table) -> tuple[dict, dict, dict]:
    """(model arguments, [train] overrides, [window] overrides) of one [models.NAME] table, checked."""
    head = f"{path} [models.{name}"
    where = f"{head}]"
    if not isinstance(table, dict):
        raise UserError(f"{where}: must be a table")
    args = dict(table)
    train, window = args.pop("train", {}), args.pop("window", {})
    if args and not registry.recipe_fields(name):
        raise UserError(f"{where}: unknown key {sorted(args)[0]!r}; model {name} takes no arguments")
    checked = from_table(_fields_table(name), args, where)
    registry.check(name, {key: getattr(checked, key) for key in args}, where)
    from_table(TrainConfig, _train_keys(train, f"{head}.train]"), f"{head}.train]")
    from_table(WindowSpec, window, f"{head}.window]")
    return {key: getattr(checked, key) for key in args}, train, window


def _fields_table(name: str) -> type:
    """A dataclass of model ``name``'s recipe fields, for the strict TOML loader."""
    cls = registry.CONFIGS[name]
    types = typing.get_type_hints(cls)
    defaults = {f.name: f.default for f in dataclasses.fields(cls)}
    fields = [(key, types[key], dataclasses.field(default=defaults[key])) for key in registry.recipe_fields(name)]
    return dataclasses.make_dataclass("ModelFields", fields, kw_only=True)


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
    if name not in DEVICES:
        raise UserError(f"unknown `device` {name!r}; choose one of: {', '.join(DEVICES)}")
    return torch.device(name)


def model_config(config: TrainConfig, *, joints: int, mjcf: list[str]) -> ModelConfig:
    """The config of ``config.model``: the spec's window and track, the files' ``joints`` and
    nominal ``mjcf``, and the recipe's ``model_args``."""
    spec = config.spec
    return registry.of(
        config.model,
        config.model_args,
        joints=joints,
        t_in=spec.t_in,
        horizon=spec.horizon,
        rate_hz=spec.rate_hz,
        commanded=spec.track == "commanded",
        mjcf=mjcf,
    )


def override(config: TrainConfig, **flags) -> TrainConfig:
    """``config`` with ``flags`` set, wherever each lives: a window field in ``spec``, a model
    field in ``model_args``, any other in the config itself (the CLI's flags, a resume, a bench
    cell); every value is checked as a recipe's would be."""
    window = {f.name for f in dataclasses.fields(WindowSpec)}
    model = flags.get("model", config.model)
    spec = {k: flags.pop(k) for k in list(flags) if k in window}
    args = {k: flags.pop(k) for k in list(flags) if k in registry.recipe_fields(check_name(model))}
    if args:
        registry.check(model, args)
    return dataclasses.replace(config, spec=dataclasses.replace(config.spec, **spec), model_args=config.model_args | args, **flags)
