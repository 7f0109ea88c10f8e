"""The generation worker: the state a worker process builds once, and one chunk run into the
pre-laid-out file (``run_chunk``), its results in the form the journal keeps."""

from __future__ import annotations

import base64
import math
import signal

import numpy as np

from hybridmech.core.lifetime import exit_with_parent
from hybridmech.data.writer import RawWriter
from hybridmech.gen.plan import configurations
from hybridmech.sim.chunk import simulate_chunk
from hybridmech.sim.episodes import EpisodeTask
from hybridmech.sim.quiet import quiet_mujoco
from hybridmech.sim.scenario import from_json
from hybridmech.sim.stats import MOMENTS, pool_stats

WORKER: dict = {}


def worker_init(dof, model, scenario_json, partial, layout, counter):
    init = (dof, model, scenario_json, partial, layout)
    if WORKER.get("init") != init:  # a forked worker inherits the generator's (``adopt``)
        scenario = from_json(scenario_json)
        adopt(init, scenario, configurations(dof, model, scenario, check_repeats=False))  # the generator checked them
    WORKER["counter"] = counter


def adopt(init: tuple, scenario, configs) -> None:
    """Take the state ``worker_init`` would build from ``init`` as already built (the parent's):
    workers that fork from this process then start with it."""
    WORKER.update(scenario=scenario, configs=configs, partial=init[3], layout=init[4], init=init)


def local_worker_init(parent: int, *args):
    exit_with_parent(parent)
    # Ctrl-C reaches the whole process group: the parent reports it; a worker leaves quietly
    # (SystemExit, not a KeyboardInterrupt traceback on the terminal when it was waiting for work)
    signal.signal(signal.SIGINT, _leave_quietly)
    worker_init(*args)


def _leave_quietly(signum, frame):
    raise SystemExit(130)


def progress_counter(counter):
    def report(steps):
        if counter is not None:
            with counter.get_lock():
                counter.value += steps

    return report


def run_chunk(number: int, tasks: list[EpisodeTask]) -> tuple[int, list[dict]]:
    w = WORKER
    writer = RawWriter(w["partial"], w["layout"])
    try:
        # No fsync here: bytes handed to the kernel survive the process being killed; only the
        # finished file is synced (power loss is not among the faults guarded against).
        with quiet_mujoco():
            results = simulate_chunk(
                w["configs"], tasks, w["scenario"], writer=writer, slots=[t.index for t in tasks], progress=progress_counter(w["counter"])
            )
    finally:
        writer.close()
    out = [_jsonable(r) for r in results]
    return number, out


def _jsonable(result: dict) -> dict:
    """A chunk result as the journal keeps it. The statistics go as one base64 blob of float64
    per episode (every channel's mean, m2, min, max in turn): exact, and ~20× cheaper for the
    parent to journal than lists of floats, which had cost ~1 % of a run's CPU."""
    out = {"status": result["status"], "reason": result["reason"]}
    if "crc32" in result:
        out["crc32"] = result["crc32"]
    if "stats" in result:
        stats = result["stats"]
        blob = np.concatenate([s[key] for s in stats.values() for key in MOMENTS], axis=None, dtype="<f8")
        out["stats"] = {
            "count": {name: s["count"] for name, s in stats.items()},
            "shape": {name: np.shape(s["mean"]) for name, s in stats.items()},
            "f8": base64.b64encode(blob).decode(),
        }
    return out


def pooled_stats(results: list[dict]) -> dict[str, dict]:
    """Each channel's statistics over all frames of ``results`` (journal form, same mechanism)."""
    table = np.stack([np.frombuffer(base64.b64decode(r["stats"]["f8"]), "<f8") for r in results])  # (E, every statistic)
    pooled, at = {}, 0
    for name, shape in results[0]["stats"]["shape"].items():
        width = math.prod(shape)
        moments = [table[:, at + m * width : at + (m + 1) * width].reshape(len(results), *shape) for m in range(len(MOMENTS))]
        at += len(MOMENTS) * width
        pooled[name] = pool_stats(np.array([r["stats"]["count"][name] for r in results]), *moments)
    return pooled
