"""Joint-space control of a closed-loop mechanism in its actuated coordinates.

The actuated joints θ are the independent coordinates; the passive loop joints follow through
q̇ = N θ̇ with N the loop null-space basis (``mechanism.nullspace_basis``). Projected through N,
the equation of motion M q̈ + c = Bτ + passive + Jᵀλ becomes τ = Nᵀ(M q̈ + c − passive): the
constraint forces drop out because J N = 0. That projection gives the feed-forward (gravity,
Coriolis and inertia seen by the motors) and the reduced inertia Nᵀ M N that scales the PD
gains of each motor, so light wrist joints and heavy shoulder joints get the same bandwidth.
"""

from __future__ import annotations

import mujoco
import numpy as np

from hybridmech.sim import libm, linalg
from hybridmech.sim.family import FAMILY
from hybridmech.sim.mechanism import Mechanism, loop_gaps, loop_jacobian, nullspace_basis
from hybridmech.sim.quiet import quiet_mujoco
from hybridmech.sim.scenario import Controller


def dense_inertia(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    out = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, out)
    return out


def projection(mech: Mechanism, data: mujoco.MjData) -> np.ndarray:
    """(nv, na) loop null-space basis at the pose in ``data`` (kinematics and comPos done)."""
    _, jac = loop_jacobian(mech.model, data)
    return nullspace_basis(jac, mech.actuated_dofs, mech.passive_dofs)


def reduced_inertia(mech: Mechanism, data: mujoco.MjData) -> np.ndarray:
    """(na, na) inertia the motors see, Nᵀ M N, at the pose in ``data``."""
    basis = projection(mech, data)
    return linalg.matmul(linalg.matmul(basis.T, dense_inertia(mech.model, data)), basis)


def pd_gains(mech: Mechanism, config: Controller) -> tuple[np.ndarray, np.ndarray]:
    """(kp, kd), each (na,): ``config.bandwidth_hz`` and ``damping_ratio`` for every motor, scaled
    by each motor's inertia at home.

    The built-in family takes the diagonal of the reduced inertia Nᵀ M N. A user's model may
    couple its joints strongly (a light hinge on a body that slides: the diagonal counts the
    body's mass times its lever, which the hinge alone never sees), and diagonal gains then put
    a closed-loop mode far above the bandwidth; there each motor's gain scales with the inertia
    it sees when the others move freely, 1 / ((Nᵀ M N)⁻¹)ᵢᵢ, which keeps every mode within
    √(motors) × the bandwidth.
    """
    data = mech.new_data()
    reduced = reduced_inertia(mech, data)
    builtin = FAMILY.get(mech.info.dof) is mech.info
    inertia = np.diag(reduced) if builtin else 1.0 / np.diag(linalg.cholesky_solve(reduced[None], np.eye(len(reduced))[None])[0])
    omega = 2 * np.pi * config.bandwidth_hz
    return omega**2 * inertia, 2 * config.damping_ratio * omega * inertia


def feedforward(mech: Mechanism, data: mujoco.MjData, qacc: np.ndarray | None = None) -> np.ndarray:
    """(na,) motor torques Nᵀ(M q̈ + c − passive) at the state in ``data`` (mj_forward done).

    With ``qacc`` None only the bias (gravity, Coriolis, centrifugal) is compensated.
    """
    basis = projection(mech, data)
    force = data.qfrc_bias - data.qfrc_passive
    if qacc is not None:
        force = force + linalg.matmul(dense_inertia(mech.model, data), qacc)
    return linalg.matmul(basis.T, force)


def hold_and_excite(
    mech: Mechanism,
    *,
    seconds: float,
    amplitude: float = 0.0,
    frequency_hz: float = 0.5,
    seed: int = 0,
    controller: Controller = Controller(bandwidth_hz=8.0),
    return_qpos: bool = False,
):
    """Track sinusoids of ``amplitude`` (fraction of each range) around home with ``controller``'s
    gains; return the loop gap (steps, nloop) of every step, and with ``return_qpos`` the poses
    (steps, nq) too. amplitude 0 holds the mechanism at rest under gravity."""
    model, data = mech.model, mech.new_data()
    kp, kd = pd_gains(mech, controller)
    act, acts = mech.actuated_dofs, mech.actuator_of_dof
    gear = mech.gear
    limit = mech.torque_limit
    lo, hi = model.jnt_range[act].T
    span = np.where(model.jnt_limited[act].astype(bool), (hi - lo) / 2, 1.0)
    phase = np.random.default_rng(seed).uniform(0, 2 * np.pi, len(act))
    home = mech.home[act]
    w = 2 * np.pi * frequency_hz
    gaps, poses = [], []

    steps = int(round(seconds / model.opt.timestep))
    with quiet_mujoco():  # an extreme edit may make MuJoCo warn: no MUJOCO_LOG.TXT in the user's folder
        for _ in range(steps):
            t = data.time
            ref = home + amplitude * span * libm.sin(w * t + phase) * np.minimum(1.0, t)  # ramp in over 1 s
            dref = amplitude * span * w * libm.cos(w * t + phase) * np.minimum(1.0, t)
            tau = feedforward(mech, data) + kp * (ref - data.qpos[act]) + kd * (dref - data.qvel[act])
            data.ctrl[acts] = np.clip(tau, -limit, limit) / gear
            mujoco.mj_step(model, data)
            mujoco.mj_kinematics(model, data)
            gaps.append(loop_gaps(model, data))
            poses.append(data.qpos.copy())
    return (np.array(gaps), np.array(poses)) if return_qpos else np.array(gaps)
