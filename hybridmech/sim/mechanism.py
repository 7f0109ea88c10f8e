"""A compiled hybrid mechanism: load, perturb, compile, assemble onto its loops, describe.

``build(dof=6)`` or ``build(path="arm.xml")`` gives a :class:`Mechanism` whose ``home`` pose
lies on the constraint manifold (loop gap at round-off) and whose joint table says which joints
are actuated and which loop each belongs to. Loops are the ``<connect>`` and ``<weld>``
equalities of the model (``loops.py``); everything here is derived from the compiled model, so
built-in and user models go through the same code (a user's model is first made fit by
``user_model.py``).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.core.resources import data_dir
from hybridmech.sim import linalg
from hybridmech.sim import perturb as _perturb
from hybridmech.sim.family import DOFS, FAMILY, MechanismInfo
from hybridmech.sim.loops import (
    LOOP_TYPES,
    assemble,
    constraint_rank,
    loop_gaps,
    loop_jacobian,
    loop_membership,
    loop_points,
    mobility,
    nullspace_basis,
)
from hybridmech.sim.perturb import PAYLOAD_GEOM, current_link_length
from hybridmech.sim.quiet import quiet_mujoco
from hybridmech.sim.user_model import EE_SITE, check_finite, drives, first_line, prepare_user_spec, user_info

__all__ = ["EE_SITE", "Joint", "Mechanism", "assemble", "build", "loop_gaps", "loop_jacobian", "loop_points", "mobility", "nullspace_basis"]

ASSEMBLY_TOL = 1e-9  # m: kinematic loop gap an assembled pose must reach
UNHOLDABLE = 100  # × a motor's torque limit, to hold the home pose: beyond it an edit is refused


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
    drive_actuator: np.ndarray  # (na,) the actuator driving each actuated dof, in dof order
    drive_gear: np.ndarray  # (na,) its moment arm: generalized force on the dof per unit command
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
        return self.drive_actuator

    @property
    def gear(self) -> np.ndarray:
        """(na,) generalized force on each actuated dof per unit of its actuator's command."""
        return self.drive_gear

    @property
    def torque_limit(self) -> np.ndarray:
        """(na,) joint torque limit of each actuated dof (inf where the motor is unlimited)."""
        acts = self.actuator_of_dof
        gear = self.drive_gear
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

    def set_timestep(self, seconds: float) -> None:
        """Record the physics step the loop runs (the cycle over its substeps) in the model and
        its MJCF, in place of the file's own ``timestep``: the stored model says what was used."""
        self.spec.option.timestep = seconds
        self.model.opt.timestep = seconds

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
        raise UserError(f"{path}: not a valid MJCF model: {first_line(exc)}") from exc
    return spec, None, str(path)


def _compile(spec: mujoco.MjSpec, source: str) -> mujoco.MjModel:
    try:
        return spec.compile()
    except Exception as exc:
        raise UserError(f"{source}: the model does not compile: {first_line(exc)}") from exc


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
    if not np.isnan(np.asarray(geom.fromto, float)).all():  # inherited from the body's child class
        geom.fromto = [np.nan] * 6  # a sphere takes no fromto: without this the model no longer compiles


# ---------------------------------------------------------------------------------------------
# building


def build(dof: int | None = None, path: str | Path | None = None, perturbations=()) -> Mechanism:
    """Load a built-in (``dof``) or user (``path``) mechanism, perturb it, and assemble it.

    Raises UserError for a model that cannot be used or an edit it cannot take, naming the
    parameter and the limit it broke; nothing partial is ever returned.
    """
    with quiet_mujoco():  # no MUJOCO_LOG.TXT: what MuJoCo warns of is refused here in one line
        return _build(dof, path, perturbations)


