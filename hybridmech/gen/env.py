"""``FieldbusEnv``: gen's own 1 kHz fieldbus cycle as a gymnasium environment, one cycle a step.

Step k runs what ``gen`` runs in cycle k of an episode, with the same code
(``sim.numpy_loop.NumpyCycles``): the drive's ``measure``ment at the cycle's sample, then the
action in place of the scenario controller's ``command``, then ``deliver`` (latency, dropped
frames, MuJoCo stepping the jittered cycle); the logged frame becomes gen's channels through
gen's own post-processing (``sim.post.BlockPost``). Episode ``episode`` of a scenario and seed
draws gen's inputs (timing, reference, drops, torque noise) from gen's stream for that episode,
so stepping the scenario's own controller (``scenario_action``) reproduces gen's arrays bit for
bit (``tests/gen/test_env.py``).

Registered with gymnasium as ``ENV_ID`` when this module is imported (``hybridmech.FieldbusEnv``
imports it); ``gym.make`` of a recorded ``EnvSpec`` (Minari's ``recover_environment``) loads it
from ``ENTRY_POINT``.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import numpy as np

from hybridmech.core.errors import UserError
from hybridmech.gen.plan import configurations
from hybridmech.sim.chunk import block_logs, loop_arrays
from hybridmech.sim.episodes import Draws, EpisodeTask, draw_inputs
from hybridmech.sim.inputs import ChunkInput, Feedforward
from hybridmech.sim.loop_kinematics import LoopKinematics
from hybridmech.sim.measure import LiveWindowVelocity, quantize
from hybridmech.sim.numpy_loop import NumpyCycles
from hybridmech.sim.post import BlockPost
from hybridmech.sim.scenario import Scenario, from_json
from hybridmech.sim.scenario import load as load_scenario

try:
    import gymnasium as gym
    from gymnasium import spaces
    from gymnasium.envs.registration import EnvSpec
except ImportError:  # an optional dependency: say which extra brings it, in one line
    raise UserError("hybridmech.FieldbusEnv needs gymnasium: pip install 'hybridmech[export]'") from None

ENV_ID = "hybridmech/Fieldbus-v0"
ENTRY_POINT = "hybridmech.gen.env:FieldbusEnv"
REWARDS = ("tracking", None)
RESET_OPTIONS = ("config", "episode")
ONE = np.array([0])  # the env's one episode, as BlockPost's rows


class FieldbusEnv(gym.Env):
    """A hybrid mechanism behind its simulated 1 kHz fieldbus (docs/env.md).

    The observation after step k is what the drive has at the sample of cycle k + 1 (a Dict):
    ``q``, ``qd`` (J) the measured angles (encoder grid) and window velocities, ``time`` the
    sample's timestamp, ``tau`` (J) the torque sensor's reading over cycle k (noise, then
    resolution) and ``dropped`` whether cycle k's command frame was lost, and the reference of
    cycle k + 1 (``q_ref``, ``qd_ref``, ``qdd_ref``, A). The action is the torque command of each
    actuator (gen's ``ctrl_cmd``), clipped to the motors' limits; it reaches the drive
    ``latency_cycles`` later unless its frame drops. The reward (``reward="tracking"``) is
    −‖θ_exact − θ_ref‖₂ (rad) of the actuated joints at cycle k's sample; ``None`` gives 0.
    ``info["frame"]`` holds every channel gen logs for cycle k (``docs/format.md``), and
    ``info["scenario_action"]`` the command the scenario's controller sends next (``scenario_action``).

    ``scenario`` (a name, a path, a ``Scenario``, or its stored JSON, text or table), ``dof`` / ``model``
    pick what gen would run; ``seed`` (default the scenario's), ``episode`` (its index in gen's
    run) and ``config`` (default gen's: episode mod configurations) pick the episode, and are
    also ``reset(seed=..., options={"episode": e, "config": c})``. A reset without a seed runs
    the next episode.
    """

    metadata = {"render_modes": []}

    def __init__(
        self,
        *,
        dof: int | None = 6,
        model: str | None = None,
        scenario: str | Path | Scenario | dict = "default",
        config: int | None = None,
        episode: int = 0,
        seed: int | None = None,
        reward: str | None = "tracking",
        render_mode: str | None = None,
    ):
        if reward not in REWARDS:
            raise UserError(f"FieldbusEnv: reward {reward!r} is unknown; choose 'tracking' or None")
        if render_mode is not None:
            raise UserError(
                f"FieldbusEnv: render_mode {render_mode!r} is not offered; render gen's data with `hybridmech render DATA --episode K` instead"
            )
        self.scenario = _scenario(scenario)
        self.configs = configurations(dof if model is None else None, model, self.scenario)
        lead = self.configs[0]
        J, A = lead.model.njnt, len(lead.actuated_dofs)
        self.act = lead.actuated_dofs
        self._config, self._episode = _config(config, len(self.configs)), _index(episode, "episode")
        self._seed = None if seed is None else _index(seed, "seed")
        self._reward = reward
        self._next: int | None = None  # the episode index a reset without one runs; None before the first
        self._k: int | None = None  # the cycle the next step runs; None: reset() first
        low, high = _bounds(lead.torque_limit, 1.0 / lead.gear)
        self.action_space = spaces.Box(low, high, (A,), np.float64)
        real = {"time": 1, "q": J, "qd": J, "tau": J, "q_ref": A, "qd_ref": A, "qdd_ref": A}
        self.observation_space = spaces.Dict(
            {**{name: spaces.Box(-np.inf, np.inf, (size,), np.float64) for name, size in real.items()}, "dropped": spaces.MultiBinary(1)}
        )

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise UserError(f"FieldbusEnv.reset: option {unknown[0]!r} is unknown; choose from {', '.join(RESET_OPTIONS)}")
        if seed is not None:
            self._seed, self._next = _index(seed, "seed"), None
        scenario = self.scenario if self._seed is None else self.scenario.replace(seed=self._seed)
        index = _index(options["episode"], "episode") if "episode" in options else (self._episode if self._next is None else self._next)
        config = _config(options["config"], len(self.configs)) if "config" in options else self._config
        C, families = len(self.configs), scenario.motion.families
        task = EpisodeTask(index, index % C if config is None else config, families[(index // C) % len(families)])
        self._start(scenario, task)
        self._next = index + 1
        info = {"episode": index, "config": task.config, "family": task.family, "seed": scenario.seed}
        return self._observation(), info | {"scenario_action": self.scenario_action()}

    def _start(self, scenario: Scenario, task: EpisodeTask) -> None:
        """Episode ``task`` set up as gen's chunk of one, in memory of its own (gen's is shared scratch)."""
        inp = ChunkInput.build(self.configs, [task], scenario)
        drawn = draw_inputs(scenario, [task], list(inp.mechs))
        draws = Draws(*(np.array(getattr(drawn, name)) for name in Draws.__dataclass_fields__))
        kin = LoopKinematics(inp.mechs[0])
        arrays = {name: np.array(value) for name, value in loop_arrays(inp, kin, draws).items()}
        logs = {name: np.array(value) for name, value in block_logs(inp, frames=1).items()}
        self._inp, self._draws = inp, draws
        self._loop = NumpyCycles(inp, kin, arrays=arrays, logs=logs)
        self._post = BlockPost(inp, kin, draws, logs)
        self._velocity = LiveWindowVelocity(inp.window, (inp.model.nv,))
        self._low, self._high = _bounds(inp.limit[0], inp.inv_gear[0])
        self._tau, self._dropped = np.zeros(inp.model.nv), np.zeros(1, np.int8)  # before the first cycle: no reading yet
        self._k = 0
        self._sample()

    def _sample(self) -> None:
        """The start of cycle k: the feed-forward refreshed when due, the drive's reading."""
        k, loop = self._k, self._loop
        if loop.feedforward is not Feedforward.NONE and k % loop.period == 0:
            loop.refresh(k)
        self._meas = loop.measure(k, 0)

    def scenario_action(self) -> np.ndarray:
        """(A,) the command the scenario's own controller sends in this cycle (gen's ``ctrl_cmd``):
        its PD on the measured state plus the feed-forward from the exact sample."""
        if self._k is None or self._k >= self._inp.cycles:
            raise UserError("FieldbusEnv: no cycle to command; call reset() first")
        k, loop = self._k, self._loop
        return loop.command(k, loop.feedforward_span(k, k + 1)[0], *self._meas)[0].copy()

    def step(self, action):
        k = self._k
        if k is None or k >= self._inp.cycles:
            raise UserError("FieldbusEnv.step: the episode has ended (or not begun); call reset()")
        loop = self._loop
        cmd = self._action(action)
        with np.errstate(all="ignore"):  # a diverging episode ends with its reason, not with warnings
            errors = loop.deliver(k, 0, cmd[None], None)
            loop.remember_sample(0)
            channels = self._post.block(k, 1, ONE)
            reason = self._failure(errors, channels)
        frame = {name: np.array(value[0, 0]) for name, value in channels.items()}
        self._tau, self._dropped = frame["tau"], frame["dropped"].astype(np.int8).reshape(1)
        reward = 0.0 if self._reward is None else -float(np.sqrt(np.sum((frame["q_exact"][self.act] - frame["q_ref"]) ** 2)))
        self._k = k + 1
        info = {"cycle": k, "frame": frame}
        if reason:
            info["reason"], self._k = reason, self._inp.cycles  # gen drops such an episode: nothing to step on to
            return self._observation(), reward, True, False, info
        truncated = self._k == self._inp.cycles
        self._sample()
        if not truncated:  # the scripted policy through any wrapper: step(info["scenario_action"])
            info["scenario_action"] = self.scenario_action()
        return self._observation(), reward, False, truncated, info

    def _action(self, action) -> np.ndarray:
        """The action as the drive's command: (A,) finite, clipped to the motors' limits."""
        try:
            cmd = np.asarray(action, dtype=np.float64)
        except (TypeError, ValueError):
            raise UserError(f"FieldbusEnv.step: the action must be {self.action_space.shape[0]} numbers (torque commands), not {action!r}") from None
        if cmd.shape != self.action_space.shape:
            raise UserError(
                f"FieldbusEnv.step: the action has shape {cmd.shape}; give one torque command per actuator, shape {self.action_space.shape}"
            )
        if not np.isfinite(cmd).all():
            raise UserError(f"FieldbusEnv.step: the action holds non-finite commands {cmd.tolist()}; give finite torques")
        return np.minimum(np.maximum(cmd, self._low), self._high)  # a drive saturates; an in-range command passes bit for bit

    def _failure(self, errors: dict, channels: dict) -> str:
        """Why the episode cannot go on (gen would drop it), or '': called before ``_k`` advances."""
        t = float(channels["time"][0, 0])
        if errors:
            return f"MuJoCo error at t={t:.3f} s: {errors[0]}"
        qpos, qvel, limit = self._loop.qpos, self._loop.qvel, self._inp.max_speed
        checked = (self._k + 1) % self._inp.check_cycles == 0  # the speed where gen checks it: the episodes gen drops end here
        if not (np.isfinite(qpos).all() and np.isfinite(qvel).all()) or (checked and not np.abs(qvel).max() < limit):
            return f"state diverged at t={t:.3f} s (non-finite or faster than {limit:g})"
        return next(iter(self._post.rejections(channels).values()), "")

    def _observation(self) -> dict[str, np.ndarray]:
        k, draws, loop = self._k, self._draws, self._loop
        r = min(k, self._inp.cycles - 1)  # past the last cycle the reference holds its last value
        time = float(loop.time[0])
        q = quantize(loop.qpos[0], self._inp.resolution)
        return {
            "time": np.array([time]),
            "q": q,
            "qd": self._velocity(k, q, time),
            "tau": self._tau.copy(),
            "dropped": self._dropped.copy(),
            "q_ref": draws.ref[0, r].copy(),
            "qd_ref": draws.dref[0, r].copy(),
            "qdd_ref": draws.ddref[0, r].copy(),
        }


def _scenario(value) -> Scenario:
    if isinstance(value, Scenario):
        return value
    if isinstance(value, dict):  # the stored form (EnvSpec kwargs must be JSON)
        return from_json(json.dumps(value))
    if isinstance(value, str) and value.lstrip().startswith("{"):  # a dataset's `scenario` attribute
        return from_json(value)
    if isinstance(value, str | Path):
        return load_scenario(value)
    raise UserError(f"FieldbusEnv: scenario must be a name, a path, a Scenario or its JSON table, not {type(value).__name__}")


def _index(value, what: str) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
        raise UserError(f"FieldbusEnv: {what} must be an integer ≥ 0, not {value!r}")
    return int(value)


def _config(value, count: int) -> int | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not 0 <= value < count:
        raise UserError(f"FieldbusEnv: configuration {value!r} is unknown; the scenario has {count} (0…{count - 1})")
    return int(value)


def _bounds(limit: np.ndarray, inv_gear: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The command range of each actuator: its torque limit over its gear (a negative gear flips it)."""
    a, b = -limit * inv_gear, limit * inv_gear
    return np.minimum(a, b), np.maximum(a, b)


def spec_for(*, mechanism: str, scenario: str) -> EnvSpec | None:
    """The spec of the FieldbusEnv that reruns gen's episodes of ``mechanism`` (a dataset's
    ``mechanism`` attribute: "dofN" or an MJCF path) under ``scenario`` (its stored JSON), as a
    Minari export records it; None where no such environment builds (the MJCF has moved)."""
    builtin = re.fullmatch(r"dof(\d+)", mechanism)
    where = {"dof": int(builtin[1]), "model": None} if builtin else {"dof": None, "model": str(Path(mechanism).resolve())}
    spec = dataclasses.replace(gym.spec(ENV_ID), kwargs={**where, "scenario": json.loads(scenario)})
    try:
        spec.make()
    except UserError:
        return None
    return spec


if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point=ENTRY_POINT)
