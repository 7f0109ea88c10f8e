"""The 1 kHz fieldbus loop over a chunk of episodes.

The cycle runs compiled (``fieldbus.c``, one episode after the other) or, as its reference and
where no C compiler is at hand, in numpy over all episodes at once on ``mujoco.batch``
(``_NumpyCycles``: every episode one simulation of one ``Batch``; configurations differ only in
model fields, expanded per simulation). Both log the same bits. Per cycle k:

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
model terms differ by less than 2e-4 relative), and Nᵀ M N θ̈_ref is applied every cycle. The
state is checked for divergence every ``CHECK_CYCLES``. The numpy loop runs in spans between
these points; the C loop does both inside.

The logs leave in blocks of ``BLOCK_CYCLES``: a block's raw fields become schema channels, are
checked, folded into running per-episode statistics and written, and the block's buffers are
reused. A chunk's memory thus depends on its episodes, not on their length, and stays in pages
already touched (first-touch page faults cost more here than the step whose data they hold).
With the C loop each episode runs whole, block after block, post-processed and written in C
(``fieldbus.py``); the numpy loop does a block of all episodes at once (``_BlockPost``), as
does the C loop where a loop closes between bodies rather than sites.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import mujoco
import numpy as np
from mujoco import batch as mjbatch

from hybridmech import fieldbus
from hybridmech.control import ControllerConfig, pd_gains
from hybridmech.mechanism import EE_SITE, Mechanism
from hybridmech.motion import reference
from hybridmech.scenario import Scenario
from hybridmech.schema import CHANNELS, frame_shape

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
        self.site_form = all(site >= 0 for ends in self.points for site, _, _ in ends)  # every loop closes between two sites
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
                else:  # xpos + xmat·anchor, summed in fieldbus.c's order
                    r = xmat[:, body].reshape(-1, 3, 3)
                    pts.append(xpos[:, body] + (r[:, :, 0] * anchor[0] + r[:, :, 1] * anchor[1] + r[:, :, 2] * anchor[2]))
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
        basis[:, self.passive] = -_cholesky_solve(_gram(jp, jp), _gram(jp, ja))
        return basis

    def feedforward_terms(self, sample: dict, inverse_dynamics: bool) -> tuple[np.ndarray, np.ndarray | None]:
        """Nᵀ(c − passive) (n, na) and, for inverse dynamics, Nᵀ M N (n, na, na) at the sampled
        fields (``fieldbus.SAMPLED``), every sum in fieldbus.c's order."""
        basis = self.basis(sample["site_xpos"], sample["xpos"], sample["xmat"], sample["xaxis"], sample["xanchor"])
        force = sample["qfrc_bias"] - sample["qfrc_passive"]
        bias = np.zeros(basis.shape[::2])
        for v in range(self.nv):
            bias += basis[:, v] * force[:, v, None]
        if not inverse_dynamics:
            return bias, None
        inertia = self.dense_inertia(sample["M"])
        mn = np.zeros(basis.shape)
        for u in range(self.nv):
            mn += inertia[:, :, u, None] * basis[:, None, u, :]
        reduced = np.zeros(basis.shape[:1] + basis.shape[2:] * 2)
        for v in range(self.nv):
            reduced += basis[:, v, :, None] * mn[:, v, None, :]
        return bias, reduced


