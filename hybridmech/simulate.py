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
        self.ancestors = ancestors

    def dense_inertia(self, m_sparse: np.ndarray) -> np.ndarray:
        """(n, nv, nv) from MuJoCo's sparse M rows (n, nM)."""
        padded = np.concatenate([m_sparse, np.zeros((len(m_sparse), 1))], axis=1)
        return padded[:, self.m_index]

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
        rows = []
        for (pa, pb), ends in zip(self.loop_points(site_xpos, xpos, xmat), self.points, strict=True):
            jac = np.zeros((n, 3, self.nv))
            for sign, p, (_, body, _) in ((1.0, pa, ends[0]), (-1.0, pb, ends[1])):
                cols = np.flatnonzero(self.ancestors[body])
                axis, anchor = xaxis[:, cols], xanchor[:, cols]
                lever = np.where(self.is_hinge[cols][None, :, None], np.cross(axis, p[:, None, :] - anchor), axis)
                jac[:, :, cols] += sign * lever.transpose(0, 2, 1)
            rows.append(jac)
        basis = np.zeros((n, self.nv, len(self.act)))
        basis[:, self.act, np.arange(len(self.act))] = 1.0
        if rows and len(self.passive):
            jac = np.concatenate(rows, axis=1)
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


def simulate_chunk(configs: list[Mechanism], tasks: list[EpisodeTask], scenario: Scenario, *, write=None, progress=None) -> list[dict]:
    """Run ``tasks`` (episodes) of ``configs`` together, as one batch.

    For every episode that did not diverge, ``write(position, channels)`` receives each schema
    channel as a (K, ...) array (valid only during the call; the default keeps copies in the
    result). Returns one dict per task: ``status`` ("ok" | "diverged"), ``reason``, ``stats``
    (per channel: count, mean, m2, min, max over frames) and, by default, ``channels``.
    ``progress(steps)`` is called now and then with the simulation steps done since the last.
    """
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

    # --- logs, episode-major (each episode's frames contiguous), from a reused pool ----------
    shapes = {"time": (), "q_exact": (nv,), "qd_exact": (nv,), "ctrl_cmd": (na,), "ctrl_applied": (na,), "ee_xmat": (9,)}
    shapes |= {
        name: derived[name].shape[1:]
        for name in ("qacc", "qfrc_bias", "qfrc_passive", "qfrc_constraint", "qfrc_actuator", "M", "site_xpos", "xanchor")
    }
    log = {name: _buffer(name, (n, K) + shape) for name, shape in shapes.items()}

    for i, m in enumerate(mechs):
        qpos[i] = m.home
    qvel[:] = 0.0
    batch.forward()

    alive = np.ones(n, bool)
    reasons = [""] * n
    W, L, P = fb.velocity_window_cycles, fb.latency_cycles, ctl.feedforward_period_cycles
    # hot loop: locals only, one numpy call per line, nothing allocated that can be reused
    # frame-major views: log_x[k] is cycle k of every episode
    log_time, log_q, log_qd, log_cmd, log_applied = (log[name].swapaxes(0, 1) for name in ("time", "q_exact", "qd_exact", "ctrl_cmd", "ctrl_applied"))
    logged = [
        (log[name].swapaxes(0, 1), derived[name])
        for name in ("qacc", "qfrc_bias", "qfrc_passive", "qfrc_constraint", "qfrc_actuator", "M", "site_xpos", "xanchor")
    ]
    log_xmat, site_xmat = log["ee_xmat"].swapaxes(0, 1), derived["site_xmat"]
    q_hist = _buffer("q_hist", (K, n, na))  # measured actuated positions, for the velocity window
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

    def sample_derived(k):
        for dst, src in logged:
            dst[k] = src
        log_xmat[k] = site_xmat[:, ee]

    errstate = np.errstate(all="ignore")  # a diverging episode must not spam warnings: it is caught below
    errstate.__enter__()
    for k in range(K):
        log_time[k] = time
        log_q[k] = qpos
        log_qd[k] = qvel
        # the drive's measurement
        q_meas = q_hist[k]
        if quantized:
            np.multiply(np.rint(qpos[:, act] * inv_res), res, out=q_meas)
        else:
            q_meas[:] = quantize(qpos[:, act], res)
        if k:
            past = max(k - W, 0)
            v_meas = (q_meas - q_hist[past]) / (log_time[k] - log_time[past])[:, None]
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
        np.clip(tau, -limit, limit, out=tau)
        np.multiply(tau, inv_gear, out=log_cmd[k])
        if applied is None:  # before the first command arrives the drive holds the home pose
            applied = np.clip(ff_bias, -limit, limit) * inv_gear
        fresh = log_cmd[k - L] if k >= L else applied
        applied = np.where(drop[k][:, None], applied, fresh) if any_drop[k] else fresh
        log_applied[k] = applied
        ctrl[:, acts] = applied
        timestep[:] = substep[k]
        try:
            batch.step(ids)
            if fb.substeps > 1:
                sample_derived(k)
                batch.step(ids, nstep=fb.substeps - 1)
        except mjbatch.SimulationError as err:
            for i in err.ids:
                alive[i], reasons[i] = False, f"MuJoCo error at t={log_time[k, i]:.3f} s: {batch.error(i)}"
            ids = np.flatnonzero(alive)
        if fb.substeps == 1:
            sample_derived(k)
        if k % 50 == 49:
            bad = alive & ~(np.isfinite(qpos).all(1) & np.isfinite(qvel).all(1) & (np.abs(qvel).max(1) < scenario.checks.max_speed))
            for i in np.flatnonzero(bad):
                alive[i], reasons[i] = False, f"state diverged at t={log_time[k, i]:.3f} s (non-finite or faster than {scenario.checks.max_speed:g})"
            if bad.any():
                ids = np.flatnonzero(alive)
                if not len(ids):
                    break
        if progress and k % report_every == report_every - 1:
            progress(report_every * int(alive.sum()) * fb.substeps)
    errstate.__exit__(None, None, None)
    if progress:
        progress((K % report_every) * int(alive.sum()) * fb.substeps)

    results = []
    for i in range(n):
        channels = _episode(i, log, noise, drop, dt, mechs[i], scenario, kin, ee) if alive[i] else None
        reason = reasons[i] if channels is None else _rejection(channels, scenario)
        if channels is None or reason:
            results.append({"status": "diverged", "reason": reason or reasons[i]})
            continue
        result = {"status": "ok", "reason": "", "stats": {name: partial_stats(channels[name]) for name in STATS_CHANNELS}}
        if write is None:
            result["channels"] = {name: value.copy() for name, value in channels.items()}
        else:
            write(i, channels)
        results.append(result)
    return results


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
    """Per-component count, mean, sum of squared deviations, min, max over frames (axis 0).

    Sums are taken about the first frame, which keeps the one-pass variance accurate when the
    mean is far from zero; four passes over the data in all.
    """
    shape, n = x.shape[1:], len(x)
    rows = np.ascontiguousarray(x.reshape(n, -1).T)  # (components, frames): reductions along rows are ~4x faster
    first = rows[:, :1].copy()
    rows -= first
    total = rows.sum(axis=1)
    squares = np.einsum("ij,ij->i", rows, rows)
    low, high = rows.min(axis=1) + first[:, 0], rows.max(axis=1) + first[:, 0]
    mean = first[:, 0] + total / n
    m2 = np.maximum(squares - total**2 / n, 0.0)
    return {"count": n, "mean": mean.reshape(shape), "m2": m2.reshape(shape), "min": low.reshape(shape), "max": high.reshape(shape)}


