"""Baselines every table needs: they show how hard the task really is, and a learned model that
does not beat them has learned nothing."""

from __future__ import annotations

import functools

import torch
from torch import nn

from hybridmech.core.errors import UserError
from hybridmech.learn.model_config import ModelConfig


class ZeroVelocity(nn.Module):
    """The future equals the last measured angle (the end effector stays at FK of the last q)."""

    uses_physics_loss = False
    needs_q_hist = False

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.horizon = config.horizon

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        q_last = batch["q_last"]  # (B, J)
        return q_last.new_zeros(q_last.shape[0], self.horizon, q_last.shape[1])


def inference_mode_when_no_grad(forward):
    """A model's ``forward`` that, called where nothing is differentiated (``torch.no_grad``:
    evaluation, prediction), runs under ``torch.inference_mode``: no version counters or autograd
    metadata on any intermediate, ~8 % of a batch-1 prediction of ``full`` on a CPU. Every learned
    model's forward has it. The output is handed back as an ordinary tensor (a clone), so a caller
    may still use it anywhere, autograd included."""

    @functools.wraps(forward)
    def wrapped(self, batch):
        if torch.is_grad_enabled() or torch.is_inference_mode_enabled():
            return forward(self, batch)
        with torch.inference_mode():
            out = forward(self, batch)
        return out.clone()

    return wrapped


def extrapolate(batch: dict[str, torch.Tensor], steps: torch.Tensor) -> torch.Tensor:
    """Constant-velocity Δq (B, H, J): the last measured velocity times the time ahead ``steps`` (H,)."""
    return batch["qd_last"].unsqueeze(1) * steps[None, :, None]


def baseline_motion(batch: dict[str, torch.Tensor], steps: torch.Tensor) -> torch.Tensor:
    """What every learned model corrects, Δq (B, H, J): constant-velocity extrapolation; on the
    commanded track, on the actuated joints, the reference's own motion over the horizon (the
    future reference plus the present tracking offset, ``Reference``)."""
    dq = extrapolate(batch, steps)
    if "ref" in batch:
        ref = batch["ref"]  # (B, H+1, J): the reference at t and the future frames
        dq = torch.where(batch["actuated"].unsqueeze(1), ref[:, 1:] - ref[:, :1], dq)
    return dq


def learned_output(batch: dict[str, torch.Tensor], correction: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
    """The output of every learned model: ``baseline_motion`` plus a learned correction (B, H, J)
    in units of ``dq_scale`` (the training RMS of what that baseline misses)."""
    return baseline_motion(batch, steps) + correction * batch["dq_scale"].unsqueeze(1)


def zero_(layer: nn.Linear) -> nn.Linear:
    """Zero the output layer, so a learned model starts exactly at constant-velocity extrapolation."""
    nn.init.zeros_(layer.weight)
    nn.init.zeros_(layer.bias)
    return layer


def horizon_steps(horizon: int, rate_hz: float) -> torch.Tensor:
    return torch.arange(1, horizon + 1, dtype=torch.float32) / rate_hz  # (H,) seconds ahead


class ConstantVelocity(nn.Module):
    """Every joint keeps its last measured velocity (the drive's velocity estimate)."""

    uses_physics_loss = False
    needs_q_hist = False

    def __init__(self, config: ModelConfig):
        super().__init__()
        self.register_buffer("steps", horizon_steps(config.horizon, config.rate_hz), persistent=False)

    def forward(self, batch):
        return extrapolate(batch, self.steps)  # (B, H, J)


class Reference(nn.Module):
    """The commanded track's baseline: the future reference plus the present tracking offset on the
    actuated joints, q̂(t+k) = q_ref(t+k) + q(t) − q_ref(t), and the passive joints closed onto the
    loops (its config's ``loop_closure``, on by default); no parameters."""

    uses_physics_loss = False
    needs_q_hist = True  # the loop closure reads the measured history

    def __init__(self, config: ModelConfig):
        super().__init__()
        if not config.commanded:
            raise UserError("model reference predicts from the future reference angles: train it on the commanded track (`track` commanded)")
        self.register_buffer("steps", horizon_steps(config.horizon, config.rate_hz), persistent=False)

    def forward(self, batch):
        return baseline_motion(batch, self.steps)  # (B, H, J)


class Linear(nn.Module):
    """One linear map per joint from its own history to its future (NLinear): the history of each
    input channel is taken relative to its last value, so the model sees shapes, not offsets."""

    uses_physics_loss = False
    needs_q_hist = False

    def __init__(self, config: ModelConfig):
        super().__init__()
        J, H = config.joints, config.horizon
        self.commanded = config.commanded
        features = 3 * config.t_in + (H if self.commanded else 0)
        self.weight = nn.Parameter(torch.zeros(J, features, H))  # (J, F, H): zero = the constant-velocity start
        self.bias = nn.Parameter(torch.zeros(J, H))
        self.register_buffer("steps", horizon_steps(H, config.rate_hz), persistent=False)

    @inference_mode_when_no_grad
    def forward(self, batch):
        x = batch["x"]  # (B, T, J, 3)
        x = x - x[:, -1:]  # last-value normalization
        feats = x.permute(0, 2, 1, 3).flatten(2)  # (B, J, 3T)
        if self.commanded:
            feats = torch.cat([feats, batch["cmd"].transpose(1, 2)], -1)  # (B, J, 3T + H)
        out = torch.einsum("bjf,jfh->bjh", feats, self.weight) + self.bias  # (B, J, H)
        return learned_output(batch, out.transpose(1, 2), self.steps)
