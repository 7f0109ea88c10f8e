"""Generator throughput (target: ≤ 1.6× the bare simulation's time): end-to-end ``gen`` against bare ``mj_step``, same run.

Bare is a single-process Python loop of ``mj_step`` on the same compiled model, replaying the
commands of a generated episode open loop, so both paths integrate the same kind of motion.
End-to-end is the whole ``generate`` call on all cores: process start, reference motions, the
fieldbus loop (compiled where it can be built: the result records which), every channel, HDF5
writing and the final statistics.

Bare runs twice: as MuJoCo's Python bindings run ``mj_step`` (their profiler on: the
published baseline of this benchmark), and with the profiler off, as ``gen`` runs
(``fieldbus.profiler_off``). The ratio to the second is like for like: what the generator costs
beyond the very same physics.

Each figure is the best of several runs, as ``timeit`` takes the best: on a shared machine the
noise only ever slows a run down (single bare runs here vary by ±15 %). The result keeps every run.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np

from hybridmech.bench.result import Result
from hybridmech.bench.settings import GenSettings
from hybridmech.data import open_dataset
from hybridmech.gen import generate
from hybridmech.sim.native import fieldbus
from hybridmech.sim.scenario import load


def replay_inputs(path: Path) -> tuple[mujoco.MjModel, np.ndarray, np.ndarray, np.ndarray]:
    """The first configuration's model, and episode 0's initial q, q̇ and applied controls (K, nu)."""
    with open_dataset(path) as ds:
        model = ds.config_model(0, source="mjb")
        ep = ds.episode(0, ["q_exact", "qd_exact", "ctrl_applied"])

        acts = ds.actuator_indices(model)
    ctrl = np.zeros((len(ep["ctrl_applied"]), model.nu))
    ctrl[:, acts] = ep["ctrl_applied"]
    return model, ep["q_exact"][0], ep["qd_exact"][0], ctrl


def bare_steps_per_second(
    model: mujoco.MjModel, q0: np.ndarray, qd0: np.ndarray, ctrl: np.ndarray, *, seconds: float = 3.0, profiler: bool = True
) -> float:
    """Steps/s of a plain Python ``mj_step`` loop replaying ``ctrl`` (K, nu) from (q0, qd0);
    ``profiler=False`` with MuJoCo's profiler off (``fieldbus.profiler_off``)."""
    data = mujoco.MjData(model)
    with contextlib.nullcontext() if profiler else fieldbus.profiler_off():
        steps, started = 0, time.perf_counter()
        while time.perf_counter() - started < seconds:
            data.qpos[:], data.qvel[:] = q0, qd0
            for u in ctrl:
                data.ctrl[:] = u
                mujoco.mj_step(model, data)
            steps += len(ctrl)
        return steps / (time.perf_counter() - started)


def run(settings: GenSettings, *, out: Path, quick: bool) -> Result:
    cores = os.cpu_count() or 1
    loop = "compiled (fieldbus.c)" if fieldbus.library() is not None else f"numpy ({fieldbus.unavailable()})"
    rows, data = [], {"fieldbus_loop": loop}
    with tempfile.TemporaryDirectory() as tmp:
        for dof in settings.dofs:
            scenario = load().replace(episodes=settings.episodes, duration_s=settings.duration_s, chunk_episodes=settings.chunk_episodes)
            path = Path(tmp) / f"dof{dof}.h5"
            gen_rates, bare_rates, quiet_rates = [], [], []
            for _ in range(settings.repeats):  # gen, then five short bare runs of each kind; each the best of its runs
                summary = generate(dof=dof, model=None, scenario=scenario, out=path, workers=cores, command="bench gen")
                gen_rates.append(summary.sim_steps / summary.seconds)
                inputs = replay_inputs(path)
                path.unlink()  # before timing bare: the kernel drops a deleted file's dirty pages instead of writing them back meanwhile
                for _ in range(5):
                    bare_rates.append(bare_steps_per_second(*inputs, seconds=settings.bare_s))
                    quiet_rates.append(bare_steps_per_second(*inputs, seconds=settings.bare_s, profiler=False))
            gen_rate, bare, quiet = max(gen_rates), max(bare_rates), max(quiet_rates)
            ratio = gen_rate / bare
            data[f"dof{dof}"] = {
                "gen_steps_per_s": gen_rate,
                "bare_steps_per_s": bare,
                "ratio": ratio,
                "bare_profiler_off_steps_per_s": quiet,
                "ratio_profiler_off": gen_rate / quiet,
                "gen_runs_steps_per_s": gen_rates,
                "bare_runs_steps_per_s": bare_rates,
                "bare_profiler_off_runs_steps_per_s": quiet_rates,
                "seconds": summary.seconds,
                "sim_steps": summary.sim_steps,
                "bytes": summary.bytes,
            }
            rows.append(
                {
                    "mechanism": f"dof{dof}",
                    "episodes × s": f"{settings.episodes} × {settings.duration_s:g}",
                    "bare mj_step [steps/s, 1 core]": f"{bare:,.0f}",
                    "end-to-end gen [steps/s, all cores]": f"{gen_rate:,.0f}",
                    "ratio": f"{ratio:.2f}",
                    f"target (0.8 × {cores} cores)": f"{0.8 * cores:.2f}",
                    "bare, profiler off [steps/s]": f"{quiet:,.0f}",
                    "ratio to it": f"{gen_rate / quiet:.2f}",
                    "file [MB]": f"{summary.bytes / 1e6:.0f}",
                }
            )
        if settings.default_run:
            path = Path(tmp) / "default.h5"
            started = time.perf_counter()
            summary = generate(dof=6, model=None, scenario=load(), out=path, workers=cores, command="bench gen (default)")
            wall = time.perf_counter() - started
            data["default_gen_dof6_seconds"] = wall
    verdict = "; ".join(
        f"{r['mechanism']}: {r['ratio']}× bare (target {0.8 * cores:.1f}×), {r['ratio to it']}× with MuJoCo's profiler off in both" for r in rows
    )
    summary = f"Generation throughput on {cores} cores, {loop} fieldbus loop: {verdict}."
    if "default_gen_dof6_seconds" in data:
        summary += f" `hybridmech gen --dof 6` (default scenario, 64 episodes × 8 s) took {data['default_gen_dof6_seconds']:.1f} s (target ≤ 60 s)."
    return Result("gen", summary, {"generator throughput vs bare mj_step (same model, same run)": rows}, data)
