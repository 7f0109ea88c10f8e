"""The external baselines of the ladder: recurrent models with one token per time step holding
every joint's (angle, velocity, torque). ``lstm`` and ``mamba`` end in the ladder's shared
per-joint ``ForecastHead``."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from hybridmech.learn.models.spatiotemporal import ForecastHead


class JointFeatures(nn.Module):
    """(B, T, d) per-time encoder states -> (B, J, H·F) per-joint features for the ladder's shared
    ``ForecastHead``: a map over time (T -> H) lets every future step read every past state, then
    each of the H states gives every joint F numbers of its own."""

    def __init__(self, t_in: int, horizon: int, d: int, joints: int, per_step: int = 4):
        super().__init__()
        self.time = nn.Linear(t_in, horizon)
        self.joints = nn.Linear(d, joints * per_step)
        self.shape = (joints, per_step)
        self.features = horizon * per_step

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        z = self.time(h.transpose(1, 2)).transpose(1, 2)  # (B, H, d)
        z = F.gelu(self.joints(z)).unflatten(-1, self.shape)  # (B, H, J, F)
        return z.permute(0, 2, 1, 3).flatten(2)  # (B, J, H·F)


def _tokens(batch) -> torch.Tensor:
    x = batch["x"]  # (B, T, J, 3)
    return x.flatten(2)  # (B, T, 3J)


class LSTMForecaster(nn.Module):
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
        dropout: float = 0.0,
    ):
        super().__init__()
        self.lstm = nn.LSTM(3 * joints, d, num_layers=layers, batch_first=True, dropout=dropout if layers > 1 else 0.0)
        self.features = JointFeatures(t_in, horizon, d, joints)
        self.head = ForecastHead(self.features.features, horizon, rate_hz, commanded)

    def forward(self, batch):
        h, _ = self.lstm(_tokens(batch))  # (B, T, d)
        return self.head(self.features(h), batch)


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
        self.features = JointFeatures(t_in, horizon, d, joints)
        self.head = ForecastHead(self.features.features, horizon, rate_hz, commanded)

    def forward(self, batch):
        h = self.embed(_tokens(batch))  # (B, T, d)
        for norm, block in zip(self.norms, self.blocks, strict=True):
            h = h + block(norm(h))
        return self.head(self.features(self.norm(h)), batch)
