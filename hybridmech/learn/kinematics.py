"""Differentiable forward kinematics in torch, built from a compiled MuJoCo model.

``ForwardKinematics(model)`` copies the kinematic tree of an ``MjModel`` (body offsets, joint
anchors and axes, site offsets) into buffers and evaluates, for joint angles ``q`` of shape
(..., nq), the world positions of every joint anchor, every site (end effector, loop-closure
sites) and the end-effector orientation, batched over any leading axes (batch, time).

It follows ``mj_kinematics`` step by step, with rotation matrices instead of quaternions:

    body b with parent p:   R_b = R_p · R(body_quat_b),   x_b = x_p + R_p · body_pos_b
    hinge j of body b:      anchor = x_b + R_b · jnt_pos_j,  R_b ← R_b · Rot(axis_j, q_j − qpos0_j),
                            x_b ← anchor − R_b · jnt_pos_j  (the anchor stays put)
    slide j of body b:      anchor = x_b + R_b · jnt_pos_j,  x_b ← x_b + R_b · axis_j (q_j − qpos0_j)
    site s of body b:       x_s = x_b + R_b · site_pos_s,  R_s = R_b · R(site_quat_s)

so it agrees with MuJoCo to round-off (tests: 1e-10 m in float64, 1e-5 m in float32).

``compile_mjcf`` is the one place in ``learn`` that compiles a configuration's MJCF text (stored
in datasets and checkpoints); ``ForwardKinematics.from_mjcf`` builds the kinematics from it.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from torch import nn

from hybridmech.core.errors import UserError

EE_SITE = "ee"


def compile_mjcf(text: str) -> mujoco.MjModel:
    """The compiled model of one configuration's MJCF text (as a dataset or checkpoint stores it)."""
    try:
        return mujoco.MjModel.from_xml_string(text)
    except ValueError as exc:
        reason = str(exc).strip().splitlines()[0][:160] if str(exc).strip() else "no reason given"
        raise UserError(f"a configuration's MJCF does not compile ({reason}); regenerate the dataset or retrain") from None


def _quat_to_mat(quat: np.ndarray) -> np.ndarray:
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)


def _skew(axis: torch.Tensor) -> torch.Tensor:
    """(3,) -> (3, 3) cross-product matrix."""
    x, y, z = axis.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([torch.stack([zero, -z, y]), torch.stack([z, zero, -x]), torch.stack([-y, x, zero])])


