"""The physics loss of ``full`` (the paper's eq. 7–15), as a label-free residual at the predicted
state: ``PhysicsPrior`` holds the differentiable dynamics and kinematics of every structural
configuration of the training files and scores a batch of predicted angles with

    L_phy = L_eom + λ_loop · L_loop

- L_eom, the equation of motion at the prediction (``residual.consistency_loss``): the
  Lagrange equation of the closed-loop mechanism evaluated at the predicted angles q̂ of frames
  t+1 … t+H, differenced over predicted frames only (no stencil mixes the quantized measured
  q(t) with predicted samples), with the applied torque τ̄ averaged over each stencil as the
  integrator applied it, projected on the loop-consistent directions N(q̂) so the unknown
  constraint forces drop out, and expressed as the position misfit it implies over one frame in
  units of the file's output scale (the MSE term's units).
- L_loop, the holonomic constraint (``residual.loop_gap_loss``): the squared gap of every loop
  closure at the predicted angles, in units of the gap an angle error of the output scale opens
  (lever × output scale), so it weighs like the MSE at every horizon.

Neither term reads a future state label: τ̄ is the known actuation of the horizon. Each window is
scored with the dynamics of its own configuration (training knows which structure produced its
data; the model does not see it).
"""

from __future__ import annotations

import torch
from torch import nn

from hybridmech.learn.dynamics import Dynamics
from hybridmech.learn.kinematics import ForwardKinematics
from hybridmech.learn.residual import consistency_loss, loop_gap_loss
from hybridmech.learn.windows import Files, WindowSpec


class PhysicsPrior(nn.Module):
    """The two physics terms of a batch (module docstring), per global configuration."""

    def __init__(self, files: Files, spec: WindowSpec, dtype: torch.dtype = torch.float32):
        super().__init__()
        self.rate_hz = spec.rate_hz
        mjcf = [xml for src in files.sources for xml in src.config_mjcf]  # the global config order of ``meta[:, 1]``
        self.dynamics = nn.ModuleList(Dynamics.from_mjcf(x, dtype) for x in mjcf)
        self.kinematics = nn.ModuleList(ForwardKinematics.from_mjcf(x, dtype) for x in mjcf)
        # the output scale (rad) of each configuration's file: the units of the MSE term
        scales = [float(sum(n.dq_scale) / len(n.dq_scale)) for src, n in zip(files.sources, files.normalizers, strict=True) for _ in src.config_mjcf]
        self.register_buffer("scale", torch.tensor(scales, dtype=dtype), persistent=False)
        self.loop_scale = [fk.loop_lever() * s for fk, s in zip(self.kinematics, scales, strict=True)]  # metres

    def terms(self, q_pred: torch.Tensor, batch: dict[str, torch.Tensor], *, one_config: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
        """(L_eom, L_loop) of predicted angles q_pred (B, H, J): means over the windows.

        ``one_config`` (training) scores only the windows of the configuration of the batch's first
        window. The dynamics' cost is per configuration, not per window (hundreds of small tensor
        operations each), and in a shuffled batch the first window's configuration is drawn with
        probability equal to its share of the data, so the estimate of the mean is unbiased at a
        fraction of the cost."""
        configs = batch["meta"][:, 1]
        times = batch["times"][:, 1:]  # (B, H): the predicted frames' instants
        tau_bar = batch["tau_bar"][:, 1:-1]  # (B, H-2, J) at the inner predicted frames
        weight = batch["stencil_weight"][:, 1:-1]  # (B, H-2) ρ, the stencils' weight sums
        eom = loop = q_pred.new_zeros(())
        chosen = [int(configs[0])] if one_config else torch.unique(configs).tolist()
        for c in chosen:
            rows = torch.nonzero(configs == c).squeeze(1)
            dyn, fk = self.dynamics[c], self.kinematics[c]
            q = q_pred[rows, :, : dyn.nv].to(self.scale.dtype)
            share = 1.0 if one_config else len(rows) / len(q_pred)
            eom = eom + share * consistency_loss(
                dyn,
                q,
                times[rows].to(q.dtype),
                tau_bar[rows, :, : dyn.nv].to(q.dtype),
                self.rate_hz,
                weight[rows].to(q.dtype),
                scale=float(self.scale[c]),
            )
            loop = loop + share * loop_gap_loss(fk, q, scale=self.loop_scale[c] or 1.0)
        return eom, loop
