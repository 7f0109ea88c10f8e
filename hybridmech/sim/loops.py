"""Loop closures of a compiled model: their points, gaps, Jacobian, null space and assembly.

A loop is an active ``<connect>`` or ``<weld>`` equality, in either form (between two sites,
or two bodies and an anchor). A connect closes three translational rows; a weld also its
three rotational ones, so it removes up to six degrees of freedom. Other equalities (joint,
tendon, flex) close no kinematic loop; they count in the mobility, and a mechanism where they tie
joints together is refused at assembly (the controller drives loops only).
"""

from __future__ import annotations

import mujoco
import numpy as np

from hybridmech.sim import linalg

LOOP_TYPES = (int(mujoco.mjtEq.mjEQ_CONNECT), int(mujoco.mjtEq.mjEQ_WELD))  # ints: a numpy int is never `in` a tuple of enums
WELD_POINT_OFFSET = 0.1  # m: the two extra points a weld is represented by in the feed-forward


def loop_equalities(model: mujoco.MjModel) -> list[int]:
    """The equality ids that are loops (connect or weld), in model order."""
    return [e for e in range(model.neq) if int(model.eq_type[e]) in LOOP_TYPES]


def has_welds(model: mujoco.MjModel) -> bool:
    return any(model.eq_type[e] == mujoco.mjtEq.mjEQ_WELD for e in range(model.neq))


def _weld_frames(model, data, e):
    """(body1, point1, rotation1 · relative rotation, body2, point2, rotation2) of weld ``e``:
    MuJoCo's own definition (mj_instantiateEquality), checked against its efc_pos in tests."""
    a, b = model.eq_obj1id[e], model.eq_obj2id[e]
    if model.eq_objtype[e] == mujoco.mjtObj.mjOBJ_SITE:
        pa, pb = data.site_xpos[a].copy(), data.site_xpos[b].copy()
        ra, rb = data.site_xmat[a].reshape(3, 3).copy(), data.site_xmat[b].reshape(3, 3).copy()
        return model.site_bodyid[a], pa, ra, model.site_bodyid[b], pb, rb
    pa = data.xpos[a] + linalg.matmul(data.xmat[a].reshape(3, 3), model.eq_data[e, 3:6])
    pb = data.xpos[b] + linalg.matmul(data.xmat[b].reshape(3, 3), model.eq_data[e, 0:3])
    rel = np.zeros(9)
    mujoco.mju_quat2Mat(rel, model.eq_data[e, 6:10] / linalg.norm(model.eq_data[e, 6:10]))
    ra = linalg.matmul(data.xmat[a].reshape(3, 3), rel.reshape(3, 3))
    return a, pa, ra, b, pb, data.xmat[b].reshape(3, 3).copy()


def loop_points(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[str, int, np.ndarray, int, np.ndarray]]:
    """For every active loop: (name, body1, world point 1, body2, world point 2); for a weld the
    points are its anchors."""
    out = []
    for e in loop_equalities(model):
        name = model.equality(e).name or f"loop{e}"
        if model.eq_type[e] == mujoco.mjtEq.mjEQ_WELD:
            a, pa, _, b, pb, _ = _weld_frames(model, data, e)
            out.append((name, a, pa, b, pb))
            continue
        a, b = model.eq_obj1id[e], model.eq_obj2id[e]
        if model.eq_objtype[e] == mujoco.mjtObj.mjOBJ_SITE:
            pa, pb = data.site_xpos[a].copy(), data.site_xpos[b].copy()
            a, b = model.site_bodyid[a], model.site_bodyid[b]
        else:  # body form: anchor in body1's frame, its image in body2's
            anchor1, anchor2 = model.eq_data[e, 0:3], model.eq_data[e, 3:6]
            pa = data.xpos[a] + linalg.matmul(data.xmat[a].reshape(3, 3), anchor1)
            pb = data.xpos[b] + linalg.matmul(data.xmat[b].reshape(3, 3), anchor2)
        out.append((name, a, pa, b, pb))
    return out


