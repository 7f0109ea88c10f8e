"""A user's MJCF made fit for the pipeline, through ``MjSpec`` so that what compiled still compiles.

Every edit is checked against the model's own defaults: an added element inherits its body's
child class (a ``fromto`` for a sphere, a ``ctrllimited`` without a range), so each attribute
that matters is set explicitly.

Transmissions. Every kept actuator drives one degree of freedom of the controller, with the
moment arm ``gear`` from its command to that dof's generalized force:
- a motor on a hinge or slide joint drives that joint (moment arm: its gear);
- a motor on a fixed tendon drives the tendon's joint with the largest coefficient that no other
  actuator drives (moment arm: gear × coefficient); the tendon's other joints feel its force too,
  and their own motors (added where missing) hold them;
- servos on joints (position, velocity, … actuators: they would act on the exact state, not on
  the measured one) are replaced by motors;
- anything else (servos on tendons, spatial tendons, site, body and slider-crank transmissions)
  is refused by name: nothing is dropped silently.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.sim import linalg
from hybridmech.sim.family import Link, MechanismInfo
from hybridmech.sim.loops import loop_jacobian, loop_membership

EE_SITE = "ee"
TRANSMISSION_NAMES = {
    int(mujoco.mjtTrn.mjTRN_SITE): "a site",
    int(mujoco.mjtTrn.mjTRN_BODY): "a body (adhesion)",
    int(mujoco.mjtTrn.mjTRN_SLIDERCRANK): "a slider-crank",
    int(mujoco.mjtTrn.mjTRN_JOINTINPARENT): "a joint in its parent frame",
}  # by int: a numpy int does not find an enum key


@dataclass(frozen=True)
class Drive:
    actuator: int
    dof: int
    gear: float  # generalized force on ``dof`` per unit of command
    via: str  # "joint J" or "tendon T"


def _is_motor(types) -> bool:
    """(dyntype, gaintype, biastype) of a plain motor: no dynamics, a fixed gain, no bias."""
    dyn, gain, bias = (int(t) for t in types)
    return dyn == mujoco.mjtDyn.mjDYN_NONE and gain == mujoco.mjtGain.mjGAIN_FIXED and bias == mujoco.mjtBias.mjBIAS_NONE


def drives(model: mujoco.MjModel, source: str) -> list[Drive]:
    """The dof each actuator of ``model`` drives, in actuator order; UserError naming the
    actuator for a transmission the pipeline cannot drive (see the module's rules)."""
    out: list[Drive] = []
    taken = {int(model.actuator_trnid[a, 0]) for a in range(model.nu) if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT}
    for a in range(model.nu):
        name = model.actuator(a).name or f"actuator {a}"
        trn, target = model.actuator_trntype[a], int(model.actuator_trnid[a, 0])
        if trn == mujoco.mjtTrn.mjTRN_JOINT:
            out.append(Drive(a, int(model.jnt_dofadr[target]), float(model.actuator_gear[a, 0]), f"joint {model.joint(target).name}"))
            continue
        if trn != mujoco.mjtTrn.mjTRN_TENDON:
            kind = TRANSMISSION_NAMES.get(int(trn), f"transmission type {int(trn)}")
            raise UserError(f"{source}: actuator '{name}' acts through {kind}; only joint and fixed-tendon actuators are supported")
        tendon = model.tendon(target).name or f"tendon {target}"
        if not _is_motor((model.actuator_dyntype[a], model.actuator_gaintype[a], model.actuator_biastype[a])):
            raise UserError(f"{source}: actuator '{name}' is a servo on tendon '{tendon}'; only motors drive tendons here (use <motor tendon=…>)")
        start, count = model.tendon_adr[target], model.tendon_num[target]
        if np.any(model.wrap_type[start : start + count] != int(mujoco.mjtWrap.mjWRAP_JOINT)):
            raise UserError(f"{source}: actuator '{name}' drives spatial tendon '{tendon}'; only fixed (joint) tendons are supported")
        coefs = [(int(model.wrap_objid[w]), float(model.wrap_prm[w])) for w in range(start, start + count) if model.wrap_prm[w] != 0]
        free = [(j, c) for j, c in coefs if j not in taken]
        if not free:
            raise UserError(f"{source}: actuator '{name}' drives tendon '{tendon}' whose joints all have actuators of their own; remove one of them")
        joint, coef = max(free, key=lambda jc: abs(jc[1]))  # the first of equals: the same choice every time
        taken.add(joint)
        out.append(Drive(a, int(model.jnt_dofadr[joint]), float(model.actuator_gear[a, 0]) * coef, f"tendon {tendon}"))
    doubled = sorted({d.dof for d in out if sum(e.dof == d.dof for e in out) > 1})
    if doubled:
        joint = model.joint(int(np.flatnonzero(model.jnt_dofadr == doubled[0])[0])).name
        raise UserError(f"{source}: joint '{joint}' is driven by several actuators; keep one motor per joint")
    return out


def _compile(spec: mujoco.MjSpec, source: str) -> mujoco.MjModel:
    try:
        return spec.compile()
    except Exception as exc:
        raise UserError(f"{source}: the model does not compile: {first_line(exc)}") from exc


def first_line(exc: Exception) -> str:
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return "; ".join(lines[:2]) if lines else type(exc).__name__


def prepare_user_spec(spec: mujoco.MjSpec, source: str) -> None:
    """Make any hinge/slide MJCF fit the pipeline: a torque motor on every joint that is not a
    passive loop joint and not driven otherwise, an ``ee`` site if there is none, a solver
    tolerance of 1e-12.

    Passive joints are chosen so that the actuated ones determine the loops: loop joints without
    an actuator, deepest first, as long as their loop-Jacobian columns stay independent; every
    other joint is driven.
    """
    if not spec.joints:
        raise UserError(f"{source}: the model has no joints; hybridmech needs hinge or slide joints to drive")
    for joint in spec.joints:
        if joint.type not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            raise UserError(
                f"{source}: joint {joint.name or '(unnamed)'} is a {joint.type.name[6:].lower()} joint; only hinge and slide joints are supported"
            )
    for i, joint in enumerate(spec.joints):
        if not joint.name:
            joint.name = f"joint{i}"
    for act in list(spec.actuators):
        motor = _is_motor((act.dyntype, act.gaintype, act.biastype))
        if act.trntype == mujoco.mjtTrn.mjTRN_JOINT and not motor:
            spec.delete(act)  # a servo acts on exact state; a motor on this joint replaces it below
    # a converged constraint solver makes the logged constraint forces satisfy the equation of
    # motion to round-off; MuJoCo's default 1e-8 leaves ~1e-4 N·m with friction loss or contacts
    spec.option.tolerance = min(spec.option.tolerance, 1e-12)
    model = _compile(spec, source)
    check_finite(model, source)  # before any kinematics: NaN geometry would fail deep inside numpy
    driven = {model.joint(int(np.flatnonzero(model.jnt_dofadr == d.dof)[0])).name for d in drives(model, source)}
    passive = _choose_passive(model, driven)
    for joint in spec.joints:
        if joint.name not in driven and joint.name not in passive:
            _add_motor(spec, joint.name)
    if not any(site.name == EE_SITE for site in spec.sites):
        leaf = deepest_body(spec)
        site = leaf.add_site()
        site.name = EE_SITE


def _add_motor(spec: mujoco.MjSpec, joint: str) -> None:
    """A plain torque motor, gear 1, unlimited: every attribute a default class could have set
    (a ``ctrllimited`` without a range, a servo's gain or bias) set explicitly."""
    motor = spec.add_actuator()
    motor.name = f"motor_{joint}"
    motor.target = joint
    motor.trntype = mujoco.mjtTrn.mjTRN_JOINT
    motor.gear = [1.0, 0, 0, 0, 0, 0]
    motor.dyntype, motor.gaintype, motor.biastype = mujoco.mjtDyn.mjDYN_NONE, mujoco.mjtGain.mjGAIN_FIXED, mujoco.mjtBias.mjBIAS_NONE
    motor.gainprm = [1.0] + [0.0] * (len(motor.gainprm) - 1)
    motor.biasprm = [0.0] * len(motor.biasprm)
    motor.ctrllimited = motor.forcelimited = motor.actlimited = mujoco.mjtLimited.mjLIMITED_FALSE


def _choose_passive(model: mujoco.MjModel, driven: set[str]) -> set[str]:
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    _, jac = loop_jacobian(model, data)
    if not len(jac):
        return set()
    member = loop_membership(model, data)
    candidates = sorted((j for j in member if model.joint(j).name not in driven), key=lambda j: -j)
    rank, chosen = linalg.rank(jac, tol=1e-8), []
    for j in candidates:
        cols = [model.jnt_dofadr[k] for k in chosen + [j]]
        if len(chosen) < rank and linalg.rank(jac[:, cols], tol=1e-8) == len(cols):
            chosen.append(j)
    return {model.joint(j).name for j in chosen}


def deepest_body(spec: mujoco.MjSpec) -> mujoco.MjsBody:
    def depth(body):
        d = 0
        while body.parent is not None and body.parent.name != "world":
            body, d = body.parent, d + 1
        return d

    bodies = [b for b in spec.bodies if b.name != "world"]
    if not bodies:
        raise UserError("the model has no bodies")
    return max(bodies, key=depth)


def user_info(spec: mujoco.MjSpec, model: mujoco.MjModel, source: str) -> MechanismInfo:
    links = []
    for body in spec.bodies:
        if body.name == "world" or not body.joints:
            continue
        ends = [np.asarray(child.pos, float) for child in body.bodies] + [np.asarray(s.pos, float) for s in body.sites]
        ends = [e for e in ends if linalg.norm(e) > 1e-9]
        if ends:
            far = max(ends, key=linalg.norm)
            length = linalg.norm(far)
            links.append(Link(body.name, body.name, tuple(far / length), length, "derived: joint to farthest child"))
    return MechanismInfo(model.njnt, f"user model {Path(source).name}", -1, {}, tuple(links))


# compiled fields that hold geometry or mass: a non-finite number in any breaks every step
GEOMETRY_FIELDS = (
    "body_pos", "body_quat", "body_ipos", "body_iquat", "body_mass", "body_inertia", "jnt_pos", "jnt_axis", "jnt_range",
    "geom_size", "geom_pos", "geom_quat", "site_pos", "site_quat", "dof_damping", "dof_armature", "actuator_gear", "eq_data",
)  # fmt: skip


def check_finite(model: mujoco.MjModel, source: str) -> None:
    """UserError naming the first element whose geometry or mass is not a finite number."""
    kinds = {"body": "body", "jnt": "joint", "dof": "joint", "geom": "geom", "site": "site", "actuator": "actuator", "eq": "equality"}
    for field in GEOMETRY_FIELDS:
        values = np.asarray(getattr(model, field))
        if not values.size:
            continue
        bad = np.flatnonzero(~np.isfinite(values.reshape(len(values), -1)).all(axis=1))
        if len(bad):
            prefix, what = field.split("_", 1)
            index = int(model.dof_jntid[bad[0]]) if prefix == "dof" else int(bad[0])
            kind = kinds[prefix]
            name = getattr(model, kind if kind != "equality" else "equality")(index).name or str(index)
            raise UserError(f"{source}: {kind} '{name}' has a non-finite {what}; give finite numbers")
