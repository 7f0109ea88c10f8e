"""The identity of the data a command reads is guarded (issue: data identity).

- ``eval RUN`` checks the fingerprints of the run's training files, as ``train --resume`` does:
  regenerated at the same path with more episodes, a file's test split holds episodes the run
  trained on; refused in one line that names ``--allow-changed-data``.
- An evaluation split that holds one of the run's training episodes (another file generated from
  the same seed) is refused.
- Training on several files that share an episode (generated from the same seed) is refused.
- A structure variant that compiles to an existing configuration is refused, as the empty one is.
- Held-out configurations, ``config:K`` splits and episode rows out of range are refused.
- Cached read handles follow the file, not the path: a file replaced at its path reads anew.

Files are small (1.5 s episodes) and made by the real generator; runs are one epoch of ``linear``.
"""

from __future__ import annotations

import os
import shutil
from contextlib import chdir
from pathlib import Path

import h5py
import numpy as np
import pytest

from hybridmech.core.errors import UserError
from hybridmech.data.writer import split_masks
from hybridmech.gen import generate
from hybridmech.sim.scenario import load
from tests.helpers.faults import assert_clean_failure, cli, gen_args, snapshot, write_scenario

torch = pytest.importorskip("torch")
torch.set_num_threads(1)

SPEC = {"t_in": 20, "horizon": 10}


def make(path: Path, episodes: int, seed: int = 0) -> Path:
    generate(dof=6, model=None, scenario=load().replace(episodes=episodes, duration_s=1.5, seed=seed, chunk_episodes=4), out=path, workers=1)
    return path


def train_linear(data: list[Path], out: Path) -> Path:
    from hybridmech.learn.recipe import TrainConfig
    from hybridmech.learn.train import train
    from hybridmech.learn.windows import WindowSpec

    config = TrainConfig(model="linear", epochs=1, batch_size=64, threads=1, logger="none", device="cpu", spec=WindowSpec(**SPEC))
    train(config, data, out)
    return out


@pytest.fixture(scope="module")
def six(tmp_path_factory) -> Path:
    """6 episodes of seed 0, and 7 episodes of the same seed beside it: episode 5 is a training
    episode of the first and the test episode of the second (the split permutation depends on
    the episode count, the episodes' seed streams do not)."""
    folder = tmp_path_factory.mktemp("identity")
    make(folder / "six.h5", 6)
    make(folder / "seven.h5", 7)
    make(folder / "other.h5", 7, seed=1)
    a, b = split_masks(6, 0), split_masks(7, 0)
    assert a["train"][5] and b["test"][5]  # what the tests below rely on
    return folder


@pytest.fixture(scope="module")
def run_on_six(six, tmp_path_factory) -> Path:
    return train_linear([six / "six.h5"], tmp_path_factory.mktemp("runs") / "run")


# ---------------------------------------------------------------------------------------------
# eval checks the data fingerprint


def test_eval_refuses_training_data_regenerated_with_more_episodes(six, run_on_six, tmp_path):
    data = tmp_path / "six.h5"
    shutil.copyfile(six / "six.h5", data)
    run = train_linear([data], tmp_path / "run")
    with chdir(tmp_path):
        assert cli("eval", "run", "--out", "e0").returncode == 0  # unchanged: evaluates
        shutil.copyfile(six / "seven.h5", data)  # regenerated at the same path, one episode more
        before = snapshot(tmp_path)
        line = assert_clean_failure(cli("eval", "run", "--out", "e1"), "six.h5", "changed", "--allow-changed-data")
        assert "Traceback" not in line and snapshot(tmp_path) == before  # nothing written
        # the flag that overrides it: evaluates (the user has been told what it means)
        assert cli("eval", "run", "--out", "e2", "--allow-changed-data").returncode == 0
    assert run.exists()


def test_eval_refuses_a_split_holding_a_training_episode_of_the_run(six, run_on_six):
    """seven.h5 (same seed, another path): its test episode 5 is a training episode of the run."""
    from hybridmech.learn.evaluate import evaluate_run

    with pytest.raises(UserError, match="training episode 5"):
        evaluate_run(run_on_six, [str(six / "seven.h5")], "test", out=run_on_six / "x")
    proc = cli("eval", run_on_six, "--data", six / "seven.h5", "--out", run_on_six / "y")
    assert_clean_failure(proc, "seven.h5", "episode 5", "another seed")
    # data of another seed shares nothing with the run: evaluates
    assert cli("eval", run_on_six, "--data", six / "other.h5", "--out", run_on_six / "z").returncode == 0
    # the train split asks for the training episodes by name: not refused
    assert cli("eval", run_on_six, "--split", "train", "--out", run_on_six / "t").returncode == 0
    # the library's own default folder, for a checkpoint file: beside it, the split's name made safe
    done = evaluate_run(run_on_six / "best.pt", [str(six / "other.h5")], "config:0")
    assert Path(done["out"]) == run_on_six / "eval-config-0" and (run_on_six / "eval-config-0" / "metrics.json").exists()


# ---------------------------------------------------------------------------------------------
# several files: no episode in two of them


def test_train_refuses_two_files_of_the_same_seed(six, tmp_path):
    proc = cli("train", six / "six.h5", six / "seven.h5", "--model", "linear", "--epochs", "1", "--out", tmp_path / "r")
    line = assert_clean_failure(proc, "seven.h5", "six.h5", "same seed", "--seed")
    assert "test split" in line and "train split" in line, line  # it says where the episode lands in each
    assert not (tmp_path / "r").exists()


