"""The external baselines of the ladder: recurrent models with one token per time step holding
every joint's (angle, velocity, torque). ``lstm`` and ``mamba`` end in the ladder's shared
per-joint ``ForecastHead``."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from hybridmech.learn.model_config import LSTMConfig, MambaConfig
from hybridmech.learn.models.baselines import inference_mode_when_no_grad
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
    needs_q_hist = False

    def __init__(self, config: LSTMConfig):
        super().__init__()
        c = config
        self.lstm = nn.LSTM(3 * c.joints, c.d, num_layers=c.layers, batch_first=True, dropout=c.dropout if c.layers > 1 else 0.0)
        self.features = JointFeatures(c.t_in, c.horizon, c.d, c.joints)
        self.head = ForecastHead(self.features.features, c)

    @inference_mode_when_no_grad
    def forward(self, batch):
        h, _ = self.lstm(_tokens(batch))  # (B, T, d)
        return self.head(self.features(h), batch)


class SelectiveScan(nn.Module):
    """One Mamba block in plain PyTorch (Gu & Dao 2023): in_proj -> causal depthwise conv -> SiLU ->
    input-dependent (Δ, B, C) -> discretized state-space scan (``selective_scan``) -> gate ->
    out_proj."""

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
        u, gate = self.in_proj(x).chunk(2, -1)  # (B, T, inner) each
        u = F.silu(causal_depthwise(u, self.conv.weight, self.conv.bias))
        dt, Bm, Cm = self.x_proj(u).split([self.dt_rank, self.state, self.state], -1)
        dt = F.softplus(self.dt_proj(dt))  # (B, T, inner)
        y = selective_scan(dt, -torch.exp(self.A_log), dt * u, Bm, Cm) + u * self.D  # (B, T, inner)
        return self.out_proj(y * F.silu(gate))


def causal_depthwise(u: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """The block's causal depthwise ``Conv1d`` as k shifted multiply-adds over (B, T, C): the same
    numbers, without the transposes and the slow CPU backward of a grouped convolution.
    weight: (C, 1, k), bias: (C,)."""
    k, T = weight.shape[-1], u.shape[1]
    padded = F.pad(u, (0, 0, k - 1, 0))  # (B, k-1+T, C): k-1 zero frames before the first
    out = bias + padded[:, k - 1 :] * weight[:, 0, k - 1]
    for j in range(k - 1):
        out = out + padded[:, j : j + T] * weight[:, 0, j]
    return out


def selective_scan(dt, A, du, Bm, Cm) -> torch.Tensor:
    """y_t = C_t · h_t with h_t = exp(Δ_t A) ⊙ h_{t-1} + (Δ_t u_t) ⊗ B_t and h_{-1} = 0.

    dt, du: (B, T, I); A: (I, N); Bm, Cm: (B, T, N) -> y: (B, T, I). ``_ScanFn`` runs the
    recurrence step by step on (B, I, N) states that stay in cache, and its backward runs it in
    reverse by hand: autograd of the plain loop keeps T strided views of (B, T, I, N) tensors and
    costs ~3x more (``tests/learn/test_models.py`` checks both against each other)."""
    return _ScanFn.apply(dt, A, du, Bm, Cm)


class _ScanFn(torch.autograd.Function):
    @staticmethod
    def forward(ctx, dt, A, du, Bm, Cm):
        dt, du = dt.transpose(0, 1).contiguous(), du.transpose(0, 1).contiguous()  # (T, B, I)
        Bm, Cm = Bm.transpose(0, 1).contiguous(), Cm.transpose(0, 1).contiguous()  # (T, B, N)
        T, batch, inner = dt.shape
        states = dt.new_empty(T, batch, inner, A.shape[1])  # h_t, kept for the backward
        y = dt.new_empty(T, batch, inner)
        h = dt.new_zeros(batch, inner, A.shape[1])
        for t in range(T):
            h.mul_(torch.exp(dt[t].unsqueeze(-1) * A)).addcmul_(du[t].unsqueeze(-1), Bm[t].unsqueeze(1))
            states[t].copy_(h)
            torch.bmm(h, Cm[t].unsqueeze(-1), out=y[t].unsqueeze(-1))
        ctx.save_for_backward(dt, A, du, Bm, Cm, states)
        return y.transpose(0, 1)

    @staticmethod
    def backward(ctx, grad_y):
        dt, A, du, Bm, Cm, states = ctx.saved_tensors
        grad_y = grad_y.transpose(0, 1).contiguous()  # (T, B, I)
        grad_dt, grad_du = torch.zeros_like(dt), torch.empty_like(du)
        grad_B, grad_C = torch.empty_like(Bm), torch.empty_like(Cm)
        grad_A = torch.zeros_like(A)
        g = torch.zeros_like(states[0])  # ∂L/∂h_t, carried from t + 1 down to t
        for t in range(dt.shape[0] - 1, -1, -1):
            g.addcmul_(grad_y[t].unsqueeze(-1), Cm[t].unsqueeze(1))
            torch.bmm(grad_y[t].unsqueeze(1), states[t], out=grad_C[t].unsqueeze(1))
            torch.bmm(g, Bm[t].unsqueeze(-1), out=grad_du[t].unsqueeze(-1))
            torch.bmm(du[t].unsqueeze(1), g, out=grad_B[t].unsqueeze(1))
            if t == 0:  # h_{-1} = 0: Δ_0 A does not reach the loss
                break
            decay = torch.exp(dt[t].unsqueeze(-1) * A)
            z = g * states[t - 1] * decay  # ∂L/∂(Δ_t A)
            grad_dt[t] = (z * A).sum(-1)
            grad_A += (z * dt[t].unsqueeze(-1)).sum(0)
            g.mul_(decay)
        return grad_dt.transpose(0, 1), grad_A, grad_du.transpose(0, 1), grad_B.transpose(0, 1), grad_C.transpose(0, 1)


class MambaForecaster(nn.Module):
    uses_physics_loss = False
    needs_q_hist = False

    def __init__(self, config: MambaConfig):
        super().__init__()
        c = config
        self.embed = nn.Linear(3 * c.joints, c.d)
        self.blocks = nn.ModuleList(SelectiveScan(c.d, c.state, c.expand) for _ in range(c.layers))
        self.norms = nn.ModuleList(nn.RMSNorm(c.d) for _ in range(c.layers))
        self.norm = nn.RMSNorm(c.d)
        self.features = JointFeatures(c.t_in, c.horizon, c.d, c.joints)
        self.head = ForecastHead(self.features.features, c)

    @inference_mode_when_no_grad
    def forward(self, batch):
        h = self.embed(_tokens(batch))  # (B, T, d)
        for norm, block in zip(self.norms, self.blocks, strict=True):
            h = h + block(norm(h))
        return self.head(self.features(self.norm(h)), batch)
