"""hybridmech train / eval end to end on real (small) data: run folder, metrics, plots, the
Python predictor, resume after kill -9, and the one-line errors."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

import hybridmech
from hybridmech.data import open_dataset
from tests.helpers.cli import assert_one_line_error, run_cli


@pytest.fixture(scope="module")
def run6(data6, tiny_recipe, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "full"
    proc = run_cli("train", data6, "--model", "full", "--recipe", tiny_recipe, "--out", out)
    assert proc.returncode == 0, proc.stderr
    return out


def test_train_writes_a_self_describing_run(run6):
    for name in ("config.json", "last.pt", "best.pt", "metrics.jsonl", "summary.json"):
        assert (run6 / name).is_file(), name
    history = [json.loads(line) for line in (run6 / "metrics.jsonl").read_text().splitlines()]
    assert [h["epoch"] for h in history] == [1, 2]
    assert all(np.isfinite(h["val_ee_rmse_mm"]) and h["train_phy"] is not None for h in history)
    ckpt = torch.load(run6 / "best.pt", weights_only=True)
    assert ckpt["config"]["model"] == "full" and ckpt["config"]["spec"]["t_in"] == 20 and ckpt["data"]["normalizers"]


def test_a_checkpoint_holds_each_model_setting_once(run6):
    """Every field of the model's config is stored in one place of the checkpoint: the window and
    track in the spec, the widths in the recipe fields, the joints and MJCF in the data files."""
    from hybridmech.learn import checkpoint

    ckpt = torch.load(run6 / "best.pt", weights_only=True)
    config = checkpoint.model_config(ckpt)

    def places(value, tree, path=""):  # every path in the checkpoint's settings that holds ``value``
        if isinstance(tree, dict):
            return [p for key, sub in tree.items() for p in places(value, sub, f"{path}/{key}")]
        if isinstance(tree, list | tuple):
            return [p for i, sub in enumerate(tree) for p in places(value, sub, f"{path}/{i}")]
        return [path] if type(tree) is type(value) and tree == value else []

    settings = {k: v for k, v in ckpt.items() if k not in ("state_dict", "optimizer", "rng", "progress")}
    for name in ("t_in", "horizon", "rate_hz", "d", "layers", "heads", "graph_layers", "loop_closure"):
        found = [p for p in places(getattr(config, name), settings) if p.endswith(f"/{name}")]
        assert len(found) == 1, (name, found)
    assert places(config.mjcf[0], settings) == ["/data/files/0/config_mjcf/0"]  # the nominal MJCF once, with the file's configurations


def test_eval_writes_metrics_and_plots(run6):
    proc = run_cli("eval", run6)
    assert proc.returncode == 0, proc.stderr
    assert "ee_rmse_mm" in proc.stdout and "Euclidean" in proc.stdout  # each metric is printed with its definition
    out = run6 / "eval-test"
    metrics = json.loads((out / "metrics.json").read_text())
    for key in (
        "ee_rmse_mm",
        "ee_mae_mm",
        "ee_rmse_by_step_mm",
        "joint_pos_rmse_mm",
        "joint_angle_rmse_deg",
        "loop_violation_mm",
        "smoothness_hf_ratio",
        "physics_residual",
        "parameters",
        "latency_ms",
    ):
        assert key in metrics and key in metrics["definitions"], key
    assert len(metrics["ee_rmse_by_step_mm"]) == 10 and metrics["ee_mae_mm"] <= metrics["ee_rmse_mm"]
    assert metrics["physics_residual_true"] < 1e-6 < metrics["physics_residual"]
    for png in ("ee_trajectory_3d.png", "ee_xyz_time.png", "joint_error_box.png", "error_vs_horizon.png"):
        assert (out / png).stat().st_size > 5000, png


def test_predictor_predicts_from_raw_measurements(run6, data6):
    predictor = hybridmech.load_predictor(run6)
    assert predictor.horizon == 10 and predictor.joint_names[0] == "base_yaw"
    with open_dataset(data6) as ds:
        row = int(np.flatnonzero(ds.split("test"))[0])
        ep = ds.episode(row, ["q", "qd", "tau", "q_exact", "ee_pos"])
    t = 100  # the present, in 100 Hz frames
    window = {k: ep[k][(t - 19) * 10 : t * 10 + 1 : 10] for k in ("q", "qd", "tau")}
    future = predictor.predict(window["q"], window["qd"], window["tau"])
    truth = ep["q_exact"][(t + 1) * 10 : (t + 11) * 10 : 10]
    assert future.shape == (10, 6)
    assert np.abs(future - truth).max() < 0.05  # radians: a forecast, not noise
    ee = predictor.fk(future)
    assert ee.shape == (10, 3) and np.linalg.norm(ee - ep["ee_pos"][(t + 1) * 10 : (t + 11) * 10 : 10], axis=1).max() < 0.05


def _weights(path):
    return torch.load(path, weights_only=True)["state_dict"]


@pytest.mark.slow
def test_resume_after_kill_gives_the_same_result(data6, tiny_recipe, tmp_path):
    recipe = tmp_path / "resume.toml"
    recipe.write_text(tiny_recipe.read_text().replace("epochs = 2", "epochs = 3\ncheckpoint_every_s = 0.0"))
    args = ["train", data6, "--model", "full", "--recipe", recipe, "--seed", "7"]
    whole = run_cli(*args, "--out", tmp_path / "whole")
    assert whole.returncode == 0, whole.stderr

    killed = tmp_path / "killed"
    proc = subprocess.Popen(
        [sys.executable, "-m", "hybridmech", *map(str, args), "--out", str(killed)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.time() + 300
    caught = False
    while time.time() < deadline and proc.poll() is None:
        try:
            progress = torch.load(killed / "last.pt", weights_only=True)["progress"]
        except Exception:  # not written yet
            time.sleep(0.02)
            continue
        if progress["epoch"] >= 1 and progress["batch"] > 0:  # in the middle of the second epoch
            os.kill(proc.pid, signal.SIGKILL)
            caught = True
            break
        time.sleep(0.02)
    proc.wait()
    assert caught, "the run finished before it could be killed mid-epoch"
    resumed = run_cli("train", data6, "--out", killed, "--resume")
    assert resumed.returncode == 0, resumed.stderr
    a, b = _weights(tmp_path / "whole" / "last.pt"), _weights(killed / "last.pt")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    history = lambda run: [(h["epoch"], h["val_ee_rmse_mm"]) for h in map(json.loads, (run / "metrics.jsonl").read_text().splitlines())]  # noqa: E731
    assert history(tmp_path / "whole") == history(killed)


def test_misspelt_model_argument_is_refused_in_one_line(data6, tiny_recipe, tmp_path):
    recipe = tmp_path / "bad.toml"
    recipe.write_text(tiny_recipe.read_text().replace("[models.transformer]\n", "[models.transformer]\nlayerz = 1\n"))
    proc = run_cli("train", data6, "--model", "transformer", "--recipe", recipe, "--out", tmp_path / "r")
    assert_one_line_error(proc, "layerz", "[models.transformer]", "layers, heads")
    assert not (tmp_path / "r").exists()


def test_wrong_type_in_a_recipe_is_refused_in_one_line(data6, tiny_recipe, tmp_path):
    recipe = tmp_path / "bad.toml"
    recipe.write_text(tiny_recipe.read_text().replace("epochs = 2", 'epochs = "two"'))
    assert_one_line_error(run_cli("train", data6, "--model", "lstm", "--recipe", recipe, "--out", tmp_path / "r"), "epochs", "[train]")


def test_unknown_model_lists_the_valid_ones(data6):
    assert_one_line_error(run_cli("train", data6, "--model", "gpt"), "unknown model", "full", "lstm", "constant-velocity")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_cuda_without_cuda(data6, tmp_path):
    assert_one_line_error(run_cli("train", data6, "--model", "lstm", "--device", "cuda", "--out", tmp_path / "r"), "cuda", "not available")


def test_eval_on_other_joints_fails(run6, data10):
    assert_one_line_error(run_cli("eval", run6, "--data", data10), "joints", "differ")


def test_corrupt_checkpoint(run6, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(run6, broken)
    data = (broken / "best.pt").read_bytes()
    (broken / "best.pt").write_bytes(data[: len(data) // 2])
    assert_one_line_error(run_cli("eval", broken), "corrupt")


def test_existing_run_needs_resume(run6, data6, tiny_recipe):
    assert_one_line_error(run_cli("train", data6, "--model", "full", "--recipe", tiny_recipe, "--out", run6), "already holds a run", "--resume")


def test_nan_loss_stops_with_a_clear_message_and_keeps_the_checkpoint(data6, tiny_recipe, tmp_path):
    recipe = tmp_path / "explode.toml"
    recipe.write_text(
        tiny_recipe.read_text()
        .replace("lr = 2e-3", "lr = 1e30")
        .replace("warmup_steps = 5", "warmup_steps = 1\ngrad_clip = 0.0\ncheckpoint_every_s = 0.0")
    )
    proc = run_cli("train", data6, "--model", "lstm", "--recipe", recipe, "--out", tmp_path / "r")
    assert_one_line_error(proc, "diverged", "last.pt")
    assert (tmp_path / "r" / "last.pt").is_file()
    weights = _weights(tmp_path / "r" / "last.pt")
    assert all(torch.isfinite(w).all() for w in weights.values())


def test_resume_checks_what_it_resumes(data6, data10, tiny_recipe, tmp_path):
    """--resume continues the run's own configuration on the run's own, unchanged data: other
    data, a flag that changes the run, or a dataset regenerated at the same path are refused."""
    data = tmp_path / "d.h5"
    shutil.copy(data6, data)
    out = tmp_path / "run"
    first = run_cli("train", data, "--model", "linear", "--recipe", tiny_recipe, "--epochs", "1", "--out", out)
    assert first.returncode == 0, first.stderr
    assert_one_line_error(run_cli("train", data10, "--out", out, "--resume"), "was trained on", str(data))
    assert_one_line_error(run_cli("train", data, "--out", out, "--resume", "--epochs", "3"), "epochs = 1", "gives 3")
    assert_one_line_error(run_cli("train", data, "--out", out, "--resume", "--model", "lstm"), "model = 'linear'")
    same = run_cli("train", data, "--out", out, "--resume", "--epochs", "1", "--device", "cpu")  # matching flags are fine
    assert same.returncode == 0, same.stderr
    shutil.copy(data10, data)  # another dataset in the run's file
    assert_one_line_error(run_cli("train", data, "--out", out, "--resume"), "has changed", "fingerprint")


def test_a_dataset_given_twice_is_refused(data6, tmp_path):
    assert_one_line_error(run_cli("train", data6, data6, "--model", "linear", "--out", tmp_path / "r"), "given twice")


def test_a_piped_train_prints_progress_and_tensorboard_gets_every_step_and_the_recipe(data6, tiny_recipe, tmp_path):
    """Under a pipe (a log, a CI job) train prints progress lines on stderr as it goes; TensorBoard
    gets the loss of every step and the run's configuration as hparams, beside the epoch scalars."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.hparams import plugin_data_pb2

    out = tmp_path / "run"
    env = {**os.environ, "HYBRIDMECH_PROGRESS_EVERY_S": "0"}
    proc = run_cli("train", data6, "--model", "linear", "--recipe", tiny_recipe, "--logger", "tensorboard", "--out", out, env=env)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("train: batches ")]
    assert lines and all("epoch " in line and "loss " in line and "elapsed" in line for line in lines), proc.stderr
    steps = [json.loads(line) for line in (out / "steps.jsonl").read_text().splitlines()]
    events = EventAccumulator(str(out / "tensorboard"), size_guidance={"scalars": 0}).Reload()
    logged = events.Scalars("train/step_loss")
    assert [e.step for e in logged] == [s["step"] for s in steps]
    assert np.allclose([e.value for e in logged], [s["loss"] for s in steps], rtol=1e-6)
    assert len(events.Scalars("val_ee_rmse_mm")) == 2  # and one point per epoch, as before
    content = events.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"]).session_start_info
    assert start.hparams["model"].string_value == "linear" and start.hparams["spec.horizon"].number_value == 10
    assert start.hparams["lr"].number_value == pytest.approx(2e-3)