def matrix_to_quat(mat: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrices -> (..., 4) unit quaternions (w, x, y, z) with w ≥ 0."""
    m = mat
    trace = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    # Four candidate formulas, each well conditioned where its component is the largest.
    candidates = torch.stack(
        [
            torch.stack([1 + trace, m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1]], -1),
            torch.stack(
                [
                    m[..., 2, 1] - m[..., 1, 2],
                    1 + m[..., 0, 0] - m[..., 1, 1] - m[..., 2, 2],
                    m[..., 0, 1] + m[..., 1, 0],
                    m[..., 0, 2] + m[..., 2, 0],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 0, 2] - m[..., 2, 0],
                    m[..., 0, 1] + m[..., 1, 0],
                    1 - m[..., 0, 0] + m[..., 1, 1] - m[..., 2, 2],
                    m[..., 1, 2] + m[..., 2, 1],
                ],
                -1,
            ),
            torch.stack(
                [
                    m[..., 1, 0] - m[..., 0, 1],
                    m[..., 0, 2] + m[..., 2, 0],
                    m[..., 1, 2] + m[..., 2, 1],
                    1 - m[..., 0, 0] - m[..., 1, 1] + m[..., 2, 2],
                ],
                -1,
            ),
        ],
        -2,
    )  # (..., 4 candidates, 4)
    diag = torch.stack([trace, m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]], -1)
    best = diag.argmax(-1, keepdim=True)  # (..., 1)
    quat = torch.gather(candidates, -2, best.unsqueeze(-1).expand(*best.shape[:-1], 1, 4)).squeeze(-2)
    quat = quat / quat.norm(dim=-1, keepdim=True)
    return torch.where(quat[..., :1] < 0, -quat, quat)


def walk(tree, q: torch.Tensor, joint_q: list[int]) -> tuple[torch.Tensor, torch.Tensor, list, list]:
    """The kinematic tree at q (..., nq), body by body from the world: every body's position
    (..., nbody, 3) and rotation (..., nbody, 3, 3), and each joint's world anchor and axis before
    its own motion (lists over joints). ``tree`` holds the buffers (``ForwardKinematics`` or
    ``dynamics.Dynamics``), ``joint_q`` each joint's coordinate: the one walk both serve."""
    lead = q.shape[:-1]
    eye = torch.eye(3, dtype=q.dtype, device=q.device)
    pos = [q.new_zeros(*lead, 3)]  # world body
    rot = [eye.expand(*lead, 3, 3)]
    anchors: list[torch.Tensor | None] = [None] * len(joint_q)
    axes: list[torch.Tensor | None] = [None] * len(joint_q)
    angle = q - tree.qpos0
    for b in range(1, tree.nbody):
        p = tree.body_parent[b]
        x = pos[p] + torch.einsum("...ij,j->...i", rot[p], tree.body_pos[b])
        r = rot[p] @ tree.body_rot[b]
        for j in tree.body_joints[b]:
            theta = angle[..., joint_q[j]]
            anchor = x + torch.einsum("...ij,j->...i", r, tree.jnt_pos[j])
            axis = torch.einsum("...ij,j->...i", r, tree.jnt_axis[j])  # unchanged by its own rotation
            anchors[j], axes[j] = anchor, axis
            if tree.jnt_is_hinge[j]:
                k = tree.jnt_skew[j]
                s, c = torch.sin(theta)[..., None, None], torch.cos(theta)[..., None, None]
                r = r @ (eye + s * k + (1 - c) * (k @ k))  # Rodrigues' formula in the body frame
                x = anchor - torch.einsum("...ij,j->...i", r, tree.jnt_pos[j])
            else:
                x = x + axis * theta[..., None]
        pos.append(x)
        rot.append(r)
    return torch.stack(pos, -2), torch.stack(rot, -3), anchors, axes


class ForwardKinematics(nn.Module):
    """Forward kinematics of one compiled model; every output is differentiable in ``q``."""

    def __init__(self, model: mujoco.MjModel, dtype: torch.dtype = torch.float64):
        super().__init__()
        if model.nq != model.nv or any(int(t) not in (int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)) for t in model.jnt_type):
            raise ValueError("ForwardKinematics supports hinge and slide joints only")
        self.nbody, self.njnt, self.nq = model.nbody, model.njnt, model.nq
        self.body_parent = [int(p) for p in model.body_parentid]
        # joints of each body in MuJoCo's order (applied one after the other)
        self.body_joints = [list(range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])) for b in range(model.nbody)]
        self.jnt_is_hinge = [int(t) == int(mujoco.mjtJoint.mjJNT_HINGE) for t in model.jnt_type]
        self.jnt_qposadr = [int(a) for a in model.jnt_qposadr]
        self.site_body = [int(b) for b in model.site_bodyid]
        self.site_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, s) or f"site{s}" for s in range(model.nsite)]
        self.joint_names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}" for j in range(model.njnt)]
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64), dtype=dtype)  # noqa: E731
        self.register_buffer("body_pos", t(model.body_pos))  # (nbody, 3) offset in the parent frame
        self.register_buffer("body_rot", t(np.stack([_quat_to_mat(q) for q in model.body_quat])))  # (nbody, 3, 3)
        self.register_buffer("jnt_pos", t(model.jnt_pos))  # (njnt, 3) anchor in the body frame
        self.register_buffer("jnt_axis", t(model.jnt_axis))  # (njnt, 3) unit axis in the body frame
        self.register_buffer("jnt_skew", torch.stack([_skew(a) for a in t(model.jnt_axis)]) if model.njnt else torch.zeros(0, 3, 3, dtype=dtype))
        self.register_buffer("qpos0", t(model.qpos0))  # (nq,)
        self.register_buffer("site_pos", t(model.site_pos))  # (nsite, 3)
        self.register_buffer(
            "site_rot", t(np.stack([_quat_to_mat(q) for q in model.site_quat])) if model.nsite else torch.zeros(0, 3, 3, dtype=dtype)
        )
        self.ee_site = self.site_names.index(EE_SITE) if EE_SITE in self.site_names else model.nsite - 1
        # loop-closure site pairs of the <connect> equalities that use sites
        self.loop_pairs: list[tuple[int, int]] = []
        for e in range(model.neq):
            if int(model.eq_type[e]) == int(mujoco.mjtEq.mjEQ_CONNECT) and int(model.eq_objtype[e]) == int(mujoco.mjtObj.mjOBJ_SITE):
                self.loop_pairs.append((int(model.eq_obj1id[e]), int(model.eq_obj2id[e])))

    @classmethod
    def from_mjcf(cls, text: str, dtype: torch.dtype = torch.float64) -> ForwardKinematics:
        """The kinematics of one configuration's MJCF text (``compile_mjcf``)."""
        return cls(compile_mjcf(text), dtype)

    def forward(self, q: torch.Tensor) -> dict[str, torch.Tensor]:
        """q (..., nq) -> {"body_pos" (..., nbody, 3), "body_rot" (..., nbody, 3, 3),
        "anchors" (..., njnt, 3), "sites" (..., nsite, 3), "site_rot" (..., nsite, 3, 3)}."""
        lead = q.shape[:-1]
        body_pos, body_rot, anchors, _ = walk(self, q, self.jnt_qposadr)
        site_body_rot = body_rot[..., self.site_body, :, :]
        sites = body_pos[..., self.site_body, :] + torch.einsum("...sij,sj->...si", site_body_rot, self.site_pos)
        return {
            "body_pos": body_pos,
            "body_rot": body_rot,
            "anchors": torch.stack(anchors, -2) if self.njnt else q.new_zeros(*lead, 0, 3),
            "sites": sites,
            "site_rot": site_body_rot @ self.site_rot,
        }

    def ee(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """End-effector position (..., 3) and orientation quaternion (..., 4), (w, x, y, z), w ≥ 0."""
        out = self.forward(q)
        return out["sites"][..., self.ee_site, :], matrix_to_quat(out["site_rot"][..., self.ee_site, :, :])

    def ee_pos(self, q: torch.Tensor) -> torch.Tensor:
        return self.forward(q)["sites"][..., self.ee_site, :]

    def loop_lever(self) -> float:
        """The gap one radian of joint error opens (m): the RMS, over the joints that move a loop
        closure's two sites apart, of ‖∂(site_a − site_b)/∂q_j‖ at ``qpos0``; 0 without loops."""
        if not self.loop_pairs:
            return 0.0

        def separation(q):  # (nq,) -> (L, 3)
            sites = self.forward(q)["sites"]
            return torch.stack([sites[i] - sites[k] for i, k in self.loop_pairs])

        jac = torch.autograd.functional.jacobian(separation, self.qpos0.detach().clone())  # (L, 3, nq)
        per_joint = jac.norm(dim=1)  # (L, nq)
        moving = per_joint[per_joint > 1e-9]
        return float(moving.pow(2).mean().sqrt()) if len(moving) else 0.0

    def loop_gaps(self, q: torch.Tensor, out: dict | None = None) -> torch.Tensor:
        """Distance between the two sites of every loop closure, (..., L) metres."""
        sites = (out or self.forward(q))["sites"]
        if not self.loop_pairs:
            return sites.new_zeros(*sites.shape[:-2], 0)
        a = torch.stack([sites[..., i, :] for i, _ in self.loop_pairs], -2)
        b = torch.stack([sites[..., k, :] for _, k in self.loop_pairs], -2)
        return (a - b).norm(dim=-1)