def merge_stats(parts: list[dict]) -> dict:
    """Chan et al.'s pairwise merge of partial statistics, in list order (deterministic)."""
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


def _rejection(channels: dict, scenario: Scenario) -> str:
    for name, value in channels.items():  # a sum is finite only if every term is (or it overflowed)
        if value.dtype.kind == "f" and not np.isfinite(value.sum()):
            return f"non-finite values in {name}"
    gap = channels["loop_gap"]
    if gap.size and gap.max() > scenario.checks.max_loop_gap:
        k = int(np.argmax(gap.max(axis=1)))
        return f"loop gap {gap.max() * 1e6:.1f} µm at t={channels['time'][k]:.3f} s exceeds {scenario.checks.max_loop_gap * 1e6:g} µm"
    return ""


def _episode(
    i: int, log: dict, noise: np.ndarray, drop: np.ndarray, dt: np.ndarray, mech: Mechanism, scenario: Scenario, kin: _Kinematics, ee: int
) -> dict:
    """Every schema channel of episode ``i``, (K, ...) each; views into the logs where possible."""
    fb = scenario.fieldbus
    act = mech.actuated_dofs
    time, q_exact, tau_exact = log["time"][i], log["q_exact"][i], log["qfrc_actuator"][i]
    q = quantize(q_exact, encoder_resolution(mech, scenario))
    tau = np.zeros_like(tau_exact)
    tau[:, act] = quantize(tau_exact[:, act] + noise[:, i], fb.torque_resolution)
    site_xpos = log["site_xpos"][i]
    if all(site >= 0 for ends in kin.points for site, _, _ in ends):  # site-form: from the log
        gaps = [np.linalg.norm(a - b, axis=-1) for a, b in kin.loop_points(site_xpos, None, None)]
        gap = np.stack(gaps, axis=-1) if gaps else np.zeros((len(time), 0))
    else:  # body-form connects: recompute from the exact poses
        gap = _body_form_gaps(mech, q_exact)
    return {
        "time": time,
        "dt": dt[:, i],
        "q": q,
        "qd": window_velocity(q, time, fb.velocity_window_cycles),
        "tau": tau,
        "q_exact": q_exact,
        "qd_exact": log["qd_exact"][i],
        "qdd_exact": log["qacc"][i],
        "tau_exact": tau_exact,
        "ctrl_cmd": log["ctrl_cmd"][i],
        "ctrl_applied": log["ctrl_applied"][i],
        "qfrc_bias": log["qfrc_bias"][i],
        "qfrc_passive": log["qfrc_passive"][i],
        "qfrc_constraint": log["qfrc_constraint"][i],
        "M": kin.dense_inertia(log["M"][i]),
        "ee_pos": np.ascontiguousarray(site_xpos[:, ee]),
        "ee_quat": mat_to_quat(log["ee_xmat"][i]),
        "joint_pos": log["xanchor"][i],
        "loop_gap": gap,
        "dropped": drop[:, i].astype(np.uint8),
    }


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
