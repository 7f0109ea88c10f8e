"""``FieldbusEnv`` runs gen's own cycle: the scenario's controller stepped through it, with gen's
seed, gives gen's arrays bit for bit (every channel of whole episodes of real ``generate`` runs);
it is a gymnasium environment (registered, ``check_env``, 1000 random steps); bad input is one line."""

import dataclasses
import json
import re
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import hybridmech
from hybridmech.core.errors import UserError
from hybridmech.data import open_dataset
from hybridmech.gen import generate
from hybridmech.gen.env import ENV_ID, FieldbusEnv
from hybridmech.gen.plan import configurations
from hybridmech.sim.chunk import simulate_chunk
from hybridmech.sim.episodes import tasks_for
from tests.helpers.cli import ROOT
from tests.helpers.gen import small


def rollout(env: FieldbusEnv, cycles: int, *, via_info: bool, **reset):
    """The scenario's own controller through ``env`` for ``cycles`` steps (its commands from
    ``info["scenario_action"]`` or ``scenario_action()``): the frames of ``info["frame"]``
    stacked per channel, and the observations before and after each step."""
    obs, info = env.reset(**reset)
    frames, before, after = [], [obs], []
    for _ in range(cycles):
        action = info["scenario_action"] if via_info else env.scenario_action()
        obs, reward, terminated, truncated, info = env.step(action)
        assert not terminated and np.isfinite(reward)
        frames.append(info["frame"])
        after.append(obs)
        before.append(obs)
    assert truncated and "scenario_action" not in info  # gen's episode ends where the env's does
    stack = {name: np.stack([f[name] for f in frames]) for name in frames[0]}
    return stack, before[:-1], after


def assert_bits(name, ours, gens):
    assert ours.dtype == gens.dtype and ours.shape == gens.shape, name
    assert ours.tobytes() == np.ascontiguousarray(gens).tobytes(), (
        f"{name}: first difference at frame {np.flatnonzero((ours != gens).reshape(len(ours), -1).any(1))[:1]}"
    )


def assert_reproduces(path, env: FieldbusEnv, rows, *, via_info=False, **reset):
    with open_dataset(path) as ds:
        for row in rows:
            ep = ds.episode(row)
            K = len(ep["time"])
            frames, before, after = rollout(env, K, via_info=via_info, options={"episode": int(ds.episodes.index[row])}, **reset)
            assert set(frames) == set(ep)
            for name, gens in ep.items():  # every channel, measured and exact
                assert_bits(f"row {row} {name}", frames[name], gens)
            # what the policy saw: the sample's readings before each step, the cycle's torque and drop after it
            for key, channel in (("q", "q"), ("qd", "qd"), ("q_ref", "q_ref"), ("qd_ref", "qd_ref"), ("qdd_ref", "qdd_ref")):
                assert_bits(f"row {row} obs {key}", np.stack([o[key] for o in before]), ep[channel])
            assert_bits(f"row {row} obs time", np.stack([o["time"][0] for o in before]), ep["time"])
            assert_bits(f"row {row} obs tau", np.stack([o["tau"] for o in after]), ep["tau"])
            assert np.array_equal(np.stack([o["dropped"][0] for o in after]), ep["dropped"])


def test_the_scenarios_controller_reproduces_gens_arrays_bit_for_bit(dof6):
    with open_dataset(dof6) as ds:
        scenario = json.loads(ds.attrs["scenario"])
        configs = ds.episodes.config.tolist()
        families = list(ds.episodes.family)
    rows = [0, 3, 5]  # the nominal configuration, a perturbed one, the second motion family
    assert configs[3] != 0 and families[5] != families[0]
    assert_reproduces(dof6, FieldbusEnv(dof=6, scenario=scenario), rows)


def test_bit_for_bit_under_a_harsher_bus_and_a_nominal_model_controller(tmp_path):
    # two cycles of latency, frequent drops, two substeps, feed-forward every 7 cycles on the nominal model, another seed
    sc = small(episodes=3, seed=11)
    sc = sc.replace(
        fieldbus=dataclasses.replace(sc.fieldbus, latency_cycles=2, drop_probability=0.05, substeps=2),
        controller=dataclasses.replace(sc.controller, model="nominal", feedforward_period_cycles=7),
        structure=dataclasses.replace(sc.structure, configurations=3),
    )
    out = tmp_path / "harsh.h5"
    generate(dof=7, model=None, scenario=sc, out=out, workers=1)
    env = FieldbusEnv(dof=7, scenario=sc.replace(seed=0))
    with open_dataset(out) as ds:
        assert ds.episodes.valid.all() and ds.read("dropped", 0).any()
    assert_reproduces(out, env, [0, 2], via_info=True, seed=11)  # reset(seed=) is the scenario's seed


def test_registered_and_checked_by_gymnasium():
    env = gym.make(ENV_ID)
    assert isinstance(env.unwrapped, FieldbusEnv) and env.spec.entry_point == "hybridmech.gen.env:FieldbusEnv"
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*(infinity|symmetric and normalized)")  # measured signals are unbounded
        check_env(env.unwrapped, skip_render_check=True)
    assert hybridmech.FieldbusEnv is FieldbusEnv


