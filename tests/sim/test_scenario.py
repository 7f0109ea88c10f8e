"""Scenarios: the shipped default, strict loading (a wrong key or value is refused in one line
that names it), the JSON a dataset stores, and the chunk input derived from a scenario once."""

import dataclasses

import numpy as np
import pytest

from hybridmech.core.errors import UserError
from hybridmech.gen.plan import configurations
from hybridmech.sim import scenario
from hybridmech.sim.episodes import tasks_for
from hybridmech.sim.inputs import ChunkInput, Feedforward


def test_the_shipped_default_is_the_dataclass_default():
    """generators/default.toml spells out every default, so the file and the code cannot drift."""
    shipped = scenario.load()
    assert dataclasses.replace(shipped, description="") == scenario.Scenario()
    assert shipped.name == "default" and shipped.cycles == 8000


def test_stored_json_round_trips():
    sc = scenario.load().replace(
        episodes=3, seed=2**40, structure=scenario.Structure(configurations=3, variants=(("payload=0.5",), ("link:coupler=1.02",)))
    )
    assert scenario.from_json(sc.to_json()) == sc


@pytest.mark.parametrize(
    "text,words",
    [
        ("episode = 2\n", ["unknown key", "episode", "episodes"]),
        ("[fieldbus]\nlatency_cycle = 1\n", ["[fieldbus]", "latency_cycle", "latency_cycles"]),
        ("episodes = 'x'\n", ["episodes"]),
        ("episodes = 2.5\n", ["episodes"]),
        ("[fieldbus]\nsubsteps = true\n", ["substeps"]),
        ("fieldbus = 3\n", ["fieldbus", "table"]),
        ("[motion]\nfamilies = ['spiral']\n", ["motion.families", "spiral"]),
        ("duration_s = inf\n", ["duration_s", "finite"]),
        ("episodes = 0\n", ["episodes", "≥ 1"]),
        ("[fieldbus]\njitter_std_s = 0.001\n", ["jitter_std_s"]),
        ("episodes = [\n", ["not valid TOML"]),
        ("[fieldbus]\nsubsteps = 1000000\n", ["physics step", "below 1 µs"]),
        ("[fieldbus]\ncycle_s = 5.0\n", ["cycle_s", "≤ 1 s"]),
        ("[controller]\nmodel = 'oracle'\n", ["controller.model", "own, nominal"]),
    ],
)
def test_bad_files_are_refused_in_one_line_that_names_the_key(tmp_path, text, words):
    path = tmp_path / "s.toml"
    path.write_text(text)
    with pytest.raises(UserError) as err:
        scenario.load(path)
    message = str(err.value)
    assert "\n" not in message and str(path) in message
    for word in words:
        assert word in message, message


def test_an_unknown_name_is_refused():
    with pytest.raises(UserError):
        scenario.load("no-such-generator")


def test_replace_checks_like_a_file_and_none_keeps_a_field():
    sc = scenario.load()
    assert sc.replace(episodes=None, seed=None) == sc
    with pytest.raises(UserError, match="episodes"):
        sc.replace(episodes=0)
    with pytest.raises(UserError, match="ramp_s"):
        sc.replace(duration_s=0.5)  # the default ramp (1 s) no longer fits


def test_the_chunk_input_is_derived_once_from_the_scenario():
    sc = scenario.load().replace(episodes=3, duration_s=2.0, chunk_episodes=3, structure=scenario.Structure(configurations=2))
    tasks = tasks_for(sc)
    chunk = ChunkInput.build(configurations(6, None, sc), tasks, sc)
    fb = sc.fieldbus
    assert (chunk.n, chunk.cycles, chunk.window, chunk.latency) == (3, sc.cycles, fb.velocity_window_cycles, fb.latency_cycles)
    assert chunk.feedforward is Feedforward.of(sc.controller.feedforward) is Feedforward.INVERSE_DYNAMICS
    assert [Feedforward.of(name) for name in scenario.FEEDFORWARD] == [Feedforward.INVERSE_DYNAMICS, Feedforward.GRAVITY, Feedforward.NONE]
    assert chunk.kp.shape == chunk.kd.shape == chunk.limit.shape == (3, chunk.na)
    assert chunk.home.shape == (3, chunk.model.nq)
    assert [m.config_id for m in chunk.mechs] == [configurations(6, None, sc)[t.config].config_id for t in tasks]
    # the inverses are the ones the loops multiply by: 1 where a grid is 0 (exact readings)
    assert np.array_equal(chunk.inv_resolution, 1.0 / np.where(chunk.resolution > 0, chunk.resolution, 1.0))
    assert chunk.inv_torque_resolution == 1.0 / fb.torque_resolution
    exact = sc.replace(fieldbus=dataclasses.replace(fb, encoder_resolution_deg=0.0, torque_resolution=0.0))
    chunk = ChunkInput.build(configurations(6, None, exact), tasks_for(exact), exact)
    assert (chunk.resolution == 0).all() and (chunk.inv_resolution == 1).all() and chunk.inv_torque_resolution == 1.0
