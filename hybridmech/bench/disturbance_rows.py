"""The graded test structures of the ``disturbance`` suite, each chosen so that it changes what the
mechanism does (its motion, its torques or its kinematics), and the measure of how often a
restricted range binds.

Grades are read from the nominal *training* episodes (``NominalMotion``), never from the test
episodes:

- link: the loop link whose length both re-shapes its loop and enters the end effector's forward
  kinematics (``upper_arm`` for the 6-dof arm: its change moves the passive joints *and* puts the
  nominal kinematics off; the coupler closes the loop but lies off the end effector's chain, so
  there the nominal kinematics scores like the structure's own), ±``link_pct`` % of its length;
- range: the passive joint with the widest nominal motion, restricted to the central quantile
  interval of its nominal ``q_exact`` that leaves out ``range_pct`` % of the training frames
  (``range:JOINT=LO:HI``). The nominal motion is heavy-tailed — most episodes keep the passive
  joint within a tenth of a radian, a few point-to-point ones reach ±0.7 — so shrinking the
  observed [min, max] envelope binds on < 3 % of frames even at −50 %; a quantile grade binds on
  about its share of frames in every row;
- payload: ``payload_pct`` % of the moving mass at the end effector;
- damping: every joint's viscous damping raised by ``damping_pct`` % of its nominal value;
- friction: dry friction (``frictionloss``, nominal 0) on every actuated joint of ``friction_pct`` %
  of that joint's RMS drive torque in the nominal training episodes (passive joints keep none);
- combined: link, range and payload at the same grade; the range interval moves with the passive
  joint's assembled home pose under the link change (a longer link shifts the joint's whole
  motion), so it keeps cutting the same share of the motion.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from hybridmech.core.errors import UserError


@dataclass(frozen=True)
class NominalMotion:
    """What the nominal training episodes say about the motion (grades are set from it)."""

    joint_names: list[str]
    q: np.ndarray  # (frames, J) q_exact of every valid training episode
    torque_rms: dict[str, float]  # RMS drive torque (tau_exact) of each actuated joint

    def joint(self, name: str) -> np.ndarray:
        return self.q[:, self.joint_names.index(name)]

    def interval(self, name: str, cut_pct: float) -> tuple[float, float]:
        """The central quantile interval of joint ``name`` that leaves out ``cut_pct`` % of the frames."""
        if not 0 <= cut_pct < 100:
            raise UserError(f"disturbance settings: a range grade cuts 0..100 % of the nominal frames, not {cut_pct:g}")
        lo, hi = (float(v) for v in np.quantile(self.joint(name), [cut_pct / 200, 1 - cut_pct / 200]))
        if not hi > lo:
            raise UserError(f"disturbance: joint {name!r} does not move in the nominal training data; choose another passive_joint")
        return lo, hi


def nominal_motion(train_data: Path) -> NominalMotion:
    from hybridmech.data import open_dataset

    with open_dataset(train_data) as ds:
        names = list(ds.joint_names)
        e = ds.episodes
        rows = np.flatnonzero(ds.split("train") & e.valid)
        frames = np.concatenate([np.arange(e.start[r], e.start[r] + e.length[r]) for r in rows])
        q = ds.channel("q_exact")[:][frames]
        tau = ds.channel("tau_exact")[:][frames]
        actuated = ds.actuated
    rms = {n: float(np.sqrt(np.mean(tau[:, j] ** 2))) for j, n in enumerate(names) if actuated[j]}
    return NominalMotion(names, q, rms)


def moving_mass(dof: int) -> float:
    from hybridmech.sim.mechanism import build

    m = build(dof=dof).model
    return float(sum(m.body_mass[b] for b in range(m.nbody) if m.body_jntnum[b] > 0))


def _kinematic_loop_link(dof: int, base, loop_links: list[str]) -> str:
    """The first loop link whose 1 % stretch both moves the assembled home pose (re-shapes its loop)
    and moves the end effector at the nominal joint angles (enters its forward kinematics); the
    last loop link where none does both."""
    import mujoco

    from hybridmech.sim.mechanism import EE_SITE, build

    def ee_at(model, q):
        data = mujoco.MjData(model)
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        return data.site_xpos[model.site(EE_SITE).id].copy()

    ee0 = ee_at(base.model, base.home)
    for name in loop_links:
        mech = build(dof=dof, perturbations=[f"link:{name}=1.01"])
        if np.abs(mech.home - base.home).max() > 1e-6 and np.linalg.norm(ee_at(mech.model, base.home) - ee0) > 1e-6:
            return name
    return loop_links[-1]


def perturbations(dof: int, settings, train_data: Path) -> tuple[list[dict], dict]:
    """The graded test structures: name, family, signed severity (%; the grade for combined rows),
    grade and perturbation strings; and what they were chosen from."""
    from hybridmech.sim.mechanism import build

    base = build(dof=dof)
    m = base.model
    motion = nominal_motion(train_data)
    in_loop = {m.body(m.jnt_bodyid[m.joint(j.name).id]).name for j in base.joints if j.loop}
    loop_links = [link.name for link in base.info.links if link.body in in_loop]
    link = _kinematic_loop_link(dof, base, loop_links) if settings.link == "auto" else settings.link
    passive = [j.name for j in base.joints if not j.actuated]
    if settings.passive_joint == "auto":
        if not passive:
            raise UserError(f"disturbance: the {dof}-dof mechanism has no passive joint to restrict; set passive_joint")
        joint = max(passive, key=lambda n: float(np.subtract(*np.quantile(motion.joint(n), [0.95, 0.05]))))
    else:
        joint = settings.passive_joint
    mass = moving_mass(dof)
    damping = {m.joint(i).name: float(m.dof_damping[m.jnt_dofadr[i]]) for i in range(m.njnt)}
    out = []

    def add(family, grade, severity, name, perturb):
        out.append({"name": name, "family": family, "severity": severity, "grade": grade, "perturb": perturb})

    for g, pct in enumerate(settings.link_pct, start=1):
        for sign in (-1, 1):
            add("link", g, sign * pct, f"link {link} {sign * pct:+g}%", [f"link:{link}={1 + sign * pct / 100:g}"])
    for g, pct in enumerate(settings.range_pct, start=1):
        lo, hi = motion.interval(joint, pct)
        add("range", g, -pct, f"range {joint} [{lo:+.3f}, {hi:+.3f}] (cuts {pct:g}% of nominal frames)", [f"range:{joint}={lo:.6g}:{hi:.6g}"])
    for g, pct in enumerate(settings.payload_pct, start=1):
        add("payload", g, pct, f"payload +{pct:g}% ({mass * pct / 100:.2f} kg)", [f"payload={mass * pct / 100:.4g}"])
    for g, pct in enumerate(settings.damping_pct, start=1):
        add("damping", g, pct, f"damping +{pct:g}% (every joint)", [f"damping:{n}={d * (1 + pct / 100):.6g}" for n, d in damping.items()])
    for g, pct in enumerate(settings.friction_pct, start=1):
        name = f"friction {pct:g}% of RMS drive torque"
        add("friction", g, pct, name, [f"friction:{n}={t * pct / 100:.6g}" for n, t in motion.torque_rms.items()])
    j = next(jj.dof for jj in base.joints if jj.name == joint)
    for g, (lp, rp, pp) in enumerate(zip(settings.link_pct, settings.range_pct, settings.payload_pct, strict=True), start=1):
        stretch = f"link:{link}={1 + lp / 100:g}"
        offset = float(build(dof=dof, perturbations=[stretch]).home[j] - base.home[j])  # the joint's motion moves with its home pose
        lo, hi = motion.interval(joint, rp)
        name = f"combined grade {g} (link +{lp:g}%, range cut {rp:g}%, payload +{pp:g}%)"
        add("combined", g, g, name, [stretch, f"range:{joint}={lo + offset:.6g}:{hi + offset:.6g}", f"payload={mass * pp / 100:.4g}"])
    meta = {
        "link": link,
        "passive_joint": joint,
        "moving_mass_kg": mass,
        "nominal_damping": damping,
        "nominal_drive_torque_rms": motion.torque_rms,
        "passive_envelope": [float(motion.joint(joint).min()), float(motion.joint(joint).max())],
    }
    return out, meta


def range_binding(perturbed: Path, tests: list[dict], joint: str, dof: int) -> dict[int, dict]:
    """Per structure with a range restriction: the share of its frames at which the restricted joint
    is within 0.5 % of the new width of a limit or beyond it ("binds"), the largest overshoot past
    a limit (MuJoCo's limits are soft: a motor pushing into one sinks it a few mrad) and the limits."""
    from hybridmech.data import open_dataset
    from hybridmech.sim.mechanism import build

    out = {}
    with open_dataset(perturbed) as ds:
        q = ds.channel("q_exact")[:, list(ds.joint_names).index(joint)]
        start, length, config, valid = ds.episodes.start, ds.episodes.length, ds.episodes.config, ds.episodes.valid
    for k, t in enumerate(tests, start=1):
        if not any(p.startswith("range:") for p in t["perturb"]):
            continue
        mech = build(dof=dof, perturbations=t["perturb"])
        lo, hi = next(jj.range for jj in mech.joints if jj.name == joint)
        tol = 0.005 * (hi - lo)
        rows = np.flatnonzero((config == k) & valid)
        frames = np.concatenate([q[start[e] : start[e] + length[e]] for e in rows]) if len(rows) else np.zeros(0)
        binds = float(((frames <= lo + tol) | (frames >= hi - tol)).mean()) if len(frames) else float("nan")
        overshoot = float(max(lo - frames.min(), frames.max() - hi, 0.0)) if len(frames) else float("nan")
        out[k] = {"binds": binds, "overshoot": overshoot, "limits": [float(lo), float(hi)]}
    return out


def motion_shift(perturbed: Path, twin: Path) -> dict[int, dict[str, float]]:
    """Per test structure k ≥ 1, how far its episodes move from their nominal twins (the same
    episode index: reference, noise and controller alike): the RMS change of the actuated joints'
    angles [mrad] and of their joint torques [N·m], over every frame of the episodes valid in both."""
    from hybridmech.data import open_dataset

    sums: dict[int, np.ndarray] = {}  # k -> (Σ dq², Σ dτ², values)
    with open_dataset(perturbed) as p, open_dataset(twin) as t:
        act = np.flatnonzero(p.actuated)
        twin_row = {int(e): r for r, e in enumerate(t.episodes.index) if t.episodes.valid[r]}
        for row, (e, k) in enumerate(zip(p.episodes.index, p.episodes.config, strict=True)):
            if k == 0 or not p.episodes.valid[row] or int(e) not in twin_row:
                continue
            a, b = p.episode(row, ["q_exact", "tau_exact"]), t.episode(twin_row[int(e)], ["q_exact", "tau_exact"])
            dq, dtau = a["q_exact"][:, act] - b["q_exact"][:, act], a["tau_exact"][:, act] - b["tau_exact"][:, act]
            sums.setdefault(int(k), np.zeros(3))[:] += [(dq**2).sum(), (dtau**2).sum(), dq.size]
    return {k: {"joint_rms_mrad": float(np.sqrt(s[0] / s[2]) * 1e3), "torque_rms_nm": float(np.sqrt(s[1] / s[2]))} for k, s in sorted(sums.items())}
