"""The 1 kHz fieldbus loop over a chunk of episodes.

The cycle runs compiled (``fieldbus.c``, one episode after the other) or, as its reference and
where no C compiler is at hand, in numpy over all episodes at once on ``mujoco.batch``
(``numpy_loop.NumpyCycles``: every episode one simulation of one ``Batch``; configurations differ only in
model fields, expanded per simulation). Both log the same bits. Per cycle k:

1. sample the exact state (time, q, q̇) — the start of the cycle;
2. the drive measures: q quantized to the encoder grid, q̇ as the difference of quantized
   positions over a window, by timestamps;
3. the controller computes τ_cmd = τ_ff + Kp(θ_ref − θ_meas) + Kd(θ̇_ref − θ̇_meas), clipped, and
   logs it with the reference it read (θ_ref, θ̇_ref, θ̈_ref: ``q_ref``, ``qd_ref``, ``qdd_ref``);
4. the fieldbus delivers τ_cmd[k − latency] unless this cycle's frame is dropped (the drive then
   holds its last command);
5. MuJoCo steps for this cycle's (jittered) duration; the forces, accelerations and kinematics it
   computes in that step describe the cycle's start state, and are logged with it (after an RK4
   step they would not: there ``mj_forward`` at the sample computes them first, ``inputs.forward_at_sample``).

The feed-forward τ_ff = Nᵀ(M N θ̈_ref + c − passive) projects the dynamics through the loop
null-space basis N (``control.py``, ``loop_kinematics.py``); M, c, N are refreshed every ``feedforward_period_cycles``
from the latest sampled state (the exact one rather than its 0.01°-quantized reading: the
model terms differ by less than 2e-4 relative), and Nᵀ M N θ̈_ref is applied every cycle. The
state is checked for divergence every ``CHECK_CYCLES``. The numpy loop runs in spans between
these points; the C loop does both inside.

The logs leave in blocks of ``BLOCK_CYCLES``: a block's raw fields become schema channels, are
checked, folded into running per-episode statistics and written, and the block's buffers are
reused. A chunk's memory thus depends on its episodes, not on their length, and stays in pages
already touched (first-touch page faults cost more here than the step whose data they hold).
With the C loop each episode runs whole, block after block, post-processed and written in C
(``native/``); the numpy loop does a block of all episodes at once (``post.BlockPost``), as
does the C loop where a loop closes between bodies rather than sites.
"""

from __future__ import annotations

import os

import numpy as np

from hybridmech.sim.channels import CHANNELS, frame_bytes, frame_shape
from hybridmech.sim.episodes import Draws, EpisodeTask, draw_inputs
from hybridmech.sim.inputs import ChunkInput
from hybridmech.sim.loop_kinematics import LoopKinematics
from hybridmech.sim.mechanism import Mechanism
from hybridmech.sim.native import fieldbus
from hybridmech.sim.native.mirrors import EpisodeOutcome
from hybridmech.sim.numpy_loop import NumpyCycles
from hybridmech.sim.post import BlockPost, CompiledBlockPost
from hybridmech.sim.scenario import Scenario
from hybridmech.sim.scratch import scratch

# cycles logged between two hand-offs to ``write``, so memory does not grow with the episode; large
# enough that a channel's pieces are written in ~80 kB blocks, which the page cache takes cheaply
BLOCK_CYCLES = 1000


