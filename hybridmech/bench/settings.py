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
from hybridmech.sim.scenario import CONTROLLER_MODELS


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

    def __post_init__(self):
        check_numbers(self)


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

    def __post_init__(self):
        check_numbers(self)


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

    def __post_init__(self):
        check_numbers(self)


@dataclass(frozen=True)
class Data:
    """The nominal training dataset of the learning suites."""

    episodes: int
    duration_s: float
    seed: int
    dof: int = 6

    def __post_init__(self):
        check_numbers(self)


@dataclass(frozen=True)
class TestFile:
    """The ablation's test file: longer episodes, scored after the reference's ramp from rest."""

    episodes: int
    duration_s: float
    seed: int
    skip_s: float = 1.0  # windows whose input starts before this are not scored

    def __post_init__(self):
        check_numbers(self)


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
        check_numbers(self)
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
    controller: str = "nominal"  # controller.model of the test files: "nominal" (does not know the drift) | "own"

    def __post_init__(self):
        check_numbers(self)
        if self.controller not in CONTROLLER_MODELS:
            raise UserError(f"disturbance settings: test.controller must be one of {', '.join(CONTROLLER_MODELS)}, not {self.controller!r}")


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

    def __post_init__(self):
        check_numbers(self)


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

    def __post_init__(self):
        check_numbers(self)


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

    def __post_init__(self):
        check_numbers(self)


# The range of every number of a settings file, by field name (every suite's field of that name,
# and the [budget] table's): (lowest, highest). Integers outside (``None``: unbounded) and floats
# that are NaN, infinite or outside are refused in one line when the file is read, before any
# work starts, not after the suite has run. A tuple's bounds apply to each of its entries; a
# tuple must be non-empty unless it is in MAY_BE_EMPTY.
BIG = 10**9
RANGES: dict[str, tuple[float, float | None]] = {
    # counts of things to do: at least one
    "episodes": (1, BIG), "episodes_per_config": (1, BIG), "chunk_episodes": (1, BIG), "repeats": (1, BIG),
    "sizes": (1, 10_000), "steps": (1, BIG), "rounds": (1, BIG), "memory_steps": (1, BIG), "paper_steps": (1, BIG),
    "batch_size": (1, 1 << 20), "paper_batch_size": (1, 1 << 20), "runs": (1, BIG), "paper_runs": (1, BIG),
    "warmup": (0, BIG), "bootstrap": (1, 10**7), "seeds_per_horizon": (1, 1000), "commanded_seeds": (1, 1000),
    "scarce_episodes": (1, BIG), "scarce_seeds": (1, 1000), "window_stride": (1, 10_000), "patience": (1, BIG),
    "max_epochs": (1, BIG), "warmup_steps": (0, BIG), "physics_rows": (0, 1 << 20),
    # where it runs
    "threads": (1, 1024), "paper_threads": (1, 1024), "workers": (1, 256),
    # windows: WindowSpec's t_in ≥ 2 and horizon ≥ 3
    "lengths": (2, 100_000), "complexity_lengths": (2, 100_000), "paper_lengths": (2, 100_000),
    "horizons": (3, 100_000), "commanded_horizons": (3, 100_000), "scarce_horizon": (3, 100_000), "sweep_horizon": (3, 100_000),
    # seeds: any gen takes
    "seed": (0, None), "seeds": (0, None), "bootstrap_seed": (0, None),
    "dof": (6, 10), "dofs": (6, 10),
    # seconds, rates and weights
    "duration_s": (1e-3, 1e6), "bare_s": (1e-3, 1e6), "min_round_s": (0, 1e6), "skip_s": (0, 1e6),
    "max_minutes": (0, 1e6), "cutoff_hz": (1e-6, 1e6), "lrs": (1e-12, 10.0), "lambda_phy": (0, 1e6),
    # severities of the disturbance suite, in % (0 would be the nominal structure again)
    "link_pct": (1e-6, 99.0), "range_pct": (1e-6, 99.0), "payload_pct": (1e-6, 1e4), "damping_pct": (1e-6, 1e6), "friction_pct": (1e-6, 1e4),
}  # fmt: skip
MAY_BE_EMPTY = {
    "paper_models",
    "paper_lengths",
    "scarce_episodes",
    "scarce_models",
    "lambda_phy",
    "commanded_horizons",
    "link_pct",
    "range_pct",
    "payload_pct",
    "damping_pct",
    "friction_pct",
    "dofs",
}
MODEL_FIELDS = {"models", "paper_models", "scarce_models", "memory_model", "trajectory_model"}


def check_numbers(settings, where: str | None = None) -> None:
    """A one-line UserError for any number of ``settings`` (a suite's dataclass, or its
    ``budget``) outside ``RANGES``, an empty list that must not be, or a model name that is none."""
    if where is None:
        suite = next((k for k, cls in SETTINGS.items() if type(settings) is cls), None)
        tables = {"Data": "data", "TestFile": "test", "DisturbanceTest": "test"}
        where = f"{suite} settings" if suite else f"bench settings [{tables.get(type(settings).__name__, type(settings).__name__)}]"
    for f in dataclasses.fields(settings):
        name, value = f.name, getattr(settings, f.name)
        if dataclasses.is_dataclass(value):
            if type(value).__name__ == "Budget":  # bench.cells.Budget checks nothing itself
                check_numbers(value, f"{where} [{name}]")
            continue  # the other tables checked themselves
        if value is None or isinstance(value, str) and name not in MODEL_FIELDS:
            continue
        if name in MODEL_FIELDS:
            _check_models(where, name, value if isinstance(value, tuple) else (value,))
            continue
        if name not in RANGES:
            continue
        entries = value if isinstance(value, tuple) else (value,)
        if isinstance(value, tuple) and not value and name not in MAY_BE_EMPTY:
            raise UserError(f"{where}: {name} is empty; give at least one value")
        low, high = RANGES[name]
        for entry in entries:
            _check_number(where, name, entry, low, high, isinstance(value, tuple))
    if getattr(settings, "paper_models", None) and hasattr(settings, "paper_lengths") and not settings.paper_lengths:
        raise UserError(f"{where}: paper_lengths is empty while paper_models names models to time; give at least one length")


def _check_number(where: str, name: str, value, low, high, listed: bool) -> None:
    import math

    what = f"every entry of {name}" if listed else name  # settings-file keys, not flags: no backticks
    whole = isinstance(low, int) and (high is None or isinstance(high, int))
    span = f"from {low:g} to {high:g}" if high is not None else f"≥ {low:g}"
    if whole:
        span = f"from {low} to {high}" if high is not None else f"≥ {low}"
        if isinstance(value, bool) or not isinstance(value, int) or value < low or (high is not None and value > high):
            raise UserError(f"{where}: {what} must be an integer {span}, not {value!r}")
        return
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not math.isfinite(value)
        or value < low
        or (high is not None and value > high)
    ):
        raise UserError(f"{where}: {what} must be a finite number {span}, not {value!r}")


def _check_models(where: str, name: str, names: tuple) -> None:
    from hybridmech.learn.model_config import NAMES as MODELS  # the registry's names, torch-free

    if name == "models" and not names:
        raise UserError(f"{where}: models is empty; name at least one of: {', '.join(MODELS)}")
    for model in names:
        if model not in MODELS:
            raise UserError(f"{where}: {name} names no model {model!r}; choose among: {', '.join(MODELS)}")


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
