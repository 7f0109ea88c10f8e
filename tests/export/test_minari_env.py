"""A Minari export records ``hybridmech/Fieldbus-v0`` as its environment: ``recover_environment()``
builds it, steps it, and the scenario's controller through it reproduces the exported episode's
observations bit for bit."""

import numpy as np
import pytest

from hybridmech.export import export
from hybridmech.gen.env import ENV_ID, FieldbusEnv, spec_for

minari = pytest.importorskip("minari", reason="the export extra is not installed: pip install -c constraints.txt -e '.[export]'")


def test_recover_environment_reruns_the_exported_episodes(dof6, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    export(dof6, "minari", name="hybridmech/env-v0", fps=100)
    data = minari.load_dataset("hybridmech/env-v0")
    assert data.spec.env_spec.id == ENV_ID
    env = data.recover_environment()
    assert isinstance(env.unwrapped, FieldbusEnv)
    episode = next(iter(data.iterate_episodes([0])))
    source, config = _source(data, 0)
    obs, info = env.reset(options={"episode": source, "config": config})
    assert (info["episode"], info["config"]) == (source, config)
    seen, logged = [], []
    for k in range(1000):
        before = obs
        obs, reward, terminated, truncated, info = env.step(info["scenario_action"])  # through gym.make's wrappers
        assert not (terminated or truncated) and np.isfinite(reward)
        if k % 10 == 0:  # the export's frames at 100 fps: every 10th cycle of the 1 kHz log
            seen.append(np.concatenate([before["q"], before["qd"], obs["tau"]]))  # the sample's readings, then the cycle's torque
            logged.append(np.concatenate([info["frame"][c] for c in ("q", "qd", "tau")]))
    assert np.array_equal(np.stack(seen), episode.observations[:100])
    assert np.array_equal(np.stack(logged), episode.observations[:100])


def _source(data, i: int) -> tuple[int, int]:
    """gen's episode index and configuration of exported episode ``i`` (its reset options)."""
    meta = data.storage.get_episode_metadata([i])
    options = next(iter(meta))["options"]
    return int(options["source_episode"]), int(options["config"])


def test_no_environment_where_the_users_mjcf_has_moved(tmp_path):
    assert spec_for(mechanism=str(tmp_path / "gone.xml"), scenario='{"episodes": 2}') is None
