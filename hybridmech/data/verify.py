"""Physics checks of a dataset against the models embedded in it (``hybridmech verify``).

Each check rebuilds the configuration's model from the MJCF stored in the file, replays sampled
frames by setting the logged exact q, q̇ and applied command, and compares MuJoCo's own answers
with the logged channels; the equation of motion is checked on every frame of the sampled
episodes from the logged channels alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.data.reader import Dataset
from hybridmech.sim.quiet import quiet_mujoco


@dataclass
class Check:
    name: str
    value: float
    limit: float
    unit: str
    note: str = ""
    informational: bool = False

    @property
    def passed(self) -> bool:
        return self.informational or bool(self.value <= self.limit)


def _sample(rows: np.ndarray, count: int, rng) -> np.ndarray:
    return rows if len(rows) <= count else np.sort(rng.choice(rows, count, replace=False))


def verify(ds: Dataset, *, episodes: int = 8, frames: int = 40, seed: int = 0, on_progress=None) -> list[Check]:
    """The checks of ``episodes`` sampled episodes, ``frames`` frames each; ``on_progress(done,
    total)`` counts the replayed episodes."""
    # checking nothing must not read as "all checks passed"
    if episodes < 1:
        raise UserError(f"`episodes` must be ≥ 1 to verify anything (got {episodes})")
    if frames < 1:
        raise UserError(f"`frames` must be ≥ 1 to verify anything (got {frames})")
    with quiet_mujoco():  # the replay's warnings (a contact-rich model warns) must not land in the user's folder
        return _verify(ds, episodes, frames, seed, on_progress)


def _verify(ds: Dataset, episodes: int, frames: int, seed: int, on_progress) -> list[Check]:
    rng = np.random.default_rng(seed)
    rows = _sample(np.flatnonzero(ds.episodes.valid), episodes, rng)
    models = {}
    ee_err = m_err = bias_err = tau_err = anchor_err = qacc_err = 0.0
    residual_rel, fd_rel, grid_err = 0.0, 0.0, 0.0
    gap_max = 0.0
    step_q = step_qd = 0.0
    resolution = np.deg2rad(_scenario_value(ds, "fieldbus", "encoder_resolution_deg"))
    substeps = int(_scenario_value(ds, "fieldbus", "substeps"))
    hinge = np.array([k == "hinge" for k in _json(ds, "joint_kinds")])
    for done, row in enumerate(rows, 1):
        config = int(ds.episodes.config[row])
        if config not in models:
            models[config] = ds.config_model(config)
        model = models[config]
        data = mujoco.MjData(model)
        ep = ds.episode(row)
        ee = model.site("ee").id
        acts = ds.actuator_indices(model)
        picks = _sample(np.arange(len(ep["time"]) - 1), frames, rng)
        for k in picks:
            data.qpos[:], data.qvel[:] = ep["q_exact"][k], ep["qd_exact"][k]
            data.ctrl[:] = 0.0
            data.ctrl[acts] = ep["ctrl_applied"][k]
            model.opt.timestep = ep["dt"][k] / substeps  # this cycle's (jittered) physics step
            mujoco.mj_forward(model, data)
            dense = np.zeros((model.nv, model.nv))
            mujoco.mj_fullM(model, data, dense)
            ee_err = max(ee_err, np.abs(data.site_xpos[ee] - ep["ee_pos"][k]).max())
            m_err = max(m_err, np.abs(dense - ep["M"][k]).max() / np.abs(ep["M"][k]).max())
            bias_err = max(bias_err, np.abs(data.qfrc_bias - ep["qfrc_bias"][k]).max() / max(np.abs(ep["qfrc_bias"][k]).max(), 1e-12))
            tau_err = max(tau_err, np.abs(data.qfrc_actuator - ep["tau_exact"][k]).max())
            anchor_err = max(anchor_err, np.abs(data.xanchor - ep["joint_pos"][k]).max())
            qacc_err = max(qacc_err, np.abs(data.qacc - ep["qdd_exact"][k]).max() / max(np.abs(ep["qdd_exact"][k]).max(), 1e-9))
            # one cycle of MuJoCo's own stepping from the logged state lands on the next frame
            for _ in range(substeps):
                mujoco.mj_step(model, data)
            step_q = max(step_q, np.abs(data.qpos - ep["q_exact"][k + 1]).max())
            step_qd = max(step_qd, np.abs(data.qvel - ep["qd_exact"][k + 1]).max() / max(np.abs(ep["qd_exact"][k + 1]).max(), 1e-3))
        # equation of motion on every frame, from the logged channels alone
        torque_rms = np.sqrt(np.mean(ep["tau_exact"] ** 2))
        residual = np.einsum("kij,kj->ki", ep["M"], ep["qdd_exact"]) + ep["qfrc_bias"] - ep["tau_exact"] - ep["qfrc_passive"] - ep["qfrc_constraint"]
        residual_rel = max(residual_rel, np.abs(residual).max() / torque_rms)
        fd = np.diff(ep["qd_exact"], axis=0) / np.diff(ep["time"])[:, None]
        fd_residual = (
            np.einsum("kij,kj->ki", ep["M"][:-1], fd)
            + ep["qfrc_bias"][:-1]
            - ep["tau_exact"][:-1]
            - ep["qfrc_passive"][:-1]
            - ep["qfrc_constraint"][:-1]
        )
        fd_rel = max(fd_rel, np.sqrt(np.mean(fd_residual**2)) / torque_rms)
        if hinge.any() and resolution > 0:
            steps = ep["q"][:, hinge] / resolution
            grid_err = max(grid_err, np.abs(steps - np.rint(steps)).max())
        if on_progress is not None:
            on_progress(done, len(rows))
    gap = ds.channel("loop_gap")
    if gap.shape[1]:
        for start in range(0, gap.shape[0], 1 << 18):
            gap_max = max(gap_max, float(gap[start : start + (1 << 18)].max()))
    n = len(rows)
    return [
        Check("end-effector position (replay)", ee_err, 1e-9, "m", f"{n} episodes × {frames} frames"),
        Check("mass matrix M(q) (replay)", m_err, 1e-9, "relative"),
        Check("bias forces c(q, q̇) (replay)", bias_err, 1e-9, "relative"),
        Check("actuator torque from the applied command (replay)", tau_err, 1e-9, "N·m"),
        Check("joint anchors (replay)", anchor_err, 1e-9, "m"),
        Check("equation of motion r = Mq̈ + c − τ − passive − constraint", residual_rel, 1e-6, "of RMS torque", "every frame, logged exact q̈"),
        Check(
            "same with finite-difference q̈ of the logged q̇ (RMS)",
            fd_rel,
            np.inf,
            "of RMS torque",
            "implicitfast integrates damping implicitly, so Δq̇/Δt ≠ q̈",
            informational=True,
        ),
        Check("acceleration q̈ (replay, constraint solver)", qacc_err, 1e-4, "relative", "iterative solver, warm start differs"),
        Check("one cycle of mj_step from a frame lands on the next: q", step_q, 1e-9, "rad|m", "stored model, logged dt"),
        Check("… and q̇", step_qd, 1e-4, "relative", "iterative solver, warm start differs"),
        Check("measured angles on the encoder grid", grid_err, 1e-6, "of a count"),
        Check("loop gap, all frames", gap_max, 1e-4, "m"),
    ]


def _json(ds: Dataset, key: str):
    import json

    return json.loads(ds.attrs[key])


def _scenario_value(ds: Dataset, section: str, key: str):
    import json

    return json.loads(ds.attrs["scenario"])[section][key]
