"""The model registry: a plain dict from name to builder, one input/output contract for all.

Every model maps a batch of ``windows.collate`` to the change of every joint angle over the
horizon, ``Δq`` (B, H, J) in radians, added to the last measured angle. Every learned model
predicts the same thing: a correction to constant-velocity extrapolation in units of
``dq_scale`` (the training RMS of what extrapolation misses at step H), so the comparison is
about the models, not about their output parameterization, and every model starts at the
strongest trivial baseline (benchmark pitfall 11). Models with ``uses_physics_loss`` are trained with L = λ1·MSE + λ2·L_phy.
"""

from __future__ import annotations

from hybridmech.core.errors import UserError
from hybridmech.learn.models.baselines import ConstantVelocity, Linear, ZeroVelocity
from hybridmech.learn.models.sequence import LSTMForecaster, MambaForecaster, TransformerForecaster
from hybridmech.learn.models.spatiotemporal import SpatioTemporal

MODELS = {
    "zero-velocity": ZeroVelocity,
    "constant-velocity": ConstantVelocity,
    "linear": Linear,
    "lstm": LSTMForecaster,
    "mamba": MambaForecaster,
    "transformer": TransformerForecaster,
    "st": lambda **args: SpatioTemporal(graph=False, physics=False, **args),
    "st-dgcn": lambda **args: SpatioTemporal(graph=True, physics=False, **args),
    "full": lambda **args: SpatioTemporal(graph=True, physics=True, **args),
}


def check_name(name: str) -> str:
    if name not in MODELS:
        raise UserError(f"unknown model {name!r}; choose one of: {', '.join(MODELS)}")
    return name


def build_model(name: str, **args):
    """The model ``name`` built from its arguments (the ones a checkpoint stores)."""
    check_name(name)
    try:
        return MODELS[name](**args)
    except TypeError as exc:
        raise UserError(f"model {name}: bad arguments ({exc}); check the recipe's [models.{name}] table") from None


def count_parameters(model) -> int:
    return sum(p.numel() for p in model.parameters())
