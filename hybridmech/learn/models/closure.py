"""Loop closure at the predicted state: ``full`` meets the holonomic constraints of its
mechanism by construction.

The passive joints of a closed-loop mechanism are not free: given the actuated joints, the loop
closures fix them (locally, in one assembly mode). ``LoopClosure`` moves the predicted passive
angles q̂_p onto that manifold with one Gauss–Newton step over the passive joints,

    q_p = q̂_p − (J_pᵀ J_p + μ·1)⁻¹ J_pᵀ (r(q̂) − r₀),

r the loop closures' violation (``Dynamics.loop_residual``: 3 rows per connect, plus 3 per weld)
and J_p its Jacobian's passive columns, both of the nominal geometry of the window's file (the
``mjcf`` the graph is built from too): what a deployed predictor knows. The mechanism that made
the data is not the nominal one (the family perturbs link lengths), so its true angles do not
close the nominal loops: they leave a gap of ~3 mm, and closing onto the nominal manifold would
cost ~7–15 mm of EE error. So the target is r₀, the nominal violation of the last
``OFFSET_FRAMES`` measured frames: the step keeps the loops as far from nominal closure as the
measured mechanism is now (tests/learn measure the gap it leaves and what it costs the truth).

Newton's error is quadratic in the gap, so one step suffices. The step is computed without
autograd at q̂ and differentiated as its linearization (r ≈ r(q̂) + J·(q − q̂), J and the gain
constant), so the gradient that reaches the actuated predictions is the implicit one,
∂q_p/∂q_a = −J_p⁺ J_a: training sees every actuated joint move the passive ones as the mechanism
does, and the raw passive outputs get none. μ (1e-9 of the mean diagonal) only guards a singular
J_p. Evaluation and prediction on a CPU may ask for MuJoCo's kinematics and numpy instead
(``learn.inference``): the torch tree's many small operations dominate a batch-1 prediction.
"""

from __future__ import annotations

import mujoco
import torch
from torch import nn

from hybridmech.learn import inference
from hybridmech.learn.dynamics import Dynamics
from hybridmech.learn.kinematics import compile_mjcf

DAMPING = 1e-9  # μ, relative to the mean diagonal of J_pᵀ J_p
OFFSET_FRAMES = 5  # measured frames averaged into r₀ (the encoders' quantization averages down)


class LoopClosure(nn.Module):
    """(B, H, J) predicted displacements from the last measured angles (a model's output) -> the
    same with every passive joint closed onto the loops of its window's mechanism (``mjcf[file]``,
    ``batch["meta"][:, 0]`` the file of each window) as far as its measured history
    (``batch["q_hist"]``) closes them."""

    damping, offset_frames = DAMPING, OFFSET_FRAMES  # read by ``inference.close`` too

    def __init__(self, mjcf: list[str], joints: int):
        super().__init__()
        self.dynamics = nn.ModuleList()
        self.passive: list[list[int]] = []
        self.mjcf = list(mjcf)  # what ``inference.close`` builds MuJoCo's kinematics from
        for text in mjcf:
            model = compile_mjcf(text)
            actuated = {int(model.actuator_trnid[a, 0]) for a in range(model.nu) if int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)}
            self.dynamics.append(Dynamics(model, torch.float32))
            passive = [int(model.jnt_dofadr[j]) for j in range(model.njnt) if j not in actuated]
            self.passive.append(passive if model.neq and passive else [])

    def forward(self, dq: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        if inference.numpy_paths_on() and not torch.is_grad_enabled() and dq.device.type == "cpu" and dq.dtype in (torch.float32, torch.float64):
            closed = inference.close(self, dq, batch)  # evaluation and prediction asked for it: no autograd, no torch tree
            if closed is not None:
                return closed
        with torch.autocast(dq.device.type, enabled=False):  # millimetre gaps of metre-long links: never in bf16
            return self._close(dq.float(), batch).to(dq.dtype)

    def _close(self, dq: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        file, history = batch["meta"][:, 0], batch["q_hist"][:, -OFFSET_FRAMES:]  # (B,), (B, K, J) measured
        q = batch["q_last"].unsqueeze(1) + dq  # (B, H, J) predicted angles
        correction = torch.zeros_like(q)
        for f in torch.unique(file).tolist():
            passive = self.passive[f]
            if not passive:
                continue
            rows, dyn = torch.nonzero(file == f).squeeze(1), self.dynamics[f]
            angles = q[rows, :, : dyn.nv].to(dyn.qpos0.dtype)  # (n, H, nv)
            with torch.no_grad():  # the step at q̂, and its gain
                residual, jac = dyn.loop_residual(angles)  # (n, H, C), (n, H, C, nv)
                residual -= dyn.loop_residual(history[rows, :, : dyn.nv].to(angles.dtype))[0].mean(1, keepdim=True)  # − r₀
                jac_p = jac[..., passive].double()  # (n, H, C, P)
                normal = jac_p.transpose(-1, -2) @ jac_p  # (n, H, P, P)
                mu = DAMPING * normal.diagonal(dim1=-2, dim2=-1).mean(-1).clamp_min(1e-30)
                normal += mu[..., None, None] * torch.eye(len(passive), dtype=normal.dtype, device=normal.device)
                gain = torch.linalg.solve(normal, jac_p.transpose(-1, -2)).to(angles.dtype)  # (n, H, P, C)
            # r(q̂) to first order about q̂ itself: the same value, and the gradient J (constant)
            residual = residual + (jac @ (angles - angles.detach()).unsqueeze(-1)).squeeze(-1)
            step = torch.zeros_like(angles)
            step[..., passive] = -(gain @ residual.unsqueeze(-1)).squeeze(-1)  # (n, H, P)
            correction = correction.index_add(0, rows, torch.nn.functional.pad(step.to(q.dtype), (0, q.shape[-1] - dyn.nv)))
        return dq + correction
