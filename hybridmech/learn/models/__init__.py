"""The model registry: a plain dict from name to builder, one input/output contract for all.

Every model maps a ``batches.Batch`` to the change of every joint angle over the
horizon, ``Δq`` (B, H, J) in radians, added to the last measured angle. Every learned model
predicts the same thing: a correction to constant-velocity extrapolation in units of
``dq_scale`` (the training RMS of what extrapolation misses at step H), so the comparison is
about the models, not about their output parameterization, and every model starts at the
strongest trivial baseline (benchmark pitfall 11). Models with ``uses_physics_loss`` are trained with L = λ1·MSE + λ2·L_phy.
Only the models with ``needs_q_hist`` (the graph's kinematics, the loop closure) read the batch's
``q_hist``; training gathers it for them alone.
"""

from __future__ import annotations

import dataclasses
import functools
import inspect

from hybridmech.core.errors import UserError
from hybridmech.learn.models.baselines import ConstantVelocity, Linear, ZeroVelocity
from hybridmech.learn.models.sequence import LSTMForecaster, MambaForecaster
from hybridmech.learn.models.spatiotemporal import SpatioTemporal, SpatioTemporalGraph, SpatioTemporalPhysics, TemporalTransformer

MODELS = {
    "zero-velocity": ZeroVelocity,
    "constant-velocity": ConstantVelocity,
    "linear": Linear,
    "lstm": LSTMForecaster,
    "mamba": MambaForecaster,
    "transformer": TemporalTransformer,
    "st": SpatioTemporal,
    "st-dgcn": SpatioTemporalGraph,
    "full": SpatioTemporalPhysics,
}

# what the data decides (``train.model_arguments``), offered to every model: each constructor
# takes the ones it needs; a recipe sets only the others
DATA_ARGUMENTS = ("joints", "t_in", "horizon", "rate_hz", "commanded", "mjcf")


def check_name(name: str) -> str:
    if name not in MODELS:
        raise UserError(f"unknown model {name!r}; choose one of: {', '.join(MODELS)}")
    return name


def _parameters(name: str) -> dict[str, inspect.Parameter]:
    return dict(inspect.signature(MODELS[check_name(name)], eval_str=True).parameters)


def recipe_arguments(name: str) -> list[str]:
    """The arguments of model ``name`` that a recipe's [models.NAME] table may set."""
    return [p for p in _parameters(name) if p not in DATA_ARGUMENTS]


@functools.cache
def arguments_table(name: str) -> type:
    """A dataclass of the recipe arguments of ``name`` (types and defaults from its constructor),
    for the strict TOML loader."""
    params = _parameters(name)
    return dataclasses.make_dataclass(
        "ModelArguments",
        [(p, params[p].annotation, dataclasses.field(default=params[p].default)) for p in recipe_arguments(name)],
        kw_only=True,
        frozen=True,
    )


# the range of every integer argument a recipe may set (the widths and depths of the models)
ARGUMENT_RANGES = {
    "d": (1, 4096),
    "layers": (1, 64),
    "heads": (1, 256),
    "ffn": (1, 64),
    "patch": (1, 10_000),
    "graph_layers": (1, 64),
    "state": (1, 1024),
    "expand": (1, 64),
}


def check_arguments(name: str, args: dict, where: str | None = None) -> None:
    """A one-line UserError for a model argument out of range, before the model is built: an
    integer outside ``ARGUMENT_RANGES``, a dropout outside [0, 1), or attention heads that do not
    divide the width ``d`` (each head takes d / heads of it)."""
    head = f"{where}: " if where else f"model {name}: "
    params = _parameters(name)
    values = {p: args.get(p, params[p].default) for p in recipe_arguments(name)}
    for key, (low, high) in ARGUMENT_RANGES.items():
        if key in args:
            value = args[key]
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise UserError(f"{head}{key} must be an integer from {low} to {high}, not {value!r}")
    if "dropout" in args:
        value = args["dropout"]
        if isinstance(value, bool) or not isinstance(value, int | float) or not 0 <= value < 1:
            raise UserError(f"{head}dropout must be a number ≥ 0 and < 1, not {value!r}")
    if "heads" in values and "d" in values and isinstance(values["d"], int) and isinstance(values["heads"], int) and values["d"] % values["heads"]:
        raise UserError(
            f"{head}heads = {values['heads']} does not divide the width d = {values['d']} (each attention head takes d / heads of it); choose heads among the divisors of d"
        )


def build_model(name: str, **args):
    """The model ``name`` built from its arguments (the ones a checkpoint stores): data-derived
    arguments it does not take are left out; any other argument it does not take is refused."""
    params = _parameters(name)
    unknown = sorted(set(args) - set(params) - set(DATA_ARGUMENTS))
    if unknown:
        raise UserError(f"model {name}: unknown argument {unknown[0]!r}; valid ones are {', '.join(recipe_arguments(name)) or 'none'}")
    missing = [p for p, v in params.items() if v.default is inspect.Parameter.empty and p not in args]
    if missing:
        raise UserError(f"model {name}: argument {missing[0]!r} is missing")
    check_arguments(name, {k: v for k, v in args.items() if k in recipe_arguments(name)})
    return MODELS[name](**{k: v for k, v in args.items() if k in params})


def count_parameters(model) -> int:
    return sum(p.numel() for p in model.parameters())
