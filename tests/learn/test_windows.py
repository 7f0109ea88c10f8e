"""The windowed loader: windows stay inside episodes and splits, statistics come from train only,
nothing is dropped, batches do not depend on the number of workers, and the commanded track feeds
the future reference angles (q_ref), from the loader to ``Predictor.predict``."""

import dataclasses
import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from hybridmech.core.errors import UserError
from hybridmech.data import open_dataset
from hybridmech.data.schema import metadata_digest
from hybridmech.learn.batches import Windows
from hybridmech.learn.models import build_model
from hybridmech.learn.predictor import Predictor
from hybridmech.learn.recipe import TrainConfig
from hybridmech.learn.windows import WindowSpec, open_files
from hybridmech.sim.channels import REFERENCE_CHANNELS

SPEC = WindowSpec(t_in=20, horizon=10)


def _all(stream):
    return list(iter(stream))


def test_windows_stay_in_their_episode_and_split(data6):
    files = open_files([data6], SPEC)
    with open_dataset(data6) as ds:
        q_exact = ds.channel("q_exact")[:]
        q = ds.channel("q")[:]
        start = ds.episodes.start
        seen = {}
        for split in ("train", "val", "test"):
            stream = Windows(files, SPEC, split, batch_size=97, shuffle=split == "train", fields=("kinematics",), storage="lazy")
            batches = _all(stream)
            meta = torch.cat([b["meta"] for b in batches]).numpy()
            assert len(meta) == stream.windows  # no window dropped, the last partial batch included
            rows = set(meta[:, 2])
            assert rows == set(np.flatnonzero(ds.split(split)))
            seen[split] = rows
            for b in batches[:3]:
                for i, (_, _, row, t) in enumerate(b["meta"].numpy()):
                    s = start[row]
                    np.testing.assert_allclose(
                        b["y"][i].numpy(), q_exact[s + 10 * (t + 1) : s + 10 * (t + 11) : 10], rtol=1e-6
                    )  # the next H frames at 100 Hz
                    np.testing.assert_allclose(b["q_last"][i].numpy(), q[s + 10 * t], rtol=1e-6)  # the present, measured
                    assert 10 * (t + SPEC.horizon) < ds.frames_per_episode and t >= SPEC.t_in - 1  # inside the episode
        assert not (seen["train"] & seen["val"]) and not (seen["train"] & seen["test"]) and not (seen["val"] & seen["test"])


def test_normalization_is_fit_on_train_only_and_guards_zero_variance(data6):
    files = open_files([data6], SPEC)
    norm = files.normalizers[0]
    with open_dataset(data6) as ds:
        rows = np.flatnonzero(ds.split("train"))
        tau = np.concatenate([ds.episode(r, ["tau"])["tau"][::10] for r in rows])
        passive = ~ds.actuated
    np.testing.assert_allclose(norm.mean[2], tau.mean(0), atol=1e-9)
    np.testing.assert_allclose(np.array(norm.std[2])[~passive], tau.std(0)[~passive], rtol=1e-6)
    assert np.all(np.array(norm.std[2])[passive] == 1.0)  # passive joints carry no torque: centred, not divided by 0
    batch = next(iter(Windows(files, SPEC, "train", batch_size=64, shuffle=True)))
    assert torch.isfinite(batch["x"]).all()


def test_held_out_configurations(data6):
    spec = WindowSpec(t_in=20, horizon=10, holdout_configs=[2])
    files = open_files([data6], spec)
    with open_dataset(data6) as ds:
        config = ds.episodes.config
    for split in ("train", "val", "test"):
        s = Windows(files, spec, split, batch_size=64, shuffle=False, storage="lazy")
        assert all(config[row] != 2 for _, row, _ in s.episodes)
    ood = Windows(files, spec, "ood", batch_size=64, shuffle=False)
    assert ood.episodes and all(config[row] == 2 for _, row, _ in ood.episodes)


def without_reference(data: Path, out: Path) -> Path:
    """A copy of ``data`` as format 1.0 wrote it: no q_ref, qd_ref, qdd_ref, no format_minor (the
    metadata digest recomputed, so it opens as a valid file of that format)."""
    shutil.copy(data, out)
    with h5py.File(out, "r+") as f:
        for name in REFERENCE_CHANNELS:
            del f["data"][name]
        schema = [c for c in json.loads(f["schema"][()]) if c["name"] not in REFERENCE_CHANNELS]
        del f["schema"]
        f.create_dataset("schema", data=json.dumps(schema, ensure_ascii=False))
        del f.attrs["format_minor"]
        f["checksums"]["meta"][...] = np.frombuffer(metadata_digest(f), np.uint8)
    return out


