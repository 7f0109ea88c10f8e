"""CPU time per simulated step of one generator chunk, for A/B comparisons of two checkouts.

    python tools/chunk_cpu.py --dof 10                      # this checkout
    python tools/chunk_cpu.py --dof 10 --repo /tmp/base     # another one (git worktree add /tmp/base HEAD~1)

Runs one chunk of 32 episodes × 4 s as a worker does (``gen.workers.run_chunk``), each time into
a freshly laid-out file, and prints the least process CPU time per step of ``--repeats`` runs.
CPU time, not wall time, and the least of several, because single runs on a shared machine
vary by ±15 % while the changes worth measuring are a few per cent: alternate the two
checkouts a few times and compare. ``hybridmech bench gen`` gives the ratio to report.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dof", type=int, default=6)
    parser.add_argument("--repo", type=Path, default=Path(__file__).resolve().parents[1], help="checkout to import hybridmech from")
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    sys.path.insert(0, str(args.repo))
    from hybridmech.data import writer
    from hybridmech.gen import workers
    from hybridmech.gen.plan import configurations
    from hybridmech.sim.episodes import tasks_for
    from hybridmech.sim.scenario import load

    scenario = load().replace(episodes=32, duration_s=4.0, chunk_episodes=32)
    configs = configurations(args.dof, None, scenario)
    tasks = tasks_for(scenario)
    best = float("inf")
    with tempfile.TemporaryDirectory() as tmp:
        for run in range(args.repeats):
            partial = Path(tmp) / f"chunk{run}.h5.partial"
            layout = writer.create(partial, mechanism=configs[0], configs=configs, scenario=scenario, episodes=len(tasks), command="chunk_cpu")
            workers.worker_init(args.dof, None, scenario.to_json(), partial, layout, None)
            started = time.process_time()
            workers.run_chunk(0, tasks)
            best = min(best, time.process_time() - started)
            partial.unlink()
    print(f"{best / (len(tasks) * scenario.cycles) * 1e6:.3f} µs CPU per step ({args.repo}, dof{args.dof})")


if __name__ == "__main__":
    main()
