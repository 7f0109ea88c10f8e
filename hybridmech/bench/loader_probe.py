"""The measurements behind the ``train`` and ``loader`` suites: the real training step
(``learn.train.train_step`` on a run built by ``learn.train.setup``) fed by the run's own data
path against the same step on batches gathered beforehand, and the process's peak memory.

    python -m hybridmech.bench.loader_probe DATA.h5 [--model full] [--recipe cpu-small] [--steps 30] [--in-memory auto|never]

``measure_overhead`` returns both step times and their ratio, measured in one process, the two
kinds of step alternating one by one, so machine load affects both alike; run as a module it also reports the peak
resident memory, so each model is measured in a fresh process (``bench.train`` does so) and one
measurement cannot inherit another's pages.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import tempfile
import time
from pathlib import Path

import torch

from hybridmech.learn.batches import loader
from hybridmech.learn.train import load_recipe, override, setup, train_step


def _run(data: str, model_name: str, recipe: str, in_memory: str, workers: int, out: Path, batch_size: int | None):
    """A real training run's state (data path, model, optimizer), built as ``hybridmech train`` builds it."""
    config = load_recipe(recipe, model_name)
    config = override(config, in_memory=in_memory, workers=workers, threads=torch.get_num_threads(), batch_size=batch_size or config.batch_size)
    return setup(config, [data], out, resume=False)


def measure_overhead(
    data: str,
    model_name: str = "full",
    recipe: str = "cpu-small",
    *,
    steps: int = 30,
    rounds: int = 3,
    in_memory: str = "auto",
    workers: int = 0,
    batch_size: int | None = None,
    min_round_s: float = 1.0,
    max_steps: int = 300,
    max_held_mb: float = 64.0,
) -> dict:
    """Seconds per training step with the run's data path vs on the same batches pre-gathered.
    A round is at least ``steps`` steps and, up to ``max_steps``, at least ``min_round_s`` seconds
    long: a round of 20 steps of ``linear`` (3 ms each) is shorter than the machine's noise. At
    most ``max_held_mb`` of pre-gathered batches are held (they count in the peak memory), and a
    longer round cycles through them."""
    with tempfile.TemporaryDirectory() as tmp:
        run = _run(data, model_name, recipe, in_memory, workers, Path(tmp) / "run", batch_size)
        stream = run.train_stream

        def epoch(e):
            stream.epoch, stream.skip_batches = e, 0
            return loader(stream, workers)

        def gathered(n: int) -> list[dict]:
            batches, e = [], 0
            while len(batches) < n:  # as many epochs as it takes: every dataset size runs the same steps
                batches += [batch for _, batch in zip(range(n - len(batches)), epoch(10**6 + e), strict=False)]  # epochs no round uses
                e += 1
            return batches

        def fresh_batches(r):  # fresh epochs, as many as a round takes: the data path gathers (or reads) every batch
            e = 0
            while True:
                yield from epoch(r * 1000 + e)
                e += 1

        memory = gathered(steps)
        for batch in memory[:2]:  # warm up allocator and kernels
            train_step(run, batch)
        t0 = time.perf_counter()
        for batch in memory[:3]:
            train_step(run, batch)
        wanted = min(max(steps, math.ceil(min_round_s / ((time.perf_counter() - t0) / len(memory[:3])))), max(steps, max_steps))
        batch_mb = sum(t.numel() * t.element_size() for t in memory[0].values()) / 2**20
        if wanted > steps:
            memory = gathered(min(wanted, max(steps, int(max_held_mb / batch_mb))))
        # paired: within a round every step on a freshly gathered (or read) batch is followed by one
        # on a pre-gathered batch, so a change in machine load hits both alike; each round gives
        # one ratio, and the median round counts
        with_loader, in_memory_s, ratios = [], [], []
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        for r in range(rounds):
            fresh, loader_s, memory_s = fresh_batches(r), 0.0, 0.0
            for i in range(wanted):
                t0 = time.perf_counter()
                train_step(run, next(fresh))
                t1 = time.perf_counter()
                train_step(run, memory[i % len(memory)])
                loader_s, memory_s = loader_s + t1 - t0, memory_s + time.perf_counter() - t1
            fresh.close()
            with_loader.append(loader_s / wanted)
            in_memory_s.append(memory_s / wanted)
            ratios.append(loader_s / memory_s)
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        run.steps_log.close()
    loader_s, memory_s = min(with_loader), min(in_memory_s)
    rows = run.config.batch_size
    return {
        "model": model_name,
        "recipe": recipe,
        "parameters": sum(p.numel() for p in run.model.parameters()),
        "data_path": stream.storage,
        "batch_size": rows,
        "steps": wanted,
        "threads": torch.get_num_threads(),
        "step_s_loader": loader_s,
        "step_s_in_memory": memory_s,
        "windows_per_s": rows / loader_s,
        "train_windows": stream.windows,
        "ratio": statistics.median(ratios),
        "round_ratios": ratios,
        "page_faults_per_step": faults / (2 * wanted * rounds),  # minor faults: memory the allocator did not keep
    }


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--model", default="full")
    parser.add_argument("--recipe", default="cpu-small")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--in-memory", default="auto")
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--batch-size", type=int, default=None)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--min-round-s", type=float, default=1.0)
    a = parser.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    result = measure_overhead(
        a.data,
        a.model,
        a.recipe,
        steps=a.steps,
        rounds=a.rounds,
        in_memory=a.in_memory,
        workers=a.workers,
        batch_size=a.batch_size,
        min_round_s=a.min_round_s,
    )
    print(json.dumps(result | {"peak_rss_mb": peak_rss_mb()}))
