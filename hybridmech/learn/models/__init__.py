"""The model registry: a plain dict from name to builder, one input/output contract for all.

Every model maps a ``batches.Batch`` to the change of every joint angle over the
horizon, ``Δq`` (B, H, J) in radians, added to the last measured angle. Every learned model
predicts the same thing: a correction to constant-velocity extrapolation in units of
``dq_scale`` (the training RMS of what extrapolation misses at step H), so the comparison is
about the models, not about their output parameterization, and every model starts at the
strongest trivial baseline: a model that does not beat it has learned nothing. Models with ``uses_physics_loss`` are trained with L = λ1·MSE + λ2·L_phy.
Only the models with ``needs_q_hist`` (the graph's kinematics, the loop closure) read the batch's
``q_hist``; training gathers it for them alone.
"""

from __future__ import annotations

import dataclasses

import torch

from hybridmech.core.errors import UserError
from hybridmech.learn.model_config import CONFIGS, DATA_FIELDS, NAMES, ModelConfig, check, check_name, recipe_fields
from hybridmech.learn.models.baselines import ConstantVelocity, Linear, Reference, ZeroVelocity
from hybridmech.learn.models.sequence import LSTMForecaster, MambaForecaster
from hybridmech.learn.models.spatiotemporal import SpatioTemporal, SpatioTemporalGraph, SpatioTemporalPhysics, TemporalTransformer

MODELS = {
    "zero-velocity": ZeroVelocity,
    "constant-velocity": ConstantVelocity,
    "reference": Reference,
    "linear": Linear,
    "lstm": LSTMForecaster,
    "mamba": MambaForecaster,
    "transformer": TemporalTransformer,
    "st": SpatioTemporal,
    "st-dgcn": SpatioTemporalGraph,
    "full": SpatioTemporalPhysics,
}
assert tuple(MODELS) == NAMES, "the registry and model_config.NAMES name the same models in the same order"


def build_model(name: str, config: ModelConfig | None = None, /, **fields):
    """Model ``name`` from its config, or from the config's ``fields`` (data fields and recipe
    fields; a field the model does not have is refused in one line)."""
    check_name(name)
    if config is None:
        unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(CONFIGS[name])})
        if unknown:
            raise UserError(f"model {name}: unknown argument {unknown[0]!r}; valid ones are {', '.join(recipe_fields(name)) or 'none'}")
        check(name, {k: v for k, v in fields.items() if k not in DATA_FIELDS})
        config = CONFIGS[name](**fields)
    model = MODELS[name](config)
    if config.loop_closure and not getattr(model, "closes_loops", False):
        model = Closed(model, config)
    return model


class Closed(torch.nn.Module):
    """Any model with its predictions closed onto the loops (``loop_closure = true``)."""

    needs_q_hist = True  # the closure reads the measured history

    def __init__(self, model, config: ModelConfig):
        super().__init__()
        from hybridmech.learn.models.closure import LoopClosure

        self.model, self.closure = model, LoopClosure(list(config.mjcf), config.joints)
        self.uses_physics_loss = model.uses_physics_loss

    def forward(self, batch):
        return self.closure(self.model(batch), batch)


def count_parameters(model) -> int:
    return sum(p.numel() for p in model.parameters())
