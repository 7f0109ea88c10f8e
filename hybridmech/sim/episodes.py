"""Episodes and their random streams: the reproducibility contract of a dataset.

Every episode draws from a stream of its own, ``SeedSequence([scenario.seed, index])``, so its
arrays depend only on the scenario, the seed and its index: never on chunking, workers or the
other episodes. Within the stream the draws come in one fixed order, ``DRAW_ORDER``; changing
it (or inserting a draw) changes every dataset, which is why ``draw_inputs`` is the one place
that draws.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from hybridmech.sim.motion import reference
from hybridmech.sim.scenario import Scenario
from hybridmech.sim.scratch import scratch

# the order of an episode's draws from its stream (``draw_inputs``): part of the data format
DRAW_ORDER = (
    "jitter",  # K normal draws: each cycle's duration, clipped at ±3σ (none where jitter_std_s = 0)
    "reference",  # the motion family's draws (motion.reference)
    "drops",  # K uniform draws: a frame is dropped below drop_probability
    "torque_noise",  # K × na normal draws: the torque sensor's noise (none where torque_noise_std = 0)
)
SPLIT_STREAM = 0x5EED  # the second word of the episode split's stream: SeedSequence([seed, SPLIT_STREAM])


@dataclass(frozen=True)
class EpisodeTask:
    index: int  # episode number within the scenario
    config: int  # configuration number
    family: str  # reference-motion family


def tasks_for(scenario: Scenario) -> list[EpisodeTask]:
    """Episode i runs configuration i mod C with the families in turn, every C episodes."""
    families, n_config = scenario.motion.families, scenario.structure.configurations
    return [EpisodeTask(i, i % n_config, families[(i // n_config) % len(families)]) for i in range(scenario.episodes)]


def seed_sequence(seed: int, index: int) -> np.random.SeedSequence:
    """Episode ``index``'s own stream (``index`` = SPLIT_STREAM: the splits' stream)."""
    return np.random.SeedSequence([seed, index])


def episode_rng(scenario: Scenario, index: int) -> np.random.Generator:
    return np.random.default_rng(seed_sequence(scenario.seed, index))


def stored_seed(seed: int, index: int) -> int:
    """The 64-bit word the episode table stores for an episode's stream (``episodes/seed``)."""
    return int(seed_sequence(seed, index).generate_state(1, np.uint64)[0])


@dataclass(frozen=True)
class Draws:
    """A chunk's random inputs, episode-major (n, K, ...): each episode's in one piece, as the C
    loop reads them. Scratch memory: valid until the next chunk of this process draws."""

    dt: np.ndarray  # (n, K) cycle durations, s
    ref: np.ndarray  # (n, K, na) reference positions of the actuated joints
    dref: np.ndarray  # (n, K, na) … velocities
    ddref: np.ndarray  # (n, K, na) … accelerations
    drop: np.ndarray  # (n, K) bool: the cycle's command frame is dropped
    noise: np.ndarray  # (n, K, na) torque sensor noise


def draw_inputs(scenario: Scenario, tasks: list[EpisodeTask], mechs: list) -> Draws:
    """Every random input of ``tasks`` (episode i runs ``mechs[i]``), drawn in ``DRAW_ORDER`` from
    each episode's own stream."""
    fb, K = scenario.fieldbus, scenario.cycles
    n, act = len(tasks), mechs[0].actuated_dofs
    na = len(act)
    dt = scratch("dt", (n, K))
    ref, dref, ddref = (scratch(name, (n, K, na)) for name in ("ref", "dref", "ddref"))
    drop = np.empty((n, K), bool)
    noise = scratch("noise", (n, K, na))
    sigma = fb.jitter_std_s
    for i, task in enumerate(tasks):
        rng = episode_rng(scenario, task.index)
        dt[i] = fb.cycle_s + np.clip(rng.normal(0.0, sigma, K), -3 * sigma, 3 * sigma) if sigma > 0 else fb.cycle_s
        t = np.concatenate([[0.0], np.cumsum(dt[i, :-1])])
        model = mechs[i].model
        lo, hi = model.jnt_range[act].T
        limited = model.jnt_limited[act].astype(bool)
        lo, hi = np.where(limited, lo, -np.inf), np.where(limited, hi, np.inf)
        ref[i], dref[i], ddref[i] = reference(task.family, t, mechs[i].home[act], lo, hi, scenario.motion, rng)
        drop[i] = rng.random(K) < fb.drop_probability
        noise[i] = rng.normal(0.0, fb.torque_noise_std, (K, na)) if fb.torque_noise_std > 0 else 0.0
    return Draws(dt, ref, dref, ddref, drop, noise)
