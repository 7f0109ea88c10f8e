"""The fieldbus cycle in numpy on ``mujoco.batch``, all episodes of a chunk at once: the
reference that ``native/fieldbus.c`` is held to, and the loop where no C compiler is at hand."""

from __future__ import annotations

import mujoco
import numpy as np
from mujoco import batch as mjbatch

from hybridmech.sim.inputs import ChunkInput, Feedforward
from hybridmech.sim.loop_kinematics import LoopKinematics
from hybridmech.sim.measure import quantize
from hybridmech.sim.native import fieldbus


def _model_fields_differing(models: list[mujoco.MjModel]) -> list[str]:
    base, out = models[0], []
    for name in sorted(mjbatch.MODEL_FIELDS):
        if name.startswith("opt."):
            continue
        ref = getattr(base, name, None)
        if isinstance(ref, np.ndarray) and any(not np.array_equal(getattr(m, name), ref, equal_nan=True) for m in models[1:]):
            out.append(name)
    return out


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


class NumpyCycles:
    """The fieldbus cycle in numpy on ``mujoco.batch``, for all episodes at once — the reference
    that ``fieldbus.c`` is held to, and the loop where no C compiler is at hand.

    Takes the inputs, state and logs of ``fieldbus.CompiledCycles``; ``sample`` holds the
    feed-forward's fields of the latest sample. One cycle is ``cycle``: ``measure``, ``command``
    (the scenario's controller), ``deliver`` (bus and physics); ``gen.env.FieldbusEnv`` calls the
    same three, a cycle per step, with its action in place of ``command``'s.
    """

    def __init__(self, inp: ChunkInput, kin: LoopKinematics, *, arrays: dict[str, np.ndarray], logs: dict[str, np.ndarray]):
        self.kin, self.check_cycles, self.feedforward, self.period = kin, inp.check_cycles, inp.feedforward, inp.period
        self.batch = batch = mjbatch.Batch(inp.model, nsim=inp.n, nthread=1)
        distinct = list({id(m): m.model for m in inp.mechs}.values())
        for name in _model_fields_differing(distinct):
            per_sim = batch.expand(name)
            for i, mech in enumerate(inp.mechs):
                # bvh_aabb expands only its leading (body) rows; the mesh rows after them are shared
                per_sim[i] = getattr(mech.model, name)[: per_sim.shape[1]]
        self.timestep = batch.expand("opt.timestep")
        self.time, self.qpos, self.qvel, self.ctrl = (batch.bind(name) for name in ("time", "qpos", "qvel", "ctrl"))
        # derived fields bound before a call: a field bound after it reads zero until the next
        self.sample = {name: batch.bind(name) for name in fieldbus.SAMPLED}
        self.act, self.actuator, self.ee, self.substeps, self.max_speed = inp.act, inp.actuator, inp.ee, inp.substeps, inp.max_speed
        self.W, self.L = inp.window, inp.latency
        self.forward_at_sample = inp.forward_at_sample
        self.a, self.logs = arrays, logs
        self.any_drop = arrays["drop"].view(bool).any(axis=0)  # (K,): a cycle with a dropped frame
        self.quantized = bool(np.all(arrays["res"] > 0))  # encoder_resolution_deg = 0: exact readings
        # frame-major views of the logs: log[j] is frame j of every episode, and where it comes from
        self.logged = [
            (logs[name].swapaxes(0, 1), batch.bind(name))
            for name in ("qacc", "qfrc_bias", "qfrc_passive", "qfrc_constraint", "qfrc_actuator", "M", "site_xpos", "xanchor")
        ]
        self.site_xmat, self.log_xmat = batch.bind("site_xmat"), logs["ee_xmat"].swapaxes(0, 1)
        self.log_time, self.log_q, self.log_qd, self.log_cmd, self.log_applied, self.log_ref, self.log_dref, self.log_ddref = (
            logs[name].swapaxes(0, 1) for name in ("time", "q_exact", "qd_exact", "ctrl_cmd", "ctrl_applied", "q_ref", "qd_ref", "qdd_ref")
        )
        self.tau, self.low = np.empty(arrays["applied"].shape), -arrays["limit"]  # the controller's torque, reused every cycle
        self.qpos[:] = inp.home
        self.qvel[:] = 0.0
        batch.forward()
        self.controller = inp.controller
        if inp.controller is not None:  # the feed-forward on the nominal model, at each episode's samples
            self.ff_model = inp.controller.model
            self.ff_data = mujoco.MjData(self.ff_model)
            self.ff_state = np.concatenate([inp.home, np.zeros_like(inp.home)], axis=1)  # (n, 2 nv): the latest sample
            self.ff_sample = {name: np.zeros(view.shape) for name, view in self.sample.items()}

    def _controller_sample(self) -> dict[str, np.ndarray]:
        """fieldbus.SAMPLED of the controller's model at each episode's latest sample: the calls
        mj_step makes first, as fieldbus.c's controller_fields."""
        data, nv = self.ff_data, self.ff_model.nv
        for i, state in enumerate(self.ff_state):
            data.qpos[:], data.qvel[:] = state[:nv], state[nv:]
            mujoco.mj_fwdPosition(self.ff_model, data)
            mujoco.mj_fwdVelocity(self.ff_model, data)
            for name, out in self.ff_sample.items():
                out[i] = getattr(data, name)
        return self.ff_sample

    def run(self, k0, k1, b0, alive):
        """As ``fieldbus.CompiledCycles.run``: in spans that end where the feed-forward's model
        terms are refreshed (every ``period`` cycles, from the latest sample) or the state is
        checked (every ``check_cycles``)."""
        P, C = self.period, self.check_cycles
        failed: dict[int, tuple[int, str | None]] = {}
        alive = alive.copy()
        k = k0
        while k < k1 and alive.any():
            if self.feedforward is not Feedforward.NONE and k % P == 0:
                self.refresh(k)
            end = min(k1, (k // C + 1) * C, (k // P + 1) * P if self.feedforward is not Feedforward.NONE else k1)
            tff = self.feedforward_span(k, end)
            for i, why in self._cycles(k, end, b0, tff, end % C == 0, alive).items():
                failed[i], alive[i] = why, False
            self.remember_sample(end - 1 - b0)
            k = end
        return failed

    def refresh(self, k: int) -> None:
        """The feed-forward's model terms from the latest sample (due every ``period`` cycles);
        at k = 0 also the command the drive holds before the first one arrives."""
        a = self.a
        sample = self.sample if self.controller is None else self._controller_sample()
        a["ff_bias"][:], reduced = self.kin.feedforward_terms(sample, self.feedforward is Feedforward.INVERSE_DYNAMICS)
        if reduced is not None:
            a["reduced"][:] = reduced
        if k == 0:  # before the first command arrives the drive holds the home pose
            a["applied"][:] = np.clip(a["ff_bias"], -a["limit"], a["limit"]) * a["inv_gear"]

    def feedforward_span(self, k0: int, k1: int) -> np.ndarray:
        """(k1 - k0, n, na) feed-forward torque of cycles [k0, k1) from the current model terms."""
        a = self.a
        reduced = a["reduced"] if self.feedforward is Feedforward.INVERSE_DYNAMICS else None
        return feedforward_torque(a["ff_bias"], reduced, a["ddref"][:, k0:k1].swapaxes(0, 1))

    def remember_sample(self, j: int) -> None:
        """Frame j's exact state as the controller model's latest sample (for the next refresh)."""
        if self.controller is not None:
            nv = self.ff_model.nv
            self.ff_state[:, :nv], self.ff_state[:, nv:] = self.logs["q_exact"][:, j], self.logs["qd_exact"][:, j]

    def _cycles(self, k0, k1, b0, tff, check, alive):
        """Cycles [k0, k1) with the feed-forward torque ``tff`` (k1 - k0, n, na); the state checked
        after the last when ``check``."""
        ids = None if alive.all() else np.flatnonzero(alive)
        failed: dict[int, tuple[int, str | None]] = {}
        for k in range(k0, k1):
            errors = self.cycle(k, k - b0, tff[k - k0], ids)
            if errors:
                failed |= {i: (k, why) for i, why in errors.items()}
                alive = alive.copy()
                alive[list(errors)] = False
                ids = np.flatnonzero(alive)
        if check:
            qpos, qvel = self.qpos, self.qvel
            bad = alive & ~(np.isfinite(qpos).all(1) & np.isfinite(qvel).all(1) & (np.abs(qvel).max(1) < self.max_speed))
            failed |= {int(i): (k1 - 1, None) for i in np.flatnonzero(bad)}
        return failed

    def cycle(self, k: int, j: int, tff: np.ndarray, ids) -> dict[int, str | None]:
        """One fieldbus cycle k, logged in frame j: the drive measures, the scenario's controller
        commands with feed-forward ``tff`` (n, na), the bus delivers, MuJoCo steps the episodes
        ``ids`` (None: all). Returns MuJoCo's error of each episode that raised one."""
        q_meas, v_meas = self.measure(k, j)
        return self.deliver(k, j, self.command(k, tff, q_meas, v_meas), ids)

    def measure(self, k: int, j: int) -> tuple[np.ndarray, np.ndarray]:
        """The start of cycle k: the exact sample logged in frame j, and the drive's reading of it,
        (q_meas, v_meas) of the actuated joints (n, na) each (q_meas stays valid W cycles)."""
        time, qpos, W = self.time, self.qpos, self.W
        self.log_time[j] = time
        self.log_q[j] = qpos
        self.log_qd[j] = self.qvel
        q_ring, t_ring = self.a["q_ring"], self.a["t_ring"]
        t_ring[k % (W + 1)] = time
        q_meas = q_ring[k % (W + 1)]
        if self.quantized:
            np.multiply(np.rint(qpos[:, self.act] * self.a["inv_res"]), self.a["res"], out=q_meas)
        else:
            q_meas[:] = quantize(qpos[:, self.act], self.a["res"])
        if k:
            past = max(k - W, 0) % (W + 1)
            v_meas = (q_meas - q_ring[past]) / (time - t_ring[past])[:, None]
        else:
            v_meas = np.zeros_like(q_meas)
        return q_meas, v_meas

    def command(self, k: int, tff: np.ndarray, q_meas: np.ndarray, v_meas: np.ndarray) -> np.ndarray:
        """The scenario's controller in cycle k: τ_ff + Kp(θ_ref − θ_meas) + Kd(θ̇_ref − θ̇_meas),
        clipped to the torque limits, as the command (n, na) in the bus's slot of cycle k."""
        a, tau = self.a, self.tau
        tau[:] = tff
        tau += a["kp"] * (a["ref"][:, k] - q_meas)
        tau += a["kd"] * (a["dref"][:, k] - v_meas)
        np.maximum(tau, self.low, out=tau)  # clip, without np.clip's wrapper (4x the clipping itself)
        np.minimum(tau, a["limit"], out=tau)
        cmd = a["cmd_ring"][k % (self.L + 1)]
        np.multiply(tau, a["inv_gear"], out=cmd)
        return cmd

    def deliver(self, k: int, j: int, cmd: np.ndarray, ids) -> dict[int, str | None]:
        """The rest of cycle k, logged in frame j: command ``cmd`` (n, na) goes on the bus, the
        command of cycle k - L arrives unless the frame is dropped, MuJoCo steps the episodes
        ``ids`` (None: all). Returns MuJoCo's error of each episode that raised one."""
        a, L, batch = self.a, self.L, self.batch
        cmd_ring, applied, drop = a["cmd_ring"], a["applied"], a["drop"].view(bool)
        slot = cmd_ring[k % (L + 1)]
        if cmd is not slot:  # a command from outside the controller (FieldbusEnv's action)
            slot[:] = cmd
        self.log_cmd[j] = slot
        # the reference this cycle's command was computed from (ddref: the feed-forward's, in tff)
        self.log_ref[j] = a["ref"][:, k]
        self.log_dref[j] = a["dref"][:, k]
        self.log_ddref[j] = a["ddref"][:, k]
        fresh = cmd_ring[(k - L) % (L + 1)] if k >= L else applied
        if self.any_drop[k]:
            applied[:] = np.where(drop[:, k, None], applied, fresh)
        else:
            applied[:] = fresh
        self.log_applied[j] = applied
        self.ctrl[:, self.actuator] = applied
        self.timestep[:] = a["substep"][:, k]
        errors: dict[int, str | None] = {}
        try:
            if self.forward_at_sample:  # RK4 & co. leave their last stage's fields: compute the sample's own
                batch.forward(ids)
                self._log_derived(j)
                batch.step(ids, nstep=self.substeps)
            else:
                batch.step(ids)
                if self.substeps > 1:
                    self._log_derived(j)
                    batch.step(ids, nstep=self.substeps - 1)
        except mjbatch.SimulationError as err:
            errors = {int(i): batch.error(i) for i in err.ids}
        if self.substeps == 1 and not self.forward_at_sample:
            self._log_derived(j)
        return errors

    def _log_derived(self, j):
        for dst, src in self.logged:
            dst[j] = src
        self.log_xmat[j] = self.site_xmat[:, self.ee]
