"""The paper's model family (the paper's §III) as a nested ladder: every rung has the same tokens,
the same width and the same output head, and adds exactly one component to the rung below.

    transformer   temporal attention per joint                    (eq. 2)
    st            + spatial attention per token time, fused       (eq. 3–4)
    st-dgcn       + dynamic graph convolution over the joints     (eq. 5–6, ``graph.py``)
    full          + the physics loss in training                  (eq. 7–15, ``physics_loss.py``)

Tokens (``PatchEmbedding``). The input X ∈ R^{T×J×3} (angle, velocity, torque per joint, eq. 1
normalized) is cut into N = ⌈T/P⌉ temporal patches of P frames per joint (PatchTST): one token
holds P·3 numbers of one joint, so a window is J×N tokens, not J×T (40 frames → 10 tokens at
P = 4). The attention cost falls by P² and every linear layer by P, which is what makes the
model trainable on a CPU; the tokens are kept as one (B, J, N, d) tensor throughout.

A layer (``SpatioTemporalLayer``) projects the tokens once into the queries, keys and values of
both attentions, attends over the N tokens of each joint (temporal) and over the J joints at each
token time (spatial, padded joints masked), and fuses them as eq. 4 does,
H⁽ˡ⁺¹⁾ = LayerNorm(H⁽ˡ⁾ + FFN(W_t·H⁽ᵗ⁾ + W_s·H⁽ˢ⁾)). The temporal-only layer of ``transformer``
has a feed-forward 2d wider, so both layers have the same parameter count and the ladder compares
components, not sizes.

The head (``ForecastHead``) is per joint: joint j's N·d encoded history (and on the commanded
track its H future reference samples) -> its H future corrections, as every learned model
predicts (``baselines.learned_output``).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from hybridmech.learn.model_config import GraphConfig, ModelConfig, PhysicsConfig, TransformerConfig
from hybridmech.learn.models.baselines import horizon_steps, inference_mode_when_no_grad, learned_output, zero_


class PatchEmbedding(nn.Module):
    """x (B, T, J, 3) -> tokens (B, J, N, d): P consecutive frames of one joint per token, plus a
    joint and a token-time embedding. T not a multiple of P: the oldest frame is repeated in front."""

    def __init__(self, *, joints: int, t_in: int, patch: int, d: int):
        super().__init__()
        self.patch, self.patches = patch, math.ceil(t_in / patch)
        self.pad = self.patches * patch - t_in
        self.proj = nn.Linear(3 * patch, d)
        self.joint = nn.Parameter(torch.randn(joints, 1, d) * 0.02)
        self.position = nn.Parameter(torch.randn(self.patches, d) * 0.02)

    def last_frames(self, t_in: int) -> slice:
        """The input frames that end each token (for the graph's state at each token)."""
        return slice(self.patch - 1 - self.pad, t_in, self.patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, T, J, C = x.shape
        if self.pad:
            x = torch.cat([x[:, :1].expand(B, self.pad, J, C), x], 1)
        tokens = x.view(B, self.patches, self.patch, J, C).permute(0, 3, 1, 2, 4).reshape(B, J, self.patches, self.patch * C)
        return self.proj(tokens) + self.joint + self.position  # (B, J, N, d)


class SpatioTemporalLayer(nn.Module):
    """Eq. 2–4 on tokens (B, J, N, d); ``spatial=False`` is the temporal-only layer of ``transformer``."""

    def __init__(self, d: int, heads: int, ffn: int, dropout: float, spatial: bool = True):
        super().__init__()
        if d % heads:
            raise TypeError(f"width d = {d} is not a multiple of heads = {heads}")
        self.heads, self.spatial, self.dropout = heads, spatial, dropout
        branches = 2 if spatial else 1
        self.qkv = nn.Linear(d, 3 * d * branches)  # the q, k, v projections of every branch in one matmul
        self.mix = nn.Linear(d * branches, d)  # W_t·H⁽ᵗ⁾ + W_s·H⁽ˢ⁾ in one matmul
        hidden = (ffn if spatial else ffn + 2) * d  # temporal-only: the spatial branch's 4d² go to the FFN
        self.ffn = nn.Sequential(nn.Linear(d, hidden), nn.ReLU(), nn.Dropout(dropout), nn.Linear(hidden, d))  # two layers + ReLU, as in the paper
        self.norm = nn.LayerNorm(d)

    def forward(self, h: torch.Tensor, joint_mask: torch.Tensor | None) -> torch.Tensor:
        """h (B, J, N, d), joint_mask (B, J) True for real joints, or None when none is padding
        -> (B, J, N, d)."""
        B, J, N, d = h.shape
        hd = d // self.heads
        p = self.dropout if self.training else 0.0
        qkv = self.qkv(h).view(B, J, N, -1, 3, self.heads, hd)  # (B, J, N, branch, q|k|v, heads, hd)
        # eq. 2: every joint attends over its own tokens; SDPA gets 4-D contiguous blocks (its fast
        # CPU kernel; 5-D or strided inputs fall back to a path ~5x slower)
        q, k, v = qkv[:, :, :, 0].permute(3, 0, 1, 4, 2, 5).reshape(3, B * J, self.heads, N, hd).unbind(0)
        temporal = F.scaled_dot_product_attention(q, k, v, dropout_p=p)  # (B·J, heads, N, hd)
        parts = [temporal.view(B, J, self.heads, N, hd).permute(0, 1, 3, 2, 4).reshape(B, J, N, d)]
        if self.spatial:  # eq. 3: at every token time the joints attend over each other
            q, k, v = qkv[:, :, :, 1].permute(3, 0, 2, 4, 1, 5).reshape(3, B * N, self.heads, J, hd).unbind(0)
            # padded joints are no keys (a mixed-dof batch); without padding no mask, which is faster
            real = None if joint_mask is None else joint_mask.repeat_interleave(N, 0)[:, None, None, :]  # (B·N, 1, 1, J)
            spatial = F.scaled_dot_product_attention(q, k, v, attn_mask=real, dropout_p=p)  # (B·N, heads, J, hd)
            parts.append(spatial.view(B, N, self.heads, J, hd).permute(0, 3, 1, 2, 4).reshape(B, J, N, d))
        return self.norm(h + self.ffn(self.mix(torch.cat(parts, -1) if self.spatial else parts[0])))  # eq. 4


class ForecastHead(nn.Module):
    """(B, J, F) per-joint features (+ the commanded track's (B, H, J) future reference) -> (B, H, J)."""

    def __init__(self, features: int, config: ModelConfig):
        super().__init__()
        self.commanded, H = config.commanded, config.horizon
        self.linear = zero_(nn.Linear(features + (H if self.commanded else 0), H))
        self.register_buffer("steps", horizon_steps(H, config.rate_hz), persistent=False)

    def forward(self, z: torch.Tensor, batch) -> torch.Tensor:
        if self.commanded:
            z = torch.cat([z, batch["cmd"].transpose(1, 2)], -1)
        return learned_output(batch, self.linear(z).transpose(1, 2), self.steps)  # (B, H, J)


class SpatioTemporal(nn.Module):
    """``st``; ``transformer`` (no spatial attention), ``st-dgcn`` (plus the graph, which needs the
    mechanism's ``mjcf``) and ``full`` (``uses_physics_loss``) are its rungs (module docstring)."""

    spatial = True
    uses_physics_loss = False

    def __init__(self, config: TransformerConfig):
        super().__init__()
        c = config
        self.t_in = c.t_in
        self.embed = PatchEmbedding(joints=c.joints, t_in=c.t_in, patch=c.patch, d=c.d)
        self.layers = nn.ModuleList(SpatioTemporalLayer(c.d, c.heads, c.ffn, c.dropout, self.spatial) for _ in range(c.layers))
        self.graph = None
        self.head = ForecastHead(self.embed.patches * c.d, c)

    @property
    def needs_q_hist(self) -> bool:
        return self.graph is not None  # the graph (and the loop closure, which comes with it) computes kinematics

    @inference_mode_when_no_grad
    def forward(self, batch):
        x, mask = batch["x"], batch["mask"]  # (B, T, J, 3), (B, J)
        h = self.embed(x)  # (B, J, N, d)
        padding = None if bool(mask.all()) else mask  # one check (a device sync on a GPU) per forward, not per layer
        for layer in self.layers:
            h = layer(h, padding)
        if self.graph is not None:
            q = batch["q_hist"][:, self.embed.last_frames(self.t_in)]  # (B, N, J) measured angles at each token's end
            h = self.graph(h, q, batch["meta"][:, 0])
        return self.head(h.flatten(2), batch)  # (B, J, N·d) -> (B, H, J)


class TemporalTransformer(SpatioTemporal):
    """``transformer``: the ladder's first rung, temporal attention per joint only (eq. 2)."""

    spatial = False


class SpatioTemporalGraph(SpatioTemporal):
    """``st-dgcn``: ``st`` plus the dynamic graph convolution over the joints (eq. 5–6), on the
    topology and inertia of the training files' mechanisms (``mjcf``, one per file)."""

    def __init__(self, config: GraphConfig):
        super().__init__(config)
        from hybridmech.learn.models.graph import DynamicGraph

        c = config
        self.graph = DynamicGraph(c.d, c.graph_layers, c.rate_hz / c.patch, list(c.mjcf), c.joints)


class SpatioTemporalPhysics(SpatioTemporalGraph):
    """``full``: ``st-dgcn`` with the physics prior: trained with the physics loss (eq. 7–15,
    ``physics_loss.py``), and its predictions closed onto the mechanism's loops (``closure.py``; off with
    ``loop_closure = false``, the paper's loss-only form)."""

    uses_physics_loss = True
    closes_loops = True  # its own closure (``loop_closure``), not build_model's wrapper

    def __init__(self, config: PhysicsConfig):
        super().__init__(config)
        from hybridmech.learn.models.closure import LoopClosure

        self.closure = LoopClosure(list(config.mjcf), config.joints) if config.loop_closure else None

    @inference_mode_when_no_grad
    def forward(self, batch):
        q = super().forward(batch)  # (B, H, J)
        return q if self.closure is None else self.closure(q, batch)
