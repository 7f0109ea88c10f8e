"""Differentiable rigid-body dynamics in torch, built from a compiled MuJoCo model.

``Dynamics.from_mjcf(text)`` copies the kinematic and inertial tree of a model with hinge and
slide joints into buffers and evaluates, batched over any leading axes and differentiably in
``q`` and ``q̇``, the terms of MuJoCo's equation of motion

    (M(q) + h·D) q̈ = τ + f_passive(q, q̇) + J(q)ᵀλ − c(q, q̇)

``mass_matrix`` (= ``mj_fullM``), ``bias`` (= ``qfrc_bias``), ``passive`` (= ``qfrc_passive``),
``loop_residual`` (= the equality rows of ``efc_pos`` and ``efc_J``), ``loop_jacobian`` (its J)
and ``null_basis`` (an orthonormal basis of the loop-consistent velocities, J N = 0).
``implicit_damping`` is the D of the integrator's (M + h·D) (implicit, implicitfast and Euler's
implicit damping).

Everything is expressed in world coordinates about the world origin (MuJoCo uses the subtree
centre of mass; the results are the same up to round-off). Spatial vectors are [angular; linear],
(..., 6):

    kinematics (as ``ForwardKinematics``): body b with parent p, joints applied in order
        R_b = R_p·R(body_quat_b), x_b = x_p + R_p·body_pos_b, hinge j: rotate about its anchor
    joint j's motion subspace (MuJoCo's cdof), axis a_j = R·jnt_axis_j, anchor p_j:
        hinge  S_j = [a_j; p_j × a_j]        slide  S_j = [0; a_j]
    body inertia about the origin, com c_b = x_b + R_b·ipos_b, I_c = R_i diag(I) R_iᵀ with
    R_i = R_b·R(iquat_b):
        I6_b = [[I_c + m [c]ₓ[c]ₓᵀ, m [c]ₓ], [m [c]ₓᵀ, m·1]]

Mass matrix (composite rigid body): Ic_b = I6_b + Σ_children Ic, and for dofs i, j whose bodies
are ancestor-or-self of each other

    M_ij = S_iᵀ · Ic_body(j) · S_j   (body(i) ancestor of body(j)),   M_ii += armature_i

Bias (recursive Newton–Euler with q̈ = 0, gravity as a base acceleration −g):

    v_b = v_p + Σ_j S_j q̇_j,   a_b = a_p + Σ_j (v_(up to j) ×ₘ S_j) q̇_j,   a_0 = [0; −g]
    f_b = I6_b a_b + v_b ×* (I6_b v_b),   F_b = f_b + Σ_children F,   c_j = S_jᵀ F_body(j)

    with [w; v] ×ₘ [m; n] = [w×m; w×n + v×m],  [w; v] ×* [n; f] = [w×n + v×f; w×f]

Passive: f_passive = −k ⊙ (q − q_spring) − d ⊙ q̇ (joint stiffness and damping). Models whose
passive force has any other nonzero part (gravity compensation, fluid forces, tendon springs or
dampers, polynomial stiffness/damping, spring yield, flexes) are refused with a ``UserError``
rather than modelled partially, as are joints other than hinge and slide.

Loop closures: every active ``connect`` gives 3 rows, the translational Jacobian of its two
anchor points, J = Jp(p1, body1) − Jp(p2, body2), column j = S_j,lin + S_j,ang × p on the chain
of the body. Every ``weld`` adds 3 rotation rows 0.5·s·(e_w·1 − [e_v]ₓ)·R2ᵀ(Jr1 − Jr2), with
e = q2⁻¹ ⊗ q1 ⊗ relpose the orientation error quaternion and s the torquescale — MuJoCo's
formula, with e's sign chosen so that e_w ≥ 0 (MuJoCo's sign follows its quaternion arithmetic,
so a weld's rotation rows may have the opposite sign there).

``null_basis(q)``: the right singular vectors of J(q) past its rank. The rank is decided once,
at the home pose (a keyframe named ``home``, else ``qpos0`` clipped to the joint ranges), with
the tolerance of the simulator's ``mobility``, so the shape (..., nv, nv − rank) is
fixed. The basis is computed without gradient (it is only unique up to a rotation, and nothing
downstream needs its derivative); a residual projected on it stays differentiable in q through
M, c and f_passive.
"""