def test_window_dataset_refuses_files_sharing_episodes(six):
    import hybridmech

    with pytest.raises(UserError, match="same seed"):
        hybridmech.WindowDataset([six / "six.h5", six / "seven.h5"], **SPEC)
    # a copy of a file at another path shares every episode: refused too
    with pytest.raises(UserError, match="count twice|evaluated|validated"):
        shutil.copyfile(six / "six.h5", six / "copy.h5")
        try:
            hybridmech.WindowDataset([six / "six.h5", six / "copy.h5"], **SPEC)
        finally:
            (six / "copy.h5").unlink()
    # files of other seeds share nothing
    assert len(hybridmech.WindowDataset([six / "six.h5", six / "other.h5"], **SPEC)) > 0


# ---------------------------------------------------------------------------------------------
# structure variants that repeat a configuration


@pytest.mark.parametrize(
    "variants, words",
    [
        ('[["link:coupler=1.0"]]', ["variant 1", "nominal configuration 0"]),
        ('[["payload=0"]]', ["variant 1", "nominal configuration 0"]),
        ('[["payload=0.5"], ["payload=0.50"]]', ["variant 2", "configuration 1"]),
        ('[["link:coupler=1.05"], ["link:coupler=1.05", "payload=0"]]', ["variant 2", "configuration 1"]),
    ],
)
def test_a_variant_that_compiles_to_an_existing_configuration_is_refused(tmp_path, variants, words):
    configs = variants.count("[") - 1
    write_scenario(tmp_path, "small", f"[structure]\nconfigurations = {configs + 1}\nvariants = {variants}\n")
    before = snapshot(tmp_path)
    with chdir(tmp_path):
        proc = cli(*gen_args())
    assert_clean_failure(proc, "same model", *words)
    assert snapshot(tmp_path) == before  # refused before anything is written


# ---------------------------------------------------------------------------------------------
# indices out of range


def test_holdout_and_config_indices_out_of_range_are_refused(six, run_on_six, tmp_path):
    import hybridmech

    configs = len(h5py.File(six / "six.h5")["configs"])
    proc = cli("train", six / "six.h5", "--model", "linear", "--holdout-config", "99", "--out", tmp_path / "r")
    assert_clean_failure(proc, "--holdout-config", "99", "out of range", f"{configs} configurations")
    assert not (tmp_path / "r").exists()
    assert_clean_failure(cli("train", six / "six.h5", "--model", "linear", "--holdout-config", "-1", "--out", tmp_path / "r"), "--holdout-config")
    with pytest.raises(UserError, match="out of range"):
        hybridmech.WindowDataset(six / "six.h5", holdout_configs=[configs], **SPEC)
    with pytest.raises(UserError, match="holdout_configs"):
        hybridmech.WindowDataset(six / "six.h5", holdout_configs=[-2], **SPEC)
    with pytest.raises(UserError, match="configuration 99"):
        hybridmech.WindowDataset(six / "six.h5", split="config:99", **SPEC)
    assert_clean_failure(cli("eval", run_on_six, "--split", "config:99", "--out", tmp_path / "e"), "config:99", f"{configs}")
    predictor = hybridmech.load_predictor(run_on_six)
    with pytest.raises(UserError, match="out of range"):
        predictor.fk(np.zeros(6), config=configs)
    with pytest.raises(UserError, match="out of range"):
        predictor.episode_errors(six / "six.h5", 6)


# ---------------------------------------------------------------------------------------------
# cached handles follow the file, not its path


def _first_target(ds, path: Path) -> np.ndarray:
    """The exact future angles of window 0 of ``ds``, read from ``path`` with h5py alone."""
    _, _, row, end = (int(v) for v in ds[0]["meta"])  # (file, configuration, episode row, end frame)
    with h5py.File(path) as f:
        start, step = int(f["episodes/start"][row]), 10  # 1 kHz log, 100 Hz windows
        frames = start + step * (end + 1 + np.arange(ds.spec.horizon))
        return f["data/q_exact"][frames].astype(np.float32)


@pytest.mark.parametrize("how", ["rename", "in-place"])
def test_window_dataset_reads_the_file_now_at_its_path(six, tmp_path, how):
    import hybridmech

    path = tmp_path / "d.h5"
    shutil.copyfile(six / "six.h5", path)
    old = hybridmech.WindowDataset(path, **SPEC)
    old_y = old[0]["y"].numpy()  # the old file's handle is open now
    assert np.array_equal(old_y, _first_target(old, path))
    if how == "rename":
        shutil.copyfile(six / "other.h5", tmp_path / "new.h5")
        os.replace(tmp_path / "new.h5", path)
    else:  # rewritten where it is: the same inode
        shutil.copyfile(six / "other.h5", path)
        os.utime(path, ns=(1, 1))  # another mtime even on a coarse clock
    new = hybridmech.WindowDataset(path, **SPEC)
    new_y = new[0]["y"].numpy()
    assert np.array_equal(new_y, _first_target(new, path))  # the new file's values, not the old handle's
    assert not np.array_equal(new_y, old_y)  # (another seed: other motions)


def test_repeated_configurations_only_where_a_caller_means_them():
    """The disturbance bench's nominal twin repeats configuration 0 on purpose (every variant the
    no-op payload=0): kept only where the caller says so (``check_repeats=False``, which
    ``generate(repeated_configurations=True)`` passes)."""
    import dataclasses

    from hybridmech.gen.plan import configurations

    base = load()
    scenario = base.replace(structure=dataclasses.replace(base.structure, configurations=3, variants=(("payload=0",),) * 2))
    with pytest.raises(UserError, match="variant 1 .*same model as the nominal configuration 0"):
        configurations(6, None, scenario)
    configs = configurations(6, None, scenario, check_repeats=False)
    assert len({c.config_id for c in configs}) == 1
