"""``hybridmech export``: a 6-episode dof7 dataset as Minari (read back by ``minari.load_dataset``)
and as the LeRobot v3.0 layout (read back with pyarrow and ``datasets``; with ``LeRobotDataset``
and LeRobot's policy configurations in test_lerobot.py), whole or one split at a time."""

import json
import warnings

import numpy as np
import pytest

from hybridmech.data import open_dataset
from tests.helpers.cli import assert_one_line_error, run_cli

minari = pytest.importorskip("minari", reason="the export extra is not installed: pip install -c constraints.txt -e '.[export]'")
pq = pytest.importorskip("pyarrow.parquet")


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


def test_lerobot_layout_loads_with_datasets(lerobot_dir):
    datasets = pytest.importorskip("datasets")
    loaded = datasets.load_dataset("parquet", data_files=str(lerobot_dir / "data" / "*" / "*.parquet"), split="train")
    assert loaded.num_rows == 900 and len(loaded[0]["observation.state"]) == 21 and len(loaded[0]["action"]) == 5
    assert not [k for k in loaded.column_names if k.startswith("action") and k != "action"]  # the applied command is no second action
    assert len(loaded[0]["observation.environment_state"]) == 3 + 4 + 5 + 5  # ee_pos, ee_quat, q_ref, qd_ref


def test_fps_decimates_and_bad_requests_are_one_line(dof7, tmp_path):
    out = tmp_path / "at50"
    proc = run_cli("export", dof7, "--to", "lerobot", "--out", out, "--fps", "50")
    assert proc.returncode == 0, proc.stderr
    assert json.loads((out / "meta" / "info.json").read_text())["total_frames"] == 6 * 75
    assert_one_line_error(run_cli("export", dof7, "--to", "lerobot", "--out", out), "already exists")
    assert_one_line_error(run_cli("export", dof7, "--to", "lerobot", "--out", tmp_path / "x", "--fps", "300"), "divide")
    assert_one_line_error(run_cli("export", dof7, "--to", "minari", "--name", "no spaces allowed"), "minari dataset id")


def test_split_exports_only_its_episodes_with_config_and_split_per_step(dof7, tmp_path):
    with open_dataset(dof7) as ds:
        config = np.asarray(ds.episodes.config)
        train = [r for r in np.flatnonzero(ds.split("train")) if config[r] != 0]
        ood = list(np.flatnonzero(config == 0))
    proc = run_cli("export", dof7, "--to", "lerobot", "--split", "train", "--holdout-config", "0", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    folder = tmp_path / "dof7-train"  # the split named in the default folder: one export per split side by side
    episodes = pq.read_table(folder / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["source_row"] for e in episodes] == train and {e["split"] for e in episodes} == {"train"}
    info = json.loads((folder / "meta" / "info.json").read_text())
    assert info["splits"] == {"train": f"0:{len(train)}"} and info["total_episodes"] == len(train)
    frames = pq.read_table(folder / info["data_path"].format(chunk_index=0, file_index=0)).to_pydict()
    assert set(frames["split_index"]) == {0} and set(frames["config_index"]) == {int(config[r]) for r in train}
    proc = run_cli("export", dof7, "--to", "lerobot", "--split", "ood", "--holdout-config", "0", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    episodes = pq.read_table(tmp_path / "dof7-ood" / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()
    assert [e["source_row"] for e in episodes] == ood and {e["split"] for e in episodes} == {"ood"}
    assert_one_line_error(run_cli("export", dof7, "--to", "lerobot", "--split", "ood", cwd=tmp_path), "--holdout-config")
    assert_one_line_error(run_cli("export", dof7, "--to", "lerobot", "--split", "training", cwd=tmp_path), "unknown split", "train, val, test, ood")
    assert_one_line_error(run_cli("export", dof7, "--to", "minari", "--split", "all", "--holdout-config", "9", cwd=tmp_path), "out of range")
    assert_one_line_error(run_cli("export", dof7, "--to", "lerobot", "--license", "Apache 2", cwd=tmp_path), "--license")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dof7-ood", "dof7-train"]  # nothing written by the refused ones


def test_minari_split_export_warns_nothing_and_combines_with_config_per_step(dof7, tmp_path, monkeypatch):
    from hybridmech.export import export

    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # Minari's UserWarnings (code_permalink, author_email, …) fail the test
        for split in ("train", "val"):
            export(dof7, "minari", split=split, author_email="lab@example.org")
    train, val = minari.load_dataset("hybridmech/dof7-train-v0"), minari.load_dataset("hybridmech/dof7-val-v0")
    assert train.storage.metadata["author_email"] == {"lab@example.org"} and train.storage.metadata["code_permalink"].startswith("hybridmech==")
    with open_dataset(dof7) as ds:
        assert len(train) == int(ds.split("train").sum()) and len(val) == int(ds.split("val").sum())
        rows = [int(o["options"]["source_row"]) for o in train.storage.get_episode_metadata(range(len(train)))]
        assert all(ds.split("train")[r] for r in rows)
        combined = minari.combine_datasets([train, val], "hybridmech/dof7-trainval-v0")
        for episode in combined.iterate_episodes():
            n = len(episode.observations)
            assert episode.infos["config_index"].shape == (n,) and len(set(episode.infos["split_index"])) == 1
        configs = [int(e.infos["config_index"][0]) for e in combined.iterate_episodes()]
        assert sorted(configs) == sorted(int(ds.episodes.config[r]) for r in np.flatnonzero(ds.split("train") | ds.split("val")))
