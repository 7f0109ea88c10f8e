"""The paper's model family (seed-paper §III): hierarchical spatio-temporal attention (``st``,
eq. 2–4), plus a dynamic graph convolution over the joints (``st-dgcn``, eq. 5–6), plus the
Lagrangian physics loss in training (``full``, eq. 7–15; the loss lives in ``physics.py``).

Tokens are (time step, joint) pairs: X ∈ R^{T×N×3} (angle, velocity, torque per joint) is
embedded to H⁽⁰⁾ ∈ R^{T×N×d}. Each layer attends over time per joint and over joints per time
step, then fuses: H⁽ˡ⁺¹⁾ = LayerNorm(H⁽ˡ⁾ + FFN(H⁽ᵗ⁾ + H⁽ˢ⁾)) (eq. 4).

The graph is state-dependent (benchmark pitfall 7): A(t)_ij = exp(−‖p_i(t) − p_j(t)‖ / ℓ), the
proximity of the joint anchors p(t) that forward kinematics of the measured angles gives at every
input frame, so the coupling changes with the configuration. Eq. 6's rate of change
ΔA(t) = A(t) − A(t−1) modulates it multiplicatively, Ã = A ⊙ (1 + tanh(γ·ΔA/Δt)) ≥ 0, then
self-loops and symmetric normalization D̃^{-½}(Ã + I)D̃^{-½} (eq. 5). ℓ and γ are learned.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from hybridmech.learn.kinematics import ForwardKinematics
from hybridmech.learn.models.baselines import horizon_steps, learned_output, zero_


class SpatioTemporalLayer(nn.Module):
    """Eq. 2–4: temporal attention per joint, spatial attention per time step, fused by an FFN."""

    def __init__(self, d: int, heads: int, ffn: int, dropout: float):
        super().__init__()
        self.temporal = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.spatial = nn.MultiheadAttention(d, heads, dropout=dropout, batch_first=True)
        self.ffn = nn.Sequential(nn.Linear(d, ffn * d), nn.ReLU(), nn.Dropout(dropout), nn.Linear(ffn * d, d))  # two layers + ReLU, as in the paper
        self.norm = nn.LayerNorm(d)

    def forward(self, h: torch.Tensor, joint_padding: torch.Tensor) -> torch.Tensor:
        B, T, J, d = h.shape
        per_joint = h.transpose(1, 2).reshape(B * J, T, d)  # (B·J, T, d): eq. 2, every joint in parallel
        h_t, _ = self.temporal(per_joint, per_joint, per_joint, need_weights=False)
        h_t = h_t.view(B, J, T, d).transpose(1, 2)
        per_time = h.reshape(B * T, J, d)  # (B·T, J, d): eq. 3, every time step in parallel
        pad = joint_padding.repeat_interleave(T, 0)  # (B·T, J) True where a joint is padding
        h_s, _ = self.spatial(per_time, per_time, per_time, key_padding_mask=pad, need_weights=False)
        h_s = h_s.view(B, T, J, d)
        return self.norm(h + self.ffn(h_t + h_s))  # eq. 4


class DynamicGraph(nn.Module):
    """Eq. 5–6 on a state-dependent adjacency (module docstring)."""

    def __init__(self, d: int, layers: int, rate_hz: float, length_m: float = 0.3):
        super().__init__()
        self.log_length = nn.Parameter(torch.tensor(float(length_m)).log())  # ℓ, metres
        self.gain = nn.Parameter(torch.tensor(0.1))  # γ: seconds, scales ΔA/Δt before tanh
        self.convs = nn.ModuleList(nn.Linear(d, d, bias=False) for _ in range(layers))  # W_g of eq. 5
        self.fuse = nn.Linear(2 * d, d)
        self.norm = nn.LayerNorm(d)
        self.rate_hz = rate_hz

    def adjacency(self, anchors: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """anchors (B, T, J, 3), mask (B, J) -> normalized adjacency (B, T, J, J)."""
        J = anchors.shape[-2]
        eye = torch.eye(J, dtype=anchors.dtype, device=anchors.device)
        distance = (anchors.unsqueeze(-2) - anchors.unsqueeze(-3)).norm(dim=-1)  # (B, T, J, J)
        real = (mask.unsqueeze(-1) & mask.unsqueeze(-2)).unsqueeze(1)  # (B, 1, J, J)
        A = torch.exp(-distance / self.log_length.exp()) * real * (1 - eye)
        delta = A - torch.cat([A[:, :1], A[:, :-1]], 1)  # eq. 6: change since the previous frame
        A = A * (1 + torch.tanh(self.gain * delta * self.rate_hz)) + eye  # modulated, ≥ 0, with self-loops
        degree = A.sum(-1)  # (B, T, J) ≥ 1
        scale = degree.rsqrt()
        return scale.unsqueeze(-1) * A * scale.unsqueeze(-2)

    def forward(self, h: torch.Tensor, anchors: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        A = self.adjacency(anchors, mask)
        z = h
        for conv in self.convs:
            z = F.gelu(A @ conv(z))  # eq. 5, independently at every time step
        return self.norm(h + self.fuse(torch.cat([h, z], -1)))  # residual fusion of Z with H


class SpatioTemporal(nn.Module):
    """``st``; its subclasses ``st-dgcn`` (``with_graph`` adds the DGCN, which needs the
    mechanism's ``mjcf``) and ``full`` (``uses_physics_loss`` marks it for training with the
    physics loss) are the same network."""

    with_graph = False
    uses_physics_loss = False

    def __init__(
        self,
        *,
        joints: int,
        t_in: int,
        horizon: int,
        rate_hz: float,
        commanded: bool = False,
        d: int = 32,
        layers: int = 2,
        heads: int = 4,
        ffn: int = 2,
        graph_layers: int = 2,
        dropout: float = 0.0,
        mjcf: list[str] | None = None,
    ):
        super().__init__()
        graph = self.with_graph
        self.commanded, self.horizon = commanded, horizon
        self.embed = nn.Linear(3, d)  # shared over joints and modes (eq. 1 already harmonized the scales)
        self.joint_embedding = nn.Parameter(torch.randn(joints, d) * 0.02)
        self.time_embedding = nn.Parameter(torch.randn(t_in, d) * 0.02)
        self.layers = nn.ModuleList(SpatioTemporalLayer(d, heads, ffn, dropout) for _ in range(layers))
        self.graph = DynamicGraph(d, graph_layers, rate_hz) if graph else None
        if graph:
            if not mjcf:
                raise TypeError("st-dgcn and full need the mechanism's MJCF (mjcf=[...]) for the joint geometry")
            # one forward kinematics per training file (mechanism); its buffers are rebuilt from mjcf
            self.kinematics = nn.ModuleList(ForwardKinematics.from_mjcf(x, torch.float32) for x in mjcf)
            for fk in self.kinematics:
                for name, buf in list(fk.named_buffers()):
                    fk.register_buffer(name, buf, persistent=False)  # derived from mjcf, not learned
        # per-joint decoder: a joint's whole encoded history (and its future commands) -> its H future changes
        self.head = zero_(nn.Linear(t_in * d + (horizon if commanded else 0), horizon))
        self.register_buffer("steps", horizon_steps(horizon, rate_hz), persistent=False)

    def anchors(self, batch) -> torch.Tensor:
        """Joint anchor positions (B, T, J, 3) of the measured input angles."""
        q = batch["q_hist"]  # (B, T, J)
        files = batch["meta"][:, 0]
        out = q.new_zeros(*q.shape, 3)
        for k, fk in enumerate(self.kinematics):
            rows = torch.nonzero(files == k).squeeze(1)
            if len(rows):
                out[rows, :, : fk.njnt] = fk(q[rows, :, : fk.nq])["anchors"]
        return out

    def forward(self, batch):
        x, mask = batch["x"], batch["mask"]  # (B, T, J, 3), (B, J)
        h = self.embed(x) + self.joint_embedding + self.time_embedding[:, None]  # (B, T, J, d)
        padding = ~mask
        for layer in self.layers:
            h = layer(h, padding)
        if self.graph is not None:
            h = self.graph(h, self.anchors(batch), mask)
        B, T, J, d = h.shape
        z = h.permute(0, 2, 1, 3).reshape(B, J, T * d)  # (B, J, T·d)
        if self.commanded:
            z = torch.cat([z, batch["cmd"].transpose(1, 2)], -1)
        return learned_output(batch, self.head(z).transpose(1, 2), self.steps)  # (B, H, J)


class SpatioTemporalGraph(SpatioTemporal):
    """``st-dgcn``: ``st`` plus the dynamic graph convolution over the joints (eq. 5–6)."""

    with_graph = True


class SpatioTemporalPhysics(SpatioTemporalGraph):
    """``full``: ``st-dgcn`` trained with the Lagrangian physics loss (eq. 7–15)."""

    uses_physics_loss = True
