"""One input contract for a chunk: ``ChunkInput``, derived once from the scenario and the chunk's
mechanisms, read by both loops (``numpy_loop``, ``native``) and both post-processors (``post``).

What all four need (encoder resolutions and their inverses, windows, gains, limits, the
feed-forward mode) is computed here, once, so the loops cannot disagree about it.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import mujoco
import numpy as np

from hybridmech.sim.control import pd_gains
from hybridmech.sim.episodes import EpisodeTask
from hybridmech.sim.measure import encoder_resolution
from hybridmech.sim.mechanism import EE_SITE, Mechanism
from hybridmech.sim.scenario import Scenario

CHECK_CYCLES = 50  # cycles between two checks of the state for divergence
# integrators whose mj_step leaves MuJoCo's derived fields (forces, qacc, kinematics) at the
# state it started from; after any other (RK4: its last stage) the loop runs mj_forward at the
# sample and logs that, for one forward more per cycle (docs/format.md)
SAMPLE_EXACT_INTEGRATORS = ("mjINT_EULER", "mjINT_IMPLICIT", "mjINT_IMPLICITFAST")


def forward_at_sample(model) -> bool:
    """Whether the loop must compute the sample's fields with mj_forward before each step."""
    return mujoco.mjtIntegrator(model.opt.integrator).name not in SAMPLE_EXACT_INTEGRATORS


class Feedforward(enum.IntEnum):
    """``controller.feedforward``, as fieldbus.c's ``feedforward`` field numbers it."""

    NONE = 0
    GRAVITY = 1  # Nᵀ(c − passive)
    INVERSE_DYNAMICS = 2  # … + Nᵀ M N θ̈_ref

    @classmethod
    def of(cls, name: str) -> Feedforward:
        return cls[name.upper()]


@dataclass(frozen=True, eq=False)
class ChunkInput:
    """A chunk of n episodes of one mechanism family (configurations differ in model fields
    only): the scenario's settings and every per-episode array the cycle reads."""

    mechs: tuple[Mechanism, ...]  # (n,) the configuration each episode runs
    cycles: int  # K, cycles per episode
    cycle_s: float
    substeps: int  # mj_step calls per cycle
    window: int  # W, cycles of the drive's velocity window
    latency: int  # L, cycles from command to drive
    feedforward: Feedforward
    period: int  # P, cycles between two refreshes of the feed-forward's model terms
    check_cycles: int
    forward_at_sample: bool  # mj_forward at each sample before stepping (forward_at_sample)
    max_speed: float  # |q̇| beyond which an episode has diverged
    max_loop_gap: float  # m
    torque_resolution: float
    inv_torque_resolution: float  # 1 / torque_resolution (1 where it is 0: no grid)
    act: np.ndarray  # (na,) actuated dofs
    actuator: np.ndarray  # (na,) the actuator of each
    ee: int  # end-effector site id
    resolution: np.ndarray  # (nv,) encoder grid of every joint (0: exact readings)
    inv_resolution: np.ndarray  # (nv,) 1 / resolution (1 where it is 0), as quantize() computes it
    kp: np.ndarray  # (n, na) PD gains of each episode's configuration
    kd: np.ndarray  # (n, na)
    limit: np.ndarray  # (n, na) torque limits
    inv_gear: np.ndarray  # (n, na) 1 / moment arm of each actuator on its dof (its gear for a joint motor)
    home: np.ndarray  # (n, nq) initial pose
    controller: Mechanism | None  # the model the feed-forward uses (the nominal one); None: each episode's own

    @classmethod
    def build(cls, configs: list[Mechanism], tasks: list[EpisodeTask], scenario: Scenario) -> ChunkInput:
        fb, ctl = scenario.fieldbus, scenario.controller
        mechs = tuple(configs[t.config] for t in tasks)
        lead = mechs[0]
        nominal = ctl.model == "nominal"
        gains = {c: pd_gains(configs[0] if nominal else configs[c], ctl) for c in sorted({t.config for t in tasks})}
        res = encoder_resolution(lead, scenario)
        tres = fb.torque_resolution
        return cls(
            mechs=mechs,
            cycles=scenario.cycles,
            cycle_s=fb.cycle_s,
            substeps=fb.substeps,
            window=fb.velocity_window_cycles,
            latency=fb.latency_cycles,
            feedforward=Feedforward.of(ctl.feedforward),
            period=ctl.feedforward_period_cycles,
            check_cycles=CHECK_CYCLES,
            forward_at_sample=forward_at_sample(lead.model),
            max_speed=scenario.checks.max_speed,
            max_loop_gap=scenario.checks.max_loop_gap,
            torque_resolution=tres,
            inv_torque_resolution=1.0 / tres if tres > 0 else 1.0,
            act=lead.actuated_dofs,
            actuator=lead.actuator_of_dof,
            ee=lead.model.site(EE_SITE).id,
            resolution=res,
            inv_resolution=1.0 / np.where(res > 0, res, 1.0),
            kp=np.array([gains[t.config][0] for t in tasks]),
            kd=np.array([gains[t.config][1] for t in tasks]),
            limit=np.array([m.torque_limit for m in mechs]),
            inv_gear=1.0 / np.array([m.gear for m in mechs]),
            home=np.array([m.home for m in mechs]),
            controller=configs[0] if nominal else None,
        )

    @property
    def n(self) -> int:
        return len(self.mechs)

    @property
    def na(self) -> int:
        return len(self.act)

    @property
    def model(self):
        """The lead configuration's model: the sizes every episode of the chunk shares."""
        return self.mechs[0].model
