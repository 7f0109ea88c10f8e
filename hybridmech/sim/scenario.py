"""Generation scenarios: small TOML files in ``generators/`` (or any path), read strictly.

A scenario names everything that shapes a dataset: episodes and durations, the structural
configurations, the reference-motion families, the controller and every fieldbus setting. It is
stored whole in the dataset, so a file says how it was made. Unknown keys are refused by name.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from hybridmech.core.config import from_table, load_toml
from hybridmech.core.errors import UserError
from hybridmech.core.resources import named_file

MOTION_FAMILIES = ("smooth", "point_to_point", "scan")
FEEDFORWARD = ("inverse_dynamics", "gravity", "none")
# whose model the controller's feed-forward and gains come from: each episode's own configuration
# (a drive that knows the drift exactly), or the nominal configuration 0, as a real drive's is
CONTROLLER_MODELS = ("own", "nominal")


@dataclass(frozen=True)
class Structure:
    configurations: int = 5
    variants: str | tuple[tuple[str, ...], ...] = "auto"


@dataclass(frozen=True)
class Motion:
    families: tuple[str, ...] = MOTION_FAMILIES
    range_fraction: float = 0.6
    max_velocity: float = 0.6
    max_acceleration: float = 2.0
    ramp_s: float = 1.0


@dataclass(frozen=True)
class Controller:
    bandwidth_hz: float = 5.0
    damping_ratio: float = 1.0
    feedforward: str = "inverse_dynamics"
    feedforward_period_cycles: int = 10
    model: str = "own"


@dataclass(frozen=True)
class Fieldbus:
    cycle_s: float = 0.001
    substeps: int = 1
    latency_cycles: int = 1
    jitter_std_s: float = 2e-5
    drop_probability: float = 0.001
    encoder_resolution_deg: float = 0.01
    velocity_window_cycles: int = 10
    torque_noise_std: float = 0.02
    torque_resolution: float = 0.05


@dataclass(frozen=True)
class Checks:
    max_loop_gap: float = 1e-4
    max_speed: float = 50.0


@dataclass(frozen=True)
class Scenario:
    name: str = "default"
    description: str = ""
    episodes: int = 64
    duration_s: float = 8.0
    seed: int = 0
    chunk_episodes: int = 32
    structure: Structure = field(default_factory=Structure)
    motion: Motion = field(default_factory=Motion)
    controller: Controller = field(default_factory=Controller)
    fieldbus: Fieldbus = field(default_factory=Fieldbus)
    checks: Checks = field(default_factory=Checks)

    @property
    def cycles(self) -> int:
        return int(round(self.duration_s / self.fieldbus.cycle_s))

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    def replace(self, **changes) -> Scenario:
        """A copy with ``changes`` (None leaves a field as it is), checked like a loaded file."""
        return validate(dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None}))


def validate(s: Scenario, where: str = "scenario") -> Scenario:
    def need(ok: bool, what: str):
        if not ok:
            raise UserError(f"{where}: {what}")

    for name, value in _numbers(s):  # inf and nan pass comparisons below, then break the run
        need(math.isfinite(value), f"{name} must be a finite number, not {value!r}")
    need(s.episodes >= 1, "episodes must be ≥ 1")
    need(s.seed >= 0, "seed must be ≥ 0")
    need(s.duration_s > 0, "duration_s must be > 0")
    need(s.chunk_episodes >= 1, "chunk_episodes must be ≥ 1")
    need(s.structure.configurations >= 1, "structure.configurations must be ≥ 1")
    variants = s.structure.variants
    need(variants == "auto" or isinstance(variants, tuple), 'structure.variants must be "auto" or a list of lists of perturbations')
    if isinstance(variants, tuple):
        need(all(isinstance(v, tuple) for v in variants), "structure.variants: each variant is a list of perturbations")
        need(
            len(variants) >= s.structure.configurations - 1,
            f"structure.variants lists {len(variants)} variants, fewer than configurations - 1 = {s.structure.configurations - 1}",
        )
        # a variant past configurations - 1 would never run: say so rather than drop it
        need(
            len(variants) <= s.structure.configurations - 1,
            f"structure.variants lists {len(variants)} variants, more than configurations - 1 = {s.structure.configurations - 1} "
            "(configuration 0 is the nominal one); raise structure.configurations or list fewer",
        )
        empty = [k + 1 for k, v in enumerate(variants) if not v]
        need(
            not empty,
            f"structure.variants: variant {(empty or [0])[0]} is empty (it would repeat the nominal configuration 0); give it a perturbation",
        )
        need(
            all(isinstance(p, str) and p.strip() for v in variants for p in v),
            'structure.variants: every perturbation is a non-empty string such as "payload=0.5"',
        )
    unknown = [f for f in s.motion.families if f not in MOTION_FAMILIES]
    need(s.motion.families and not unknown, f"motion.families: unknown family {unknown[:1]}; choose from {', '.join(MOTION_FAMILIES)}")
    need(0 < s.motion.range_fraction <= 1, "motion.range_fraction must be in (0, 1]")
    need(s.motion.max_velocity > 0 and s.motion.max_acceleration > 0, "motion.max_velocity and max_acceleration must be > 0")
    need(
        s.motion.ramp_s >= 0 and s.motion.ramp_s < s.duration_s,
        f"motion.ramp_s ({s.motion.ramp_s:g} s) must be ≥ 0 and shorter than duration_s ({s.duration_s:g} s); shorten the one or lengthen the other",
    )
    need(s.controller.feedforward in FEEDFORWARD, f"controller.feedforward must be one of {', '.join(FEEDFORWARD)}")
    need(s.controller.model in CONTROLLER_MODELS, f"controller.model must be one of {', '.join(CONTROLLER_MODELS)}")
    need(s.controller.bandwidth_hz > 0 and s.controller.damping_ratio >= 0, "controller.bandwidth_hz must be > 0 and damping_ratio ≥ 0")
    need(s.controller.feedforward_period_cycles >= 1, "controller.feedforward_period_cycles must be ≥ 1")
    fb = s.fieldbus
    need(fb.cycle_s > 0 and fb.substeps >= 1, "fieldbus.cycle_s must be > 0 and substeps ≥ 1")
    need(fb.cycle_s <= 1.0, f"fieldbus.cycle_s must be ≤ 1 s (a control cycle; 0.001 is 1 kHz), not {fb.cycle_s:g}")
    need(
        fb.cycle_s / fb.substeps >= 1e-6,
        f"fieldbus.cycle_s / substeps is a physics step of {fb.cycle_s / fb.substeps:.3g} s, below 1 µs; use fewer substeps",
    )
    need(fb.latency_cycles >= 0, "fieldbus.latency_cycles must be ≥ 0")
    need(0 <= fb.jitter_std_s < fb.cycle_s / 3, "fieldbus.jitter_std_s must be ≥ 0 and below cycle_s / 3")
    need(0 <= fb.drop_probability < 1, "fieldbus.drop_probability must be in [0, 1)")
    need(fb.encoder_resolution_deg >= 0 and fb.torque_resolution >= 0 and fb.torque_noise_std >= 0, "fieldbus resolutions and noise must be ≥ 0")
    need(fb.velocity_window_cycles >= 1, "fieldbus.velocity_window_cycles must be ≥ 1")
    need(s.cycles >= 2 * max(fb.velocity_window_cycles, fb.latency_cycles + 1), "duration_s is too short for the fieldbus windows")
    need(s.checks.max_loop_gap > 0 and s.checks.max_speed > 0, "checks must be > 0")
    return s


def _numbers(obj, prefix: str = ""):
    """(dotted name, value) of every float field of a scenario and its sections."""
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            yield from _numbers(value, f"{prefix}{f.name}.")
        elif isinstance(value, float):
            yield f"{prefix}{f.name}", value


def load(name_or_path: str | Path = "default") -> Scenario:
    """The scenario shipped under ``name`` in ``generators/``, or the TOML file at a path."""
    path = named_file("generators", str(name_or_path), ".toml")
    return validate(load_toml(path, Scenario), str(path))


def from_json(text: str) -> Scenario:
    return validate(from_table(Scenario, json.loads(text), "stored scenario"))
