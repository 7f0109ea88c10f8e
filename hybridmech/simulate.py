"""The 1 kHz fieldbus loop, vectorized over a chunk of episodes on ``mujoco.batch``.

Every episode of a chunk is one simulation of one ``Batch``; configurations differ only in model
fields, which are expanded per simulation (bit-identical to running each configuration's own
model). Per cycle k, for all simulations at once:

1. sample the exact state (time, q, q̇) — the start of the cycle;
2. the drive measures: q quantized to the encoder grid, q̇ as the difference of quantized
   positions over a window, by timestamps;
3. the controller computes τ_cmd = τ_ff + Kp(θ_ref − θ_meas) + Kd(θ̇_ref − θ̇_meas), clipped;
4. the fieldbus delivers τ_cmd[k − latency] unless this cycle's frame is dropped (the drive then
   holds its last command);
5. MuJoCo steps for this cycle's (jittered) duration; the forces, accelerations and kinematics it
   computes in that step describe the cycle's start state, and are logged with it.

The feed-forward τ_ff = Nᵀ(M N θ̈_ref + c − passive) projects the dynamics through the loop
null-space basis N (``control.py``); M, c, N are refreshed every ``feedforward_period_cycles``
from the latest sampled state (the exact one rather than its 0.01°-quantized reading: the
model terms differ by less than 2e-4 relative), and Nᵀ M N θ̈_ref is applied every cycle.

The logs leave in blocks of ``BLOCK_CYCLES``: every BLOCK_CYCLES cycles the block's raw fields
become schema channels for all episodes at once (``_BlockPost``), are checked, folded into
running per-episode statistics and handed to ``write``, and the block's buffers are reused. A
chunk's memory thus depends on its episodes, not on their length, and stays in pages already
touched (first-touch page faults cost more here than the step whose data they hold).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import batch as mjbatch

from hybridmech.control import ControllerConfig, pd_gains
from hybridmech.mechanism import EE_SITE, Mechanism
from hybridmech.motion import reference
from hybridmech.scenario import Scenario

SLIDE_RESOLUTION = 1e-5  # m: encoder grid of slide joints


@dataclass(frozen=True)
class EpisodeTask:
    index: int  # episode number within the scenario
    config: int  # configuration number
    family: str  # reference-motion family


def tasks_for(scenario: Scenario) -> list[EpisodeTask]:
    families, n_config = scenario.motion.families, scenario.structure.configurations
    return [EpisodeTask(i, i % n_config, families[(i // n_config) % len(families)]) for i in range(scenario.episodes)]


def episode_rng(scenario: Scenario, index: int) -> np.random.Generator:
    """Each episode's own stream: independent of chunking, workers and other episodes."""
    return np.random.default_rng(np.random.SeedSequence([scenario.seed, index]))


def encoder_resolution(mech: Mechanism, scenario: Scenario) -> np.ndarray:
    hinge = np.deg2rad(scenario.fieldbus.encoder_resolution_deg)
    return np.array([SLIDE_RESOLUTION if j.kind == "slide" else hinge for j in mech.joints])


def quantize(x: np.ndarray, resolution) -> np.ndarray:
    """Round to the nearest multiple of ``resolution`` (as rint(x · (1/res)) · res, the same
    operations the live loop uses, so both give identical bits); 0 leaves x unquantized."""
    resolution = np.asarray(resolution, dtype=float)
    if np.all(resolution > 0):
        return np.rint(x * (1.0 / resolution)) * resolution
    safe = np.where(resolution > 0, resolution, 1.0)
    return np.where(resolution > 0, np.rint(x * (1.0 / safe)) * safe, x)


def window_velocity(q_meas: np.ndarray, time: np.ndarray, window: int) -> np.ndarray:
    """(K, ...) velocity a drive derives from quantized positions: (q[k] − q[k−W]) / (t[k] − t[k−W]),
    with k − W clipped to 0 at the start (0 at k = 0). The live loop computes the same values."""
    past = np.maximum(np.arange(len(time)) - window, 0)
    dt = time - time[past]
    dt = dt.reshape(dt.shape + (1,) * (q_meas.ndim - 1))
    return np.where(dt > 0, (q_meas - q_meas[past]) / np.where(dt > 0, dt, 1.0), 0.0)


