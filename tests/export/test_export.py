"""``hybridmech export``: a 6-episode dof7 dataset as Minari (read back by ``minari.load_dataset``)
and as the LeRobot v3.0 layout (read back with pyarrow and ``datasets``)."""

import json

import numpy as np
import pytest

from hybridmech.data import open_dataset
from tests.helpers.cli import assert_one_line_error, run_cli

minari = pytest.importorskip("minari", reason="the export extra is not installed: pip install -c constraints.txt -e '.[export]'")
pq = pytest.importorskip("pyarrow.parquet")


@pytest.fixture(scope="module")
def dof7(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "dof7.h5"
    proc = run_cli("gen", "--dof", "7", "--episodes", "6", "--duration", "1.5", "--workers", "1", "--out", out)
    assert proc.returncode == 0, proc.stderr
    return out


@pytest.fixture(scope="module")
def lerobot_dir(dof7, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "dof7"
    proc = run_cli("export", dof7, "--to", "lerobot", "--out", out)
    assert proc.returncode == 0, proc.stderr
    return out


def test_minari_load_dataset_reads_every_episode(dof7, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari"))
    proc = run_cli("export", dof7, "--to", "minari", "--name", "hybridmech/dof7-v0")
    assert proc.returncode == 0, proc.stderr
    data = minari.load_dataset("hybridmech/dof7-v0")
    assert len(data) == 6
    with open_dataset(dof7) as ds:
        J, A = ds.joints, len(json.loads(ds.attrs["actuator_joints"]))
        meta = data.storage.metadata["hybridmech"]
        options = [m["options"] for m in data.storage.get_episode_metadata(range(6))]
        for i, episode in enumerate(data.iterate_episodes()):
            assert episode.observations.shape == (150, 3 * J) and episode.actions.shape == (149, A)
            row = int(options[i]["source_row"])
            assert options[i]["config"] == ds.episodes.config[row] and ds.split(options[i]["split"])[row]
            raw = ds.episode(row, ["q", "ctrl_cmd", "q_exact"])
            np.testing.assert_array_equal(episode.observations[:, :J], raw["q"][::10])
            np.testing.assert_allclose(episode.actions[3], raw["ctrl_cmd"][30:40].mean(0))
            np.testing.assert_array_equal(episode.infos["q_exact"], raw["q_exact"][::10])
        assert [c["mjcf"] for c in meta["configs"]] == [ds.config_mjcf(k) for k in range(ds.configs)]
    assert sorted(i for ids in meta["splits"].values() for i in ids) == list(range(6))
    again = run_cli("export", dof7, "--to", "minari", "--name", "hybridmech/dof7-v0")
    assert_one_line_error(again, "already exists")


def test_lerobot_v3_layout(dof7, lerobot_dir):
    info = json.loads((lerobot_dir / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 100 and info["total_episodes"] == 6
    assert {"observation.state", "action", "timestamp", "frame_index", "episode_index", "index", "task_index"} <= set(info["features"])
    data = pq.read_table(lerobot_dir / info["data_path"].format(chunk_index=0, file_index=0))
    assert data.num_rows == info["total_frames"] == 6 * 150
    assert data.schema.field("observation.state").type.list_size == info["features"]["observation.state"]["shape"][0]
    episodes = pq.read_table(lerobot_dir / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["episode_index"] for e in episodes] == list(range(6))
    assert [(e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == [(150 * i, 150 * (i + 1)) for i in range(6)]
    frames = data.to_pydict()
    with open_dataset(dof7) as ds:
        for e in episodes:
            row = e["source_row"]
            assert e["config_index"] == ds.episodes.config[row] and ds.split(e["split"])[row]
            start, stop = info["splits"][e["split"]].split(":")
            assert int(start) <= e["episode_index"] < int(stop)  # LeRobot's episode ranges keep the splits
            first = e["dataset_from_index"]
            assert frames["episode_index"][first] == e["episode_index"] and frames["config_index"][first] == e["config_index"]
            np.testing.assert_allclose(frames["observation.state"][first + 7][: ds.joints], ds.episode(row, ["q"])["q"][70], rtol=1e-6)
        hybrid = json.loads((lerobot_dir / "meta" / "hybridmech.json").read_text())
        assert [c["mjcf"] for c in hybrid["configs"]] == [ds.config_mjcf(k) for k in range(ds.configs)]
    stats = json.loads((lerobot_dir / "meta" / "stats.json").read_text())
    state = np.array(frames["observation.state"])
    np.testing.assert_allclose(stats["observation.state"]["mean"], state.mean(0), rtol=1e-5, atol=1e-7)
    assert stats["observation.state"]["count"] == [len(state)]
    tasks = pq.read_table(lerobot_dir / "meta" / "tasks.parquet").to_pandas()
    assert list(tasks["task_index"]) == [0] and tasks.index.name == "task"


def test_lerobot_layout_loads_with_datasets_and_lerobot(lerobot_dir):
    datasets = pytest.importorskip("datasets")
    loaded = datasets.load_dataset("parquet", data_files=str(lerobot_dir / "data" / "*" / "*.parquet"), split="train")
    assert loaded.num_rows == 900 and len(loaded[0]["observation.state"]) == 21 and len(loaded[0]["action"]) == 5
    try:
        from lerobot.datasets.lerobot_dataset import LeRobotDataset
    except ImportError:
        pytest.skip("lerobot is not importable here (it needs Python ≥ 3.12 or torch < 2.11)")
    frame = LeRobotDataset("hybridmech/dof7", root=lerobot_dir)[0]
    assert frame["observation.state"].shape == (21,)


def test_fps_decimates_and_bad_requests_are_one_line(dof7, tmp_path):
    out = tmp_path / "at50"
    proc = run_cli("export", dof7, "--to", "lerobot", "--out", out, "--fps", "50")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "meta" / "info.json").read_text())["total_frames"] == 6 * 75
    assert_one_line_error(run_cli("export", dof7, "--to", "lerobot", "--out", out), "already exists")
    assert_one_line_error(run_cli("export", dof7, "--to", "lerobot", "--out", tmp_path / "x", "--fps", "300"), "divide")
    assert_one_line_error(run_cli("export", dof7, "--to", "minari", "--name", "no spaces allowed"), "minari dataset id")