def loop_gaps(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """(nloop,) distance between the two points of each loop closure, metres (needs kinematics)."""
    return np.array([linalg.norm(pa - pb) for _, _, pa, _, pb in loop_points(model, data)])


def _rotation_error(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """World rotation vector from frame b to frame a: its rate is ω_a − ω_b, so it pairs with
    the rotational Jacobian rows jacr_a − jacr_b in a Gauss-Newton step."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, linalg.matmul(ra, rb.T).reshape(9))
    vel = np.zeros(3)
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel


def loop_jacobian(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """Residual and Jacobian (rows, nv) of the loop closures: three rows per connect, six per weld
    (translation, then rotation)."""
    rows_r, rows_j = [], []
    jac_a, jac_b = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    rot_a, rot_b = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for e, (_, a, pa, b, pb) in zip(loop_equalities(model), loop_points(model, data), strict=True):
        if model.eq_type[e] == mujoco.mjtEq.mjEQ_WELD:
            mujoco.mj_jac(model, data, jac_a, rot_a, pa, a)
            mujoco.mj_jac(model, data, jac_b, rot_b, pb, b)
            _, _, ra, _, _, rb = _weld_frames(model, data, e)
            rows_r += [pa - pb, _rotation_error(ra, rb)]
            rows_j += [jac_a - jac_b, rot_a - rot_b]
            continue
        mujoco.mj_jac(model, data, jac_a, None, pa, a)
        mujoco.mj_jac(model, data, jac_b, None, pb, b)
        rows_r.append(pa - pb)
        rows_j.append(jac_a - jac_b)
    if not rows_r:
        return np.zeros(0), np.zeros((0, model.nv))
    return np.concatenate(rows_r), np.vstack(rows_j)


def point_pairs(model: mujoco.MjModel, home: np.ndarray) -> list[tuple[tuple[int, int, np.ndarray | None], ...]]:
    """Each loop as pairs of coincident points for the feed-forward's null-space basis, as
    ((site or -1, body, point in the body's frame or None), (…)) per pair: a connect is one pair,
    a weld three non-collinear ones (rank six together), placed at the assembled ``home``."""
    data = mujoco.MjData(model)
    data.qpos[:] = home
    mujoco.mj_kinematics(model, data)
    out = []
    for e in loop_equalities(model):
        a, b = model.eq_obj1id[e], model.eq_obj2id[e]
        if model.eq_type[e] == mujoco.mjtEq.mjEQ_CONNECT:
            if model.eq_objtype[e] == mujoco.mjtObj.mjOBJ_SITE:
                out.append(((a, model.site_bodyid[a], None), (b, model.site_bodyid[b], None)))
            else:
                out.append(((-1, a, model.eq_data[e, 0:3].copy()), (-1, b, model.eq_data[e, 3:6].copy())))
            continue
        body_a, _, _, body_b, pb, rb = _weld_frames(model, data, e)
        for offset in (np.zeros(3), WELD_POINT_OFFSET * rb[:, 0], WELD_POINT_OFFSET * rb[:, 1]):
            world = pb + offset
            local = [linalg.matmul(data.xmat[body].reshape(3, 3).T, world - data.xpos[body]) for body in (body_a, body_b)]
            out.append(((-1, body_a, local[0]), (-1, body_b, local[1])))
    return out


def nullspace_basis(jac: np.ndarray, actuated: np.ndarray, passive: np.ndarray) -> np.ndarray:
    """(nv, na) map from actuated to all joint velocities that keeps the loops closed.

    From J q̇ = 0 with q̇ split into actuated and passive parts: q̇_p = -J_p⁺ J_a q̇_a. J_p has
    full column rank wherever the actuated joints determine the loops (checked at assembly), so
    the pseudo-inverse needs no numerical rank decision, which would flicker between steps; it is
    (J_pᵀJ_p)⁻¹J_pᵀ, by Cholesky in the compiled loop's order.
    """
    nv = jac.shape[1]
    basis = np.zeros((nv, len(actuated)))
    basis[actuated, np.arange(len(actuated))] = 1.0
    if len(passive) and jac.shape[0]:
        jp, ja = jac[None][:, :, passive], jac[None][:, :, actuated]
        basis[passive] = -linalg.cholesky_solve(linalg.gram(jp, jp), linalg.gram(jp, ja))[0]
    return basis


def assemble(model: mujoco.MjModel, data: mujoco.MjData, qpos: np.ndarray, free: np.ndarray, *, iterations: int = 100) -> np.ndarray:
    """Close the loops by moving only the dofs in ``free``; returns the new qpos.

    Damped Gauss-Newton on the loop residual, steps capped at 0.2 rad, from ``qpos``.
    ``data`` is left at the result with kinematics computed.
    """
    q = np.array(qpos, dtype=float)
    for _ in range(iterations):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        mujoco.mj_comPos(model, data)
        residual, jac = loop_jacobian(model, data)
        if not len(residual) or np.abs(residual).max() < 1e-14:
            break
        step = linalg.lstsq(jac[:, free], -residual)
        step *= min(1.0, 0.2 / max(np.abs(step).max(), 1e-300))
        q[free] += step
    return q


def equality_jacobian(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """(rows, nv) MuJoCo's constraint rows of every active equality (loops, joint, tendon, …) at
    the state in ``data`` (mj_forward done)."""
    rows = np.flatnonzero(data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY)
    if mujoco.mj_isSparse(model):
        dense = np.zeros((data.nefc, model.nv))
        mujoco.mju_sparse2dense(dense, data.efc_J, data.efc_J_rownnz, data.efc_J_rowadr, data.efc_J_colind)
    else:
        dense = data.efc_J.reshape(data.nefc, model.nv)
    return dense[rows]


def constraint_rank(jac: np.ndarray) -> int:
    if not len(jac):
        return 0
    sv = linalg.singular_values(jac)
    return int((sv > 1e-8 * max(sv.max(), 1.0)).sum())


def mobility(model: mujoco.MjModel, data: mujoco.MjData) -> int:
    """nv minus the rank of every active equality constraint at the state in ``data`` (mj_forward
    done): a joint or tendon equality removes freedom as a loop does."""
    return model.nv - constraint_rank(equality_jacobian(model, data))


def loop_membership(model: mujoco.MjModel, data: mujoco.MjData) -> dict[int, str]:
    """joint id -> first loop whose closure path runs through it."""

    def chain(body):
        bodies = []
        while body != 0:
            bodies.append(body)
            body = model.body_parentid[body]
        return bodies

    member: dict[int, str] = {}
    for name, a, _, b, _ in loop_points(model, data):
        path = set(chain(a)) ^ set(chain(b))  # bodies between the closure and the common ancestor
        for j in range(model.njnt):
            if model.jnt_bodyid[j] in path:
                member.setdefault(j, name)
    return member
