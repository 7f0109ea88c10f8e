"""Tiny real datasets and an isolated work folder for the benchmark-suite tests."""

import pytest


@pytest.fixture(autouse=True)
def bench_work(tmp_path_factory, monkeypatch):
    """Every test caches datasets and runs in one session-wide temporary work folder."""
    work = tmp_path_factory.getbasetemp() / "bench-work"
    monkeypatch.setenv("HYBRIDMECH_BENCH_WORK", str(work))
    return work


TINY_DATA = {"episodes": 20, "duration_s": 1.5, "seed": 3}
TINY_BUDGET = {
    "recipe": "cpu-small",
    "max_epochs": 2,
    "patience": 1,
    "window_stride": 20,
    "batch_size": 32,
    "warmup_steps": 2,
    "threads": 1,
    "lrs": (1e-3,),
    "sweep_horizon": 10,
}