# ---------------------------------------------------------------------------------------------


class _Kinematics:
    """Dense M and the loop null-space basis N from a batch's derived fields, in numpy.

    The loop Jacobian of a world point p on body b is Σ over the joints j above b of
    axis_j × (p − anchor_j) (hinge) or axis_j (slide); MuJoCo already computed axes and anchors.
    """

    def __init__(self, mech: Mechanism):
        m = mech.model
        self.nv = m.nv
        data = mujoco.MjData(m)
        data.M[:] = np.arange(1, m.nM + 1)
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
        self.points = []  # per loop: ((site or -1, body, anchor), (…))
        for e in range(m.neq):
            if m.eq_type[e] != mujoco.mjtEq.mjEQ_CONNECT:
                continue
            a, b = m.eq_obj1id[e], m.eq_obj2id[e]
            if m.eq_objtype[e] == mujoco.mjtObj.mjOBJ_SITE:
                ends = ((a, m.site_bodyid[a], None), (b, m.site_bodyid[b], None))
            else:
                ends = ((-1, a, m.eq_data[e, 0:3].copy()), (-1, b, m.eq_data[e, 3:6].copy()))
            self.points.append(ends)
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
                else:
                    pts.append(xpos[:, body] + np.einsum("nij,j->ni", xmat[:, body].reshape(-1, 3, 3), anchor))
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
        jpt = jp.transpose(0, 2, 1)
        basis[:, self.passive] = -np.linalg.solve(jpt @ jp, jpt @ ja)
        return basis


def _model_fields_differing(models: list[mujoco.MjModel]) -> list[str]:
    base, out = models[0], []
    for name in sorted(mjbatch.MODEL_FIELDS):
        if name.startswith("opt."):
            continue
        ref = getattr(base, name, None)
        if isinstance(ref, np.ndarray) and any(not np.array_equal(getattr(m, name), ref, equal_nan=True) for m in models[1:]):
            out.append(name)
    return out


_POOL: dict[str, np.ndarray] = {}


