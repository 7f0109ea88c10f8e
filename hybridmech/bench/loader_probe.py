"""The measurements behind the ``train`` and ``loader`` suites (SPEC §9): the real training step
(``learn.train.train_step`` on a run built by ``learn.train.setup``) fed by the run's own data
path against the same step on batches gathered beforehand, and the process's peak memory.

    python -m hybridmech.bench.loader_probe DATA.h5 [--model full] [--recipe cpu-small] [--steps 30] [--in-memory auto|never]

``measure_overhead`` returns both step times and their ratio, measured in one process,
alternating rounds, so machine load affects both alike; run as a module it also reports the peak
resident memory, so each model is measured in a fresh process (``bench.train`` does so) and one
measurement cannot inherit another's pages.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import resource
import tempfile
import time
from pathlib import Path

import torch

from hybridmech.learn.train import load_recipe, setup, train_step
from hybridmech.learn.windows import loader


def _run(data: str, model_name: str, recipe: str, in_memory: str, workers: int, out: Path, batch_size: int | None):
    """A real training run's state (data path, model, optimizer), built as ``hybridmech train`` builds it."""
    config = load_recipe(recipe, model_name)
    config = dataclasses.replace(
        config, in_memory=in_memory, workers=workers, threads=torch.get_num_threads(), batch_size=batch_size or config.batch_size
    )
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
) -> dict:
    """Seconds per training step with the run's data path vs on the same batches pre-gathered."""
    with tempfile.TemporaryDirectory() as tmp:
        run = _run(data, model_name, recipe, in_memory, workers, Path(tmp) / "run", batch_size)
        stream = run.train_stream

        def epoch(e):
            stream.epoch, stream.skip_batches = e, 0
            return loader(stream, workers)

        memory, e = [], 0
        while len(memory) < steps:  # as many epochs as it takes: every dataset size runs the same steps
            memory += [batch for _, batch in zip(range(steps - len(memory)), epoch(10**6 + e), strict=False)]  # epochs no round uses
            e += 1
        for batch in memory[:2]:  # warm up allocator and kernels
            train_step(run, batch)
        with_loader, in_memory_s = [], []
        for r in range(rounds):  # alternate, so a change in machine load hits both
            t0 = time.perf_counter()
            done, e = 0, 0
            while done < len(memory):  # fresh epochs: the data path gathers (or reads) every batch
                for batch in epoch(r * 1000 + e):
                    train_step(run, batch)
                    done += 1
                    if done == len(memory):
                        break
                e += 1
            with_loader.append((time.perf_counter() - t0) / done)
            t0 = time.perf_counter()
            for batch in memory:
                train_step(run, batch)
            in_memory_s.append((time.perf_counter() - t0) / len(memory))
        run.steps_log.close()
    loader_s, memory_s = min(with_loader), min(in_memory_s)
    rows = run.config.batch_size
    return {
        "model": model_name,
        "recipe": recipe,
        "parameters": sum(p.numel() for p in run.model.parameters()),
        "data_path": type(stream).__name__,
        "batch_size": rows,
        "steps": len(memory),
        "threads": torch.get_num_threads(),
        "step_s_loader": loader_s,
        "step_s_in_memory": memory_s,
        "windows_per_s": rows / loader_s,
        "train_windows": stream.windows,
        "ratio": loader_s / memory_s,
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
    a = parser.parse_args()
    if a.threads:
        torch.set_num_threads(a.threads)
    result = measure_overhead(
        a.data, a.model, a.recipe, steps=a.steps, rounds=a.rounds, in_memory=a.in_memory, workers=a.workers, batch_size=a.batch_size
    )
    print(json.dumps(result | {"peak_rss_mb": peak_rss_mb()}))
