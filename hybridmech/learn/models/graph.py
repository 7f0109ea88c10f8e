"""The dynamic graph convolution of ``st-dgcn`` and ``full`` (the paper's eq. 5–6), on a graph that
follows the state.

Which joints are neighbours comes from the mechanism, not from a learned or all-pairs guess
(``topology``): a joint is linked to its kinematic parent and children, and the two joints that
meet at each loop closure (a ``connect`` or ``weld`` equality) are linked to each other.

How strongly they are linked comes from the physics at the measured state: the normalized
inertial coupling of the joint-space inertia M(q) of the nominal mechanism,

    C_ij(q) = |M_ij(q)| / sqrt(M_ii(q) · M_jj(q))  ∈ [0, 1],

which is how much an acceleration of joint j loads joint i. It changes with the posture (the
coupling of two joints of one chain follows the cosine of the angles between them) and with the
structure (link lengths and payload enter M). Some links carry no inertial coupling at all (a yaw
joint and the pitch joint it carries have perpendicular axes; so do the two passive joints where a
parallelogram closes), so every link keeps a learned base weight β > 0 (softplus, starting at 0.1):
A(t) = mask ⊙ (C(q(t)) + β) at the last frame of every token (patch). On the default dataset the
coupling of the links that have one ranges over 6–34 % of its mean across test windows (shoulder–
elbow 0.46–0.65); the old all-pairs proximity graph moved by 0.3 %. Eq. 6's rate of change ΔA = A(t) − A(t−1) between consecutive tokens modulates it,
Ã = A ⊙ (1 + tanh(γ·ΔA·f)) with f the token rate, then self-loops and the symmetric
normalization D̃^{-½}(Ã + I)D̃^{-½} of eq. 5. γ is learned.
"""

from __future__ import annotations

import math

import mujoco
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from hybridmech.learn import inference
from hybridmech.learn.kinematics import compile_mjcf

LOOP_EQUALITIES = (int(mujoco.mjtEq.mjEQ_CONNECT), int(mujoco.mjtEq.mjEQ_WELD))


def _object_body(model: mujoco.MjModel, objtype: int, objid: int) -> int:
    return int(model.site_bodyid[objid]) if objtype == int(mujoco.mjtObj.mjOBJ_SITE) else objid


def _last_joint(model: mujoco.MjModel, body: int) -> int | None:
    """The joint nearest to ``body`` on its path to the world (its own last joint, or an ancestor's)."""
    while body > 0:
        if model.body_jntnum[body]:
            return int(model.body_jntadr[body] + model.body_jntnum[body] - 1)
        body = int(model.body_parentid[body])
    return None


def topology(model: mujoco.MjModel) -> np.ndarray:
    """(J, J) bool, symmetric, no self-loops: kinematic parent–child pairs and loop partners."""
    J = model.njnt
    linked = np.zeros((J, J), bool)
    for j in range(J):
        body = int(model.jnt_bodyid[j])
        parent = j - 1 if j > model.body_jntadr[body] else _last_joint(model, int(model.body_parentid[body]))
        if parent is not None:
            linked[j, parent] = linked[parent, j] = True
    for e in range(model.neq):
        if int(model.eq_type[e]) in LOOP_EQUALITIES:
            objtype = int(model.eq_objtype[e])
            a = _last_joint(model, _object_body(model, objtype, int(model.eq_obj1id[e])))
            b = _last_joint(model, _object_body(model, objtype, int(model.eq_obj2id[e])))
            if a is not None and b is not None and a != b:
                linked[a, b] = linked[b, a] = True
    return linked


