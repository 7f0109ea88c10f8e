"""The windowed loader: windows stay inside episodes and splits, statistics come from train only,
nothing is dropped, and batches do not depend on the number of workers."""

import numpy as np
import torch

from hybridmech.data import open_dataset
from hybridmech.learn.windows import WindowSpec, WindowStream, build_layout, loader

SPEC = WindowSpec(t_in=20, horizon=10)


def _all(stream):
    return list(iter(stream))


def test_windows_stay_in_their_episode_and_split(data6):
    layout = build_layout([data6], SPEC)
    with open_dataset(data6) as ds:
        q_exact = ds.channel("q_exact")[:]
        q = ds.channel("q")[:]
        start = ds.episodes.start
        seen = {}
        for split in ("train", "val", "test"):
            stream = WindowStream(layout, SPEC, split, batch_size=97, shuffle=split == "train", fields=("kinematics",))
            batches = _all(stream)
            meta = torch.cat([b["meta"] for b in batches]).numpy()
            assert len(meta) == stream.windows  # no window dropped, the last partial batch included
            rows = {stream.episodes[e][1] for e in meta[:, 2]}
            assert rows == set(np.flatnonzero(ds.split(split)))
            seen[split] = rows
            for b in batches[:3]:
                for i, (_, _, e, t) in enumerate(b["meta"].numpy()):
                    s = start[stream.episodes[e][1]]
                    np.testing.assert_allclose(
                        b["y"][i].numpy(), q_exact[s + 10 * (t + 1) : s + 10 * (t + 11) : 10], rtol=1e-6
                    )  # the next H frames at 100 Hz
                    np.testing.assert_allclose(b["q_last"][i].numpy(), q[s + 10 * t], rtol=1e-6)  # the present, measured
                    assert 10 * (t + SPEC.horizon) < ds.frames_per_episode and t >= SPEC.t_in - 1  # inside the episode
        assert not (seen["train"] & seen["val"]) and not (seen["train"] & seen["test"]) and not (seen["val"] & seen["test"])


def test_normalization_is_fit_on_train_only_and_guards_zero_variance(data6):
    layout = build_layout([data6], SPEC)
    norm = layout.normalizers[0]
    with open_dataset(data6) as ds:
        rows = np.flatnonzero(ds.split("train"))
        tau = np.concatenate([ds.episode(r, ["tau"])["tau"][::10] for r in rows])
        passive = ~ds.actuated
    np.testing.assert_allclose(norm.mean[2], tau.mean(0), atol=1e-9)
    np.testing.assert_allclose(np.array(norm.std[2])[~passive], tau.std(0)[~passive], rtol=1e-6)
    assert np.all(np.array(norm.std[2])[passive] == 1.0)  # passive joints carry no torque: centred, not divided by 0
    batch = next(iter(WindowStream(layout, SPEC, "train", batch_size=64, shuffle=True)))
    assert torch.isfinite(batch["x"]).all()


def test_batches_do_not_depend_on_workers_and_resume_mid_epoch(data6):
    layout = build_layout([data6], SPEC)

    def stream(skip=0):
        s = WindowStream(layout, SPEC, "train", batch_size=50, shuffle=True, seed=3, group_episodes=3)
        s.epoch, s.skip_batches = 2, skip
        return s

    inline = [b["meta"] for b in loader(stream(), 0)]
    parallel = [b["meta"] for b in loader(stream(), 2)]
    assert len(inline) == len(parallel) and all(torch.equal(a, b) for a, b in zip(inline, parallel, strict=True))
    resumed = [b["meta"] for b in loader(stream(skip=5), 0)]
    assert all(torch.equal(a, b) for a, b in zip(inline[5:], resumed, strict=True)) and len(resumed) == len(inline) - 5
    other_epoch = WindowStream(layout, SPEC, "train", batch_size=50, shuffle=True, seed=3, group_episodes=3)
    assert not torch.equal(next(iter(other_epoch))["meta"], inline[0])  # epochs are shuffled differently


def test_held_out_configurations(data6):
    spec = WindowSpec(t_in=20, horizon=10, holdout_configs=[2])
    layout = build_layout([data6], spec)
    with open_dataset(data6) as ds:
        config = ds.episodes.config
    for split in ("train", "val", "test"):
        s = WindowStream(layout, spec, split, batch_size=64, shuffle=False)
        assert all(config[row] != 2 for _, row, _ in s.episodes)
    ood = WindowStream(layout, spec, "ood", batch_size=64, shuffle=False)
    assert ood.episodes and all(config[row] == 2 for _, row, _ in ood.episodes)


def test_mixed_dof_pads_joints_with_a_mask(data6, data10):
    layout = build_layout([data6, data10], SPEC)
    stream = WindowStream(layout, SPEC, "train", batch_size=128, shuffle=True, group_episodes=20)
    batch = next(iter(stream))
    files = batch["meta"][:, 0]
    assert set(files.tolist()) == {0, 1}
    assert batch["x"].shape[2] == 10
    assert batch["mask"][files == 0].sum(1).eq(6).all() and batch["mask"][files == 1].all()
    assert batch["x"][files == 0][:, :, 6:].abs().sum() == 0
