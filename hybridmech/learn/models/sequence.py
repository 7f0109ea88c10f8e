"""Temporal sequence models: one token per time step holding every joint's (angle, velocity,
torque). ``lstm`` and ``mamba`` are recurrent, ``transformer`` attends over time."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from hybridmech.learn.models.baselines import horizon_steps, learned_output, zero_


class TemporalHead(nn.Module):
    """(B, T, d) encoder states -> (B, H, J) normalized Δq. A linear map over time (T -> H) lets
    every future step read every past state (not just the last one), then a per-step projection
    that also sees the future commands on the commanded track."""

    def __init__(self, t_in: int, horizon: int, d: int, joints: int, commanded: bool, rate_hz: float):
        super().__init__()
        self.register_buffer("steps", horizon_steps(horizon, rate_hz), persistent=False)
        self.time = nn.Linear(t_in, horizon)
        self.out = nn.Sequential(nn.Linear(d + (joints if commanded else 0), d), nn.GELU(), zero_(nn.Linear(d, joints)))
        self.commanded = commanded

    def forward(self, h: torch.Tensor, batch) -> torch.Tensor:
        z = self.time(h.transpose(1, 2)).transpose(1, 2)  # (B, H, d)
        if self.commanded:
            z = torch.cat([z, batch["cmd"]], -1)
        return learned_output(batch, self.out(z), self.steps)


def _tokens(batch) -> torch.Tensor:
    x = batch["x"]  # (B, T, J, 3)
    return x.flatten(2)  # (B, T, 3J)


class LSTMForecaster(nn.Module):
    uses_physics_loss = False

    def __init__(
        self,
        *,
        joints: int,
        horizon: int,
        rate_hz: float,
        commanded: bool = False,
        d: int = 64,
        layers: int = 2,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.lstm = nn.LSTM(3 * joints, d, num_layers=layers, batch_first=True, dropout=dropout if layers > 1 else 0.0)
        self.commanded, self.horizon, self.joints = commanded, horizon, joints
        self.head = nn.Sequential(nn.Linear(d + (horizon * joints if commanded else 0), 2 * d), nn.GELU(), zero_(nn.Linear(2 * d, horizon * joints)))
        self.register_buffer("steps", horizon_steps(horizon, rate_hz), persistent=False)

    def forward(self, batch):
        h, _ = self.lstm(_tokens(batch))  # (B, T, d)
        z = h[:, -1]  # the last state summarizes the history
        if self.commanded:
            z = torch.cat([z, batch["cmd"].flatten(1)], -1)
        return learned_output(batch, self.head(z).view(-1, self.horizon, self.joints), self.steps)


class TransformerForecaster(nn.Module):
    """Temporal self-attention over the T input steps (a standard pre-norm encoder)."""

    uses_physics_loss = False

    def __init__(
        self,
        *,
        joints: int,
        t_in: int,
        horizon: int,
        rate_hz: float,
        commanded: bool = False,
        d: int = 64,
        layers: int = 2,
        heads: int = 4,
        ffn: int = 4,
        dropout: float = 0.0,
    ):
        super().__init__()
        self.embed = nn.Linear(3 * joints, d)
        self.position = nn.Parameter(torch.randn(t_in, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, heads, ffn * d, dropout, activation="gelu", batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(d)
        self.head = TemporalHead(t_in, horizon, d, joints, commanded, rate_hz)

    def forward(self, batch):
        h = self.embed(_tokens(batch)) + self.position  # (B, T, d)
        return self.head(self.norm(self.encoder(h)), batch)


class SelectiveScan(nn.Module):
    """One Mamba block in plain PyTorch (Gu & Dao 2023): in_proj -> causal depthwise conv -> SiLU ->
    input-dependent (Δ, B, C) -> discretized state-space scan -> gate -> out_proj. The scan runs
    sequentially over time, which is fine on a CPU for T ≤ 100 (benchmark pitfall 12)."""

    def __init__(self, d: int, state: int = 16, expand: int = 2, conv: int = 4):
        super().__init__()
        inner = expand * d
        self.dt_rank = math.ceil(d / 16)
        self.in_proj = nn.Linear(d, 2 * inner)
        self.conv = nn.Conv1d(inner, inner, conv, groups=inner, padding=conv - 1)
        self.x_proj = nn.Linear(inner, self.dt_rank + 2 * state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, inner)
        # S4D-real initialization: A = -(1..N) per channel, kept as log for positivity
        self.A_log = nn.Parameter(torch.log(torch.arange(1, state + 1, dtype=torch.float32)).repeat(inner, 1))  # (inner, N)
        self.D = nn.Parameter(torch.ones(inner))
        self.out_proj = nn.Linear(inner, d)
        self.state = state
        with torch.no_grad():  # Δ starts between 1e-3 and 1e-1, as in the reference implementation
            dt = torch.exp(torch.rand(inner) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, _ = x.shape
        u, gate = self.in_proj(x).chunk(2, -1)  # (B, T, inner) each
        u = F.silu(self.conv(u.transpose(1, 2))[..., :T].transpose(1, 2))  # causal: drop the right padding
        dt, Bm, Cm = self.x_proj(u).split([self.dt_rank, self.state, self.state], -1)
        dt = F.softplus(self.dt_proj(dt))  # (B, T, inner)
        A = -torch.exp(self.A_log)  # (inner, N)
        decay = torch.exp(dt.unsqueeze(-1) * A)  # (B, T, inner, N)
        drive = (dt * u).unsqueeze(-1) * Bm.unsqueeze(2)  # (B, T, inner, N)
        h = x.new_zeros(B, u.shape[-1], self.state)
        ys = []
        # unbind, not decay[:, t]: the backward of T slices would allocate T full-size gradients
        for decay_t, drive_t, c_t in zip(decay.unbind(1), drive.unbind(1), Cm.unbind(1), strict=True):
            h = decay_t * h + drive_t  # (B, inner, N)
            ys.append(torch.bmm(h, c_t.unsqueeze(-1)).squeeze(-1))  # y_t = C_t · h_t
        y = torch.stack(ys, 1) + u * self.D  # (B, T, inner)
        return self.out_proj(y * F.silu(gate))


class MambaForecaster(nn.Module):
    uses_physics_loss = False

    def __init__(
        self,
        *,
        joints: int,
        t_in: int,
        horizon: int,
        rate_hz: float,
        commanded: bool = False,
        d: int = 64,
        layers: int = 2,
        state: int = 16,
        expand: int = 2,
    ):
        super().__init__()
        self.embed = nn.Linear(3 * joints, d)
        self.blocks = nn.ModuleList(SelectiveScan(d, state, expand) for _ in range(layers))
        self.norms = nn.ModuleList(nn.RMSNorm(d) for _ in range(layers))
        self.norm = nn.RMSNorm(d)
        self.head = TemporalHead(t_in, horizon, d, joints, commanded, rate_hz)

    def forward(self, batch):
        h = self.embed(_tokens(batch))  # (B, T, d)
        for norm, block in zip(self.norms, self.blocks, strict=True):
            h = h + block(norm(h))
        return self.head(self.norm(h), batch)
