"""A ``--split train`` LeRobot export in the real ``lerobot`` (0.4.4): ``LeRobotDataset`` reads
only training episodes, with the HDF5 source's values; LeRobot's own feature typing
(``dataset_to_policy_features``, as ``make_policy`` splits it into inputs and outputs) gives ACT
and Diffusion configurations that validate, and their delta timestamps load; the dataset card
parses with the Hub's own ``DatasetCard``. Runs in CI (tools/install-test-deps.sh installs lerobot)."""

import json

import numpy as np
import pytest

from hybridmech.data import open_dataset
from tests.helpers.cli import run_cli
from tests.helpers.lerobot import require_lerobot

require_lerobot()


@pytest.fixture(scope="module")
def train_dir(dof7, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot") / "dof7-train"
    proc = run_cli("export", dof7, "--to", "lerobot", "--split", "train", "--out", out, "--name", "hybridmech/dof7-train")
    assert proc.returncode == 0, proc.stderr
    return out


def test_lerobot_dataset_reads_only_training_episodes_with_the_source_values(dof7, train_dir):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    dataset = LeRobotDataset("hybridmech/dof7-train", root=train_dir)
    hybrid = json.loads((train_dir / "meta" / "hybridmech.json").read_text())
    with open_dataset(dof7) as ds:
        train = np.flatnonzero(ds.split("train") & ds.episodes.valid)
        assert dataset.num_episodes == len(train) and len(dataset) == 150 * len(train)
        assert {int(dataset[i]["split_index"]) for i in range(0, len(dataset), 50)} == {0}
        rows = [int(e["source_row"]) for e in dataset.meta.episodes]
        assert rows == list(train) and hybrid["split"] == "train"
        frame = dataset[150 + 40]  # the second episode's frame 40: logged frame 400 of its source row
        raw = ds.episode(rows[1], ["q", "ee_pos", "ee_quat", "q_ref", "ctrl_applied"])
        np.testing.assert_allclose(frame["observation.state"][: ds.joints].numpy(), raw["q"][400], rtol=1e-6)
        env = frame["observation.environment_state"].numpy()
        np.testing.assert_allclose(env[:7], np.concatenate([raw["ee_pos"][400], raw["ee_quat"][400]]), rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(env[7:12], raw["q_ref"][400], rtol=1e-6)
        np.testing.assert_allclose(frame["observation.applied_command"].numpy(), raw["ctrl_applied"][400:410].mean(0), rtol=1e-5, atol=1e-6)
        assert int(frame["config_index"]) == int(ds.episodes.config[rows[1]])
        assert float(frame["timestamp"]) == pytest.approx(0.4) and float(frame["bus_time"]) == pytest.approx(0.4, abs=0.01)


@pytest.mark.parametrize("policy", ["act", "diffusion"])
def test_act_and_diffusion_accept_the_features(train_dir, policy):
    from lerobot.configs.types import FeatureType
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.utils import dataset_to_policy_features
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.diffusion.configuration_diffusion import DiffusionConfig

    meta = LeRobotDatasetMetadata("hybridmech/dof7-train", root=train_dir)
    features = dataset_to_policy_features(meta.features)
    cfg = {"act": ACTConfig, "diffusion": DiffusionConfig}[policy](device="cpu")
    cfg.output_features = {key: ft for key, ft in features.items() if ft.type is FeatureType.ACTION}  # as make_policy types them
    cfg.input_features = {key: ft for key, ft in features.items() if key not in cfg.output_features}
    cfg.validate_features()  # "You must provide at least one image or the environment state" before
    assert list(cfg.output_features) == ["action"] and cfg.action_feature.shape == (5,)
    assert cfg.env_state_feature.shape == (17,) and cfg.robot_state_feature.shape == (21,)
    delta = resolve_delta_timestamps(cfg, meta)
    item = LeRobotDataset("hybridmech/dof7-train", root=train_dir, delta_timestamps=delta)[140]
    horizon = cfg.chunk_size if policy == "act" else cfg.horizon
    assert item["action"].shape == (horizon, 5) and bool(item["action_is_pad"][-1]) == (140 + horizon > 150)
    if policy == "diffusion":
        assert item["observation.environment_state"].shape == (cfg.n_obs_steps, 17)


def test_dataset_card_is_hub_ready(dof7, train_dir):
    from huggingface_hub import DatasetCard

    card = DatasetCard.load(train_dir / "README.md")
    assert card.data.license == "apache-2.0" and "LeRobot" in card.data.tags and card.data.task_categories == ["robotics"]
    assert card.data.to_dict()["codebase_version"] == "v3.0" and card.data.configs[0]["data_files"] == "data/*/*.parquet"
    with open_dataset(dof7) as ds:
        assert str(ds.attrs["command"]) in card.text  # the command that made the data
    assert "hybridmech export" in card.text and "--split train" in card.text and "| train | 4 | `0:4` |" in card.text
    assert "`observation.environment_state`" in card.text and "hf upload hybridmech/dof7-train" in card.text


def test_aggregating_split_exports_keeps_config_and_split_per_frame(dof7, train_dir, tmp_path):
    from lerobot.datasets.aggregate import aggregate_datasets
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    proc = run_cli("export", dof7, "--to", "lerobot", "--split", "val", "--out", tmp_path / "val", "--name", "hybridmech/dof7-val")
    assert proc.returncode == 0, proc.stderr
    aggregate_datasets(
        ["hybridmech/dof7-train", "hybridmech/dof7-val"], "hybridmech/dof7-trainval", roots=[train_dir, tmp_path / "val"], aggr_root=tmp_path / "both"
    )
    both = LeRobotDataset("hybridmech/dof7-trainval", root=tmp_path / "both")
    with open_dataset(dof7) as ds:
        rows = [*np.flatnonzero(ds.split("train")), *np.flatnonzero(ds.split("val"))]
        assert both.num_episodes == len(rows)
        for i, row in enumerate(rows):  # LeRobot's merge keeps per-frame features: each episode's configuration and split
            frame = both[150 * i + 75]
            assert int(frame["config_index"]) == int(ds.episodes.config[row]) and int(frame["split_index"]) == (0 if ds.split("train")[row] else 1)
