"""Latency and complexity (the paper's §V.B and §V.E, Figs. 7 and 10; target: ``full`` at batch 1 under the paper's 18.7 ms).

Every registry model is built at the ``cpu-small`` and the ``paper`` recipe's sizes for input
lengths T_in = 10..100 frames (the weights are untrained: latency does not depend on their
values) and fed one real window (batch 1) of a small nominal dataset. Timing: ``warmup`` forward
passes, then ``runs`` timed ones under ``torch.no_grad`` with a fixed torch thread count; median
and 95th percentile, in ms (CUDA too when a GPU is present, synchronized around each pass).
Parameters: trainable parameters. MACs: ``torch.utils.flop_counter.FlopCounterMode`` FLOPs / 2 of
one forward pass (it counts matrix products, convolutions and attention; elementwise operations,
normalizations and the Mamba scan's elementwise recurrence are not counted).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from hybridmech.bench.common import PAPER_FIG7_LATENCY_MS, PAPER_FIG10, dataset, pyplot
from hybridmech.bench.result import Result
from hybridmech.bench.settings import LatencySettings


def _setup(model_name: str, recipe: str, t_in: int, data: Path):
    import torch

    from hybridmech.learn.batches import Windows
    from hybridmech.learn.models import build_model, count_parameters
    from hybridmech.learn.train import load_recipe, model_config, override
    from hybridmech.learn.windows import open_files

    config = load_recipe(recipe, model_name)
    config = override(config, t_in=t_in)
    spec = config.spec
    files = _files(data, spec, open_files)
    torch.manual_seed(0)
    model = build_model(model_name, model_config(config, joints=files.joints, mjcf=[s.config_mjcf[0] for s in files.sources])).eval()
    batch = next(iter(Windows(files, spec, "train", batch_size=1, shuffle=False, storage="lazy")))
    return model, batch, count_parameters(model)


_FILES: dict = {}


def _files(data, spec, open_files):
    key = (str(data), spec.t_in, spec.horizon)
    if key not in _FILES:
        _FILES[key] = open_files([data], spec)
    return _FILES[key]


def time_forward(model, batch, runs: int, warmup: int, device: str = "cpu") -> dict:
    import torch

    model = model.to(device)
    batch = {k: v.to(device) for k, v in batch.items()}
    sync = torch.cuda.synchronize if device == "cuda" else (lambda: None)
    times = []
    from hybridmech.learn import inference

    with torch.no_grad(), inference.numpy_paths():  # as a Predictor runs it
        for _ in range(warmup):
            model(batch)
        sync()
        for _ in range(runs):
            t0 = time.perf_counter()
            model(batch)
            sync()
            times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)), "runs": runs}


def macs(model, batch) -> float:
    """Multiply-accumulates of one forward pass: FlopCounterMode FLOPs / 2, in training mode (the
    fused inference kernels of nn.MultiheadAttention / nn.TransformerEncoderLayer are invisible to
    the counter; dropout adds no products), plus nn.LSTM counted analytically (a fused op the
    counter has no formula for): 4·h·(in + h) per step, layer and sample."""
    import torch
    from torch import nn
    from torch.utils.flop_counter import FlopCounterMode

    was_training = model.training
    model.train()
    try:
        with torch.no_grad(), FlopCounterMode(display=False) as counter:
            model(batch)
    finally:
        model.train(was_training)
    total = counter.get_total_flops() / 2
    B, T = batch["x"].shape[:2]
    for module in model.modules():
        if isinstance(module, nn.LSTM):
            for layer in range(module.num_layers):
                width = module.input_size if layer == 0 else module.hidden_size
                total += B * T * 4 * module.hidden_size * (width + module.hidden_size)
    return total


def run(settings: LatencySettings, *, out: Path, quick: bool) -> Result:
    import torch

    data = dataset("latency", dof=settings.dof, episodes=4, duration_s=2.0, seed=31)
    lengths, runs, warmup = list(settings.lengths), settings.runs, settings.warmup
    threads_all = list(settings.threads)
    paper_threads = settings.paper_threads if settings.paper_threads is not None else threads_all[-1]
    paper_runs = settings.paper_runs if settings.paper_runs is not None else runs
    devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
    threads_before = torch.get_num_threads()
    curves, complexity = {}, []
    try:
        for threads in threads_all:
            torch.set_num_threads(threads)
            for m in settings.models:
                for device in devices:
                    for L in lengths:
                        model, batch, _ = _setup(m, "cpu-small", L, data)
                        curves.setdefault(f"{m}|cpu-small|{device}|{threads}", {})[L] = time_forward(model, batch, runs, warmup, device)
            for m in settings.paper_models if threads == paper_threads else ():
                for device in devices:
                    for L in settings.paper_lengths:
                        model, batch, _ = _setup(m, "paper", L, data)
                        curves.setdefault(f"{m}|paper|{device}|{threads}", {})[L] = time_forward(model, batch, paper_runs, warmup, device)
        torch.set_num_threads(threads_all[-1])
        for m in settings.models:
            row = {"model": m}
            for recipe in ("cpu-small", "paper"):
                for L in settings.complexity_lengths:
                    model, batch, params = _setup(m, recipe, L, data)
                    row[f"{recipe} params T={L}"] = f"{params:,}"  # time embeddings and heads grow with T_in
                    row[f"{recipe} MACs T={L}"] = f"{macs(model, batch) / 1e6:,.2f} M"
            paper = PAPER_FIG10.get(m)
            row["paper params / latency (Fig. 10)"] = f"{paper[0] / 1e6:.0f} M / {paper[1]} ms" if paper else "—"
            complexity.append(row)
    finally:
        torch.set_num_threads(threads_before)

    t_max = max(lengths)
    latency_rows = []
    for key, by_len in curves.items():
        m, recipe, device, threads = key.split("|")
        row = {"model": m, "size": recipe, "device": device, "threads": threads}
        for L in sorted(by_len):
            row[f"T={L} median / p95 [ms]"] = f"{by_len[L]['median_ms']:.2f} / {by_len[L]['p95_ms']:.2f}"
        latency_rows.append(row)
    small_rows = [r for r in latency_rows if r["size"] == "cpu-small"]
    paper_rows = [r for r in latency_rows if r["size"] == "paper"]
    caption_small = (
        f"Batch-1 latency (Fig. 7), cpu-small sizes: median / 95th percentile of {runs} timed forward passes after {warmup} warm-up passes, "
        "torch.no_grad, one real input window, the given torch thread count; input lengths in frames. "
        "Paper Fig. 7 at 100 frames: " + ", ".join(f"{k} {v} ms" for k, v in PAPER_FIG7_LATENCY_MS.items()) + " (their hardware)."
    )
    caption_paper = f"Batch-1 latency, paper sizes (≈20M parameters for full): median / p95 of {paper_runs} passes after {warmup} warm-up passes."
    caption_cx = (
        "Complexity (Fig. 10): trainable parameters and multiply-accumulates of one batch-1 forward pass at input lengths T (FlopCounterMode FLOPs / 2 in "
        "training mode, so fused attention kernels are counted: matrix products, convolutions and attention; nn.LSTM counted analytically; elementwise work "
        "and the Mamba scan's elementwise recurrence uncounted), at the cpu-small and paper recipes' sizes (the recipes train at T = 40)."
    )
    tables = {caption_small: small_rows}
    if paper_rows:
        tables[caption_paper] = paper_rows
    tables[caption_cx] = complexity
    plots = _plot(out, curves, lengths)
    target_key = f"full|cpu-small|cpu|{2 if 2 in threads_all else threads_all[-1]}"
    verdict = ""
    if target_key in curves and t_max in curves[target_key]:
        v = curves[target_key][t_max]["median_ms"]
        verdict = f" Target: full (cpu-small) at {t_max} input frames, batch 1, {target_key.split('|')[-1]} CPU threads: median {v:.2f} ms vs the paper's 18.7 ms — {'met' if v < 18.7 else 'NOT met'}."
    pk = f"full|paper|cpu|{paper_threads}"
    if pk in curves and t_max in curves[pk]:
        verdict += f" At the paper's size (≈20M parameters) the same measurement gives {curves[pk][t_max]['median_ms']:.1f} ms."
    summary = (
        f"Batch-1 latency over input lengths {min(lengths)}–{t_max} frames on {', '.join(devices)}, torch threads {threads_all}, and parameters/MACs at both sizes."
        + verdict
    )
    return Result(
        "latency",
        summary,
        tables,
        {"curves": curves, "complexity": complexity, "devices": devices, "paper_fig7_ms": PAPER_FIG7_LATENCY_MS, "paper_fig10": PAPER_FIG10},
        plots,
    )


def _plot(out: Path, curves: dict, lengths) -> list[str]:
    plt = pyplot()
    keys = [k for k in curves if k.split("|")[1] == "cpu-small" and k.split("|")[2] == "cpu"]
    threads = sorted({k.split("|")[3] for k in keys})
    fig, axes = plt.subplots(1, len(threads), figsize=(6 * len(threads), 4), squeeze=False)
    for ax, th in zip(axes[0], threads, strict=True):
        for k in keys:
            if k.split("|")[3] != th:
                continue
            by_len = curves[k]
            xs = sorted(by_len)
            ax.plot(xs, [by_len[x]["median_ms"] for x in xs], marker="o", ms=3, label=k.split("|")[0])
        for v in PAPER_FIG7_LATENCY_MS.values():
            ax.scatter([100], [v], marker="x", color="gray")
        ax.set_xlabel("input length [frames]")
        ax.set_ylabel("median batch-1 latency [ms]")
        ax.set_title(f"cpu-small sizes, {th} CPU thread(s) (x: paper Fig. 7 at 100)")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "latency_vs_length.png", dpi=80)
    plt.close(fig)
    return ["latency_vs_length.png"]