from __future__ import annotations

import mujoco
import numpy as np
import torch
from torch import nn

from hybridmech.core.errors import UserError
from hybridmech.learn.kinematics import _quat_to_mat, compile_mjcf, matrix_to_quat, walk

RANK_TOL = 1e-8  # relative singular-value tolerance of the loop Jacobian's rank (as sim.mechanism)
_HINGE, _SLIDE = int(mujoco.mjtJoint.mjJNT_HINGE), int(mujoco.mjtJoint.mjJNT_SLIDE)
_CONNECT, _WELD = int(mujoco.mjtEq.mjEQ_CONNECT), int(mujoco.mjtEq.mjEQ_WELD)


def _refuse_unsupported(model: mujoco.MjModel) -> None:
    """UserError in one line for the first joint, equality or passive force this module does not model."""
    for j in range(model.njnt):
        if int(model.jnt_type[j]) not in (_HINGE, _SLIDE):
            kind = mujoco.mjtJoint(int(model.jnt_type[j])).name.removeprefix("mjJNT_").lower()
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint {j}"
            raise UserError(f"joint '{name}' is a {kind} joint; the torch dynamics supports hinge and slide joints only")
    for e in range(model.neq):
        if model.eq_active0[e] and int(model.eq_type[e]) not in (_CONNECT, _WELD):
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_EQUALITY, e) or f"equality {e}"
            raise UserError(f"equality '{name}' is not a connect or weld; the torch dynamics supports those only")
    unmodelled = {
        "gravity compensation (body gravcomp)": model.body_gravcomp,
        "fluid forces (option density/viscosity)": [model.opt.density, model.opt.viscosity],
        "tendon stiffness/damping": np.concatenate([model.tendon_stiffness.ravel(), model.tendon_damping.ravel()]),
        "polynomial joint stiffness/damping": np.concatenate([model.jnt_stiffnesspoly.ravel(), model.dof_dampingpoly.ravel()]),
        "joint spring yield": model.jnt_springyield,
        "flex bodies": [model.nflex],
    }
    for what, values in unmodelled.items():
        if np.any(np.asarray(values, dtype=np.float64) != 0):
            raise UserError(f"the model has {what}, which the torch dynamics does not model; remove it to use the physics residual")


def _skew(v: torch.Tensor) -> torch.Tensor:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    x, y, z = v.unbind(-1)
    zero = torch.zeros_like(x)
    return torch.stack([torch.stack([zero, -z, y], -1), torch.stack([z, zero, -x], -1), torch.stack([-y, x, zero], -1)], -2)


def _cross_motion(v: torch.Tensor, m: torch.Tensor) -> torch.Tensor:
    """Spatial motion cross product v ×ₘ m, both (..., 6)."""
    w, lin = v[..., :3], v[..., 3:]
    cross = lambda a, b: torch.linalg.cross(a, b, dim=-1)  # noqa: E731
    return torch.cat([cross(w, m[..., :3]), cross(w, m[..., 3:]) + cross(lin, m[..., :3])], -1)


def _cross_force(v: torch.Tensor, f: torch.Tensor) -> torch.Tensor:
    """Spatial force cross product v ×* f, both (..., 6)."""
    w, lin = v[..., :3], v[..., 3:]
    cross = lambda a, b: torch.linalg.cross(a, b, dim=-1)  # noqa: E731
    return torch.cat([cross(w, f[..., :3]) + cross(lin, f[..., 3:]), cross(w, f[..., 3:])], -1)


def _home_pose(model: mujoco.MjModel) -> np.ndarray:
    for k in range(model.nkey):
        if mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_KEY, k) == "home":
            return model.key_qpos[k].copy()
    q = model.qpos0.copy()
    limited = model.jnt_limited.astype(bool)
    q[limited] = np.clip(q[limited], model.jnt_range[limited, 0], model.jnt_range[limited, 1])
    return q