def chunk_memory(episodes: int, cycles: int, mech: Mechanism) -> int:
    """Bytes a chunk of ``episodes`` × ``cycles`` holds: its inputs drawn up front (timing,
    references, drops, noise: ~33 bytes per actuator and cycle) plus three blocks' worth of logs
    (raw, channels, scratch)."""
    inputs = 17 + 32 * len(mech.actuated_dofs)
    return episodes * (cycles * inputs + 3 * min(cycles, BLOCK_CYCLES) * frame_bytes(mech))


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

    Every schema channel goes to ``writer`` (a ``data.RawWriter``), episode ``tasks[e]`` into
    file row ``slots[e]``, block by block (``BLOCK_CYCLES`` frames) as the episode runs. An
    episode that diverges or breaks a check stops there; its earlier blocks are left to the
    caller to discard. Without ``writer`` the result keeps the channels in memory instead, under
    ``channels``. Returns one dict per task: ``status`` ("ok" | "diverged"), ``reason`` and, for
    "ok", ``stats`` (per channel of STATS_CHANNELS: count, mean, m2, min, max over frames) and
    ``crc32`` (each channel's CRC-32, in schema order). ``progress(steps)`` is called now and
    then with the simulation steps done since the last.

    ``compiled`` picks the cycle's implementation: the C loop of ``native/`` (True), the numpy
    loop on ``mujoco.batch`` (False), or the C loop where it can be built (None). Both log the
    same bits.
    """
    if writer is None:
        memory = MemoryWriter(configs[tasks[0].config], len(tasks), scenario.cycles)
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

    inp = ChunkInput.build(configs, tasks, scenario)
    draws = draw_inputs(scenario, tasks, list(inp.mechs))  # everything random, up front
    kin = LoopKinematics(inp.mechs[0])
    state = loop_arrays(inp, kin, draws)
    log = block_logs(inp)
    # whole episodes in C where the loop closes between sites and a CRC-32 is at hand; else block by block
    in_c = compiled and kin.site_form and bool(fieldbus.crc32_functions())
    post = (CompiledBlockPost if in_c else BlockPost)(inp, kin, draws, log)
    if compiled:
        loop = fieldbus.CompiledCycles(inp, arrays=state, logs=log)
    else:
        loop = NumpyCycles(inp, kin, arrays=state, logs=log)

    n, B = inp.n, log["time"].shape[1]
    alive = np.ones(n, bool)
    reasons = [""] * n
    slots = np.arange(n) if slots is None else np.asarray(slots)
    crcs = np.zeros((n, len(CHANNELS)), np.uint32)  # each episode's channels' CRC-32 so far

    def diverged(i, k, error):
        t = log["time"][i, k % B]
        if error is None:
            reasons[i] = f"state diverged at t={t:.3f} s (non-finite or faster than {inp.max_speed:g})"
        else:
            reasons[i] = f"MuJoCo error at t={t:.3f} s: {error}"
        alive[i] = False

    with np.errstate(all="ignore"):  # a diverging episode must not spam warnings: it is caught
        if in_c:  # the C loop, post and writer: one episode after the other, block by block
            _episodes_in_c(inp, loop, post, writer, slots, crcs, alive, reasons, diverged, progress)
        else:  # block by block, all episodes together
            _blocks(inp, loop, post, writer, slots, crcs, alive, reasons, diverged, progress, B)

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


def _episodes_in_c(inp, loop, post, writer, slots, crcs, alive, reasons, diverged, progress) -> None:
    """``simulate_chunk``'s compiled path: each episode's whole run of cycles, post-processing and
    writes in C, one episode after the other."""
    K = inp.cycles
    fd, offsets = writer.target()
    sink = fieldbus.sink(fd, list(zip(post.sources.values(), offsets, strict=True)), K)
    for i in range(inp.n):
        outcome = loop.episode(i, post.post, sink, int(slots[i]), crcs[i])
        status = EpisodeOutcome(outcome.status)
        if status is EpisodeOutcome.WRITE_FAILED:
            raise OSError(outcome.errnum, os.strerror(outcome.errnum))
        if status in (EpisodeOutcome.DIVERGED, EpisodeOutcome.MUJOCO_ERROR):
            diverged(i, outcome.cycle, outcome.error.decode(errors="replace") if status is EpisodeOutcome.MUJOCO_ERROR else None)
        elif status is EpisodeOutcome.FAILED_CHECK:
            reasons[i], alive[i] = post.reason(outcome.verdict, outcome.gap, outcome.when), False
        if progress:
            progress((outcome.cycle + 1) * inp.substeps)
    for st in post.stats.values():
        st["count"] = K


def _blocks(inp, loop, post, writer, slots, crcs, alive, reasons, diverged, progress, B: int) -> None:
    """``simulate_chunk``'s block path: ``B`` cycles of every live episode at a time, then their
    post-processing and writes."""
    K = inp.cycles
    for b0 in range(0, K, B):
        k1 = min(K, b0 + B)
        for i, (k, error) in loop.run(b0, k1, b0, alive).items():
            diverged(i, k, error)
        if progress:
            progress((k1 - b0) * int(alive.sum()) * inp.substeps)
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


def loop_arrays(inp: ChunkInput, kin: LoopKinematics, draws: Draws) -> dict[str, np.ndarray]:
    """The cycle's inputs and state, by fieldbus.c's names (float64 unless said, C-contiguous)."""
    n, na, act = inp.n, inp.na, inp.act
    W, L = inp.window, inp.latency
    return {
        "res": inp.resolution[act],
        "inv_res": inp.inv_resolution[act],
        "kp": inp.kp,  # (n, na)
        "kd": inp.kd,
        "limit": inp.limit,
        "inv_gear": inp.inv_gear,
        "substep": draws.dt / inp.substeps,  # (n, K)
        "ref": draws.ref,
        "dref": draws.dref,
        "drop": draws.drop.view(np.uint8),
        # rings of the last cycles: measured positions and times for the drive's velocity
        # window, commands for the bus latency
        "q_ring": scratch("q_ring", (W + 1, n, na)),
        "t_ring": scratch("t_ring", (W + 1, n)),
        "cmd_ring": scratch("cmd_ring", (L + 1, n, na)),
        "applied": np.zeros((n, na)),  # what each drive holds
        # the feed-forward: reference accelerations, the loop closures it projects through,
        # and its model terms Nᵀ(c − passive), Nᵀ M N (refreshed every P cycles)
        "ddref": draws.ddref,
        "passive_dofs": np.ascontiguousarray(inp.mechs[0].passive_dofs, np.int32),
        "end_site": np.array([site for ends in kin.points for site, _, _ in ends], np.int32),
        "end_body": np.array([body for ends in kin.points for _, body, _ in ends], np.int32),
        "end_anchor": np.array([np.zeros(3) if anchor is None else anchor for ends in kin.points for _, _, anchor in ends]).reshape(-1, 3),
        "end_sign": np.ascontiguousarray(kin.end_signs),
        "is_hinge": kin.is_hinge.astype(np.uint8),
        "m_index": np.ascontiguousarray(kin.m_index, np.int32),
        "ff_bias": np.zeros((n, na)),
        "reduced": np.zeros((n, na, na)),
    }


def block_logs(inp: ChunkInput, *, frames: int | None = None) -> dict[str, np.ndarray]:
    """One block of raw logs (``frames`` per episode, BLOCK_CYCLES by default), episode-major
    (each episode's frames contiguous), reused."""
    model, n, na = inp.model, inp.n, inp.na
    nv, B = model.nv, min(inp.cycles, frames or BLOCK_CYCLES)
    shapes = {"time": (), "q_exact": (nv,), "qd_exact": (nv,), "ctrl_cmd": (na,), "ctrl_applied": (na,), "qacc": (nv,)}
    shapes |= {name: (na,) for name in ("q_ref", "qd_ref", "qdd_ref")}  # the reference each cycle's controller read
    shapes |= {name: (nv,) for name in ("qfrc_bias", "qfrc_passive", "qfrc_constraint", "qfrc_actuator")}
    shapes |= {"M": (model.nC,), "site_xpos": (model.nsite, 3), "xanchor": (model.njnt, 3), "ee_xmat": (9,)}
    return {name: scratch(name, (n, B) + shape) for name, shape in shapes.items()}


class MemoryWriter:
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
