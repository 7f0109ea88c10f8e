"""Typed settings of the benchmark suites: one frozen dataclass per suite, read strictly from the
``[quick]`` or ``[full]`` table of ``benchmarks/<suite>.toml`` by ``core.config.load_toml``, so a
misspelt key is refused in one line that names it and lists the valid ones.

A settings file holds ``name`` (the suite it sets; the file's stem where absent), an optional
``description`` and the two tables; a file of one's own (any path) runs as the suite it names.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

from hybridmech.bench.cells import Budget
from hybridmech.core.config import load_toml, read_toml
from hybridmech.core.errors import UserError
from hybridmech.core.resources import named_file


@dataclass(frozen=True)
class GenSettings:
    """``gen``: generator throughput against bare ``mj_step``."""

    dofs: tuple[int, ...]
    episodes: int  # per dof
    duration_s: float
    chunk_episodes: int
    repeats: int  # gen runs, each followed by five bare runs of each kind
    bare_s: float  # one bare run
    default_run: bool = False  # also time `hybridmech gen --dof 6` as it ships


@dataclass(frozen=True)
class LoaderSettings:
    """``loader``: the lazy loader's cost per training step, and memory vs dataset size."""

    episodes: int  # the base dataset
    duration_s: float
    sizes: tuple[int, ...]  # multiples of it
    models: tuple[str, ...]
    steps: int
    rounds: int
    memory_model: str
    memory_steps: int
    threads: int = 1
    min_round_s: float = 1.0  # a round of cheap steps is lengthened to this (``loader_probe.measure_overhead``)


@dataclass(frozen=True)
class TrainSpeedSettings:
    """``train``: windows/s of the training step per model, and what the data path costs."""

    episodes: int  # the dataset (the nominal structure)
    duration_s: float
    models: tuple[str, ...]  # at cpu-small sizes
    paper_models: tuple[str, ...]  # at the paper's sizes
    steps: int
    rounds: int
    batch_size: int = 256
    paper_batch_size: int = 128
    paper_steps: int = 3  # a paper-sized step takes seconds on a CPU
    threads: int = 2
    min_round_s: float = 1.0  # a round of cheap steps is lengthened to this (``loader_probe.measure_overhead``)


@dataclass(frozen=True)
class Data:
    """The nominal training dataset of the learning suites."""

    episodes: int
    duration_s: float
    seed: int
    dof: int = 6


@dataclass(frozen=True)
class TestFile:
    """The ablation's test file: longer episodes, scored after the reference's ramp from rest."""

    episodes: int
    duration_s: float
    seed: int
    skip_s: float = 1.0  # windows whose input starts before this are not scored


@dataclass(frozen=True)
class AblationSettings:
    """``ablation``: every model at several horizons under one training rule, several seeds,
    the commanded track, and a data-scarce study (``bench/ablation.py``)."""

    models: tuple[str, ...]
    horizons: tuple[int, ...]
    seeds_per_horizon: tuple[int, ...]  # seeds 0..n-1 at each horizon
    data: Data
    test: TestFile
    commanded_horizons: tuple[int, ...] = (50,)
    commanded_seeds: int = 3
    scarce_episodes: tuple[int, ...] = (5, 20, 80)  # training episodes (≥ the training split: all of it)
    scarce_horizon: int = 25
    scarce_seeds: int = 3
    scarce_models: tuple[str, ...] = ()  # default: every learned model
    budget: Budget = field(default_factory=Budget)
    workers: int = 2
    bootstrap: int = 2000  # resamples of the test episodes
    bootstrap_seed: int = 0

    def __post_init__(self):
        if len(self.horizons) != len(self.seeds_per_horizon):
            raise UserError(
                f"ablation settings: `seeds_per_horizon` needs one count per horizon ({len(self.horizons)}), not {len(self.seeds_per_horizon)}"
            )