def _refuse_hidden_couplings(model: mujoco.MjModel, loop_jac: np.ndarray, computed: int, actuated: list[int], source: str) -> None:
    """UserError where constraints the controller does not drive tie joints together: a joint or
    tendon equality (the mobility counts it, the loops' null space would not), or motors on
    more joints than the mechanism has freedoms."""
    if model.nv - constraint_rank(loop_jac) > computed:
        other = [e for e in range(model.neq) if model.eq_active0[e] and int(model.eq_type[e]) not in LOOP_TYPES]
        name = next((model.equality(e).name or f"equality {e}" for e in other), "an equality")
        kind = mujoco.mjtEq(model.eq_type[other[0]]).name[5:].lower() if other else "equality"
        raise UserError(
            f"{source}: {kind} equality '{name}' ties joints together; hybridmech drives every joint outside the loops"
            " (<connect>, <weld>) with its own motor: remove the equality, or close the coupling as a loop"
        )
    if len(actuated) > computed:
        names = [model.joint(int(np.flatnonzero(model.jnt_dofadr == d)[0])).name for d in actuated]
        raise UserError(
            f"{source}: {len(actuated)} joints are driven ({', '.join(names)}) but the mechanism has {computed} degree(s) of freedom; the loops tie"
            " driven joints together: remove the motors of the loop joints the others determine (a loop joint without one is passive)"
        )


def _build(dof, path, perturbations) -> Mechanism:
    spec, info, source = _load_spec(dof, path)
    if info is None:
        prepare_user_spec(spec, source)
    _add_payload_geom(spec)
    if info is None:
        info = user_info(spec, _compile(spec, source), source)
    perturbations = tuple(_perturb.parse_all(perturbations))
    _perturb.apply(spec, info, perturbations)
    model = _compile(spec, source)
    if model.nq != model.nv:
        raise UserError(f"{source}: only hinge and slide joints are supported")
    check_finite(model, source)
    data = mujoco.MjData(model)
    what = ", ".join(map(str, perturbations)) or source

    by_dof = {d.dof: d for d in drives(model, source)}
    actuated_dofs = set(by_dof)
    passive = np.array(sorted(set(range(model.nv)) - actuated_dofs), dtype=int)

    # the home pose: the model's first keyframe where it has one, else its reference pose
    q0 = model.key_qpos[0].copy() if model.nkey else model.qpos0.copy()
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
    _refuse_hidden_couplings(model, jac, computed, sorted(actuated_dofs), source)
    determined = not len(passive) or not len(jac) or linalg.rank(jac[:, passive], tol=1e-8) == len(passive)
    if info.mobility >= 0 and computed < info.mobility:
        raise UserError(f"{what}: removes mobility (computed {computed}, the mechanism has {info.mobility})")
    if not determined:
        raise UserError(f"{what}: the actuated joints no longer determine the passive ones (singular loop pose)")
    if info.mobility < 0:
        info = MechanismInfo(info.dof, info.title, computed, info.joints, info.links)

    member = loop_membership(model, data)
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
    order = sorted(actuated_dofs)
    drive_actuator = np.array([by_dof[d].actuator for d in order], dtype=int)
    drive_gear = np.array([by_dof[d].gear for d in order], dtype=float)
    mech = Mechanism(source, info, spec, model, joints, tuple(names), home, computed, drive_actuator, drive_gear, perturbations)
    if perturbations:
        _refuse_unholdable(mech, what)
    return mech


def _refuse_unholdable(mech: Mechanism, what: str) -> None:
    """UserError where an edit (a payload of 1e12 kg, a mass ×1e300) asks a motor for more than
    ``UNHOLDABLE``× its torque limit to hold the home pose: a typo, not a drift. Within that
    margin the run goes ahead: saturating episodes diverge and are counted, as any do."""
    data = mech.new_data()
    _, jac = loop_jacobian(mech.model, data)
    basis = nullspace_basis(jac, mech.actuated_dofs, mech.passive_dofs)
    hold = linalg.matmul(basis.T, data.qfrc_bias - data.qfrc_passive)
    over = np.flatnonzero(~(np.abs(hold) <= UNHOLDABLE * mech.torque_limit))
    if len(over):
        a = int(over[0])
        name = next(j.name for j in mech.joints if j.dof == mech.actuated_dofs[a])
        raise UserError(
            f"{what}: the motors cannot hold the mechanism at home: joint '{name}' needs {abs(hold[a]):.3g} N·m against gravity, "
            f"over {UNHOLDABLE}× the {mech.torque_limit[a]:.3g} N·m its motor gives; ask for a smaller edit"
        )
