"""The mechanism family as dm_control environments (dm_env API).

``load(dof=6)`` returns a ``dm_control.rl.control.Environment`` whose task is reference
tracking: actions are motor torques (in each motor's ctrl range), observations are joint
angles, velocities and the reference, and the reward is a smooth tolerance on the tracking
error. The viewer and agents of dm_control work on it as on any suite task.
"""

from __future__ import annotations

import collections
import tempfile

import mujoco
import numpy as np
from dm_control import mujoco as dm_mujoco
from dm_control.rl import control
from dm_control.suite import base
from dm_control.utils import rewards

from hybridmech.sim.mechanism import Mechanism, build


class Tracking(base.Task):
    """Follow a slow sinusoidal reference of the actuated joints about the home pose."""

    def __init__(self, mech: Mechanism, *, amplitude: float = 0.3, frequency_hz: float = 0.3, random=None):
        super().__init__(random=random)
        self._mech = mech
        self._amplitude, self._omega = amplitude, 2 * np.pi * frequency_hz
        act = mech.actuated_dofs
        lo, hi = mech.model.jnt_range[act].T
        self._span = np.where(mech.model.jnt_limited[act].astype(bool), (hi - lo) / 2, 1.0)
        self._phase = np.zeros(len(act))

    def initialize_episode(self, physics):
        physics.data.qpos[:] = self._mech.home
        physics.data.qvel[:] = 0
        self._phase = self.random.uniform(0, 2 * np.pi, len(self._span))

    def reference(self, physics) -> np.ndarray:
        t = physics.data.time
        return self._mech.home[self._mech.actuated_dofs] + self._amplitude * self._span * np.sin(self._omega * t + self._phase)

    def get_observation(self, physics):
        obs = collections.OrderedDict()
        obs["qpos"] = physics.data.qpos.copy()
        obs["qvel"] = physics.data.qvel.copy()
        obs["reference"] = self.reference(physics)
        return obs

    def get_reward(self, physics):
        error = np.linalg.norm(physics.data.qpos[self._mech.actuated_dofs] - self.reference(physics))
        return float(rewards.tolerance(error, bounds=(0, 0.02), margin=0.5))


def _physics(mech: Mechanism) -> dm_mujoco.Physics:
    # Physics.from_model does not accept MuJoCo 4 models; a binary round trip keeps meshes.
    with tempfile.TemporaryDirectory() as tmp:
        path = f"{tmp}/model.mjb"
        mujoco.mj_saveModel(mech.model, path, None)
        return dm_mujoco.Physics.from_binary_path(path)


def load(
    dof: int | None = 6,
    *,
    model: str | None = None,
    perturb=(),
    time_limit: float = 10.0,
    seed: int | None = None,
    control_timestep: float | None = None,
) -> control.Environment:
    """A dm_env environment of the built-in ``dof`` mechanism (or the MJCF at ``model``)."""
    mech = build(dof=None if model else dof, path=model, perturbations=perturb)
    physics = _physics(mech)
    task = Tracking(mech, random=seed)
    return control.Environment(physics, task, time_limit=time_limit, control_timestep=control_timestep or mech.model.opt.timestep)