def test_commanded_track_feeds_the_future_reference_angles(data6):
    spec = WindowSpec(t_in=20, horizon=10, track="commanded")
    files = open_files([data6], spec)
    norm = files.normalizers[0]
    assert norm.cmd_channel == "q_ref"
    with open_dataset(data6) as ds:
        act = ds.actuated
        columns = [ds.joint_names.index(name) for name in json.loads(ds.attrs["actuator_joints"])]
        q_ref = np.zeros((len(ds.channel("q_ref")), ds.joints))
        q_ref[:, columns] = ds.channel("q_ref")[:]
        start = ds.episodes.start
        # its own statistics, over the training frames at 100 Hz; passive joints centred on 0, not scaled
        train = np.concatenate([q_ref[start[r] : start[r] + ds.frames_per_episode : 10] for r in np.flatnonzero(ds.split("train"))])
        np.testing.assert_allclose(np.array(norm.cmd_mean)[act], train.mean(0)[act], rtol=1e-5, atol=1e-6)  # float32 frames
        np.testing.assert_allclose(np.array(norm.cmd_std)[act], train.std(0)[act], rtol=1e-4)
        assert np.all(np.array(norm.cmd_mean)[~act] == 0) and np.all(np.array(norm.cmd_std)[~act] == 1)
        stream = Windows(files, spec, "val", batch_size=64, shuffle=False)
        b = next(iter(stream))
        assert b["cmd"].shape == (len(b["meta"]), spec.horizon, ds.joints)
        cmd = b["cmd"].numpy() * np.array(norm.cmd_std, np.float32) + np.array(norm.cmd_mean, np.float32)
        for i, (_, _, row, t) in enumerate(b["meta"].numpy()):
            s = start[row]
            # the reference of the predicted frames t+1 … t+H, sampled like q (not averaged over intervals)
            np.testing.assert_allclose(cmd[i], q_ref[s + 10 * (t + 1) : s + 10 * (t + 11) : 10], atol=1e-5)
            assert np.all(b["cmd"][i].numpy()[:, ~act] == 0)


def test_commanded_track_needs_a_file_that_logs_the_reference(data6, tmp_path):
    old = without_reference(data6, tmp_path / "v1.0.h5")
    with open_dataset(old) as ds:  # the file itself reads as before
        assert not ds.has_reference and ds.format_minor == 0
    with pytest.raises(UserError) as err:
        open_files([old], WindowSpec(t_in=20, horizon=10, track="commanded"))
    assert "\n" not in str(err.value) and "q_ref" in str(err.value) and "regenerate the dataset with this version" in str(err.value)
    files = open_files([old], SPEC)  # the forecast track needs no reference
    assert torch.isfinite(next(iter(Windows(files, SPEC, "val", batch_size=16, shuffle=False)))["x"]).all()


def _commanded_checkpoint(data6, spec):
    opened = open_files([data6], spec)
    src = opened.sources[0]
    args = {"joints": src.joints, "t_in": spec.t_in, "horizon": spec.horizon, "rate_hz": spec.rate_hz, "commanded": spec.track == "commanded"}
    model = build_model("linear", **args)
    torch.manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.1)  # away from the zero start, so the reference matters
    files = [{"path": src.path, "joint_names": src.joint_names, "actuated": src.actuated, "config_mjcf": src.config_mjcf}]
    normalizers = [dataclasses.asdict(n) for n in opened.normalizers]
    return files, {
        "config": dataclasses.asdict(TrainConfig(model="linear", spec=spec)),
        "state_dict": model.state_dict(),
        "data": {"files": files, "normalizers": normalizers},
    }


def test_predictor_takes_the_future_reference(data6):
    spec = WindowSpec(t_in=20, horizon=10, track="commanded")
    _, ckpt = _commanded_checkpoint(data6, spec)
    files = open_files([data6], spec)
    predictor = Predictor(ckpt)
    stream = Windows(files, spec, "val", batch_size=4, shuffle=False)
    batch = next(iter(stream))
    with open_dataset(data6) as ds:
        act = ds.actuated
        for i, (_, _, row, t) in enumerate(batch["meta"].numpy()):
            s = ds.episodes.start[row]
            past = slice(s + 10 * (t - spec.t_in + 1), s + 10 * t + 1, 10)
            future = slice(s + 10 * t, s + 10 * (t + spec.horizon + 1), 10)  # the last input frame and the horizon
            q, qd, tau = (ds.channel(name)[past] for name in ("q", "qd", "tau"))
            ref = ds.channel("q_ref")[future]  # (H+1, A): the actuated joints, in joint order
            full = np.zeros((spec.horizon + 1, ds.joints))
            full[:, act] = ref
            full[:, ~act] = 123.0  # passive entries are ignored
            by_actuated = predictor.predict(q, qd, tau, future_ref=ref)
            np.testing.assert_allclose(predictor.predict(q, qd, tau, future_ref=full), by_actuated, atol=1e-12)
            np.testing.assert_allclose(by_actuated, predictor.predict(batch)[i].double().numpy(), atol=1e-4)  # the training batch's prediction
            later = ref + 0.1 * (np.arange(len(ref)) > 0)[:, None]  # the future reference moved, the present kept
            assert not np.allclose(predictor.predict(q, qd, tau, future_ref=later), by_actuated, atol=1e-6)  # the reference is used
            batched = predictor.predict(q[None], qd[None], tau[None], future_ref=ref[None])
            np.testing.assert_allclose(batched[0], by_actuated, atol=1e-12)
        for wrong in (None, ref[:-1], ref[:, :-1]):
            with pytest.raises(UserError) as err:
                predictor.predict(q, qd, tau, future_ref=wrong)
            text = str(err.value)
            assert (
                "\n" not in text
                and "future_ref" in text
                and f"({spec.horizon + 1}, {int(act.sum())})" in text
                and f"({spec.horizon + 1}, {ds.joints})" in text
            )


def test_a_run_of_the_earlier_commanded_track_is_refused(data6):
    """Its model learned from the future ctrl_cmd: fed reference angles it would predict nonsense."""
    spec = WindowSpec(t_in=20, horizon=10, track="commanded")
    _, ckpt = _commanded_checkpoint(data6, spec)
    for n in ckpt["data"]["normalizers"]:
        del n["cmd_channel"]  # as checkpoints of the earlier version stored it
    with pytest.raises(UserError, match="earlier commanded track.*retrain"):
        Predictor(ckpt)
    _, ckpt = _commanded_checkpoint(data6, WindowSpec(t_in=20, horizon=10))
    for n in ckpt["data"]["normalizers"]:
        del n["cmd_channel"]
    Predictor(ckpt)  # the forecast track never read it
