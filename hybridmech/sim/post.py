"""A block of raw logs → the schema channels, their checks and running statistics.

``BlockPost`` does it in numpy for all episodes of a block at once; ``CompiledBlockPost`` hands
it to ``native/fieldbus.c`` (run inside ``CompiledCycles.episode``) where every loop closes
between two sites. Both give the same channels bit for bit.
"""

from __future__ import annotations

import mujoco
import numpy as np

from hybridmech.sim.channels import CHANNELS
from hybridmech.sim.episodes import Draws
from hybridmech.sim.inputs import ChunkInput
from hybridmech.sim.loop_kinematics import LoopKinematics
from hybridmech.sim.measure import quantize
from hybridmech.sim.mechanism import Mechanism, loop_gaps
from hybridmech.sim.native import fieldbus
from hybridmech.sim.rotation import mat_to_quat
from hybridmech.sim.scratch import scratch
from hybridmech.sim.stats import MOMENTS, STATS_CHANNELS, merge_stats, partial_stats


class BlockPost:
    """Turns a block of raw logs into the schema channels, checks them and keeps running
    per-episode statistics — for all episodes of the block at once."""

    def __init__(self, inp: ChunkInput, kin: LoopKinematics, draws: Draws, log: dict[str, np.ndarray]):
        self.inp, self.mechs, self.kin, self.ee = inp, inp.mechs, kin, inp.ee
        self.noise, self.drop, self.dt, self.log = draws.noise, draws.drop, draws.dt, log
        self.act = inp.act
        self.W = W = inp.window
        # the last W frames of measured q and of time, right-aligned: the velocity window reaches back into them
        self.carry_q, self.carry_t = np.zeros((inp.n, W, inp.model.nv)), np.zeros((inp.n, W))
        self.stats: dict[str, dict] = {}

    def process(self, b0: int, b: int, rows: np.ndarray) -> tuple[dict[str, np.ndarray], dict[int, str]]:
        """Frames [b0, b0 + b) of episodes ``rows``: every schema channel, (len(rows), b, ...)
        each; why episodes (by position in ``rows``) fail the checks; the statistics updated."""
        channels = self.block(b0, b, rows)
        rejected = self.rejections(channels)
        self.accumulate(channels, rows)
        return channels, rejected

    def block(self, b0: int, b: int, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Every schema channel of frames [b0, b0 + b) of episodes ``rows``, (len(rows), b, ...) each."""
        sel = slice(None) if len(rows) == len(self.mechs) else rows  # a view when all are alive
        raw = {name: value[sel, :b] for name, value in self.log.items()}
        time, q_exact, tau_exact = raw["time"], raw["q_exact"], raw["qfrc_actuator"]
        r = len(rows)
        q = quantize(q_exact, self.inp.resolution)
        tau = np.zeros_like(tau_exact)
        tau[..., self.act] = quantize(tau_exact[..., self.act] + self.noise[sel, b0 : b0 + b], self.inp.torque_resolution)
        site_xpos = raw["site_xpos"]
        if self.kin.site_form:  # site-form: from the log
            flat = site_xpos.reshape((r * b,) + site_xpos.shape[2:])
            gaps = [_norm3(pa - pb) for pa, pb in self.kin.loop_points(flat, None, None)]
            gap = np.stack(gaps, axis=-1).reshape(r, b, -1) if gaps else np.zeros((r, b, 0))
        else:  # body-form connects: recompute from the exact poses
            gap = np.stack([_body_form_gaps(self.mechs[i], q_exact[e]) for e, i in enumerate(rows)])
        nM = raw["M"].shape[-1]
        self.sparse_inertia = raw["M"]
        return {
            "time": time,
            "dt": self.dt[sel, b0 : b0 + b],
            "q": q,
            "qd": self._velocity(q, time, b0, rows),
            "tau": tau,
            "q_exact": q_exact,
            "qd_exact": raw["qd_exact"],
            "qdd_exact": raw["qacc"],
            "tau_exact": tau_exact,
            "ctrl_cmd": raw["ctrl_cmd"],
            "ctrl_applied": raw["ctrl_applied"],
            "qfrc_bias": raw["qfrc_bias"],
            "qfrc_passive": raw["qfrc_passive"],
            "qfrc_constraint": raw["qfrc_constraint"],
            "M": self.kin.dense_inertia(raw["M"].reshape(r * b, nM)).reshape(r, b, self.kin.nv, self.kin.nv),
            "ee_pos": np.ascontiguousarray(site_xpos[:, :, self.ee]),
            "ee_quat": mat_to_quat(raw["ee_xmat"].reshape(r * b, 9)).reshape(r, b, 4),
            "joint_pos": raw["xanchor"],
            "loop_gap": gap,
            "dropped": self.drop[sel, b0 : b0 + b].view(np.uint8),
            "q_ref": raw["q_ref"],
            "qd_ref": raw["qd_ref"],
            "qdd_ref": raw["qdd_ref"],
        }

    def _velocity(self, q, time, b0, rows):
        """The drive's window velocity (``window_velocity``), continued across blocks."""
        W, b = self.W, q.shape[1]
        c = min(W, b0)  # frames of the window that lie in earlier blocks
        ext_q = np.concatenate([self.carry_q[rows, W - c :], q], axis=1) if c else q
        ext_t = np.concatenate([self.carry_t[rows, W - c :], time], axis=1) if c else time
        k = np.arange(b0, b0 + b)
        cur, past = k - (b0 - c), np.maximum(k - W, 0) - (b0 - c)
        dt = ext_t[:, cur] - ext_t[:, past]
        qd = np.where(dt[..., None] > 0, (ext_q[:, cur] - ext_q[:, past]) / np.where(dt > 0, dt, 1.0)[..., None], 0.0)
        keep = min(W, c + b)
        if keep:
            self.carry_q[rows, W - keep :] = ext_q[:, -keep:]
            self.carry_t[rows, W - keep :] = ext_t[:, -keep:]
        return qd

    def rejections(self, channels: dict) -> dict[int, str]:
        """Why episodes (by position in the block) fail the scenario's checks; {} when none do."""
        out: dict[int, str] = {}
        for name, value in channels.items():
            if name not in CHECKED:
                continue
            if name == "M":  # the dense M holds the same numbers as MuJoCo's sparse rows, and zeros
                value = self.sparse_inertia
            if value.size:
                for e in np.flatnonzero(~np.isfinite(value.reshape(len(value), -1)).all(axis=1)):
                    out.setdefault(int(e), f"non-finite values in {name}")
        gap, limit = channels["loop_gap"], self.inp.max_loop_gap
        if gap.size:
            worst = gap.max(axis=2)  # (episodes, frames)
            for e in np.flatnonzero(worst.max(axis=1) > limit):
                k = int(np.argmax(worst[e]))
                out.setdefault(int(e), _gap_reason(worst[e, k], channels["time"][e, k], limit))
        return out

    def accumulate(self, channels: dict, rows: np.ndarray) -> None:
        for name in STATS_CHANNELS:
            part = partial_stats(channels[name])
            if name not in self.stats:
                shape = part["mean"].shape[1:]
                self.stats[name] = {"count": 0, **{key: np.zeros((len(self.mechs),) + shape) for key in MOMENTS}}
            total = self.stats[name]
            if total["count"] == 0:
                for key in MOMENTS:
                    total[key][rows] = part[key]
            else:
                merged = merge_stats([{"count": total["count"], **{key: total[key][rows] for key in MOMENTS}}, part])
                for key in MOMENTS:
                    total[key][rows] = merged[key]
            total["count"] += part["count"]


def _body_form_gaps(mech: Mechanism, q_exact: np.ndarray) -> np.ndarray:
    data = mujoco.MjData(mech.model)
    out = np.empty((len(q_exact), len(mech.loops)))
    for k, q in enumerate(q_exact):
        data.qpos[:] = q
        mujoco.mj_kinematics(mech.model, data)
        out[k] = loop_gaps(mech.model, data)
    return out


def _norm3(d: np.ndarray) -> np.ndarray:
    """Length of (..., 3) vectors, summed in the order fieldbus.c sums them."""
    return np.sqrt(d[..., 0] * d[..., 0] + d[..., 1] * d[..., 1] + d[..., 2] * d[..., 2])


def _gap_reason(gap: float, t: float, limit: float) -> str:
    return f"loop gap {gap * 1e6:.1f} µm at t={t:.3f} s exceeds {limit * 1e6:g} µm"


# the channels checked for non-finite values, in schema order: q, qd and tau are elementwise
# from q_exact and tau_exact (finite when they are), dropped is not a float
CHECKED = tuple(c.name for c in CHANNELS if c.name not in ("q", "qd", "tau", "dropped"))
# the schema channels that are MuJoCo's fields as logged, by log name
FROM_LOG = {
    "time": "time", "q_exact": "q_exact", "qd_exact": "qd_exact", "qdd_exact": "qacc", "tau_exact": "qfrc_actuator",
    "ctrl_cmd": "ctrl_cmd", "ctrl_applied": "ctrl_applied", "qfrc_bias": "qfrc_bias", "qfrc_passive": "qfrc_passive",
    "qfrc_constraint": "qfrc_constraint", "joint_pos": "xanchor", "q_ref": "q_ref", "qd_ref": "qd_ref", "qdd_ref": "qdd_ref",
}  # fmt: skip


class CompiledBlockPost:
    """``BlockPost`` in C (``fieldbus.CompiledPost``, run by ``CompiledCycles.episode``), for
    loops that close between sites: the same channels bit for bit and the same checks; the
    statistics equal to rounding (the sums over a block's frames run in another order than
    numpy's pairwise ones)."""

    def __init__(self, inp: ChunkInput, kin: LoopKinematics, draws: Draws, log: dict[str, np.ndarray]):
        model = inp.model
        n, B = log["time"].shape
        nv, W = model.nv, inp.window
        sites = np.array([[site for site, _, _ in ends] for ends in kin.points], np.int32).reshape(-1, 2)
        shapes = {"dt": (), "q": (nv,), "qd": (nv,), "tau": (nv,), "M": (nv, nv), "ee_pos": (3,), "ee_quat": (4,), "loop_gap": (len(sites),)}
        computed = {name: scratch(f"channel_{name}", (n, B) + shape) for name, shape in shapes.items()}
        computed["dropped"] = np.empty((n, B), np.uint8)
        self.sources = {c.name: log[FROM_LOG[c.name]] if c.name in FROM_LOG else computed[c.name] for c in CHANNELS}  # (n, B, ...) each
        self.checked = [name for name in CHECKED if self.sources[name].size]
        self.stats = {name: {"count": 0, **{key: np.zeros((n,) + self.sources[name].shape[2:]) for key in MOMENTS}} for name in STATS_CHANNELS}
        sizes = dict(
            n=n, block=B, cycles=inp.cycles, nv=nv, na=inp.na, nM=model.nC, nloop=len(sites), ee=inp.ee, nsite=model.nsite, window=W,
            torque_res=inp.torque_resolution, inv_torque_res=inp.inv_torque_resolution, max_gap=inp.max_loop_gap,
        )  # fmt: skip
        arrays = {
            "act": np.ascontiguousarray(inp.act, np.int32),
            "res": inp.resolution,
            "inv_res": inp.inv_resolution,
            "m_index": np.ascontiguousarray(kin.m_index, np.int32),
            "loop_sites": sites,
            "noise": draws.noise,
            "dt": draws.dt,
            "drop": draws.drop.view(np.uint8),
            **{name: log[name] for name in ("time", "q_exact", "site_xpos", "ee_xmat")},
            "tau_exact": log["qfrc_actuator"],
            "M_sparse": log["M"],
            **{name if name != "dt" else "dt_out": a for name, a in computed.items()},
            "carry_q": np.zeros((n, W, nv)),
            "carry_t": np.zeros((n, W)),
        }
        checks = [log["M"] if name == "M" else self.sources[name] for name in self.checked]  # M: MuJoCo's sparse rows hold the same numbers
        stats = [(self.sources[name], tuple(s[key] for key in MOMENTS)) for name, s in self.stats.items()]
        self.post = fieldbus.CompiledPost(sizes, arrays, checks, stats)
        self.limit = inp.max_loop_gap

    def reason(self, verdict: int, gap: float, when: float) -> str:
        """Why an episode failed the checks, from fieldbus.c's verdict."""
        return f"non-finite values in {self.checked[verdict - 1]}" if verdict > 0 else _gap_reason(gap, when, self.limit)
