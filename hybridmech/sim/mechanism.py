"""A compiled hybrid mechanism: load, perturb, compile, assemble onto its loops, describe.

``build(dof=6)`` or ``build(path="arm.xml")`` gives a :class:`Mechanism` whose ``home`` pose
lies on the constraint manifold (loop gap at round-off) and whose joint table says which joints
are actuated and which loop each belongs to. Loops are the ``<connect>`` equalities of the
model; everything here is derived from the compiled model, so built-in and user models go
through the same code.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.core.resources import data_dir
from hybridmech.sim import perturb as _perturb
from hybridmech.sim.family import DOFS, FAMILY, Link, MechanismInfo
from hybridmech.sim.perturb import PAYLOAD_GEOM, current_link_length

ASSEMBLY_TOL = 1e-9  # m: kinematic loop gap an assembled pose must reach
EE_SITE = "ee"


@dataclass(frozen=True)
class Joint:
    name: str
    kind: str  # "hinge" | "slide"
    actuated: bool
    loop: str | None  # name of the first loop the joint belongs to
    range: tuple[float, float] | None  # None: unlimited
    dof: int  # index into qpos / qvel (equal for hinge/slide-only models)


@dataclass
class Mechanism:
    source: str  # "dof6" or the user's path
    info: MechanismInfo
    spec: mujoco.MjSpec
    model: mujoco.MjModel
    joints: tuple[Joint, ...]
    loops: tuple[str, ...]
    home: np.ndarray  # (nq,) assembled pose
    mobility: int  # computed: nv - rank(loop Jacobian) at home
    perturbations: tuple[_perturb.Perturbation, ...] = ()

    @property
    def actuated_dofs(self) -> np.ndarray:
        return np.array([j.dof for j in self.joints if j.actuated], dtype=int)

    @property
    def passive_dofs(self) -> np.ndarray:
        return np.array([j.dof for j in self.joints if not j.actuated], dtype=int)

    @property
    def actuator_of_dof(self) -> np.ndarray:
        """(na,) actuator id driving each actuated dof, in ``actuated_dofs`` order."""
        by_dof = {int(self.model.jnt_dofadr[self.model.actuator_trnid[a, 0]]): a for a in range(self.model.nu)}
        return np.array([by_dof[d] for d in self.actuated_dofs], dtype=int)

    @property
    def torque_limit(self) -> np.ndarray:
        """(na,) joint torque limit of each actuated dof (inf where the motor is unlimited)."""
        acts = self.actuator_of_dof
        gear = self.model.actuator_gear[acts, 0]
        limit = np.where(self.model.actuator_ctrllimited[acts].astype(bool), np.abs(self.model.actuator_ctrlrange[acts]).min(axis=1), np.inf)
        return limit * np.abs(gear)

    @property
    def joint_names(self) -> list[str]:
        return [j.name for j in self.joints]

    @property
    def xml(self) -> str:
        """The perturbed model as self-contained MJCF, every number saved exactly (it compiles
        to a model bit-identical to ``self.model``)."""
        self.spec.compiler.savecompiled = False
        return self.spec.to_xml()

    @property
    def config_id(self) -> str:
        """A short hash of the compiled MJCF: two configurations with the same id are identical."""
        return hashlib.sha256(self.xml.encode()).hexdigest()[:16]

    def link_lengths(self) -> dict[str, float]:
        return {link.name: current_link_length(self.spec, link) for link in self.info.links}

    def new_data(self) -> mujoco.MjData:
        """An MjData at the assembled home pose, forward-computed."""
        data = mujoco.MjData(self.model)
        data.qpos[:] = self.home
        mujoco.mj_forward(self.model, data)
        return data


# ---------------------------------------------------------------------------------------------
# loading


def _load_spec(dof: int | None, path: str | Path | None) -> tuple[mujoco.MjSpec, MechanismInfo, str]:
    if (dof is None) == (path is None):
        raise UserError("give either `dof` N or `model` PATH.xml, not both")
    if dof is not None:
        if dof not in FAMILY:
            raise UserError(f"`dof` {dof} is not built in; choose one of {', '.join(map(str, DOFS))}, or `model` PATH.xml")
        info = FAMILY[dof]
        return mujoco.MjSpec.from_file(str(data_dir("models_xml") / info.xml_name)), info, f"dof{dof}"
    path = Path(path)
    if not path.is_file():
        raise UserError(f"{path}: no such MJCF file")
    try:
        spec = mujoco.MjSpec.from_file(str(path))
    except Exception as exc:  # MuJoCo raises ValueError with a multi-line message
        raise UserError(f"{path}: not a valid MJCF model: {_first_line(exc)}") from exc
    return spec, None, str(path)


def _first_line(exc: Exception) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return "; ".join(lines[:2]) if lines else type(exc).__name__


def _compile(spec: mujoco.MjSpec, source: str) -> mujoco.MjModel:
    try:
        return spec.compile()
    except Exception as exc:
        raise UserError(f"{source}: the model does not compile: {_first_line(exc)}") from exc


def _prepare_user_spec(spec: mujoco.MjSpec, source: str) -> None:
    """Make any hinge/slide MJCF fit the pipeline: a torque motor on every joint that is not a
    passive loop joint, an ``ee`` site if there is none, a solver tolerance of 1e-12.

    Servo-type actuators are replaced by motors (they would act on the exact state, not on the
    measured one). Passive joints are chosen so that the actuated ones determine the loops:
    loop joints without a motor, deepest first, as long as their loop-Jacobian columns stay
    independent; every other joint is driven.
    """
    for joint in spec.joints:
        if joint.type not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            raise UserError(
                f"{source}: joint {joint.name or '(unnamed)'} is a {joint.type.name[6:].lower()} joint; only hinge and slide joints are supported"
            )
    for i, joint in enumerate(spec.joints):
        if not joint.name:
            joint.name = f"joint{i}"
    motor_joints = set()
    for act in list(spec.actuators):
        is_motor = act.trntype == mujoco.mjtTrn.mjTRN_JOINT and act.biastype == mujoco.mjtBias.mjBIAS_NONE and act.dyntype == mujoco.mjtDyn.mjDYN_NONE
        if is_motor:
            motor_joints.add(act.target)
        else:  # servos act on exact state; the controller of this package replaces them
            spec.delete(act)
    # a converged constraint solver makes the logged constraint forces satisfy the equation of
    # motion to round-off; MuJoCo's default 1e-8 leaves ~1e-4 N·m with friction loss or contacts
    spec.option.tolerance = min(spec.option.tolerance, 1e-12)
    passive = _choose_passive(_compile(spec, source), motor_joints)
    for joint in spec.joints:
        if joint.name not in motor_joints and joint.name not in passive:
            motor = spec.add_actuator()
            motor.name = f"motor_{joint.name}"
            motor.target = joint.name
            motor.trntype = mujoco.mjtTrn.mjTRN_JOINT
            motor.gear[0] = 1.0
    if not any(site.name == EE_SITE for site in spec.sites):
        leaf = _deepest_body(spec)
        site = leaf.add_site()
        site.name = EE_SITE


def _choose_passive(model: mujoco.MjModel, motor_joints: set[str]) -> set[str]:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    _, jac = loop_jacobian(model, data)
    if not len(jac):
        return set()
    member = _loop_membership(model, data)
    candidates = sorted((j for j in member if model.joint(j).name not in motor_joints), key=lambda j: -j)
    rank, chosen = np.linalg.matrix_rank(jac, tol=1e-8), []
    for j in candidates:
        cols = [model.jnt_dofadr[k] for k in chosen + [j]]
        if len(chosen) < rank and np.linalg.matrix_rank(jac[:, cols], tol=1e-8) == len(cols):
            chosen.append(j)
    return {model.joint(j).name for j in chosen}


def _deepest_body(spec: mujoco.MjSpec) -> mujoco.MjsBody:
    def depth(body):
        d = 0
        while body.parent is not None and body.parent.name != "world":
            body, d = body.parent, d + 1
        return d

    bodies = [b for b in spec.bodies if b.name != "world"]
    if not bodies:
        raise UserError("the model has no bodies")
    return max(bodies, key=depth)


def _add_payload_geom(spec: mujoco.MjSpec) -> None:
    """A massless sphere at the end effector: ``payload=KG`` perturbations set its mass, so
    every configuration of one mechanism keeps the same model sizes (and can share a batch)."""
    ee = next(site for site in spec.sites if site.name == EE_SITE)
    body = ee.parent
    geom = body.add_geom()
    geom.name = PAYLOAD_GEOM
    geom.type = mujoco.mjtGeom.mjGEOM_SPHERE
    geom.size = [0.02, 0, 0]
    geom.pos = ee.pos
    geom.mass = 0.0
    geom.contype = geom.conaffinity = 0
    geom.rgba = [0.9, 0.6, 0.1, 0.0]  # invisible until it weighs something


def _user_info(spec: mujoco.MjSpec, model: mujoco.MjModel, source: str) -> MechanismInfo:
    links = []
    for body in spec.bodies:
        if body.name == "world" or not body.joints:
            continue
        ends = [np.asarray(child.pos, float) for child in body.bodies] + [np.asarray(s.pos, float) for s in body.sites]
        ends = [e for e in ends if np.linalg.norm(e) > 1e-9]
        if ends:
            far = max(ends, key=np.linalg.norm)
            length = float(np.linalg.norm(far))
            links.append(Link(body.name, body.name, tuple(far / length), length, "derived: joint to farthest child"))
    return MechanismInfo(model.njnt, f"user model {Path(source).name}", -1, {}, tuple(links))


# ---------------------------------------------------------------------------------------------
# loops


def loop_points(model: mujoco.MjModel, data: mujoco.MjData) -> list[tuple[str, int, np.ndarray, int, np.ndarray]]:
    """For every active ``connect``: (name, body1, world point 1, body2, world point 2)."""
    out = []
    for e in range(model.neq):
        if model.eq_type[e] != mujoco.mjtEq.mjEQ_CONNECT:
            continue
        a, b = model.eq_obj1id[e], model.eq_obj2id[e]
        if model.eq_objtype[e] == mujoco.mjtObj.mjOBJ_SITE:
            pa, pb = data.site_xpos[a].copy(), data.site_xpos[b].copy()
            a, b = model.site_bodyid[a], model.site_bodyid[b]
        else:  # body form: anchor in body1's frame, its image in body2's
            anchor1, anchor2 = model.eq_data[e, 0:3], model.eq_data[e, 3:6]
            pa = data.xpos[a] + data.xmat[a].reshape(3, 3) @ anchor1
            pb = data.xpos[b] + data.xmat[b].reshape(3, 3) @ anchor2
        out.append((model.equality(e).name or f"loop{e}", a, pa, b, pb))
    return out


def loop_gaps(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """(nloop,) distance between the two points of each loop closure, metres (needs kinematics)."""
    return np.array([np.linalg.norm(pa - pb) for _, _, pa, _, pb in loop_points(model, data)])


def loop_jacobian(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """Residual (3·nloop,) and its Jacobian (3·nloop, nv) of the loop closures."""
    rows_r, rows_j = [], []
    jac_a, jac_b = np.zeros((3, model.nv)), np.zeros((3, model.nv))
    for _, a, pa, b, pb in loop_points(model, data):
        mujoco.mj_jac(model, data, jac_a, None, pa, a)
        mujoco.mj_jac(model, data, jac_b, None, pb, b)
        rows_r.append(pa - pb)
        rows_j.append(jac_a - jac_b)
    if not rows_r:
        return np.zeros(0), np.zeros((0, model.nv))
    return np.concatenate(rows_r), np.vstack(rows_j)


def nullspace_basis(jac: np.ndarray, actuated: np.ndarray, passive: np.ndarray) -> np.ndarray:
    """(nv, na) map from actuated to all joint velocities that keeps the loops closed.

    From J q̇ = 0 with q̇ split into actuated and passive parts: q̇_p = -J_p⁺ J_a q̇_a. J_p has
    full column rank wherever the actuated joints determine the loops (checked at assembly), so
    the pseudo-inverse needs no numerical rank decision, which would flicker between steps.
    """
    nv = jac.shape[1]
    basis = np.zeros((nv, len(actuated)))
    basis[actuated, np.arange(len(actuated))] = 1.0
    if len(passive) and jac.shape[0]:
        basis[passive] = -np.linalg.lstsq(jac[:, passive], jac[:, actuated], rcond=None)[0]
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
        step = np.linalg.lstsq(jac[:, free], -residual, rcond=None)[0]
        step *= min(1.0, 0.2 / max(np.abs(step).max(), 1e-300))
        q[free] += step
    return q


def mobility(model: mujoco.MjModel, data: mujoco.MjData) -> int:
    """nv minus the rank of the loop-closure Jacobian at the current pose."""
    _, jac = loop_jacobian(model, data)
    if not len(jac):
        return model.nv
    sv = np.linalg.svd(jac, compute_uv=False)
    return model.nv - int((sv > 1e-8 * max(sv.max(), 1.0)).sum())


def _loop_membership(model: mujoco.MjModel, data: mujoco.MjData) -> dict[int, str]:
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


# ---------------------------------------------------------------------------------------------
# building


def build(dof: int | None = None, path: str | Path | None = None, perturbations=()) -> Mechanism:
    """Load a built-in (``dof``) or user (``path``) mechanism, perturb it, and assemble it.

    Raises UserError for a model that cannot be used or an edit it cannot take, naming the
    parameter and the limit it broke; nothing partial is ever returned.
    """
    spec, info, source = _load_spec(dof, path)
    if info is None:
        _prepare_user_spec(spec, source)
    _add_payload_geom(spec)
    if info is None:
        info = _user_info(spec, _compile(spec, source), source)
    perturbations = tuple(_perturb.parse_all(perturbations))
    _perturb.apply(spec, info, perturbations)
    model = _compile(spec, source)
    if model.nq != model.nv:
        raise UserError(f"{source}: only hinge and slide joints are supported")
    data = mujoco.MjData(model)
    what = ", ".join(map(str, perturbations)) or source

    actuated_dofs = {
        int(model.jnt_dofadr[model.actuator_trnid[a, 0]]) for a in range(model.nu) if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
    }
    passive = np.array(sorted(set(range(model.nv)) - actuated_dofs), dtype=int)

    q0 = model.qpos0.copy()
    limited = model.jnt_limited.astype(bool)
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    q0[limited] = np.clip(q0[limited], lo[limited], hi[limited])
    home = assemble(model, data, q0, passive)
    gaps = loop_gaps(model, data)
    names = [name for name, *_ in loop_points(model, data)]
    if len(gaps) and gaps.max() > ASSEMBLY_TOL:
        worst = int(np.argmax(gaps))
        raise UserError(
            f"{what}: loop '{names[worst]}' cannot close (gap {gaps[worst] * 1e3:.3g} mm after assembly, limit {ASSEMBLY_TOL * 1e3:g} mm)"
        )
    for j in np.flatnonzero(limited):
        if not lo[j] - 1e-9 <= home[j] <= hi[j] + 1e-9:
            raise UserError(
                f"{what}: joint '{model.joint(j).name}' must sit at {home[j]:.4g} to close the loops, outside its range [{lo[j]:.4g}, {hi[j]:.4g}]"
            )

    mujoco.mj_forward(model, data)
    computed = mobility(model, data)
    _, jac = loop_jacobian(model, data)
    determined = not len(passive) or not len(jac) or np.linalg.matrix_rank(jac[:, passive], tol=1e-8) == len(passive)
    if info.mobility >= 0 and computed < info.mobility:
        raise UserError(f"{what}: removes mobility (computed {computed}, the mechanism has {info.mobility})")
    if not determined:
        raise UserError(f"{what}: the actuated joints no longer determine the passive ones (singular loop pose)")
    if info.mobility < 0:
        info = MechanismInfo(info.dof, info.title, computed, info.joints, info.links)

    member = _loop_membership(model, data)
    joints = tuple(
        Joint(
            name=model.joint(j).name,
            kind="slide" if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE else "hinge",
            actuated=int(model.jnt_dofadr[j]) in actuated_dofs,
            loop=member.get(j),
            range=(float(lo[j]), float(hi[j])) if limited[j] else None,
            dof=int(model.jnt_dofadr[j]),
        )
        for j in range(model.njnt)
    )
    return Mechanism(source, info, spec, model, joints, tuple(names), home, computed, perturbations)