class DynamicGraph(nn.Module):
    """Eq. 5–6 over the mechanism's topology with inertial-coupling weights (module docstring).

    ``dynamics`` holds one ``Dynamics`` per training file (the nominal mechanism of each)."""

    def __init__(self, d: int, layers: int, token_rate_hz: float, mjcf: list[str], joints: int):
        super().__init__()
        from hybridmech.learn.dynamics import Dynamics

        self.gain = nn.Parameter(torch.tensor(0.1))  # γ: seconds, scales ΔA/Δt before tanh
        self.base = nn.Parameter(torch.tensor(math.log(math.expm1(0.1))))  # β = softplus(base) = 0.1 at the start
        self.convs = nn.ModuleList(nn.Linear(d, d, bias=False) for _ in range(layers))  # W_g of eq. 5
        self.norm = nn.LayerNorm(d)
        self.token_rate_hz = token_rate_hz
        self.dynamics = nn.ModuleList(Dynamics.from_mjcf(x, torch.float32) for x in mjcf)
        self.mujoco = [compile_mjcf(x) for x in mjcf]  # the same inertia from MuJoCo itself (the CPU fast path)
        self.mujoco_data = [mujoco.MjData(m) for m in self.mujoco]
        masks = torch.zeros(len(mjcf), joints, joints)
        for k, model in enumerate(self.mujoco):
            links = topology(model)
            masks[k, : len(links), : len(links)] = torch.from_numpy(links)
        self.register_buffer("topology", masks, persistent=False)  # (files, J, J), derived from mjcf
        self.topology_numpy = masks.numpy().copy()  # the same, for the CPU path
        for dyn in self.dynamics:
            for name, buf in list(dyn.named_buffers()):
                dyn.register_buffer(name, buf, persistent=False)  # derived from mjcf, not learned

    def mass_matrices(self, k: int, q: torch.Tensor) -> torch.Tensor:
        """M(q) (..., n, n) of file ``k``'s mechanism: MuJoCo's on a CPU (``_mujoco_mass``), the
        torch ``Dynamics``' elsewhere, on the device. Both agree to round-off (tests)."""
        if q.device.type != "cpu":
            return self.dynamics[k].mass_matrix(q)
        return torch.from_numpy(self._mujoco_mass(k, q.numpy())).to(q.dtype)

    def _mujoco_mass(self, k: int, q: np.ndarray) -> np.ndarray:
        """q (..., n) -> M(q) (..., n, n), float64, from MuJoCo (``mj_makeM``, ~3 µs a state, 5–20x
        faster than the batched torch ``Dynamics``, whose hundreds of small operations dominated a
        batch-1 prediction). The coupling needs no gradient, so this serves training too."""
        model, data = self.mujoco[k], self.mujoco_data[k]
        states = q.reshape(-1, q.shape[-1])
        out = np.empty((len(states), model.nv, model.nv))
        for i, state in enumerate(states):
            data.qpos[:] = state
            mujoco.mj_kinematics(model, data)
            mujoco.mj_comPos(model, data)
            mujoco.mj_makeM(model, data)
            mujoco.mj_fullM(model, data, out[i])
        return out.reshape(*q.shape, model.nv)

    @torch.no_grad()
    def coupling(self, q: torch.Tensor, files: torch.Tensor) -> torch.Tensor:
        """q (B, N, J) measured angles at the tokens' last frames -> mask ⊙ C(q), (B, N, J, J).
        On a CPU all of it is numpy on MuJoCo's inertia (a dozen array operations, not ~20 torch
        ones at a few µs each in a batch-1 prediction), in q's dtype as the torch path."""
        if q.device.type == "cpu":
            return torch.from_numpy(self._coupling_numpy(q.numpy(), files.numpy()))
        B, N, J = q.shape
        out = q.new_zeros(B, N, J, J)
        for k, dyn in enumerate(self.dynamics):
            rows = torch.nonzero(files == k).squeeze(1)
            if len(rows):
                n = dyn.nv
                M = dyn.mass_matrix(q[rows, :, :n])  # (b, N, n, n)
                diag = torch.diagonal(M, dim1=-2, dim2=-1).clamp_min(1e-12).sqrt()
                out[rows, :, :n, :n] = M.abs() / (diag.unsqueeze(-1) * diag.unsqueeze(-2))  # |M_ij| / sqrt(M_ii M_jj)
        return out * self.topology[files].unsqueeze(1)

    def _coupling_numpy(self, q: np.ndarray, files: np.ndarray) -> np.ndarray:
        B, N, J = q.shape
        if len(self.mujoco) == 1 and self.mujoco[0].nv == J:  # one mechanism, no padding: no row bookkeeping
            return self._normalized(self._mujoco_mass(0, q).astype(q.dtype)) * self.topology_numpy[0]
        out = np.zeros((B, N, J, J), q.dtype)
        for k in set(files.tolist()):
            rows, n = np.flatnonzero(files == k), self.mujoco[k].nv
            out[rows, :, :n, :n] = self._normalized(self._mujoco_mass(k, q[rows, :, :n]).astype(q.dtype))  # (b, N, n, n)
        return out * self.topology_numpy[files][:, None]

    @staticmethod
    def _normalized(M: np.ndarray) -> np.ndarray:
        """|M_ij| / sqrt(M_ii M_jj), with torch's float32 sqrt as on the device path and in every
        trained cell (it differs from numpy's correctly rounded one in the last bit for ~20 % of inputs)."""
        diag = torch.from_numpy(np.maximum(M.diagonal(axis1=-2, axis2=-1), 1e-12)).sqrt().numpy()
        return np.abs(M) / (diag[..., :, None] * diag[..., None, :])

    def adjacency(self, q: torch.Tensor, files: torch.Tensor) -> torch.Tensor:
        """q (B, N, J) -> normalized adjacency (B, N, J, J) of eq. 5–6."""
        if inference.numpy_paths_on() and q.device.type == "cpu" and not torch.is_grad_enabled():
            return torch.from_numpy(inference.adjacency(self, q.numpy(), files.numpy()))  # evaluation and prediction asked for it
        links = self.topology[0] if len(self.dynamics) == 1 else self.topology[files].unsqueeze(1)
        A = self.coupling(q, files) + F.softplus(self.base) * links
        eye = torch.eye(A.shape[-1], dtype=A.dtype, device=A.device)
        delta = A - torch.cat([A[:, :1], A[:, :-1]], 1)  # eq. 6: change since the previous token
        A = A * (1 + torch.tanh(self.gain * delta * self.token_rate_hz)) + eye  # modulated, ≥ 0, with self-loops
        scale = A.sum(-1).rsqrt()  # (B, N, J), degree ≥ 1
        return scale.unsqueeze(-1) * A * scale.unsqueeze(-2)

    def forward(self, h: torch.Tensor, q: torch.Tensor, files: torch.Tensor) -> torch.Tensor:
        """h (B, J, N, d) tokens, q (B, N, J) angles at the tokens' last frames -> (B, J, N, d)."""
        A = self.adjacency(q, files)  # (B, N, J, J)
        z = h
        for conv in self.convs:
            z = F.gelu(
                (A @ conv(z).transpose(1, 2)).transpose(1, 2)
            )  # eq. 5, independently at every token time (einsum "bnij,bjnd->bind", without its parsing)
        return self.norm(h + z)  # residual fusion of Z with H