def test_a_thousand_random_steps_stay_in_the_spaces():
    env = gym.make(ENV_ID, reward="tracking")
    env.action_space.seed(0)
    obs, info = env.reset(seed=0)
    assert info.pop("scenario_action").shape == (4,) and info == {"episode": 0, "config": 0, "family": "smooth", "seed": 0}
    for _ in range(1000):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert not (terminated or truncated)
        assert env.observation_space.contains(obs) and reward <= 0
    assert info["cycle"] == 999 and obs["time"][0] == pytest.approx(1.0, abs=1e-3)
    # the next reset runs the next episode: gen's episode 1, on configuration 1
    _, info = env.reset()
    assert (info["episode"], info["config"]) == (1, 1)


def test_options_pick_the_episode_and_configuration():
    env = FieldbusEnv(dof=6, scenario=small(), reward=None)
    _, info = env.reset(seed=4, options={"episode": 7, "config": 2})
    assert {k: v for k, v in info.items() if k != "scenario_action"} == {
        "episode": 7,
        "config": 2,
        "family": "point_to_point",
        "seed": 4,
    }  # gen's family of episode 7
    a = [env.step(env.scenario_action())[0]["q"] for _ in range(50)]
    env.reset(seed=4, options={"episode": 7, "config": 2})
    b = [env.step(env.scenario_action())[0]["q"] for _ in range(50)]
    assert np.array_equal(a, b)
    assert env.step(env.scenario_action())[1] == 0.0  # reward=None


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda env: env.reset(options={"config": 5}), "configuration 5 is unknown; the scenario has 5"),
        (lambda env: env.reset(options={"split": "train"}), "option 'split' is unknown"),
        (lambda env: env.reset(options={"episode": -1}), "episode must be an integer ≥ 0"),
        (lambda env: env.step(np.zeros(4)), "call reset()"),
        (lambda env: (env.reset(), env.step(np.zeros(3))), "the action has shape (3,)"),
        (lambda env: (env.reset(), env.step([0.0, np.nan, 0.0, 0.0])), "non-finite"),
        (lambda env: (env.reset(), env.step("push")), "must be 4 numbers"),
    ],
)
def test_bad_input_is_one_line(call, message):
    env = FieldbusEnv(dof=6, scenario=small())
    with pytest.raises(UserError) as err:
        call(env)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_bad_construction_is_one_line():
    for kwargs, message in (
        ({"reward": "speed"}, "reward 'speed' is unknown"),
        ({"config": 9}, "configuration 9 is unknown"),
        ({"scenario": 3}, "scenario must be"),
    ):
        with pytest.raises(UserError, match=message):
            FieldbusEnv(**kwargs)


def test_import_hybridmech_loads_no_gymnasium():
    probe = "import sys, hybridmech; assert 'gymnasium' not in sys.modules; env = hybridmech.FieldbusEnv; print(env.__module__, 'hybridmech/Fieldbus-v0' in sys.modules['gymnasium'].registry)"
    done = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert done.stdout.split() == ["hybridmech.gen.env", "True"]


def test_the_worked_examples_in_the_docs_run(dof6, capsys):
    text = (ROOT / "docs" / "env.md").read_text()
    code = re.search(r"<!-- example: FieldbusEnv -->\n```python\n(.*?)```", text, re.S)[1]
    exec(compile(code.replace('"data/dof6.h5"', repr(str(dof6))), "env.md", "exec"), {})
    assert capsys.readouterr().out.strip() == "23 of 23 channels bit for bit over 2000 cycles; truncated: True"
    registry = re.search(r"registers the id\):\n\n```python\n(.*?)```", text, re.S)[1]
    exec(compile(registry, "env.md", "exec"), {})
    readme = re.search(r"## A gymnasium environment with the fieldbus.*?```python\n(.*?)```", (ROOT / "README.md").read_text(), re.S)[1]
    exec(compile(readme, "README.md", "exec"), {})


def test_environments_side_by_side_keep_their_own_memory():
    # gen's chunks share scratch memory per process; two environments stepped in turn must not
    env_a, env_b, alone = (FieldbusEnv(dof=6, scenario=small()) for _ in range(3))
    env_a.reset(options={"episode": 0})
    env_b.reset(options={"episode": 4})
    alone.reset(options={"episode": 0})
    for _ in range(300):
        a = env_a.step(env_a.scenario_action())[4]["frame"]
        env_b.step(env_b.scenario_action())
        b = alone.step(alone.scenario_action())[4]["frame"]
        assert all(np.array_equal(a[name], b[name]) for name in a)


def test_it_ends_the_episodes_gen_drops():
    # stiff undamped gains behind two cycles of latency: some episodes go unstable (tests/sim/test_fieldbus.py)
    sc = small(episodes=4)
    sc = sc.replace(
        fieldbus=dataclasses.replace(sc.fieldbus, latency_cycles=2),
        controller=dataclasses.replace(sc.controller, bandwidth_hz=30.0, damping_ratio=0.0),
    )
    gens = [r["status"] == "diverged" for r in simulate_chunk(configurations(6, None, sc), tasks_for(sc), sc)]
    assert 0 < sum(gens) < len(gens)
    env, ended = FieldbusEnv(dof=6, scenario=sc), []
    for episode in range(sc.episodes):
        env.reset(options={"episode": episode})
        terminated = truncated = False
        while not (terminated or truncated):
            _, reward, terminated, truncated, info = env.step(env.scenario_action())
        ended.append(terminated)
        if terminated:
            assert info["reason"].startswith("state diverged at t=") and "\n" not in info["reason"]
            with pytest.raises(UserError, match="the episode has ended"):
                env.step(np.zeros(4))
    assert ended == gens