@dataclass(frozen=True)
class DisturbanceTest:
    """The perturbed test file of the ``disturbance`` suite (and its nominal twin)."""

    episodes_per_config: int
    duration_s: float
    seed: int


@dataclass(frozen=True)
class DisturbanceSettings:
    """``disturbance``: nominal-trained models on unseen structures at graded severities.
    ``data`` and ``budget`` default to the ablation suite's, so its runs are reused."""

    models: tuple[str, ...]
    seeds: tuple[int, ...]
    test: DisturbanceTest
    link_pct: tuple[float, ...]  # ± each, of the loop link's length
    range_pct: tuple[float, ...]  # share of the nominal training frames the restricted range leaves out
    payload_pct: tuple[float, ...]  # of the moving mass
    damping_pct: tuple[float, ...]  # increase of every joint's nominal damping
    friction_pct: tuple[float, ...]  # dry friction of each actuated joint, of its nominal RMS drive torque
    workers: int = 2
    bootstrap: int = 2000
    bootstrap_seed: int = 0
    window_stride: int = 1  # every n-th test window (must divide the horizon)
    link: str = "auto"
    passive_joint: str = "auto"
    trajectory_model: str = "full"
    data: Data | None = None
    budget: Budget | None = None


@dataclass(frozen=True)
class PhysicsSettings:
    """``physics``: acceleration smoothness with and without the physics loss.
    ``data`` and ``budget`` default to the ablation suite's, so its runs are reused."""

    models: tuple[str, ...]
    seeds: tuple[int, ...]
    workers: int = 2
    cutoff_hz: float = 10.0
    bootstrap: int = 2000
    lambda_phy: tuple[float, ...] = ()  # λ2 of `full` swept on validation (seed 0, the budget's sweep horizon)
    data: Data | None = None
    budget: Budget | None = None


@dataclass(frozen=True)
class LatencySettings:
    """``latency``: batch-1 latency over input lengths, parameters and MACs."""

    models: tuple[str, ...]
    lengths: tuple[int, ...]
    threads: tuple[int, ...]
    runs: int
    warmup: int
    complexity_lengths: tuple[int, ...]
    dof: int = 6
    paper_models: tuple[str, ...] = ()
    paper_lengths: tuple[int, ...] = ()
    paper_runs: int | None = None  # default: runs
    paper_threads: int | None = None  # default: the last of threads


SETTINGS = {
    "gen": GenSettings,
    "loader": LoaderSettings,
    "train": TrainSpeedSettings,
    "ablation": AblationSettings,
    "disturbance": DisturbanceSettings,
    "physics": PhysicsSettings,
    "latency": LatencySettings,
}
_TOP = ("name", "description", "quick", "full")


def suite_file(suite: str) -> tuple[str, Path]:
    """The suite that ``suite`` (a shipped name or a settings file's path) names, and its file."""
    path = named_file("benchmarks", suite, ".toml")
    table = read_toml(path)
    unknown = sorted(set(table) - set(_TOP))
    if unknown:
        raise UserError(f"{path}: unknown key {unknown[0]!r}; known keys are {', '.join(_TOP)}")
    name = table.get("name", path.stem)
    if name not in SETTINGS:
        raise UserError(f"{path}: name {name!r} is no benchmark suite; choose one of: {', '.join(SETTINGS)}")
    return name, path


def load(suite: str, quick: bool):
    """The ``[quick]`` or ``[full]`` settings of ``suite`` (a name or a path), as its dataclass."""
    name, path = suite_file(suite)
    return load_toml(path, SETTINGS[name], section="quick" if quick else "full")


def with_ablation_data(settings, quick: bool):
    """``settings`` with the ablation suite's data and budget where it gives none of its own."""
    if settings.data is not None and settings.budget is not None:
        return settings
    ablation = load("ablation", quick)
    return dataclasses.replace(settings, data=settings.data or ablation.data, budget=settings.budget or ablation.budget)
