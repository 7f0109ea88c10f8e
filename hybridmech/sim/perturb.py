"""Structural perturbations: one atomic edit of a mechanism's spec per parameter.

Text syntax (CLI ``--perturb``, repeatable, or a TOML file with the same keys)::

    link:NAME=1.05        scale link NAME's length by 1.05
    link:NAME=0.55m       set it to 0.55 m
    range:JOINT=0.5       restrict the joint's range to 50 % of its width, about its centre
    range:JOINT=shift:0.1 shift the range by +0.1 (rad, or m for a slide)
    range:JOINT=-0.4:0.6  set the range
    mass:BODY=1.2         scale the body's mass (its geoms' density; inertia follows)
    payload=0.5           put 0.5 kg at the end effector
    damping:JOINT=0.1     set the joint's linear damping (N·m·s/rad; a model's polynomial terms
                          stay as they are); JOINT may be * for all joints
    friction:JOINT=0.05   set dry friction (frictionloss, N·m); * for all joints

What each edit changes in the compiled model, and nothing else (``tests/sim/test_perturb.py``
checks every kind against MuJoCo's fields): link — the link body's children, sites and geoms
(positions, sizes) and, through its geometry, that body's mass and inertia; range —
``jnt_range`` (and the joint becomes limited); mass — ``body_mass`` and ``body_inertia`` of the
body, by the factor; payload — the mass, inertia and centre of mass of the end-effector body (and
the payload's colour); damping — ``dof_damping``; friction — ``dof_frictionloss``. Quantities MuJoCo
derives from these (subtree masses, ``dof_M0``, ``*_invweight0``, ``actuator_acc0``) follow.

A TOML file holds tables named like the kinds: ``[link] coupler = 1.05``,
``[range] elbow_p = 0.5`` (or ``"shift:0.1"``, or ``[-0.4, 0.6]``), ``payload = 0.5``.

Edits apply to a copy of the spec before compilation; the mechanism is then re-assembled
(``mechanism.build``), which refuses edits that open a loop or remove mobility.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.sim import linalg
from hybridmech.sim.family import Link

PAYLOAD_GEOM = "payload"  # the geom at the end effector whose mass payload=KG sets (mechanism._add_payload_geom)
KINDS = ("link", "range", "mass", "payload", "damping", "friction")


@dataclass(frozen=True)
class Perturbation:
    kind: str
    target: str  # link, joint or body name; "" for payload; "*" for all joints
    op: str  # "scale" | "set" | "shift"
    value: tuple[float, ...]

    def __str__(self) -> str:
        head = self.kind if not self.target else f"{self.kind}:{self.target}"
        if self.kind == "link":
            body = f"{self.value[0]:g}m" if self.op == "set" else f"{self.value[0]:g}"
        elif self.kind == "range":
            if self.op == "set":
                body = f"{self.value[0]:g}:{self.value[1]:g}"
            else:
                body = f"shift:{self.value[0]:g}" if self.op == "shift" else f"{self.value[0]:g}"
        else:
            body = f"{self.value[0]:g}"
        return f"{head}={body}"

    def as_record(self) -> dict:
        return {"kind": self.kind, "target": self.target, "op": self.op, "value": list(self.value), "text": str(self)}


def _number(text: str, where: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UserError(f"perturbation {where!r}: {text!r} is not a number") from None
    if not np.isfinite(value):
        raise UserError(f"perturbation {where!r}: the value must be finite")
    return value + 0.0  # -0 is 0: one edit, one model


def parse(text: str) -> Perturbation:
    """One ``kind:target=value`` item (see the module docstring)."""
    text = text.strip()
    key, eq, value = text.partition("=")
    if not eq or not value.strip():
        raise UserError(f"perturbation {text!r}: expected KIND:NAME=VALUE, e.g. link:coupler=1.05")
    kind, _, target = key.strip().partition(":")
    kind, target, value = kind.strip(), target.strip(), value.strip()
    if kind not in KINDS:
        raise UserError(f"perturbation {text!r}: unknown kind {kind!r}; choose one of {', '.join(KINDS)}")
    if kind == "payload":
        if target:
            raise UserError(f"perturbation {text!r}: write payload=KG, without a name")
        kg = _number(value.removesuffix("kg"), text)
        if kg < 0:
            raise UserError(f"perturbation {text!r}: payload must be ≥ 0 kg")
        return Perturbation("payload", "", "set", (kg,))
    if not target:
        raise UserError(f"perturbation {text!r}: name the {'joint' if kind in ('range', 'damping', 'friction') else kind} after '{kind}:'")
    if kind == "link":
        if value.endswith("m"):
            metres = _number(value[:-1], text)
            if metres <= 0:
                raise UserError(f"perturbation {text!r}: a link length must be > 0 m")
            return Perturbation("link", target, "set", (metres,))
        factor = _number(value, text)
        if factor <= 0:
            raise UserError(f"perturbation {text!r}: a length factor must be > 0")
        return Perturbation("link", target, "scale", (factor,))
    if kind == "range":
        if value.startswith("shift:"):
            return Perturbation("range", target, "shift", (_number(value[6:], text),))
        if ":" in value[1:]:
            cut = value.index(":", 1)
            lo, hi = _number(value[:cut], text), _number(value[cut + 1 :], text)
            if lo >= hi:
                raise UserError(f"perturbation {text!r}: range low {lo:g} must be below high {hi:g}")
            return Perturbation("range", target, "set", (lo, hi))
        factor = _number(value, text)
        if not factor > 0:
            raise UserError(f"perturbation {text!r}: a range factor must be > 0 (0.5 keeps half the width)")
        return Perturbation("range", target, "scale", (factor,))
    number = _number(value, text)
    if kind == "mass" and number <= 0:
        raise UserError(f"perturbation {text!r}: a mass factor must be > 0")
    if kind in ("damping", "friction") and number < 0:
        raise UserError(f"perturbation {text!r}: {kind} must be ≥ 0")
    return Perturbation(kind, target, "scale" if kind == "mass" else "set", (number,))


def parse_file(path: str | Path) -> list[Perturbation]:
    """The perturbations of a TOML file (tables named like the kinds)."""
    try:
        table = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: cannot read the perturbation file: {exc}") from None
    items = []
    for kind, entries in table.items():
        if kind == "payload":
            items.append(parse(f"payload={entries}"))
            continue
        if kind not in KINDS or not isinstance(entries, dict):
            raise UserError(f"{path}: unknown table {kind!r}; use tables {', '.join(k for k in KINDS if k != 'payload')} and payload = KG")
        for target, value in entries.items():
            if isinstance(value, list) and len(value) == 2:
                value = f"{value[0]}:{value[1]}"
            items.append(parse(f"{kind}:{target}={value}"))
    return items


def parse_all(items) -> list[Perturbation]:
    """Perturbation objects, ``kind:name=value`` strings and TOML paths, flattened."""
    out: list[Perturbation] = []
    for item in items:
        if isinstance(item, Perturbation):
            out.append(item)
        elif str(item).endswith(".toml"):
            out.extend(parse_file(item))
        else:
            out.append(parse(str(item)))
    return out


# ---------------------------------------------------------------------------------------------
# applying


def apply(spec, info, perturbations) -> None:
    """Edit ``spec`` in place. Raises UserError naming the first parameter that cannot apply."""
    links = {link.name: link for link in info.links}
    joints = {j.name: j for j in spec.joints}
    bodies = {b.name: b for b in spec.bodies if b.name != "world"}
    for p in perturbations:
        if p.kind == "link":
            if p.target not in links:
                raise UserError(f"{p}: unknown link {p.target!r}; links are {', '.join(links) or '(none)'}")
            _stretch_link(spec, links[p.target], p)
        elif p.kind == "range":
            _set_range(_find(joints, p, "joint"), p)
        elif p.kind == "mass":
            body = _find(bodies, p, "body")
            for geom in body.geoms:
                if not np.isnan(geom.mass) and geom.mass >= 0 and geom.name != "payload":
                    geom.mass *= p.value[0]
                else:
                    geom.density *= p.value[0]
            if body.explicitinertial:
                body.mass *= p.value[0]
                body.inertia = np.asarray(body.inertia) * p.value[0]
        elif p.kind == "payload":
            next(g for g in spec.geoms if g.name == "payload").mass = p.value[0]
            next(g for g in spec.geoms if g.name == "payload").rgba = [0.9, 0.6, 0.1, 1.0 if p.value[0] > 0 else 0.0]
        else:  # damping, friction
            targets = list(joints.values()) if p.target == "*" else [_find(joints, p, "joint")]
            for joint in targets:
                if p.kind == "damping":  # the linear term; MuJoCo reads the rest of the vector as polynomial terms
                    joint.damping = np.r_[p.value[0], np.asarray(joint.damping, dtype=float)[1:]]
                else:
                    joint.frictionloss = p.value[0]


def _find(table: dict, p: Perturbation, what: str):
    if p.target not in table:
        raise UserError(f"{p}: unknown {what} {p.target!r}; {what}s are {', '.join(table)}")
    return table[p.target]


def _set_range(joint, p: Perturbation) -> None:
    lo, hi = (float(v) for v in joint.range)
    unlimited = not (hi > lo)
    if p.op == "set":
        lo, hi = p.value
    elif unlimited:
        raise UserError(f"{p}: joint {p.target!r} has no range to {'restrict' if p.op == 'scale' else 'shift'}; set one with range:{p.target}=LO:HI")
    elif p.op == "scale":
        centre, half = (lo + hi) / 2, (hi - lo) / 2 * p.value[0]
        lo, hi = centre - half, centre + half
    else:
        lo, hi = lo + p.value[0], hi + p.value[0]
    joint.range = [lo, hi]
    joint.limited = 1  # mjLIMITED_TRUE


def _stretch_link(spec, link, p: Perturbation) -> None:
    """Move everything of the link's body on the positive side of its axis along the axis.

    A point at distance s = p·u along the axis goes to s·f; points behind the joint stay.
    Geom extents follow their end points, and with inertia from geometry the compiler
    recomputes mass and inertia from the new shapes.
    """
    nominal = current_link_length(spec, link)
    factor = p.value[0] if p.op == "scale" else p.value[0] / nominal
    axis = np.asarray(link.axis, dtype=float)

    def moved(point):
        point = np.asarray(point, dtype=float)
        along = linalg.dot(point, axis)
        return point + (factor - 1.0) * max(along, 0.0) * axis

    body = spec.body(link.body)
    for child in body.bodies:
        child.pos = moved(child.pos)
    for site in body.sites:
        site.pos = moved(site.pos)
    for geom in body.geoms:
        if not np.isnan(geom.fromto[0]):
            geom.fromto = np.r_[moved(geom.fromto[:3]), moved(geom.fromto[3:])]
        else:
            geom.pos = moved(geom.pos)


def current_link_length(spec: mujoco.MjSpec, link: Link) -> float:
    """Length of ``link`` in ``spec``: the farthest point of its body along its axis."""
    body = spec.body(link.body)
    axis = np.asarray(link.axis)
    points = [np.asarray(child.pos) for child in body.bodies] + [np.asarray(s.pos) for s in body.sites]
    for geom in body.geoms:
        if geom.name == PAYLOAD_GEOM:
            continue
        ends = geom.fromto if not np.isnan(geom.fromto[0]) else np.r_[geom.pos, geom.pos]
        points += [np.asarray(ends[:3]), np.asarray(ends[3:])]
    return max((linalg.dot(p, axis) for p in points), default=0.0)
