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
J_p. Evaluation and prediction on a CPU take MuJoCo's kinematics and numpy instead
(``_close_mujoco``): the torch tree's many small operations dominate a batch-1 prediction.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from torch import nn

from hybridmech.learn.dynamics import Dynamics
from hybridmech.learn.kinematics import compile_mjcf

DAMPING = 1e-9  # μ, relative to the mean diagonal of J_pᵀ J_p
OFFSET_FRAMES = 5  # measured frames averaged into r₀ (the encoders' quantization averages down)


class LoopClosure(nn.Module):
    """(B, H, J) predicted displacements from the last measured angles (a model's output) -> the
    same with every passive joint closed onto the loops of its window's mechanism (``mjcf[file]``,
    ``batch["meta"][:, 0]`` the file of each window) as far as its measured history
    (``batch["q_hist"]``) closes them."""

    def __init__(self, mjcf: list[str], joints: int):
        super().__init__()
        self.dynamics = nn.ModuleList()
        self.passive: list[list[int]] = []
        self.mujoco: list[tuple[mujoco.MjModel, mujoco.MjData, tuple[np.ndarray, np.ndarray]] | None] = []
        for text in mjcf:
            model = compile_mjcf(text)
            actuated = {int(model.actuator_trnid[a, 0]) for a in range(model.nu) if int(model.actuator_trntype[a]) == int(mujoco.mjtTrn.mjTRN_JOINT)}
            self.dynamics.append(Dynamics(model, torch.float32))
            passive = [int(model.jnt_dofadr[j]) for j in range(model.njnt) if j not in actuated]
            self.passive.append(passive if model.neq and passive else [])
            active = [e for e in range(model.neq) if model.eq_active0[e]]
            site_connects = all(
                int(model.eq_type[e]) == int(mujoco.mjtEq.mjEQ_CONNECT) and int(model.eq_objtype[e]) == int(mujoco.mjtObj.mjOBJ_SITE) for e in active
            )
            pairs = (model.eq_obj1id[active].astype(int), model.eq_obj2id[active].astype(int))  # the sites of each connect
            self.mujoco.append((model, mujoco.MjData(model), pairs) if site_connects else None)
        self.mujoco_closes_all = all(fast is not None or not passive for fast, passive in zip(self.mujoco, self.passive, strict=True))

    def forward(self, dq: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        if not torch.is_grad_enabled() and dq.device.type == "cpu" and dq.dtype in (torch.float32, torch.float64) and self.mujoco_closes_all:
            return self._close_mujoco(dq, batch)  # evaluation and prediction: no autograd, no torch tree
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

    def _close_mujoco(self, dq: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """``_close``'s step where nothing is differentiated, on a CPU, with site-connect loops (the
        family's): MuJoCo's kinematics and numpy in float64, ~3 µs a state and a dozen array
        operations, where the torch tree's hundreds of small operations made a batch-1 prediction
        of ``full`` 4x slower. The same step to round-off (tests)."""
        files, dq_np = batch["meta"].numpy()[:, 0], dq.detach().numpy()
        q = batch["q_last"].numpy()[:, None].astype(np.float64) + dq_np  # (B, H, J) predicted angles
        history = batch["q_hist"].numpy()[:, -OFFSET_FRAMES:].astype(np.float64)  # (B, K, J) measured
        step = np.zeros(q.shape)
        for f in set(files.tolist()):
            passive = self.passive[f]
            if not passive:
                continue
            rows, nv = slice(None) if len(self.passive) == 1 else np.flatnonzero(files == f), self.mujoco[f][0].nv
            residual, jac = self._violation(f, q[rows, :, :nv], jacobian=True)  # (n, H, C), (n, H, C, nv)
            residual -= self._violation(f, history[rows, :, :nv])[0].sum(1, keepdims=True) / OFFSET_FRAMES  # − r₀
            jac_p = jac[..., passive]  # (n, H, C, P)
            normal = jac_p.swapaxes(-1, -2) @ jac_p  # (n, H, P, P)
            mu = DAMPING * np.maximum(np.trace(normal, axis1=-2, axis2=-1) / len(passive), 1e-30)
            normal += mu[..., None, None] * np.eye(len(passive))
            closed = step[rows, :, :nv] if isinstance(rows, slice) else np.zeros((len(rows), *q.shape[1:2], nv))  # (n, H, nv)
            closed[..., passive] = -np.linalg.solve(normal, jac_p.swapaxes(-1, -2) @ residual[..., None])[..., 0]
            step[rows, :, :nv] = closed
        return torch.from_numpy(dq_np + step.astype(dq_np.dtype))

    def _violation(self, f: int, q: np.ndarray, jacobian: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
        """MuJoCo's ``Dynamics.loop_residual`` of file ``f`` at q (..., nv): the connects' site gaps
        (..., C) and, with ``jacobian``, their Jacobian (..., C, nv)."""
        model, data, (first, second) = self.mujoco[f]
        states = q.reshape(-1, model.nv)
        sites = np.concatenate([first, second])
        positions = np.empty((len(states), len(sites), 3))
        jac = np.empty((len(states), len(sites), 3, model.nv)) if jacobian else None
        qpos, site_xpos = data.qpos, data.site_xpos  # views of data's own arrays, fetched once
        for i, state in enumerate(states):
            qpos[:] = state
            mujoco.mj_kinematics(model, data)
            positions[i] = site_xpos[sites]
            if jacobian:
                mujoco.mj_comPos(model, data)
                for s, site in enumerate(sites.tolist()):
                    mujoco.mj_jacSite(model, data, jac[i, s], None, site)
        pairs, lead = len(first), q.shape[:-1]
        residual = (positions[:, :pairs] - positions[:, pairs:]).reshape(*lead, 3 * pairs)  # 3 rows per connect
        if jacobian:
            jac = (jac[:, :pairs] - jac[:, pairs:]).reshape(*lead, 3 * pairs, model.nv)
        return residual, jac
