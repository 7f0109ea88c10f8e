"""Dense M and the loop null-space basis N from a batch's derived fields, in numpy: the
feed-forward's model terms as the numpy loop computes them, operation for operation as
``native/fieldbus.c`` does."""

from __future__ import annotations

import mujoco
import numpy as np

from hybridmech.sim.linalg import cholesky_solve, gram
from hybridmech.sim.loops import point_pairs
from hybridmech.sim.mechanism import Mechanism


class LoopKinematics:
    """Dense M and the loop null-space basis N from a batch's derived fields, in numpy.

    The loop Jacobian of a world point p on body b is Σ over the joints j above b of
    axis_j × (p − anchor_j) (hinge) or axis_j (slide); MuJoCo already computed axes and anchors.
    """

    def __init__(self, mech: Mechanism):
        m = mech.model
        self.nv = m.nv
        data = mujoco.MjData(m)
        data.M[:] = np.arange(1, m.nC + 1)  # MuJoCo keeps M in nC entries (nM counts the full sparsity pattern)
        index = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, data, index)
        self.m_index = index.astype(int) - 1  # -1: structural zero
        self.act, self.passive = mech.actuated_dofs, mech.passive_dofs
        ancestors = np.zeros((m.nbody, m.njnt), bool)
        for b in range(m.nbody):
            body = b
            while body > 0:
                ancestors[b, m.jnt_bodyid == body] = True
                body = m.body_parentid[body]
        self.is_hinge = m.jnt_type == mujoco.mjtJoint.mjJNT_HINGE
        # per closing point pair: ((site or -1, body, anchor), (…)); a connect is one pair, a weld three
        self.points = point_pairs(m, mech.home)
        self.site_form = all(site >= 0 for ends in self.points for site, _, _ in ends)  # every loop closes between two sites
        # the loop Jacobian of each end is ±(Σ over the joints above it): first end +, second −
        self.end_signs = np.array(
            [sign * ancestors[body] for ends in self.points for sign, (_, body, _) in zip((1.0, -1.0), ends, strict=True)]
        ).reshape(-1, m.njnt)

    def dense_inertia(self, m_sparse: np.ndarray) -> np.ndarray:
        """(n, nv, nv) from MuJoCo's sparse M rows (n, nM)."""
        padded = np.concatenate([m_sparse, np.zeros((len(m_sparse), 1))], axis=1)
        return np.take(padded, self.m_index, axis=1)  # take, not fancy indexing: 4x faster

    def loop_points(self, site_xpos, xpos, xmat) -> list[tuple[np.ndarray, np.ndarray]]:
        out = []
        for ends in self.points:
            pts = []
            for site, body, anchor in ends:
                if site >= 0:
                    pts.append(site_xpos[:, site])
                else:  # xpos + xmat·anchor, summed in fieldbus.c's order
                    r = xmat[:, body].reshape(-1, 3, 3)
                    pts.append(xpos[:, body] + (r[:, :, 0] * anchor[0] + r[:, :, 1] * anchor[1] + r[:, :, 2] * anchor[2]))
            out.append(tuple(pts))
        return out

    def basis(self, site_xpos, xpos, xmat, xaxis, xanchor) -> np.ndarray:
        """(n, nv, na) null-space basis N at the sampled state."""
        n = len(xaxis)
        basis = np.zeros((n, self.nv, len(self.act)))
        basis[:, self.act, np.arange(len(self.act))] = 1.0
        if not self.points or not len(self.passive):
            return basis
        ends = np.stack([p for pair in self.loop_points(site_xpos, xpos, xmat) for p in pair], axis=1)  # (n, 2·loops, 3)
        d = ends[:, :, None, :] - xanchor[:, None]  # (n, ends, joints, 3)
        a = np.broadcast_to(xaxis[:, None], d.shape)
        lever = np.where(self.is_hinge[:, None], a[..., [1, 2, 0]] * d[..., [2, 0, 1]] - a[..., [2, 0, 1]] * d[..., [1, 2, 0]], a)
        lever *= self.end_signs[None, :, :, None]  # +1 / −1 on the joints above each end, 0 elsewhere
        jac = (lever[:, 0::2] + lever[:, 1::2]).transpose(0, 1, 3, 2).reshape(n, -1, self.nv)  # (n, 3·loops, nv)
        jp, ja = jac[:, :, self.passive], jac[:, :, self.act]
        basis[:, self.passive] = -cholesky_solve(gram(jp, jp), gram(jp, ja))
        return basis

    def feedforward_terms(self, sample: dict, inverse_dynamics: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Nᵀ(c − passive) (n, na) and, for inverse dynamics, Nᵀ M N (n, na, na) at the sampled
        fields (``fieldbus.SAMPLED``), every sum in fieldbus.c's order."""
        basis = self.basis(sample["site_xpos"], sample["xpos"], sample["xmat"], sample["xaxis"], sample["xanchor"])
        force = sample["qfrc_bias"] - sample["qfrc_passive"]
        bias = np.zeros(basis.shape[::2])
        for v in range(self.nv):
            bias += basis[:, v] * force[:, v, None]
        if not inverse_dynamics:
            return bias, None
        inertia = self.dense_inertia(sample["M"])
        mn = np.zeros(basis.shape)
        for u in range(self.nv):
            mn += inertia[:, :, u, None] * basis[:, None, u, :]
        reduced = np.zeros(basis.shape[:1] + basis.shape[2:] * 2)
        for v in range(self.nv):
            reduced += basis[:, v, :, None] * mn[:, v, None, :]
        return bias, reduced
