"""Learn-side numbers are validated before any work starts (issue: numbers validated).

Every numeric option of ``train`` and field of a recipe (its [train], [window] and [models.NAME]
tables), of ``WindowDataset``, of the predictor's input and of the bench settings files: NaN,
infinity, zero, negative, out of range and too large values are refused in one line that names
the setting, before data are read or a suite runs. Degenerate splits (a file of one episode, a
holdout that empties validation, a horizon longer than the episodes) are refused in one line that
says what to do, not with numpy's "need at least one array to stack".
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from hybridmech.core.errors import UserError
from tests.helpers.faults import assert_clean_failure, cli
from tests.helpers.learn_data import TINY_RECIPE, make_dataset


def recipe_with(folder: Path, table: str, key: str, value: str) -> Path:
    """The tiny recipe with ``key = value`` (TOML text) set in ``[table]``."""
    sections = re.split(r"(?m)^(?=\[)", TINY_RECIPE)
    header = f"[{table}]"
    out, placed = [], False
    for section in sections:
        lines = section.splitlines()
        if lines and lines[0].strip() == header:
            lines = [lines[0], f"{key} = {value}", *(ln for ln in lines[1:] if not ln.startswith(f"{key} ="))]
            placed = True
        out.append("\n".join(lines) + "\n")
    if not placed:
        out.append(f"{header}\n{key} = {value}\n")
    path = folder / f"r-{table}-{key}.toml".replace("/", "_")
    path.write_text("".join(out))
    tomllib.loads(path.read_text())  # the test's own TOML is valid
    return path


def refused(proc, *words) -> str:
    line = assert_clean_failure(proc, *words)
    assert "need at least one array" not in line and "Error" not in line.split(":")[0], line
    return line


@pytest.fixture(scope="module")
def one_episode(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data") / "one.h5", 6, episodes=1)


@pytest.fixture(scope="module")
def predictor_run(data6, tmp_path_factory) -> Path:
    from hybridmech.learn.recipe import TrainConfig
    from hybridmech.learn.train import train
    from hybridmech.learn.windows import WindowSpec

    out = tmp_path_factory.mktemp("runs") / "linear"
    train(
        TrainConfig(model="linear", epochs=1, batch_size=64, threads=1, logger="none", device="cpu", spec=WindowSpec(t_in=20, horizon=10)),
        [data6],
        out,
    )
    return out


# ---------------------------------------------------------------------------------------------
# degenerate splits


def test_a_file_of_one_episode_is_refused_in_one_line(one_episode, tiny_recipe, tmp_path):
    proc = cli("train", one_episode, "--model", "lstm", "--recipe", tiny_recipe, "--out", tmp_path / "r")
    refused(proc, "one.h5", "val split", "no episodes", "generate more episodes")
    assert not (tmp_path / "r").exists()


def test_a_holdout_that_empties_validation_is_refused(data6, tiny_recipe, tmp_path):
    import h5py

    with h5py.File(data6) as f:
        val_configs = sorted({int(c) for c in f["episodes/config"][:][f["splits/val"][:].astype(bool)]})
    args = [a for k in val_configs for a in ("--holdout-config", str(k))]
    proc = cli("train", data6, "--model", "lstm", "--recipe", tiny_recipe, *args, "--out", tmp_path / "r")
    refused(proc, "val split", "held out", "hold out fewer")
    assert not (tmp_path / "r").exists()


def test_a_horizon_longer_than_the_episodes_is_refused(data6, tiny_recipe, tmp_path):
    proc = cli("train", data6, "--model", "lstm", "--recipe", tiny_recipe, "--horizon", "400", "--out", tmp_path / "r")
    refused(proc, "train split", "t_in + horizon", "--horizon")
    assert not (tmp_path / "r").exists()


# ---------------------------------------------------------------------------------------------
# seeds: the range gen takes


def test_train_takes_the_seeds_gen_takes(data6, tiny_recipe, tmp_path):
    from hybridmech.learn.recipe import TrainConfig
    from hybridmech.learn.train import _seed_for, train
    from hybridmech.learn.windows import WindowSpec

    refused(cli("train", data6, "--model", "lstm", "--recipe", tiny_recipe, "--seed", "-1", "--out", tmp_path / "r"), "--seed", "≥ 0", "-1")
    with pytest.raises(UserError, match="seed"):
        TrainConfig(seed=-1)
    assert _seed_for(7, 32) == 7 and _seed_for(2**32 - 1, 32) == 2**32 - 1 and _seed_for(2**40, 64) == 2**40  # as before where it fits
    big = 2**70  # gen takes it: so does train
    config = TrainConfig(
        model="linear", epochs=1, batch_size=64, threads=1, logger="none", device="cpu", seed=big, spec=WindowSpec(t_in=20, horizon=10)
    )
    result = train(config, [data6], tmp_path / "big")
    assert np.isfinite(result.best_val_ee_rmse_mm)


# ---------------------------------------------------------------------------------------------
# every number of a recipe and of train's flags

RECIPE_CASES = [
    ("train", "epochs", "0"),
    ("train", "epochs", "-1"),
    ("train", "batch_size", "0"),
    ("train", "batch_size", "100000000000"),
    ("train", "lr", "nan"),
    ("train", "lr", "inf"),
    ("train", "lr", "0.0"),
    ("train", "lr", "-1e-3"),
    ("train", "weight_decay", "-1.0"),
    ("train", "grad_clip", "nan"),
    ("train", "patience", "0"),
    ("train", "warmup_steps", "-1"),
    ("train", "threads", "-1"),
    ("train", "threads", "100000000"),
    ("train", "workers", "100000"),
    ("train", "window_stride", "0"),
    ("train", "group_episodes", "0"),
    ("train", "min_lr_fraction", "1.5"),
    ("train", "min_lr_fraction", "-inf"),
    ("train", "max_minutes", "inf"),
    ("train", "checkpoint_every_s", "nan"),
    ("train", "seed", "-3"),
    ("train", "lambda_phy", "-0.5"),
    ("train", "lambda_mse", "inf"),
    ("train", "physics_rows", "-1"),
    ("window", "t_in", "1"),
    ("window", "t_in", "0"),
    ("window", "horizon", "2"),
    ("window", "horizon", "1000000000000"),
    ("window", "rate_hz", "0.0"),
    ("window", "rate_hz", "nan"),
    ("window", "rate_hz", "inf"),
    ("window", "rate_hz", "-100.0"),
    ("window", "train_episodes", "-1"),
    ("window", "holdout_configs", "[-1]"),
    ("models.lstm", "d", "0"),
    ("models.lstm", "d", "1000000000"),
    ("models.lstm", "layers", "0"),
    ("models.lstm", "dropout", "1.5"),
    ("models.lstm", "dropout", "nan"),
    ("models.lstm", "dropout", "-0.1"),
    ("models.transformer", "heads", "0"),
    ("models.transformer", "heads", "3"),  # d = 16: heads must divide it
    ("models.full", "graph_layers", "0"),
    ("models.mamba", "state", "-4"),
]


@pytest.mark.parametrize("table, key, value", RECIPE_CASES, ids=[f"{t}.{k}={v}" for t, k, v in RECIPE_CASES])
def test_every_recipe_number_out_of_range_is_refused(data6, tmp_path, table, key, value):
    from hybridmech.cli.common import FLAGS

    recipe = recipe_with(tmp_path, table, key, value)
    proc = cli("train", data6, "--model", "lstm", "--recipe", recipe, "--out", tmp_path / "r")
    line = refused(proc)
    assert key in line or FLAGS.get(key, key) in line, line  # named as the key, or as the flag that sets it too
    assert not (tmp_path / "r").exists()


FLAG_CASES = [
    ("--epochs", "0"),
    ("--epochs", "-3"),
    ("--max-minutes", "nan"),
    ("--max-minutes", "inf"),
    ("--max-minutes", "-1"),
    ("--horizon", "2"),
    ("--horizon", "0"),
    ("--horizon", "99999999999999999999"),
    ("--seed", "-1"),
    ("--holdout-config", "-1"),
    ("--holdout-config", "99"),
]


@pytest.mark.parametrize("flag, value", FLAG_CASES, ids=[f"{f}={v}" for f, v in FLAG_CASES])
def test_every_train_flag_out_of_range_is_refused(data6, tiny_recipe, tmp_path, flag, value):
    proc = cli("train", data6, "--model", "lstm", "--recipe", tiny_recipe, flag, value, "--out", tmp_path / "r")
    refused(proc, flag)
    assert not (tmp_path / "r").exists()


def test_heads_that_do_not_divide_the_width_are_refused_by_the_api():
    from hybridmech.learn.models import build_model

    with pytest.raises(UserError, match="heads = 3 does not divide the width d = 16"):
        build_model("transformer", joints=6, t_in=20, horizon=10, rate_hz=100.0, d=16, heads=3)
    build_model("transformer", joints=6, t_in=20, horizon=10, rate_hz=100.0, d=16, heads=4)


@pytest.mark.parametrize(
    "options",
    [{"t_in": float("nan")}, {"horizon": 1.5}, {"rate_hz": float("nan")}, {"rate_hz": float("inf")}, {"cache_mb": float("nan")}, {"cache_mb": -1}],
    ids=str,
)
def test_window_dataset_numbers_are_checked(data6, options):
    import hybridmech

    with pytest.raises(UserError, match=next(iter(options))):
        hybridmech.WindowDataset(data6, **{"t_in": 20, "horizon": 10, **options})


# ---------------------------------------------------------------------------------------------
# the predictor refuses non-finite input


def test_predict_refuses_non_finite_input(predictor_run, data6):
    import hybridmech
    from hybridmech.data import open_dataset

    predictor = hybridmech.load_predictor(predictor_run)
    T = predictor.t_in
    with open_dataset(data6) as ds:
        ep = ds.episode(0, ["q", "qd", "tau"])
    q, qd, tau = (ep[k][: 10 * T : 10] for k in ("q", "qd", "tau"))
    assert np.isfinite(predictor.predict(q, qd, tau)).all()
    for name, bad in (("q", np.nan), ("qd", np.inf), ("tau", -np.inf)):
        arrays = {"q": q.copy(), "qd": qd.copy(), "tau": tau.copy()}
        arrays[name][3, 1] = bad
        with pytest.raises(ValueError, match=f"{name} holds 1 non-finite"):
            predictor.predict(arrays["q"], arrays["qd"], arrays["tau"])
        with pytest.raises(UserError):
            predictor.predict(arrays["q"][None], arrays["qd"][None], arrays["tau"][None])
    batch = hybridmech.WindowDataset(data6, split="test", t_in=T, horizon=predictor.horizon)
    item = {k: v[None] for k, v in batch[0].items()}
    assert torch.isfinite(predictor.predict(item)).all()
    item["x"][0, 2, 1, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        predictor.predict(item)


# ---------------------------------------------------------------------------------------------
# bench settings: checked when the file is read, not after the suite has run

LATENCY = """name = "latency"
[quick]
models = ["linear"]
lengths = [10]
threads = [1]
runs = 5
warmup = 1
complexity_lengths = [40]
"""

ABLATION = """name = "ablation"
[quick]
models = ["linear"]
horizons = [10]
seeds_per_horizon = [1]
bootstrap = 100
[quick.data]
episodes = 4
duration_s = 1.5
seed = 0
[quick.test]
episodes = 4
duration_s = 1.5
seed = 1
[quick.budget]
lrs = [1e-3]
"""

BENCH_CASES = [
    (LATENCY, "runs = 5", "runs = 0", "runs"),
    (LATENCY, "threads = [1]", "threads = [0]", "threads"),
    (LATENCY, "threads = [1]", "threads = []", "threads"),
    (LATENCY, "lengths = [10]", "lengths = [-10]", "lengths"),
    (LATENCY, "warmup = 1", "warmup = -1", "warmup"),
    (LATENCY, 'models = ["linear"]', 'models = ["gpt"]', "models"),
    (LATENCY, "runs = 5", "runs = 5\npaper_runs = 0", "paper_runs"),
    (ABLATION, "bootstrap = 100", "bootstrap = 0", "bootstrap"),
    (ABLATION, "horizons = [10]", "horizons = [0]", "horizons"),
    (ABLATION, "seeds_per_horizon = [1]", "seeds_per_horizon = [0]", "seeds_per_horizon"),
    (ABLATION, "bootstrap = 100", "bootstrap = 100\nworkers = 0", "workers"),
    (ABLATION, "bootstrap = 100", "bootstrap = 100\nbootstrap_seed = -1", "bootstrap_seed"),
    (ABLATION, "duration_s = 1.5\nseed = 0", "duration_s = nan\nseed = 0", "duration_s"),
    (ABLATION, "episodes = 4\nduration_s = 1.5\nseed = 1", "episodes = 0\nduration_s = 1.5\nseed = 1", "episodes"),
    (ABLATION, "lrs = [1e-3]", "lrs = [inf]", "lrs"),
    (ABLATION, "lrs = [1e-3]", "lrs = [1e-3]\nbatch_size = 0", "batch_size"),
    (ABLATION, "lrs = [1e-3]", "lrs = [1e-3]\nmax_minutes = -1.0", "max_minutes"),
]


@pytest.mark.parametrize("text, old, new, key", BENCH_CASES, ids=[f"{c[3]}:{c[2].splitlines()[-1]}" for c in BENCH_CASES])
def test_bench_settings_out_of_range_are_refused_up_front(tmp_path, text, old, new, key):
    from hybridmech.bench import settings

    good = tmp_path / "good.toml"
    good.write_text(text)
    settings.load(str(good), quick=True)  # the unchanged file loads
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1))
    with pytest.raises(UserError, match=key):
        settings.load(str(path), quick=True)
    proc = cli("bench", path, "--quick", "--out", tmp_path / "out")
    refused(proc, key)
    assert not (tmp_path / "out").exists()  # refused before the suite ran


def test_every_shipped_bench_settings_file_passes_the_checks():
    from hybridmech.bench import settings

    for suite in settings.SETTINGS:
        for quick in (True, False):
            settings.load(suite, quick)


def test_an_empty_split_in_memory_is_refused_in_one_line(one_episode):
    from hybridmech.learn.batches import Windows
    from hybridmech.learn.windows import WindowSpec, open_files

    spec = WindowSpec(t_in=20, horizon=10)
    files = open_files([one_episode], spec)
    with pytest.raises(UserError, match="the val split has no episodes"):
        Windows(files, spec, "val", batch_size=8, shuffle=False)
    assert len(Windows(files, spec, "train", batch_size=8, shuffle=False)) > 0