def _gram(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """xᵀy of stacks (n, R, p), (n, R, q) → (n, p, q), summed over R in order."""
    out = np.zeros((x.shape[0], x.shape[2], y.shape[2]))
    for r in range(x.shape[1]):
        out += x[:, r, :, None] * y[:, r, None, :]
    return out


def _cholesky_solve(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """x of a x = b for stacks of symmetric positive definite a (n, m, m), b (n, m, c): by
    Cholesky, operation for operation as fieldbus.c's cholesky_solve (np.linalg.solve's LAPACK
    order cannot be reproduced there)."""
    m = a.shape[1]
    low = np.zeros_like(a)
    for j in range(m):
        d = a[:, j, j].copy()
        for k in range(j):
            d = d - low[:, j, k] * low[:, j, k]
        low[:, j, j] = np.sqrt(d)
        for i in range(j + 1, m):
            s = a[:, i, j].copy()
            for k in range(j):
                s = s - low[:, i, k] * low[:, j, k]
            low[:, i, j] = s / low[:, j, j]
    x = b.copy()
    for i in range(m):  # L y = b
        s = x[:, i].copy()
        for k in range(i):
            s = s - low[:, i, k, None] * x[:, k]
        x[:, i] = s / low[:, i, i, None]
    for i in reversed(range(m)):  # Lᵀ x = y
        s = x[:, i].copy()
        for k in range(i + 1, m):
            s = s - low[:, k, i, None] * x[:, k]
        x[:, i] = s / low[:, i, i, None]
    return x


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


# cycles logged between two hand-offs to ``write``: memory no longer grows with the episode. 1000
# rather than 250: the page cache takes a channel's 80 kB pieces ~20 % cheaper per byte than 20 kB
# ones, 3 % of a 10-joint worker's time (docs/benchmarks.md)
BLOCK_CYCLES = 1000
CHECK_CYCLES = 50  # cycles between two checks of the state for divergence


def feedforward_torque(bias: np.ndarray, reduced: np.ndarray | None, ddref: np.ndarray) -> np.ndarray:
    """(S, n, na) feed-forward torque of S cycles: bias (n, na) plus, for inverse dynamics, the
    reduced inertia NᵀMN (n, na, na) times each cycle's reference acceleration ddref (S, n, na),
    summed in joint order (elementwise, so any loop over the same terms gets the same bits)."""
    out = np.empty(ddref.shape)
    out[:] = bias
    if reduced is not None:
        for b in range(ddref.shape[2]):
            out += reduced[:, :, b] * ddref[:, :, b, None]
    return out


def chunk_memory(episodes: int, cycles: int, mech: Mechanism) -> int:
    """Bytes a chunk of ``episodes`` × ``cycles`` holds: its inputs drawn up front (timing,
    references, drops, noise: ~33 bytes per actuator and cycle) plus three blocks' worth of logs
    (raw, channels, scratch)."""
    from hybridmech.dataset import frame_bytes

    inputs = 17 + 32 * len(mech.actuated_dofs)
    return episodes * (cycles * inputs + 3 * min(cycles, BLOCK_CYCLES) * frame_bytes(mech))


class _NumpyCycles:
    """The fieldbus cycle in numpy on ``mujoco.batch``, for all episodes at once — the reference
    that ``fieldbus.c`` is held to, and the loop where no C compiler is at hand.

    Takes the inputs, state and logs of ``fieldbus.CompiledCycles``; ``sample`` holds the
    feed-forward's fields of the latest sample.
    """

    def __init__(self, configs, tasks, home, *, kin, act, actuator, ee, window, latency, substeps, max_speed, check_cycles, feedforward, period, arrays, logs):  # fmt: skip
        model = configs[tasks[0].config].model
        self.kin, self.check_cycles, self.feedforward, self.period = kin, check_cycles, feedforward, period
        self.batch = batch = mjbatch.Batch(model, nsim=len(tasks), nthread=1)
        config_of = [t.config for t in tasks]
        for name in _model_fields_differing([configs[c].model for c in sorted(set(config_of))]):
            per_sim = batch.expand(name)
            for i, c in enumerate(config_of):
                # bvh_aabb expands only its leading (body) rows; the mesh rows after them are shared
                per_sim[i] = getattr(configs[c].model, name)[: per_sim.shape[1]]
        self.timestep = batch.expand("opt.timestep")
        self.time, self.qpos, self.qvel, self.ctrl = (batch.bind(name) for name in ("time", "qpos", "qvel", "ctrl"))
        # derived fields bound before a call: a field bound after it reads zero until the next
        self.sample = {name: batch.bind(name) for name in fieldbus.SAMPLED}
        self.act, self.actuator, self.ee, self.substeps, self.max_speed = act, actuator, ee, substeps, max_speed
        self.W, self.L = window, latency
        self.a, self.logs = arrays, logs
        self.any_drop = arrays["drop"].view(bool).any(axis=0)  # (K,): a cycle with a dropped frame
        self.quantized = bool(np.all(arrays["res"] > 0))  # encoder_resolution_deg = 0: exact readings
        # frame-major views of the logs: log[j] is frame j of every episode, and where it comes from
        self.logged = [
            (logs[name].swapaxes(0, 1), batch.bind(name))
            for name in ("qacc", "qfrc_bias", "qfrc_passive", "qfrc_constraint", "qfrc_actuator", "M", "site_xpos", "xanchor")
        ]
        self.site_xmat, self.log_xmat = batch.bind("site_xmat"), logs["ee_xmat"].swapaxes(0, 1)
        self.qpos[:] = home
        self.qvel[:] = 0.0
        batch.forward()

    def run(self, k0, k1, b0, alive):
        """As ``fieldbus.CompiledCycles.run``: in spans that end where the feed-forward's model
        terms are refreshed (every ``period`` cycles, from the latest sample) or the state is
        checked (every ``check_cycles``)."""
        a, P, C = self.a, self.period, self.check_cycles
        failed: dict[int, tuple[int, str | None]] = {}
        alive = alive.copy()
        k = k0
        while k < k1 and alive.any():
            if self.feedforward and k % P == 0:
                a["ff_bias"][:], reduced = self.kin.feedforward_terms(self.sample, self.feedforward == 2)
                if reduced is not None:
                    a["reduced"][:] = reduced
                if k == 0:  # before the first command arrives the drive holds the home pose
                    a["applied"][:] = np.clip(a["ff_bias"], -a["limit"], a["limit"]) * a["inv_gear"]
            end = min(k1, (k // C + 1) * C, (k // P + 1) * P if self.feedforward else k1)
            tff = feedforward_torque(a["ff_bias"], a["reduced"] if self.feedforward == 2 else None, a["ddref"][:, k:end].swapaxes(0, 1))
            for i, why in self._cycles(k, end, b0, tff, end % C == 0, alive).items():
                failed[i], alive[i] = why, False
            k = end
        return failed

    def _cycles(self, k0, k1, b0, tff, check, alive):
        """Cycles [k0, k1) with the feed-forward torque ``tff`` (k1 - k0, n, na); the state checked
        after the last when ``check``."""
        a, W, L, act = self.a, self.W, self.L, self.act
        time, qpos, qvel, ctrl, timestep, batch = self.time, self.qpos, self.qvel, self.ctrl, self.timestep, self.batch
        log_time, log_q, log_qd, log_cmd, log_applied = (
            self.logs[name].swapaxes(0, 1) for name in ("time", "q_exact", "qd_exact", "ctrl_cmd", "ctrl_applied")
        )
        res, inv_res, kp, kd, limit, inv_gear, applied = (a[name] for name in ("res", "inv_res", "kp", "kd", "limit", "inv_gear", "applied"))
        q_ring, t_ring, cmd_ring, drop, any_drop = a["q_ring"], a["t_ring"], a["cmd_ring"], a["drop"].view(bool), self.any_drop
        ref, dref, substep = a["ref"], a["dref"], a["substep"]
        low = -limit
        ids = None if alive.all() else np.flatnonzero(alive)
        failed: dict[int, tuple[int, str | None]] = {}
        tau = np.empty(applied.shape)
        # hot loop: locals only, one numpy call per line, nothing allocated that can be reused
        for k in range(k0, k1):
            j = k - b0
            log_time[j] = time
            log_q[j] = qpos
            log_qd[j] = qvel
            t_ring[k % (W + 1)] = time
            # the drive's measurement
            q_meas = q_ring[k % (W + 1)]
            if self.quantized:
                np.multiply(np.rint(qpos[:, act] * inv_res), res, out=q_meas)
            else:
                q_meas[:] = quantize(qpos[:, act], res)
            if k:
                past = max(k - W, 0) % (W + 1)
                v_meas = (q_meas - q_ring[past]) / (time - t_ring[past])[:, None]
            else:
                v_meas = np.zeros_like(q_meas)
            tau[:] = tff[k - k0]
            tau += kp * (ref[:, k] - q_meas)
            tau += kd * (dref[:, k] - v_meas)
            np.maximum(tau, low, out=tau)  # clip, without np.clip's wrapper (4x the clipping itself)
            np.minimum(tau, limit, out=tau)
            cmd = cmd_ring[k % (L + 1)]
            np.multiply(tau, inv_gear, out=cmd)
            log_cmd[j] = cmd
            # the bus: the command of cycle k - L arrives, unless this frame is dropped
            fresh = cmd_ring[(k - L) % (L + 1)] if k >= L else applied
            if any_drop[k]:
                applied[:] = np.where(drop[:, k, None], applied, fresh)
            else:
                applied[:] = fresh
            log_applied[j] = applied
            ctrl[:, self.actuator] = applied
            timestep[:] = substep[:, k]
            try:
                batch.step(ids)
                if self.substeps > 1:
                    self._log_derived(j)
                    batch.step(ids, nstep=self.substeps - 1)
            except mjbatch.SimulationError as err:
                for i in err.ids:
                    failed[int(i)] = (k, batch.error(i))
                alive = alive.copy()
                alive[err.ids] = False
                ids = np.flatnonzero(alive)
            if self.substeps == 1:
                self._log_derived(j)
        if check:
            bad = alive & ~(np.isfinite(qpos).all(1) & np.isfinite(qvel).all(1) & (np.abs(qvel).max(1) < self.max_speed))
            failed |= {int(i): (k1 - 1, None) for i in np.flatnonzero(bad)}
        return failed

    def _log_derived(self, j):
        for dst, src in self.logged:
            dst[j] = src
        self.log_xmat[j] = self.site_xmat[:, self.ee]


@fieldbus.profiler_off()  # nobody reads MuJoCo's timers (and mujoco.batch refuses a Python one)
def simulate_chunk(
    configs: list[Mechanism],
    tasks: list[EpisodeTask],
    scenario: Scenario,
    *,
    writer=None,
    slots=None,
    progress=None,
    compiled: bool | None = None,
) -> list[dict]:
    """Run ``tasks`` (episodes) of ``configs`` together, as one chunk.

    Every schema channel goes to ``writer`` (a ``dataset.RawWriter``), episode ``tasks[e]`` into
    file row ``slots[e]``, block by block (``BLOCK_CYCLES`` frames) as the episode runs. An
    episode that diverges or breaks a check stops there; its earlier blocks are left to the
    caller to discard. Without ``writer`` the result keeps the channels in memory instead, under
    ``channels``. Returns one dict per task: ``status`` ("ok" | "diverged"), ``reason`` and, for
    "ok", ``stats`` (per channel of STATS_CHANNELS: count, mean, m2, min, max over frames) and
    ``crc32`` (each channel's CRC-32, in schema order). ``progress(steps)`` is called now and
    then with the simulation steps done since the last.

    ``compiled`` picks the cycle's implementation: the C loop of ``fieldbus.py`` (True), the
    numpy loop on ``mujoco.batch`` (False), or the C loop where it can be built (None). Both log
    the same bits.
    """
    if writer is None:
        memory = _MemoryWriter(configs[tasks[0].config], len(tasks), scenario.cycles)
        results = simulate_chunk(configs, tasks, scenario, writer=memory, slots=np.arange(len(tasks)), progress=progress, compiled=compiled)
        for pos, r in enumerate(results):
            r.pop("crc32", None)  # of the memory written: no file to check
            if r["status"] == "ok":
                r["channels"] = {name: value[pos] for name, value in memory.arrays.items()}
        return results

    if compiled is None:
        compiled = fieldbus.library() is not None
    elif compiled and fieldbus.library() is None:
        raise RuntimeError(f"the compiled fieldbus loop is unavailable: {fieldbus.unavailable()}")

    fb, ctl, K = scenario.fieldbus, scenario.controller, scenario.cycles
    mechs = [configs[t.config] for t in tasks]
    lead = mechs[0]
    model = lead.model
    n, nv = len(tasks), model.nv
    act, acts = lead.actuated_dofs, lead.actuator_of_dof
    na = len(act)
    ee = model.site(EE_SITE).id
    kin = _Kinematics(lead)

    # --- everything random, drawn up front from each episode's own stream --------------------
    # episode-major, (n, K, ...): each episode's inputs in one piece, as the C loop reads them
    dt = _buffer("dt", (n, K))
    ref, dref, ddref = (_buffer(name, (n, K, na)) for name in ("ref", "dref", "ddref"))
    drop = np.empty((n, K), bool)
    noise = _buffer("noise", (n, K, na))
    sigma = fb.jitter_std_s
    for i, task in enumerate(tasks):
        rng = episode_rng(scenario, task.index)
        dt[i] = fb.cycle_s + np.clip(rng.normal(0.0, sigma, K), -3 * sigma, 3 * sigma) if sigma > 0 else fb.cycle_s
        t = np.concatenate([[0.0], np.cumsum(dt[i, :-1])])
        lo, hi = mechs[i].model.jnt_range[act].T
        limited = mechs[i].model.jnt_limited[act].astype(bool)
        lo, hi = np.where(limited, lo, -np.inf), np.where(limited, hi, np.inf)
        ref[i], dref[i], ddref[i] = reference(task.family, t, mechs[i].home[act], lo, hi, scenario.motion, rng)
        drop[i] = rng.random(K) < fb.drop_probability
        noise[i] = rng.normal(0.0, fb.torque_noise_std, (K, na)) if fb.torque_noise_std > 0 else 0.0

    gains = ControllerConfig(ctl.bandwidth_hz, ctl.damping_ratio)
    per_config = {c: pd_gains(configs[c], gains) for c in sorted({t.config for t in tasks})}
    res = encoder_resolution(lead, scenario)[act]
    W, L, P = fb.velocity_window_cycles, fb.latency_cycles, ctl.feedforward_period_cycles
    limit = np.array([m.torque_limit for m in mechs])  # (n, na)
    inv_gear = 1.0 / np.array([m.model.actuator_gear[acts, 0] for m in mechs])
    state = {  # the cycle's inputs and state, by fieldbus.c's names
        "res": res,
        "inv_res": 1.0 / np.where(res > 0, res, 1.0),  # quantize() computes the same
        "kp": np.array([per_config[t.config][0] for t in tasks]),  # (n, na)
        "kd": np.array([per_config[t.config][1] for t in tasks]),
        "limit": limit,
        "inv_gear": inv_gear,
        "substep": dt / fb.substeps,  # (n, K)
        "ref": ref,
        "dref": dref,
        "drop": drop.view(np.uint8),
        # rings of the last cycles: measured positions and times for the drive's velocity
        # window, commands for the bus latency
        "q_ring": _buffer("q_ring", (W + 1, n, na)),
        "t_ring": _buffer("t_ring", (W + 1, n)),
        "cmd_ring": _buffer("cmd_ring", (L + 1, n, na)),
        "applied": np.zeros((n, na)),  # what each drive holds
        # the feed-forward: reference accelerations, the loop closures it projects through,
        # and its model terms Nᵀ(c − passive), Nᵀ M N (refreshed every P cycles)
        "ddref": ddref,
        "passive_dofs": np.ascontiguousarray(lead.passive_dofs, np.int32),
        "end_site": np.array([site for ends in kin.points for site, _, _ in ends], np.int32),
        "end_body": np.array([body for ends in kin.points for _, body, _ in ends], np.int32),
        "end_anchor": np.array([np.zeros(3) if anchor is None else anchor for ends in kin.points for _, _, anchor in ends]).reshape(-1, 3),
        "end_sign": np.ascontiguousarray(kin.end_signs),
        "is_hinge": kin.is_hinge.astype(np.uint8),
        "m_index": np.ascontiguousarray(kin.m_index, np.int32),
        "ff_bias": np.zeros((n, na)),
        "reduced": np.zeros((n, na, na)),
    }

    # --- one block of logs, episode-major (each episode's frames contiguous), reused ---------
    B = min(K, BLOCK_CYCLES)
    shapes = {"time": (), "q_exact": (nv,), "qd_exact": (nv,), "ctrl_cmd": (na,), "ctrl_applied": (na,), "qacc": (nv,)}
    shapes |= {name: (nv,) for name in ("qfrc_bias", "qfrc_passive", "qfrc_constraint", "qfrc_actuator")}
    shapes |= {"M": (model.nM,), "site_xpos": (model.nsite, 3), "xanchor": (model.njnt, 3), "ee_xmat": (9,)}
    log = {name: _buffer(name, (n, B) + shape) for name, shape in shapes.items()}
    # whole episodes in C where the loop closes between sites and a CRC-32 is at hand; else block by block
    in_c = compiled and kin.site_form and bool(fieldbus.crc32_functions())
    post = (_CompiledBlockPost if in_c else _BlockPost)(mechs, scenario, kin, ee, noise, drop, dt, log)

    home = np.array([m.home for m in mechs])
    feedforward = {"none": 0, "gravity": 1, "inverse_dynamics": 2}[ctl.feedforward]
    options = dict(act=act, actuator=acts, ee=ee, window=W, latency=L, substeps=fb.substeps, max_speed=scenario.checks.max_speed)
    options |= dict(check_cycles=CHECK_CYCLES, feedforward=feedforward, period=P)
    if compiled:
        loop = fieldbus.CompiledCycles([m.model for m in mechs], home, **options, arrays=state, logs=log)
    else:
        loop = _NumpyCycles(configs, tasks, home, kin=kin, **options, arrays=state, logs=log)

    alive = np.ones(n, bool)
    reasons = [""] * n
    slots = np.arange(n) if slots is None else np.asarray(slots)
    crcs = np.zeros((n, len(CHANNELS)), np.uint32)  # each episode's channels' CRC-32 so far

    def diverged(i, k, error):
        t = log["time"][i, k % B]
        if error is None:
            reasons[i] = f"state diverged at t={t:.3f} s (non-finite or faster than {scenario.checks.max_speed:g})"
        else:
            reasons[i] = f"MuJoCo error at t={t:.3f} s: {error}"
        alive[i] = False

    with np.errstate(all="ignore"):  # a diverging episode must not spam warnings: it is caught
        if in_c:  # the C loop, post and writer: one episode after the other, block by block
            fd, offsets = writer.target()
            sink = fieldbus.sink(fd, list(zip(post.sources.values(), offsets, strict=True)), K)
            for i in range(n):
                outcome = loop.episode(i, post.post, sink, int(slots[i]), crcs[i])
                if outcome.status == 4:
                    raise OSError(outcome.errnum, os.strerror(outcome.errnum))
                if outcome.status in (1, 2):
                    diverged(i, outcome.cycle, outcome.error.decode(errors="replace") if outcome.status == 2 else None)
                elif outcome.status == 3:
                    reasons[i], alive[i] = post.reason(outcome.verdict, outcome.gap, outcome.when), False
                if progress:
                    progress((outcome.cycle + 1) * fb.substeps)
            for st in post.stats.values():
                st["count"] = K
        else:  # block by block, all episodes together
            for b0 in range(0, K, B):
                k1 = min(K, b0 + B)
                for i, (k, error) in loop.run(b0, k1, b0, alive).items():
                    diverged(i, k, error)
                if progress:
                    progress((k1 - b0) * int(alive.sum()) * fb.substeps)
                rows = np.flatnonzero(alive)
                if len(rows):
                    channels, rejected = post.process(b0, k1 - b0, rows)
                    for e, reason in rejected.items():
                        alive[rows[e]], reasons[rows[e]] = False, reason
                    keep = np.array([e for e in range(len(rows)) if e not in rejected], int)
                    if len(keep):
                        writer.block(rows[keep], slots[rows[keep]], b0, {name: value[keep] for name, value in channels.items()}, crcs)
                if not alive.any():
                    break

    stats = post.stats
    return [
        {
            "status": "ok",
            "reason": "",
            "stats": {name: {key: value if key == "count" else value[i] for key, value in s.items()} for name, s in stats.items()},
            "crc32": crcs[i].tolist(),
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
MOMENTS = ("mean", "m2", "min", "max")  # a channel's running statistics besides its count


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


def pool_stats(count: np.ndarray, mean: np.ndarray, m2: np.ndarray, low: np.ndarray, high: np.ndarray) -> dict:
    """The statistics of E parts pooled at once, each given stacked along axis 0 (count (E,),
    the others (E, ...)): mean = Σ nᵢ μᵢ / N and m2 = Σ m2ᵢ + Σ nᵢ (μᵢ − mean)², the two-pass form
    of ``merge_stats`` without its E sequential steps."""
    n = np.asarray(count, dtype=float).reshape((-1,) + (1,) * (np.ndim(mean) - 1))
    total = n.sum()
    pooled = (n * mean).sum(axis=0) / total
    return {
        "count": int(total),
        "mean": pooled,
        "m2": m2.sum(axis=0) + (n * (mean - pooled) ** 2).sum(axis=0),
        "min": low.min(axis=0),
        "max": high.max(axis=0),
    }


class _BlockPost:
    """Turns a block of raw logs into the schema channels, checks them and keeps running
    per-episode statistics — for all episodes of the block at once."""

    def __init__(self, mechs: list[Mechanism], scenario: Scenario, kin: _Kinematics, ee: int, noise, drop, dt, log: dict):
        self.mechs, self.scenario, self.kin, self.ee = mechs, scenario, kin, ee
        self.noise, self.drop, self.dt, self.log = noise, drop, dt, log
        lead = mechs[0]
        self.act = lead.actuated_dofs
        self.resolution = encoder_resolution(lead, scenario)
        self.W = W = scenario.fieldbus.velocity_window_cycles
        # the last W frames of measured q and of time, right-aligned: the velocity window reaches back into them
        self.carry_q, self.carry_t = np.zeros((len(mechs), W, lead.model.nv)), np.zeros((len(mechs), W))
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
        fb = self.scenario.fieldbus
        sel = slice(None) if len(rows) == len(self.mechs) else rows  # a view when all are alive
        raw = {name: value[sel, :b] for name, value in self.log.items()}
        time, q_exact, tau_exact = raw["time"], raw["q_exact"], raw["qfrc_actuator"]
        r = len(rows)
        q = quantize(q_exact, self.resolution)
        tau = np.zeros_like(tau_exact)
        tau[..., self.act] = quantize(tau_exact[..., self.act] + self.noise[sel, b0 : b0 + b], fb.torque_resolution)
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
        gap, limit = channels["loop_gap"], self.scenario.checks.max_loop_gap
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


class _MemoryWriter:
    """``simulate_chunk``'s writer without a file: every channel of every episode, (n, K, ...)."""

    def __init__(self, mech: Mechanism, n: int, K: int):
        sizes = {"joints": mech.model.njnt, "actuators": len(mech.actuated_dofs), "loops": len(mech.loops)}
        self.arrays = {c.name: np.zeros((n, K) + frame_shape(c, **sizes), np.uint8 if c.name == "dropped" else float) for c in CHANNELS}

    def target(self) -> tuple[int, list[int]]:
        """For ``fieldbus.sink``: no file (-1), and the address of each channel's first frame."""
        return -1, [a.ctypes.data for a in self.arrays.values()]

    def block(self, rows, slots, start, channels, crcs) -> None:
        for name, value in channels.items():
            self.arrays[name][slots, start : start + value.shape[1]] = value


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
    quat /= np.sqrt(w * w + x * x + y * y + z * z)[:, None]  # summed in this order, as fieldbus.c does
    return quat * np.where(quat[:, :1] < 0, -1.0, 1.0)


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
    "qfrc_constraint": "qfrc_constraint", "joint_pos": "xanchor",
}  # fmt: skip


class _CompiledBlockPost:
    """``_BlockPost`` in C (``fieldbus.CompiledPost``, run by ``CompiledCycles.episode``), for
    loops that close between sites: the same channels bit for bit and the same checks; the
    statistics equal to rounding (the sums over a block's frames run in another order than
    numpy's pairwise ones)."""

    def __init__(self, mechs: list[Mechanism], scenario: Scenario, kin: _Kinematics, ee: int, noise, drop, dt, log: dict):
        model, fb = mechs[0].model, scenario.fieldbus
        n, B = log["time"].shape
        nv, W = model.nv, fb.velocity_window_cycles
        sites = np.array([[site for site, _, _ in ends] for ends in kin.points], np.int32).reshape(-1, 2)
        res = encoder_resolution(mechs[0], scenario)
        shapes = {"dt": (), "q": (nv,), "qd": (nv,), "tau": (nv,), "M": (nv, nv), "ee_pos": (3,), "ee_quat": (4,), "loop_gap": (len(sites),)}
        computed = {name: _buffer(f"channel_{name}", (n, B) + shape) for name, shape in shapes.items()}
        computed["dropped"] = np.empty((n, B), np.uint8)
        self.sources = {c.name: log[FROM_LOG[c.name]] if c.name in FROM_LOG else computed[c.name] for c in CHANNELS}  # (n, B, ...) each
        self.checked = [name for name in CHECKED if self.sources[name].size]
        self.stats = {name: {"count": 0, **{key: np.zeros((n,) + self.sources[name].shape[2:]) for key in MOMENTS}} for name in STATS_CHANNELS}
        sizes = dict(
            n=n, block=B, cycles=dt.shape[1], nv=nv, na=len(mechs[0].actuated_dofs), nM=model.nM, nloop=len(sites), ee=ee, nsite=model.nsite, window=W
        )
        tres = fb.torque_resolution
        sizes |= dict(torque_res=tres, inv_torque_res=1.0 / tres if tres > 0 else 1.0, max_gap=scenario.checks.max_loop_gap)
        arrays = {
            "act": np.ascontiguousarray(mechs[0].actuated_dofs, np.int32),
            "res": res,
            "inv_res": 1.0 / np.where(res > 0, res, 1.0),  # quantize() computes the same
            "m_index": np.ascontiguousarray(kin.m_index, np.int32),
            "loop_sites": sites,
            "noise": noise,
            "dt": dt,
            "drop": drop.view(np.uint8),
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
        self.limit = scenario.checks.max_loop_gap

    def reason(self, verdict: int, gap: float, when: float) -> str:
        """Why an episode failed the checks, from fieldbus.c's verdict."""
        return f"non-finite values in {self.checked[verdict - 1]}" if verdict > 0 else _gap_reason(gap, when, self.limit)
