"""The measurements of the ``loader`` suite (SPEC §9): a training step fed by the lazy HDF5 loader
against the same step on batches already in memory, and peak memory on datasets of different sizes.

    python -m hybridmech.bench.loader_probe DATA.h5 [--model full] [--steps 30] [--workers 0]
    python -m hybridmech.bench.loader_probe DATA.h5 --memory        # peak RSS of a short training run

``measure_overhead`` returns both step times and their ratio, measured in the same process,
alternating, so machine load affects both alike. ``peak_memory_mb`` is meant for a fresh process
per dataset (``bench.loader`` runs this module for it), so one measurement cannot inherit
another's pages.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import torch

from hybridmech.learn import physics
from hybridmech.learn.models import build_model
from hybridmech.learn.train import load_recipe, masked_mse, model_arguments
from hybridmech.learn.windows import WindowStream, build_layout, loader


def _step(model, optimizer, batch, config):
    q_pred = batch["q_last"].unsqueeze(1) + model(batch)
    loss = masked_mse(q_pred, batch)
    if model.uses_physics_loss:
        loss = loss + config.lambda_phy * physics.physics_loss(q_pred, batch, config.spec.rate_hz)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()


def _setup(data: str, model_name: str, recipe: str):
    """The recipe's config, the data layout, a fresh model and its optimizer."""
    config = load_recipe(recipe, model_name)
    layout = build_layout([data], config.spec)
    model = build_model(model_name, **model_arguments(config, layout))
    return config, layout, model, torch.optim.AdamW(model.parameters(), lr=1e-4)


def _train_stream(layout, config, model, *, window_stride: int, epoch: int = 0) -> WindowStream:
    """The training windows as ``hybridmech train`` reads them, at ``epoch``."""
    s = WindowStream(
        layout,
        config.spec,
        "train",
        batch_size=config.batch_size,
        shuffle=True,
        seed=0,
        group_episodes=config.group_episodes,
        fields=("physics",) if model.uses_physics_loss else (),
        window_stride=window_stride,
    )
    s.epoch = epoch
    return s


def measure_overhead(data: str, model_name: str = "full", recipe: str = "cpu-small", steps: int = 30, workers: int = 0, rounds: int = 3) -> dict:
    """Seconds per training step with the loader vs with the same batches pre-loaded in memory."""
    config, layout, model, optimizer = _setup(data, model_name, recipe)

    def stream(epoch):
        return _train_stream(layout, config, model, window_stride=config.window_stride, epoch=epoch)

    memory = []
    for batch in loader(stream(0), 0):
        memory.append(batch)
        if len(memory) == steps:
            break
    for batch in memory[:3]:  # warm up allocator and kernels
        _step(model, optimizer, batch, config)
    with_loader, in_memory = [], []
    for r in range(rounds):  # alternate, so a change in machine load hits both
        t0 = time.perf_counter()
        for _, batch in zip(range(steps), loader(stream(r + 1), workers), strict=False):  # a fresh epoch: the loader reads from the file
            _step(model, optimizer, batch, config)
        with_loader.append((time.perf_counter() - t0) / steps)
        t0 = time.perf_counter()
        for batch in memory:
            _step(model, optimizer, batch, config)
        in_memory.append((time.perf_counter() - t0) / len(memory))
    loader_s, memory_s = min(with_loader), min(in_memory)
    return {
        "model": model_name,
        "batch_size": config.batch_size,
        "steps": steps,
        "workers": workers,
        "step_s_loader": loader_s,
        "step_s_in_memory": memory_s,
        "ratio": loader_s / memory_s,
    }


def peak_memory_mb(data: str, model_name: str = "lstm", recipe: str = "cpu-small", steps: int = 200) -> dict:
    """Peak resident memory of ``steps`` training steps (run it in a fresh process per dataset)."""
    config, layout, model, optimizer = _setup(data, model_name, recipe)
    s = _train_stream(layout, config, model, window_stride=1)
    done = 0
    while done < steps:  # as many epochs as it takes: every dataset size runs the same number of steps
        for batch in loader(s, 0):
            _step(model, optimizer, batch, config)
            done += 1
            if done == steps:
                break
        s.epoch += 1
    return {
        "data": data,
        "model": model_name,
        "steps": done,
        "train_windows": s.windows,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("data")
    parser.add_argument("--model", default=None)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--workers", type=int, default=0)
    parser.add_argument("--memory", action="store_true")
    a = parser.parse_args()
    if a.memory:
        print(json.dumps(peak_memory_mb(a.data, a.model or "lstm", steps=a.steps)))
    else:
        print(json.dumps(measure_overhead(a.data, a.model or "full", steps=a.steps, workers=a.workers)))
