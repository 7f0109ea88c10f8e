"""Training speed (target: the data path ≤ 1.1× the step on pre-gathered batches): windows per second of the real training step of every
registry model at the ``cpu-small`` sizes and of ``full`` at the paper's, on the default path
(the decimated splits held in memory, ``learn.cache``) and on the lazy path, each against the same
step on batches gathered beforehand, with the peak memory of the process.

Every row is one ``bench.loader_probe`` run in a fresh process: ``learn.train.setup`` builds the
run as ``hybridmech train`` does and ``learn.train.train_step`` is the step, so what is timed is
what trains. Steps on the data path's batches and on pre-gathered ones alternate one by one, so
a burst of machine load hits both; the median round's ratio counts.
"""

from __future__ import annotations

from pathlib import Path

from hybridmech.bench.common import dataset
from hybridmech.bench.loader import TARGET, probe
from hybridmech.bench.result import Result
from hybridmech.bench.settings import TrainSpeedSettings


def run(settings: TrainSpeedSettings, *, out: Path, quick: bool) -> Result:
    data = dataset("train-speed", episodes=settings.episodes, duration_s=settings.duration_s, seed=0)
    threads = ("--threads", str(settings.threads))
    rows, raw = [], {}
    cells = [(m, "cpu-small", settings.batch_size) for m in settings.models] + [
        (m, "paper", settings.paper_batch_size) for m in settings.paper_models
    ]
    for model, recipe, batch in cells:
        steps, rounds = (settings.steps, settings.rounds) if recipe == "cpu-small" else (settings.paper_steps, 1)
        args = ("--recipe", recipe, "--batch-size", str(batch), "--steps", str(steps), "--rounds", str(rounds), "--min-round-s", str(settings.min_round_s), *threads)
        memory = probe(data, model, *args, "--in-memory", "always")
        lazy = probe(data, model, *args, "--in-memory", "never") if recipe == "cpu-small" else None
        raw[f"{model}@{recipe}"] = {"in_memory": memory, "lazy": lazy}
        rows.append(
            {
                "model": model,
                "size": f"{recipe} ({memory['parameters']:,} parameters)",
                "batch": memory["batch_size"],
                "windows/s": f"{memory['windows_per_s']:,.0f}",
                "step [ms]": f"{memory['step_s_loader'] * 1e3:.1f}",
                "in-memory path / pre-gathered": f"{memory['ratio']:.3f}",
                "lazy path / pre-gathered": f"{lazy['ratio']:.3f}" if lazy else "—",
                "peak RSS [MB]": f"{memory['peak_rss_mb']:.0f}",
            }
        )
    small = {m: raw[f"{m}@cpu-small"]["in_memory"] for m in settings.models}
    over = [m for m, r in small.items() if r["ratio"] > TARGET]
    summary = (
        f"Training step, windows/s at cpu-small sizes on {settings.threads} thread(s): "
        + ", ".join(f"{m} {r['windows_per_s']:,.0f}" for m, r in small.items())
        + f". The in-memory data path costs ≤ {TARGET}× the step on pre-gathered batches for "
        + (f"every model but {', '.join(over)}" if over else "every model")
        + "."
    )
    if settings.paper_models:
        summary += (
            " Paper size: " + ", ".join(f"{m} {raw[f'{m}@paper']['in_memory']['windows_per_s']:,.1f} windows/s" for m in settings.paper_models) + "."
        )
    return Result("train", summary, {"training step: windows/s and data-path cost (fresh process per row, steps alternating, median round)": rows}, raw)