class Dynamics(nn.Module):
    """Rigid-body dynamics of one compiled model (module docstring); differentiable in q and q̇."""

    def __init__(self, model: mujoco.MjModel, dtype: torch.dtype = torch.float64, home: np.ndarray | None = None):
        super().__init__()
        _refuse_unsupported(model)
        self.nbody, self.nv = model.nbody, model.nv
        self.body_parent = [int(p) for p in model.body_parentid]
        self.body_children = [[c for c in range(1, model.nbody) if model.body_parentid[c] == b] for b in range(model.nbody)]
        self.body_joints = [list(range(model.body_jntadr[b], model.body_jntadr[b] + model.body_jntnum[b])) for b in range(model.nbody)]
        self.jnt_is_hinge = [int(t) == _HINGE for t in model.jnt_type]
        self.jnt_dof = [int(a) for a in model.jnt_dofadr]  # == jnt_qposadr for hinge/slide-only models
        self.dof_body = [int(b) for b in model.dof_bodyid]
        self.site_body = [int(b) for b in model.site_bodyid]
        # buffers are made in float64 (the rank below is decided there) and cast to dtype at the end
        t = lambda a: torch.as_tensor(np.asarray(a, dtype=np.float64))  # noqa: E731
        rot = lambda quats: t(np.stack([_quat_to_mat(q) for q in quats]) if len(quats) else np.zeros((0, 3, 3)))  # noqa: E731
        self.register_buffer("body_pos", t(model.body_pos))  # (nbody, 3) offset in the parent frame
        self.register_buffer("body_rot", rot(model.body_quat))  # (nbody, 3, 3)
        self.register_buffer("body_ipos", t(model.body_ipos))  # (nbody, 3) centre of mass in the body frame
        self.register_buffer("body_irot", rot(model.body_iquat))  # (nbody, 3, 3) principal axes in the body frame
        self.register_buffer("body_mass", t(model.body_mass))  # (nbody,)
        self.register_buffer("body_inertia", t(model.body_inertia))  # (nbody, 3) principal moments
        self.register_buffer("jnt_pos", t(model.jnt_pos))  # (njnt, 3) anchor in the body frame
        self.register_buffer("jnt_axis", t(model.jnt_axis))  # (njnt, 3) unit axis in the body frame
        self.register_buffer("jnt_skew", _skew(t(model.jnt_axis)) if model.njnt else torch.zeros(0, 3, 3, dtype=torch.float64))
        self.register_buffer("qpos0", t(model.qpos0))  # (nq,)
        self.register_buffer("site_pos", t(model.site_pos))  # (nsite, 3)
        self.register_buffer("site_rot", rot(model.site_quat))  # (nsite, 3, 3)
        self.register_buffer("armature", t(model.dof_armature))  # (nv,)
        disabled = int(model.opt.disableflags)
        off = lambda flag: bool(disabled & int(flag))  # noqa: E731
        self.register_buffer("damping", t(model.dof_damping) * (0.0 if off(mujoco.mjtDisableBit.mjDSBL_DAMPER) else 1.0))  # (nv,)
        stiffness = t([model.jnt_stiffness[j] for j in np.argsort(self.jnt_dof)]) if model.njnt else t(np.zeros(0))
        self.register_buffer("stiffness", stiffness * (0.0 if off(mujoco.mjtDisableBit.mjDSBL_SPRING) else 1.0))  # (nv,)
        self.register_buffer("springref", t(model.qpos_spring))  # (nq,)
        self.register_buffer("gravity", t(model.opt.gravity) * (0.0 if off(mujoco.mjtDisableBit.mjDSBL_GRAVITY) else 1.0))
        self.register_buffer("timestep", t(model.opt.timestep))
        # D of the integrator's (M + h·D): implicit and implicitfast always, Euler unless eulerdamp is off
        integrator = int(model.opt.integrator)
        implicit = integrator in (int(mujoco.mjtIntegrator.mjINT_IMPLICIT), int(mujoco.mjtIntegrator.mjINT_IMPLICITFAST)) or (
            integrator == int(mujoco.mjtIntegrator.mjINT_EULER) and not off(mujoco.mjtDisableBit.mjDSBL_EULERDAMP)
        )
        self.register_buffer("implicit_damping", self.damping * (1.0 if implicit else 0.0))
        # ancestor[b, c]: body b is c or one of its ancestors; dof pairs coupled in M follow from it
        ancestor = np.zeros((model.nbody, model.nbody), dtype=bool)
        for c in range(model.nbody):
            b = c
            while True:
                ancestor[b, c] = True
                if b == 0:
                    break
                b = int(model.body_parentid[b])
        self.register_buffer("dof_coupled", torch.as_tensor(ancestor[np.ix_(self.dof_body, self.dof_body)]))  # (nv, nv)
        self.register_buffer("body_chain", torch.as_tensor(ancestor[self.dof_body].T.copy()))  # (nbody, nv) dofs moving each body
        self._collect_equalities(model, t, rot)
        with torch.no_grad():
            jac = self.loop_jacobian(t(_home_pose(model) if home is None else home))
        sv = torch.linalg.svdvals(jac) if jac.shape[0] else torch.zeros(0, dtype=torch.float64)
        self.rank = int((sv > RANK_TOL * max(float(sv.max()) if len(sv) else 0.0, 1.0)).sum())
        self.to(dtype)

    @classmethod
    def from_mjcf(cls, text: str, dtype: torch.dtype = torch.float64, home: np.ndarray | None = None) -> Dynamics:
        """The dynamics of one configuration's MJCF text (``compile_mjcf``)."""
        return cls(compile_mjcf(text), dtype, home)

    def _collect_equalities(self, model: mujoco.MjModel, t, rot) -> None:
        """The active connect/weld equalities as (kind, object kind, ids) plus their anchor data."""
        self.equalities: list[tuple[int, bool, int, int]] = []  # (eq type, uses sites, obj1, obj2)
        anchors1, anchors2, relrots, scales = [], [], [], []
        for e in range(model.neq):
            if not model.eq_active0[e]:
                continue
            sites = int(model.eq_objtype[e]) == int(mujoco.mjtObj.mjOBJ_SITE)
            kind, data = int(model.eq_type[e]), model.eq_data[e]
            self.equalities.append((kind, sites, int(model.eq_obj1id[e]), int(model.eq_obj2id[e])))
            # body semantic: connect anchors are data[0:3] on body1 and data[3:6] on body2; a weld's are swapped
            a1, a2 = (data[0:3], data[3:6]) if kind == _CONNECT else (data[3:6], data[0:3])
            anchors1.append(a1)
            anchors2.append(a2)
            relrots.append(data[6:10] if kind == _WELD else np.array([1.0, 0, 0, 0]))
            scales.append(data[10] if kind == _WELD else 1.0)
        self.register_buffer("eq_anchor1", t(np.reshape(anchors1, (-1, 3))))  # (neq, 3)
        self.register_buffer("eq_anchor2", t(np.reshape(anchors2, (-1, 3))))
        self.register_buffer("eq_relrot", rot(relrots))  # (neq, 3, 3) weld relpose
        self.register_buffer("eq_torquescale", t(scales))  # (neq,)

    # -----------------------------------------------------------------------------------------
    # kinematics

    def tree(self, q: torch.Tensor) -> dict[str, torch.Tensor]:
        """q (..., nq) -> {"body_pos" (..., nbody, 3), "body_rot" (..., nbody, 3, 3), "motion"
        (..., nv, 6) the joints' motion subspaces S_j about the world origin, "sites" (..., nsite, 3)}."""
        lead = q.shape[:-1]
        body_pos, body_rot, anchors, axes = walk(self, q, self.jnt_dof)
        motion = [None] * self.nv
        for j, (anchor, axis) in enumerate(zip(anchors, axes, strict=True)):
            if self.jnt_is_hinge[j]:
                motion[self.jnt_dof[j]] = torch.cat([axis, torch.linalg.cross(anchor, axis, dim=-1)], -1)
            else:
                motion[self.jnt_dof[j]] = torch.cat([torch.zeros_like(axis), axis], -1)
        sites = body_pos[..., self.site_body, :] + torch.einsum("...sij,sj->...si", body_rot[..., self.site_body, :, :], self.site_pos)
        return {
            "body_pos": body_pos,
            "body_rot": body_rot,
            "motion": torch.stack(motion, -2) if self.nv else q.new_zeros(*lead, 0, 6),
            "sites": sites,
        }

    def _spatial_inertia(self, tree: dict[str, torch.Tensor]) -> torch.Tensor:
        """(..., nbody, 6, 6) each body's spatial inertia about the world origin, in world axes."""
        rot = tree["body_rot"]
        com = tree["body_pos"] + torch.einsum("...bij,bj->...bi", rot, self.body_ipos)  # (..., nbody, 3)
        principal = rot @ self.body_irot  # (..., nbody, 3, 3)
        inertia_com = principal @ (self.body_inertia[..., None] * principal.transpose(-1, -2))  # R diag(I) Rᵀ
        mass = self.body_mass[:, None, None]
        cx = _skew(com)
        upper = torch.cat([inertia_com + mass * (cx @ cx.transpose(-1, -2)), mass * cx], -1)
        eye = torch.eye(3, dtype=rot.dtype, device=rot.device)
        lower = torch.cat([mass * cx.transpose(-1, -2), mass * eye.expand_as(cx)], -1)
        return torch.cat([upper, lower], -2)

    # -----------------------------------------------------------------------------------------
    # equation of motion

    def mass_matrix(self, q: torch.Tensor, tree: dict | None = None) -> torch.Tensor:
        """M(q) (..., nv, nv), armature included (= ``mj_fullM``): composite rigid bodies."""
        tree = tree or self.tree(q)
        body_inertia = self._spatial_inertia(tree)
        composite = list(body_inertia.unbind(-3))
        for b in range(self.nbody - 1, 0, -1):  # children have larger ids than their parents
            if self.body_children[b]:
                composite[b] = composite[b] + sum(composite[c] for c in self.body_children[b])
        motion = tree["motion"]  # (..., nv, 6)
        force = torch.einsum("...jab,...jb->...ja", torch.stack([composite[b] for b in self.dof_body], -3), motion)  # Ic S_j
        inner = torch.einsum("...ia,...ja->...ij", motion, force)  # S_iᵀ Ic_body(j) S_j
        mass = torch.where(self.dof_coupled, inner, torch.where(self.dof_coupled.T, inner.transpose(-1, -2), torch.zeros_like(inner)))
        return mass + torch.diag_embed(self.armature.expand(*mass.shape[:-2], self.nv))

    def bias(self, q: torch.Tensor, qd: torch.Tensor, tree: dict | None = None) -> torch.Tensor:
        """c(q, q̇) (..., nv) = ``qfrc_bias``: gravity, Coriolis and centrifugal forces (RNE, q̈ = 0)."""
        tree = tree or self.tree(q)
        body_inertia = self._spatial_inertia(tree).unbind(-3)
        motion = tree["motion"].unbind(-2)
        lead = torch.broadcast_shapes(q.shape[:-1], qd.shape[:-1])
        vel = [qd.new_zeros(*lead, 6)]
        acc = [torch.cat([qd.new_zeros(3), -self.gravity]).expand(*lead, 6)]
        for b in range(1, self.nbody):
            v, a = vel[self.body_parent[b]], acc[self.body_parent[b]]
            for j in self.body_joints[b]:
                d = self.jnt_dof[j]
                v = v + motion[d] * qd[..., d, None]
                a = a + _cross_motion(v, motion[d]) * qd[..., d, None]  # Ṡ_j q̇_j, S_j carried by the velocity so far
            vel.append(v)
            acc.append(a)
        force = [None] + [body_inertia[b] @ acc[b][..., None] for b in range(1, self.nbody)]
        force = [None] + [force[b][..., 0] + _cross_force(vel[b], (body_inertia[b] @ vel[b][..., None])[..., 0]) for b in range(1, self.nbody)]
        for b in range(self.nbody - 1, 0, -1):
            if self.body_children[b]:
                force[b] = force[b] + sum(force[c] for c in self.body_children[b])
        if not self.nv:
            return qd.new_zeros(*lead, 0)
        return torch.stack([(motion[d] * force[self.dof_body[d]]).sum(-1) for d in range(self.nv)], -1)

    def passive(self, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        """f_passive (..., nv) = ``qfrc_passive`` of joint springs and dampers: −k(q − q_spring) − d q̇."""
        return -self.stiffness * (q - self.springref) - self.damping * qd

    # -----------------------------------------------------------------------------------------
    # loop closures

    def _point_jacobians(self, tree: dict, point: torch.Tensor, body: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Translational and rotational Jacobians (..., 3, nv) of a world point fixed to ``body``."""
        motion = tree["motion"]  # (..., nv, 6)
        chain = self.body_chain[body]  # (nv,) dofs that move the body
        angular = motion[..., :3]
        linear = motion[..., 3:] + torch.linalg.cross(angular, point[..., None, :].expand_as(angular), dim=-1)  # v_p = v_O + ω × p
        zero = torch.zeros_like(linear)
        return torch.where(chain[:, None], linear, zero).transpose(-1, -2), torch.where(chain[:, None], angular, zero).transpose(-1, -2)

    def loop_jacobian(self, q: torch.Tensor) -> torch.Tensor:
        """J(q) (..., C, nv): 3 rows per active connect, 6 per weld (module docstring), in model order."""
        return self.loop_residual(q)[1]

    def loop_residual(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(r (..., C), J (..., C, nv)): the constraint violation of every active loop closure at
        q, the rows of J in the same order: MuJoCo's ``efc_pos``. A connect's rows are p1 − p2 (m);
        a weld's add s·e_v, the vector part of its orientation error quaternion (e_w ≥ 0, so their
        sign may be MuJoCo's opposite, as J's). r is differentiable in q."""
        tree = self.tree(q)
        residual, rows = [], []
        for e, (kind, sites, obj1, obj2) in enumerate(self.equalities):
            frames = []
            for obj, anchor in ((obj1, self.eq_anchor1[e]), (obj2, self.eq_anchor2[e])):
                body = self.site_body[obj] if sites else obj
                body_rot = tree["body_rot"][..., body, :, :]
                if sites:
                    point, frame = tree["sites"][..., obj, :], body_rot @ self.site_rot[obj]
                else:
                    point, frame = tree["body_pos"][..., body, :] + torch.einsum("...ij,j->...i", body_rot, anchor), body_rot
                frames.append((body, point, frame))
            (body1, point1, frame1), (body2, point2, frame2) = frames
            jp1, jr1 = self._point_jacobians(tree, point1, body1)
            jp2, jr2 = self._point_jacobians(tree, point2, body2)
            residual.append(point1 - point2)
            rows.append(jp1 - jp2)
            if kind == _WELD:
                target = frame1 if sites else frame1 @ self.eq_relrot[e]
                error = matrix_to_quat(frame2.transpose(-1, -2) @ target)  # e = q2⁻¹ q1 relpose, e_w ≥ 0
                eye = torch.eye(3, dtype=q.dtype, device=q.device)
                mix = error[..., :1, None] * eye - _skew(error[..., 1:])
                residual.append(self.eq_torquescale[e] * error[..., 1:])
                rows.append(0.5 * self.eq_torquescale[e] * (mix @ frame2.transpose(-1, -2) @ (jr1 - jr2)))
        if not rows:
            return q.new_zeros(*q.shape[:-1], 0), q.new_zeros(*q.shape[:-1], 0, self.nv)
        return torch.cat(residual, -1), torch.cat(rows, -2)

    def null_basis(self, q: torch.Tensor) -> torch.Tensor:
        """N(q) (..., nv, nv − rank): orthonormal, J(q) N = 0; computed without gradient."""
        with torch.no_grad():
            jac = self.loop_jacobian(q.detach())
            if not jac.shape[-2]:
                return torch.eye(self.nv, dtype=q.dtype, device=q.device).expand(*q.shape[:-1], self.nv, self.nv)
            _, _, vh = torch.linalg.svd(jac, full_matrices=True)
            return vh[..., self.rank :, :].transpose(-1, -2)
