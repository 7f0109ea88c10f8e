"""The lazy data path (target: ≤ 1.1× the step on pre-gathered batches): a training step fed by the lazy HDF5 loader (``in_memory =
"never"``, the path for data larger than memory) against the same step on batches already in
memory, and peak memory of training on datasets of growing size. The default in-memory path is
measured by the ``train`` suite.

Overhead: ``bench.loader_probe.measure_overhead`` — the same model, optimizer and batch size;
every step on a batch from a fresh loader epoch (reading the file) is followed by one on a batch
collected beforehand, so a burst of machine load hits both; the median of ``rounds`` rounds'
ratios counts. Memory: peak resident set of ``memory_steps`` training steps,
each dataset size in a fresh process, so one measurement cannot inherit another's pages.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from hybridmech.bench.common import dataset
from hybridmech.bench.result import Result
from hybridmech.bench.settings import LoaderSettings

TARGET = 1.1  # a step with the loader ≤ 1.1 × the step on in-memory tensors


def probe(data: Path, model: str, *args: str) -> dict:
    """``loader_probe`` in a fresh process (so its peak memory is its own): its JSON line."""
    proc = subprocess.run([sys.executable, "-m", "hybridmech.bench.loader_probe", str(data), "--model", model, *args], capture_output=True, text=True)
    if proc.returncode != 0:  # the probe's own last words, not only its exit status
        raise RuntimeError(f"loader_probe {model} {' '.join(args)} exited {proc.returncode}: {proc.stderr.strip()[-2000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def peak_memory(data: Path, model: str, steps: int) -> dict:
    """Peak RSS of ``steps`` training steps on the lazy path (memory bounded by the shuffle buffer)."""
    return probe(data, model, "--steps", str(steps), "--rounds", "1", "--in-memory", "never", "--threads", "1", "--min-round-s", "0")


def run(settings: LoaderSettings, *, out: Path, quick: bool) -> Result:
    import torch

    from hybridmech.bench.loader_probe import measure_overhead

    torch.set_num_threads(settings.threads)  # the loader's cost is relative: one thread keeps the step steady
    base = settings.episodes
    paths = {times: dataset(f"loader-{times}x", episodes=base * times, duration_s=settings.duration_s, seed=0) for times in settings.sizes}
    smallest = paths[min(paths)]
    overhead = {m: measure_overhead(str(smallest), m, steps=settings.steps, rounds=settings.rounds, in_memory="never", min_round_s=settings.min_round_s) for m in settings.models}
    memory = {times: peak_memory(path, settings.memory_model, settings.memory_steps) for times, path in paths.items()}
    overhead_rows = [
        {
            "model": m,
            "batch": r["batch_size"],
            "step with loader [ms]": f"{r['step_s_loader'] * 1e3:.1f}",
            "step on in-memory batches [ms]": f"{r['step_s_in_memory'] * 1e3:.1f}",
            "ratio": f"{r['ratio']:.3f}",
            "target": f"≤ {TARGET}",
        }
        for m, r in overhead.items()
    ]
    memory_rows = [
        {
            "dataset": f"{times}× default ({base * times} episodes × {settings.duration_s:g} s)",
            "file [MB]": f"{paths[times].stat().st_size / 1e6:.0f}",
            "training windows": f"{m['train_windows']:,}",
            f"peak RSS, {m['steps']} steps of {m['model']} [MB]": f"{m['peak_rss_mb']:.0f}",
        }
        for times, m in memory.items()
    ]
    met = [m for m, r in overhead.items() if r["ratio"] <= TARGET]
    missed = [f"{m} (its in-memory step takes {r['step_s_in_memory'] * 1e3:.1f} ms)" for m, r in overhead.items() if r["ratio"] > TARGET]
    verdict = f"met by {', '.join(met) or 'none'}" + (f"; not by {', '.join(missed)}" if missed else "")
    sizes = sorted(memory)
    growth = memory[sizes[-1]]["peak_rss_mb"] / memory[sizes[0]]["peak_rss_mb"]
    ratios = ", ".join(f"{m} {r['ratio']:.3f}×" for m, r in overhead.items())
    summary = (
        f"Training step with the loader vs on in-memory batches: {ratios} "
        f"(target ≤ {TARGET}×: {verdict}). Peak memory on a dataset {sizes[-1] // sizes[0]}× larger: "
        f"{growth:.2f}× ({memory[sizes[0]]['peak_rss_mb']:.0f} → {memory[sizes[-1]]['peak_rss_mb']:.0f} MB)."
    )
    return Result(
        "loader",
        summary,
        {
            "training step: lazy loader vs in-memory batches (same process, steps alternating, median round)": overhead_rows,
            "peak memory of training vs dataset size (fresh process each)": memory_rows,
        },
        {"overhead": overhead, "memory": {str(k): v for k, v in memory.items()}},
    )
