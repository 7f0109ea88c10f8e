"""Each model's configuration, one dataclass passed whole to its constructor, and the registry's
names: torch-free, so the CLI, export and bench read them without importing torch.

A config has two kinds of fields. What the data decides (``ModelConfig``'s own: joints, window,
rate, track, the mechanisms' MJCF) comes from the run's ``WindowSpec`` and files (``of``), never
from a recipe. The rest (widths, depths, …) is what a recipe's [models.NAME] table sets; a
checkpoint stores those once, in its training config's ``model_args``, and the data fields once,
in its spec and files.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from hybridmech.core.errors import UserError


@dataclass(frozen=True, kw_only=True)
class ModelConfig:
    """What every model may read: the data's fields and the loop closure; the baselines read nothing else."""

    joints: int = 1  # the padded joint axis J
    t_in: int = 40
    horizon: int = 10
    rate_hz: float = 100.0
    commanded: bool = False  # the commanded track: the future reference angles are an input
    mjcf: tuple[str, ...] = ()  # each training file's nominal configuration (graph, loop closure)
    loop_closure: bool = False  # close the predicted passive joints onto the loops (``models.closure``), for any model


@dataclass(frozen=True, kw_only=True)
class ReferenceConfig(ModelConfig):
    loop_closure: bool = True  # the reference moves the actuated joints; the loops place the passive ones


@dataclass(frozen=True, kw_only=True)
class LSTMConfig(ModelConfig):
    d: int = 64
    layers: int = 2
    dropout: float = 0.0


@dataclass(frozen=True, kw_only=True)
class MambaConfig(ModelConfig):
    d: int = 64
    layers: int = 2
    state: int = 16  # the selective scan's state size per channel
    expand: int = 2  # inner width over d


@dataclass(frozen=True, kw_only=True)
class TransformerConfig(ModelConfig):
    d: int = 32
    layers: int = 2
    heads: int = 2
    ffn: int = 2  # feed-forward width over d
    patch: int = 10  # frames per token
    dropout: float = 0.0


@dataclass(frozen=True, kw_only=True)
class GraphConfig(TransformerConfig):
    graph_layers: int = 2


@dataclass(frozen=True, kw_only=True)
class PhysicsConfig(GraphConfig):
    loop_closure: bool = True  # close the predictions onto the loops; false: the paper's loss-only form


CONFIGS: dict[str, type[ModelConfig]] = {
    "zero-velocity": ModelConfig,
    "constant-velocity": ModelConfig,
    "reference": ReferenceConfig,
    "linear": ModelConfig,
    "lstm": LSTMConfig,
    "mamba": MambaConfig,
    "transformer": TransformerConfig,
    "st": TransformerConfig,
    "st-dgcn": GraphConfig,
    "full": PhysicsConfig,
}
NAMES = tuple(CONFIGS)  # the registry's names, in the ladder's order
COMMANDED_ONLY = ("reference",)  # the models that need the commanded track's reference
DATA_FIELDS = ("joints", "t_in", "horizon", "rate_hz", "commanded", "mjcf")  # what the data decides, never a recipe

# the range of every integer a recipe may set (the widths and depths of the models)
RANGES = {
    "d": (1, 4096),
    "layers": (1, 64),
    "heads": (1, 256),
    "ffn": (1, 64),
    "patch": (1, 10_000),
    "graph_layers": (1, 64),
    "state": (1, 1024),
    "expand": (1, 64),
}


def check_name(name: str) -> str:
    if name not in CONFIGS:
        raise UserError(f"unknown model {name!r}; choose one of: {', '.join(NAMES)}")
    return name


def recipe_fields(name: str) -> list[str]:
    """The fields of model ``name`` that a recipe's [models.NAME] table may set."""
    own = [f.name for f in dataclasses.fields(CONFIGS[check_name(name)]) if f.name not in DATA_FIELDS and f.name != "loop_closure"]
    return [*own, "loop_closure"]  # the model's own fields first, then what every model may set


def recipe_defaults(name: str) -> dict:
    """Model ``name``'s recipe fields at their defaults."""
    defaults = {f.name: f.default for f in dataclasses.fields(CONFIGS[check_name(name)])}
    return {key: defaults[key] for key in recipe_fields(name)}


def check(name: str, args: dict, where: str | None = None) -> None:
    """A one-line UserError for a recipe field that is unknown or out of range, before the model
    is built: an integer outside ``RANGES``, a dropout outside [0, 1), or attention heads that do
    not divide the width ``d`` (each head takes d / heads of it)."""
    head = f"{where}: " if where else f"model {name}: "
    known = recipe_fields(name)
    unknown = sorted(set(args) - set(known))
    if unknown:
        raise UserError(
            f"{head}unknown key {unknown[0]!r}; " + (f"valid ones are {', '.join(known)}" if known else f"model {name} takes no arguments")
        )
    for key, (low, high) in RANGES.items():
        value = args.get(key)
        if key in args and (isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high):
            raise UserError(f"{head}{key} must be an integer from {low} to {high}, not {value!r}")
    if "dropout" in args:
        value = args["dropout"]
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1:
            raise UserError(f"{head}dropout must be a number ≥ 0 and < 1, not {value!r}")
    values = recipe_defaults(name) | args
    if "heads" in values and isinstance(values["d"], int) and isinstance(values["heads"], int) and values["d"] % values["heads"]:
        raise UserError(
            f"{head}heads = {values['heads']} does not divide the width d = {values['d']} (each attention head takes d / heads of it); choose heads among the divisors of d"
        )


def of(name: str, args: dict, *, joints: int, t_in: int, horizon: int, rate_hz: float, commanded: bool, mjcf) -> ModelConfig:
    """Model ``name``'s config: the data's fields and the recipe's ``args``, checked."""
    check(name, args)
    data = {"joints": joints, "t_in": t_in, "horizon": horizon, "rate_hz": float(rate_hz), "commanded": commanded, "mjcf": tuple(mjcf)}
    return CONFIGS[name](**data, **args)
