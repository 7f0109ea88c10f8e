"""Where a generator worker's time goes, per simulated step (docs/benchmarks.md, `gen`).

    python tools/profile_gen.py --dof 6 --episodes 64 --duration 4

Runs one chunk in this process exactly as a worker does (``gen.workers.run_chunk`` writing a
real, throwaway file), once to warm up and once under cProfile, and prints µs per step by
category beside a bare ``mj_step`` loop. A profile, not a benchmark: cProfile adds its own
cost, and the ratio to report is ``hybridmech bench gen``'s.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
import time
from pathlib import Path

import mujoco

from hybridmech.data import writer
from hybridmech.gen import workers
from hybridmech.gen.plan import configurations
from hybridmech.sim.episodes import tasks_for
from hybridmech.sim.scenario import load

# category -> (file suffix, function name) whose cumulative time it is; builtins by their name
CATEGORIES = {
    "whole episodes in C: cycles, channels, checks, statistics, CRC-32, pwrite": ("fieldbus.py", "episode"),
    "the fieldbus cycles, compiled, block by block (body-form loops)": ("fieldbus.py", "run"),
    "the fieldbus cycles, numpy (HYBRIDMECH_LOOP=numpy)": ("numpy_loop.py", "run"),
    "  of which MuJoCo (Batch.step)": ("", "<built-in method mujoco._batch.step>"),
    "  of which logging the derived fields": ("numpy_loop.py", "_log_derived"),
    "feed-forward model terms": ("loop_kinematics.py", "basis"),
    "feed-forward torque": ("numpy_loop.py", "feedforward_torque"),
    "reference motions": ("motion.py", "reference"),
    "channels, checks, statistics": ("post.py", "process"),
    "CRC-32 and pwrite, in C (fieldbus.c)": ("fieldbus.py", "write_block"),
    "CRC-32, in Python": ("", "<built-in method zlib.crc32>"),
    "pwrite, in Python": ("", "<built-in method posix.pwrite>"),
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dof", type=int, default=6)
    parser.add_argument("--episodes", type=int, default=64)
    parser.add_argument("--duration", type=float, default=4.0)
    args = parser.parse_args()
    scenario = load().replace(episodes=args.episodes, duration_s=args.duration, chunk_episodes=args.episodes)
    configs = configurations(args.dof, None, scenario)
    tasks = tasks_for(scenario)
    with tempfile.TemporaryDirectory() as tmp:
        partial = Path(tmp) / "profile.h5.partial"
        layout = writer.create(partial, mechanism=configs[0], configs=configs, scenario=scenario, episodes=len(tasks), command="profile")
        workers.worker_init(args.dof, None, scenario.to_json(), partial, layout, None)
        workers.run_chunk(0, tasks)  # warm: pooled buffers, page cache
        profile = cProfile.Profile()
        started = time.perf_counter()
        profile.enable()
        workers.run_chunk(0, tasks)
        profile.disable()
        total = time.perf_counter() - started
    stats = pstats.Stats(profile).stats
    steps = len(tasks) * scenario.cycles

    def cumulative(suffix: str, name: str) -> float:
        return sum(row[3] for (file, _, function), row in stats.items() if function == name and file.endswith(suffix))

    model, data = configs[0].model, mujoco.MjData(configs[0].model)
    data.qpos[:] = configs[0].home
    bare_start = time.perf_counter()
    for _ in range(20_000):
        mujoco.mj_step(model, data)
    bare = (time.perf_counter() - bare_start) / 20_000

    parts = {label: cumulative(*where) for label, where in CATEGORIES.items()}
    parts["the rest: up-front draws, spans, hand-offs"] = total - sum(v for k, v in parts.items() if not k.startswith(" "))
    print(f"dof{args.dof}: one chunk of {len(tasks)} episodes × {args.duration:g} s in one process: {total / steps * 1e6:.2f} µs/step")
    print(f"bare mj_step in a Python loop: {bare * 1e6:.2f} µs/step")
    for label, seconds in parts.items():
        print(f"  {label:60s} {seconds / steps * 1e6:6.2f}")


if __name__ == "__main__":
    main()