def _buffer(name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A reused scratch array: fresh memory costs a page fault per 4 KiB on first touch, which
    on a VM costs more than the simulation step whose data it holds."""
    size = int(np.prod(shape))
    pooled = _POOL.get(name)
    if pooled is None or pooled.size < size:
        pooled = _POOL[name] = np.empty(size)
    return pooled[:size].reshape(shape)


BLOCK_CYCLES = 250  # cycles logged between two hand-offs to ``write``: memory no longer grows with the episode


def chunk_memory(episodes: int, cycles: int, mech: Mechanism) -> int:
    """Bytes a chunk of ``episodes`` × ``cycles`` holds: its inputs drawn up front (timing,
    references, drops, noise: ~33 bytes per actuator and cycle) plus three blocks' worth of logs
    (raw, channels, scratch)."""
    from hybridmech.dataset import frame_bytes

    inputs = 17 + 32 * len(mech.actuated_dofs)
    return episodes * (cycles * inputs + 3 * min(cycles, BLOCK_CYCLES) * frame_bytes(mech))


def simulate_chunk(configs: list[Mechanism], tasks: list[EpisodeTask], scenario: Scenario, *, write=None, progress=None) -> list[dict]:
    """Run ``tasks`` (episodes) of ``configs`` together, as one batch.

    The logs go out in blocks of ``BLOCK_CYCLES``: ``write(position, start, channels)`` receives,
    for each episode still valid, every schema channel as a (B, ...) array of frames
    [start, start + B) (valid only during the call). Without ``write`` the result keeps whole
    copies under ``channels``. An episode that diverges or breaks a check stops receiving
    blocks; its earlier blocks are left to the caller to discard. Returns one dict per task:
    ``status`` ("ok" | "diverged"), ``reason`` and, for "ok", ``stats`` (per channel of
    STATS_CHANNELS: count, mean, m2, min, max over frames). ``progress(steps)`` is called now and
    then with the simulation steps done since the last.
    """
    if write is None:
        kept: list[list[dict]] = [[] for _ in tasks]

        def write(pos, start, channels):
            kept[pos].append({name: value.copy() for name, value in channels.items()})

        results = simulate_chunk(configs, tasks, scenario, write=write, progress=progress)
        for pos, r in enumerate(results):
            if r["status"] == "ok":
                r["channels"] = {name: np.concatenate([b[name] for b in kept[pos]]) for name in kept[pos][0]}
        return results

    fb, ctl, K = scenario.fieldbus, scenario.controller, scenario.cycles
    mechs = [configs[t.config] for t in tasks]
    lead = mechs[0]
    model = lead.model
    n, nv = len(tasks), model.nv
    act, acts = lead.actuated_dofs, lead.actuator_of_dof
    na = len(act)
    ee = model.site(EE_SITE).id
    kin = _Kinematics(lead)

    batch = mjbatch.Batch(model, nsim=n, nthread=1)
    config_of = [t.config for t in tasks]
    distinct = sorted(set(config_of))
    for name in _model_fields_differing([configs[c].model for c in distinct]):
        per_sim = batch.expand(name)
        for i, c in enumerate(config_of):
            # bvh_aabb expands only its leading (body) rows; the mesh rows after them are shared
            per_sim[i] = getattr(configs[c].model, name)[: per_sim.shape[1]]
    timestep = batch.expand("opt.timestep")
    time, qpos, qvel, ctrl = batch.bind("time"), batch.bind("qpos"), batch.bind("qvel"), batch.bind("ctrl")
    derived = {
        name: batch.bind(name)
        for name in (
            "qacc",
            "qfrc_bias",
            "qfrc_passive",
            "qfrc_constraint",
            "qfrc_actuator",
            "M",
            "site_xpos",
            "site_xmat",
            "xpos",
            "xmat",
            "xaxis",
            "xanchor",
        )
    }

    # --- everything random, drawn up front from each episode's own stream --------------------
    dt = _buffer("dt", (K, n))
    ref, dref, ddref = (_buffer(name, (K, n, na)) for name in ("ref", "dref", "ddref"))
    drop = np.empty((K, n), bool)
    noise = _buffer("noise", (K, n, na))
    sigma = fb.jitter_std_s
    for i, task in enumerate(tasks):
        rng = episode_rng(scenario, task.index)
        dt[:, i] = fb.cycle_s + np.clip(rng.normal(0.0, sigma, K), -3 * sigma, 3 * sigma) if sigma > 0 else fb.cycle_s
        t = np.concatenate([[0.0], np.cumsum(dt[:-1, i])])
        lo, hi = mechs[i].model.jnt_range[act].T
        limited = mechs[i].model.jnt_limited[act].astype(bool)
        lo, hi = np.where(limited, lo, -np.inf), np.where(limited, hi, np.inf)
        ref[:, i], dref[:, i], ddref[:, i] = reference(task.family, t, mechs[i].home[act], lo, hi, scenario.motion, rng)
        drop[:, i] = rng.random(K) < fb.drop_probability
        noise[:, i] = rng.normal(0.0, fb.torque_noise_std, (K, na)) if fb.torque_noise_std > 0 else 0.0

    gains = ControllerConfig(ctl.bandwidth_hz, ctl.damping_ratio)
    per_config = {c: pd_gains(configs[c], gains) for c in distinct}
    kp = np.array([per_config[t.config][0] for t in tasks])  # (n, na)
    kd = np.array([per_config[t.config][1] for t in tasks])
    limit = np.array([m.torque_limit for m in mechs])
    gear = np.array([m.model.actuator_gear[acts, 0] for m in mechs])
    res = encoder_resolution(lead, scenario)[act]

    # --- one block of logs, episode-major (each episode's frames contiguous), reused ---------
    B = min(K, BLOCK_CYCLES)
    shapes = {"time": (), "q_exact": (nv,), "qd_exact": (nv,), "ctrl_cmd": (na,), "ctrl_applied": (na,), "ee_xmat": (9,)}
    shapes |= {
        name: derived[name].shape[1:]
        for name in ("qacc", "qfrc_bias", "qfrc_passive", "qfrc_constraint", "qfrc_actuator", "M", "site_xpos", "xanchor")
    }
    log = {name: _buffer(name, (n, B) + shape) for name, shape in shapes.items()}
    post = _BlockPost(mechs, scenario, kin, ee, noise, drop, dt)

    for i, m in enumerate(mechs):
        qpos[i] = m.home
    qvel[:] = 0.0
    batch.forward()

    alive = np.ones(n, bool)
    reasons = [""] * n
    W, L, P = fb.velocity_window_cycles, fb.latency_cycles, ctl.feedforward_period_cycles
    # hot loop: locals only, one numpy call per line, nothing allocated that can be reused
    # frame-major views: log_x[j] is cycle b0 + j of every episode
    log_time, log_q, log_qd, log_cmd, log_applied = (log[name].swapaxes(0, 1) for name in ("time", "q_exact", "qd_exact", "ctrl_cmd", "ctrl_applied"))
    logged = [
        (log[name].swapaxes(0, 1), derived[name])
        for name in ("qacc", "qfrc_bias", "qfrc_passive", "qfrc_constraint", "qfrc_actuator", "M", "site_xpos", "xanchor")
    ]
    log_xmat, site_xmat = log["ee_xmat"].swapaxes(0, 1), derived["site_xmat"]
    # rings of the last cycles: measured positions and times for the drive's velocity window,
    # commands for the bus latency
    q_ring, t_ring = _buffer("q_ring", (W + 1, n, na)), _buffer("t_ring", (W + 1, n))
    cmd_ring = _buffer("cmd_ring", (L + 1, n, na))
    quantized = bool(np.all(res > 0))  # encoder_resolution_deg = 0: exact readings
    inv_res = 1.0 / np.where(res > 0, res, 1.0)  # quantize() computes the same
    ff_bias = np.zeros((n, na))
    reduced = np.zeros((n, na, na))
    inverse_dynamics = ctl.feedforward == "inverse_dynamics"
    inv_gear = 1.0 / gear
    any_drop = drop.any(axis=1)
    substep = dt / fb.substeps
    applied = None
    ids = None  # None: all simulations
    report_every = 250
    tau = np.empty((n, na))
    low = -limit

    def sample_derived(j):
        for dst, src in logged:
            dst[j] = src
        log_xmat[j] = site_xmat[:, ee]

    def hand_off(b0, b):
        """Post-process frames [b0, b0 + b) of the live episodes and pass them to ``write``."""
        nonlocal ids
        rows = np.flatnonzero(alive)
        if not len(rows):
            return
        channels = post.block(log, b0, b, rows)
        rejected = post.rejections(channels)
        for e, i in enumerate(rows):
            if e in rejected:
                alive[i], reasons[i] = False, rejected[e]
            else:
                write(i, b0, {name: value[e] for name, value in channels.items()})
        post.accumulate(channels, rows)
        if rejected:
            ids = np.flatnonzero(alive)

    errstate = np.errstate(all="ignore")  # a diverging episode must not spam warnings: it is caught below
    errstate.__enter__()
    b0 = 0
    for k in range(K):
        j = k - b0
        log_time[j] = time
        log_q[j] = qpos
        log_qd[j] = qvel
        t_ring[k % (W + 1)] = time
        # the drive's measurement
        q_meas = q_ring[k % (W + 1)]
        if quantized:
            np.multiply(np.rint(qpos[:, act] * inv_res), res, out=q_meas)
        else:
            q_meas[:] = quantize(qpos[:, act], res)
        if k:
            past = max(k - W, 0) % (W + 1)
            v_meas = (q_meas - q_ring[past]) / (time - t_ring[past])[:, None]
        else:
            v_meas = np.zeros((n, na))
        # model terms of the feed-forward, from the latest sample
        if k % P == 0 and ctl.feedforward != "none":
            basis = kin.basis(derived["site_xpos"], derived["xpos"], derived["xmat"], derived["xaxis"], derived["xanchor"])
            ff_bias = np.einsum("nva,nv->na", basis, derived["qfrc_bias"] - derived["qfrc_passive"])
            if inverse_dynamics:
                reduced = basis.transpose(0, 2, 1) @ kin.dense_inertia(derived["M"]) @ basis
        if inverse_dynamics:
            np.einsum("nab,nb->na", reduced, ddref[k], out=tau)
            tau += ff_bias
        else:
            tau[:] = ff_bias
        tau += kp * (ref[k] - q_meas)
        tau += kd * (dref[k] - v_meas)
        np.maximum(tau, low, out=tau)  # clip, without np.clip's wrapper (4x the clipping itself)
        np.minimum(tau, limit, out=tau)
        cmd = cmd_ring[k % (L + 1)]
        np.multiply(tau, inv_gear, out=cmd)
        log_cmd[j] = cmd
        if applied is None:  # before the first command arrives the drive holds the home pose
            applied = np.clip(ff_bias, -limit, limit) * inv_gear
        fresh = cmd_ring[(k - L) % (L + 1)] if k >= L else applied
        applied = np.where(drop[k][:, None], applied, fresh) if any_drop[k] else fresh.copy()
        log_applied[j] = applied
        ctrl[:, acts] = applied
        timestep[:] = substep[k]
        try:
            batch.step(ids)
            if fb.substeps > 1:
                sample_derived(j)
                batch.step(ids, nstep=fb.substeps - 1)
        except mjbatch.SimulationError as err:
            for i in err.ids:
                alive[i], reasons[i] = False, f"MuJoCo error at t={log_time[j, i]:.3f} s: {batch.error(i)}"
            ids = np.flatnonzero(alive)
        if fb.substeps == 1:
            sample_derived(j)
        if k % 50 == 49:
            bad = alive & ~(np.isfinite(qpos).all(1) & np.isfinite(qvel).all(1) & (np.abs(qvel).max(1) < scenario.checks.max_speed))
            for i in np.flatnonzero(bad):
                alive[i], reasons[i] = False, f"state diverged at t={log_time[j, i]:.3f} s (non-finite or faster than {scenario.checks.max_speed:g})"
            if bad.any():
                ids = np.flatnonzero(alive)
        if j == B - 1 or k == K - 1:
            hand_off(b0, j + 1)
            b0 = k + 1
        if not alive.any():
            break
        if progress and k % report_every == report_every - 1:
            progress(report_every * int(alive.sum()) * fb.substeps)
    errstate.__exit__(None, None, None)
    if progress:
        progress((K % report_every) * int(alive.sum()) * fb.substeps)

    stats = post.stats
    return [
        {
            "status": "ok",
            "reason": "",
            "stats": {name: {key: value if key == "count" else value[i] for key, value in s.items()} for name, s in stats.items()},
        }
        if alive[i]
        else {"status": "diverged", "reason": reasons[i]}
        for i in range(n)
    ]


# channels whose exact statistics the file carries (the large M and joint_pos are left out)
STATS_CHANNELS = (
    "q",
    "qd",
    "tau",
    "q_exact",
    "qd_exact",
    "qdd_exact",
    "tau_exact",
    "ctrl_applied",
    "qfrc_bias",
    "qfrc_constraint",
    "ee_pos",
    "loop_gap",
)


def partial_stats(x: np.ndarray) -> dict:
    """Per-episode, per-component count, mean, sum of squared deviations, min, max over the
    frames of x (E, B, ...), axis 1.

    Sums are taken about each episode's first frame, which keeps the one-pass variance accurate
    when the mean is far from zero.
    """
    E, B = x.shape[:2]
    shape = x.shape[2:]
    # (E, components, frames), a copy (shifted in place below): reductions along rows are ~4x faster
    rows = x.reshape(E, B, -1).transpose(0, 2, 1).copy()
    low, high = rows.min(axis=2), rows.max(axis=2)  # of the values themselves: (x − first) + first need not be x
    first = rows[:, :, :1].copy()
    rows -= first
    total = rows.sum(axis=2)
    squares = np.einsum("ecb,ecb->ec", rows, rows)
    mean = first[:, :, 0] + total / B
    m2 = np.maximum(squares - total**2 / B, 0.0)
    return {"count": B, **{key: value.reshape((E,) + shape) for key, value in (("mean", mean), ("m2", m2), ("min", low), ("max", high))}}


def merge_stats(parts: list[dict]) -> dict:
    """Chan et al.'s pairwise merge of partial statistics, in list order (deterministic); the
    arrays may carry leading per-episode axes."""
    total = None
    for p in parts:
        if total is None:
            total = {k: np.array(v, dtype=float) if k != "count" else v for k, v in p.items()}
            continue
        n_a, n_b = total["count"], p["count"]
        delta = np.asarray(p["mean"]) - total["mean"]
        n = n_a + n_b
        total["mean"] = total["mean"] + delta * (n_b / n)
        total["m2"] = total["m2"] + np.asarray(p["m2"]) + delta**2 * (n_a * n_b / n)
        total["min"] = np.minimum(total["min"], p["min"])
        total["max"] = np.maximum(total["max"], p["max"])
        total["count"] = n
    return total


class _BlockPost:
    """Turns a block of raw logs into the schema channels, checks them and keeps running
    per-episode statistics — for all episodes of the block at once."""

    def __init__(self, mechs: list[Mechanism], scenario: Scenario, kin: _Kinematics, ee: int, noise, drop, dt):
        self.mechs, self.scenario, self.kin, self.ee = mechs, scenario, kin, ee
        self.noise, self.drop, self.dt = noise, drop, dt
        lead = mechs[0]
        self.act = lead.actuated_dofs
        self.resolution = encoder_resolution(lead, scenario)
        self.site_form = all(site >= 0 for ends in kin.points for site, _, _ in ends)
        self.W = W = scenario.fieldbus.velocity_window_cycles
        # the last W frames of measured q and of time, right-aligned: the velocity window reaches back into them
        self.carry_q, self.carry_t = np.zeros((len(mechs), W, lead.model.nv)), np.zeros((len(mechs), W))
        self.stats: dict[str, dict] = {}

    def block(self, log: dict, b0: int, b: int, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Every schema channel of frames [b0, b0 + b) of episodes ``rows``, (len(rows), b, ...) each."""
        fb = self.scenario.fieldbus
        sel = slice(None) if len(rows) == len(self.mechs) else rows  # a view when all are alive
        raw = {name: value[sel, :b] for name, value in log.items()}
        time, q_exact, tau_exact = raw["time"], raw["q_exact"], raw["qfrc_actuator"]
        r = len(rows)
        q = quantize(q_exact, self.resolution)
        tau = np.zeros_like(tau_exact)
        tau[..., self.act] = quantize(tau_exact[..., self.act] + self.noise[b0 : b0 + b, rows].swapaxes(0, 1), fb.torque_resolution)
        site_xpos = raw["site_xpos"]
        if self.site_form:  # site-form: from the log
            flat = site_xpos.reshape((r * b,) + site_xpos.shape[2:])
            gaps = [np.linalg.norm(pa - pb, axis=-1) for pa, pb in self.kin.loop_points(flat, None, None)]
            gap = np.stack(gaps, axis=-1).reshape(r, b, -1) if gaps else np.zeros((r, b, 0))
        else:  # body-form connects: recompute from the exact poses
            gap = np.stack([_body_form_gaps(self.mechs[i], q_exact[e]) for e, i in enumerate(rows)])
        nM = raw["M"].shape[-1]
        self.sparse_inertia = raw["M"]
        return {
            "time": time,
            "dt": np.ascontiguousarray(self.dt[b0 : b0 + b, rows].T),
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
            "dropped": np.ascontiguousarray(self.drop[b0 : b0 + b, rows].T, dtype=np.uint8),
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
        for name, value in channels.items():  # a sum is finite only if every term is (or it overflowed)
            if name in ("q", "qd", "tau"):  # elementwise from q_exact and tau_exact: finite when they are
                continue
            if name == "M":  # the dense M holds the same numbers as MuJoCo's sparse rows, and zeros
                value = self.sparse_inertia
            if value.dtype.kind == "f" and value.size:
                for e in np.flatnonzero(~np.isfinite(value.reshape(len(value), -1).sum(axis=1))):
                    out.setdefault(int(e), f"non-finite values in {name}")
        gap, limit = channels["loop_gap"], self.scenario.checks.max_loop_gap
        if gap.size:
            worst = gap.max(axis=2)  # (episodes, frames)
            for e in np.flatnonzero(worst.max(axis=1) > limit):
                k = int(np.argmax(worst[e]))
                out.setdefault(int(e), f"loop gap {worst[e, k] * 1e6:.1f} µm at t={channels['time'][e, k]:.3f} s exceeds {limit * 1e6:g} µm")
        return out

    def accumulate(self, channels: dict, rows: np.ndarray) -> None:
        for name in STATS_CHANNELS:
            part = partial_stats(channels[name])
            if name not in self.stats:
                shape = part["mean"].shape[1:]
                self.stats[name] = {"count": 0, **{key: np.zeros((len(self.mechs),) + shape) for key in ("mean", "m2", "min", "max")}}
            total = self.stats[name]
            if total["count"] == 0:
                for key in ("mean", "m2", "min", "max"):
                    total[key][rows] = part[key]
            else:
                merged = merge_stats([{"count": total["count"], **{key: total[key][rows] for key in ("mean", "m2", "min", "max")}}, part])
                for key in ("mean", "m2", "min", "max"):
                    total[key][rows] = merged[key]
            total["count"] += part["count"]


def _body_form_gaps(mech: Mechanism, q_exact: np.ndarray) -> np.ndarray:
    from hybridmech.mechanism import loop_gaps

    data = mujoco.MjData(mech.model)
    out = np.empty((len(q_exact), len(mech.loops)))
    for k, q in enumerate(q_exact):
        data.qpos[:] = q
        mujoco.mj_kinematics(mech.model, data)
        out[k] = loop_gaps(mech.model, data)
    return out


def mat_to_quat(xmat: np.ndarray) -> np.ndarray:
    """(K, 9) row-major rotation matrices to (K, 4) unit quaternions (w, x, y, z), w ≥ 0.

    Shepperd's method: take the largest of w, x, y, z from the diagonal for stability.
    """
    r = xmat.reshape(-1, 3, 3)
    t = np.stack(
        [
            r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2],
            r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2],
            -r[:, 0, 0] + r[:, 1, 1] - r[:, 2, 2],
            -r[:, 0, 0] - r[:, 1, 1] + r[:, 2, 2],
        ],
        axis=1,
    )
    pick = np.argmax(t, axis=1)
    s = np.sqrt(np.maximum(1.0 + t[np.arange(len(t)), pick], 1e-300)) * 2  # 4·|component|
    w = np.select(
        [pick == 0, pick == 1, pick == 2, pick == 3],
        [s / 4, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s],
    )
    x = np.select(
        [pick == 0, pick == 1, pick == 2, pick == 3],
        [(r[:, 2, 1] - r[:, 1, 2]) / s, s / 4, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s],
    )
    y = np.select(
        [pick == 0, pick == 1, pick == 2, pick == 3],
        [(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, s / 4, (r[:, 1, 2] + r[:, 2, 1]) / s],
    )
    z = np.select(
        [pick == 0, pick == 1, pick == 2, pick == 3],
        [(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, s / 4],
    )
    quat = np.stack([w, x, y, z], axis=1)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return quat * np.where(quat[:, :1] < 0, -1.0, 1.0)
