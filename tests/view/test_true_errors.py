"""True errors everywhere: ``report``, ``render --run`` and ``load_predictor`` measure a perturbed
configuration's episode with that configuration's own kinematics, and agree with ``eval``."""

import re

import numpy as np
import pytest

import hybridmech
from hybridmech.data import open_dataset
from hybridmech.learn.evaluate import evaluate_run
from tests.helpers.cli import run_cli


@pytest.fixture(scope="module")
def perturbed_run(tmp_path_factory):
    """Five 2 s episodes (one per configuration: episode i runs configuration i % 5) and a linear
    model trained on them for one epoch; the test split's episode runs a perturbed configuration."""
    root = tmp_path_factory.mktemp("true-errors")
    data = root / "dof6.h5"
    proc = run_cli("gen", "--dof", "6", "--episodes", "5", "--duration", "2", "--workers", "1", "--out", data)
    assert proc.returncode == 0, proc.stderr
    run = root / "run"
    proc = run_cli("train", data, "--model", "linear", "--epochs", "1", "--device", "cpu", "--out", run)
    assert proc.returncode == 0, proc.stderr
    with open_dataset(data) as ds:
        row = int(np.flatnonzero(ds.split("test"))[0])
        config = int(ds.episodes.config[row])
        perturbations = ds.config_attrs(config)["perturbations"]
        alone = int((ds.episodes.config == config).sum()) == 1
    assert config != 0 and perturbations and alone, "the seed's test episode should run a perturbed configuration of its own"
    return data, run, row, config


def test_report_prints_the_error_eval_gives_for_the_episode(perturbed_run, tmp_path):
    data, run, row, config = perturbed_run
    metrics = evaluate_run(run, [str(data)], split=f"config:{config}", out=tmp_path / "eval")
    proc = run_cli("report", run, "--out", tmp_path / "report.html")
    assert proc.returncode == 0, proc.stderr
    found = re.search(r"configuration (\d+), its own kinematics, all (\d+) windows.*?mean ([\d.]+) mm, RMSE ([\d.]+) mm", proc.stdout)
    assert found, proc.stdout
    assert int(found[1]) == config and int(found[2]) == metrics["windows"]
    assert float(found[3]) == pytest.approx(metrics["ee_mae_mm"], rel=0.01)
    assert float(found[4]) == pytest.approx(metrics["ee_rmse_mm"], rel=0.01)


def test_render_and_the_predictor_use_the_configuration_kinematics(perturbed_run, tmp_path):
    data, run, row, config = perturbed_run
    metrics = evaluate_run(run, [str(data)], split=f"config:{config}", out=tmp_path / "eval")
    predictor = hybridmech.load_predictor(run)
    errors = predictor.episode_errors(data, row)
    assert errors["config"] == config and errors["windows"] == metrics["windows"]
    assert errors["ee_mae_mm"] == pytest.approx(metrics["ee_mae_mm"], rel=1e-3)

    proc = run_cli("render", data, "--episode", row, "--run", run, "--out", tmp_path / "ep.gif", "--fps", "10", "--width", "64", "--height", "48")
    assert proc.returncode == 0, proc.stderr
    found = re.search(r"all \d+ windows, as eval computes it\): mean ([\d.]+) mm", proc.stdout)
    assert found and float(found[1]) == pytest.approx(metrics["ee_mae_mm"], rel=0.01), proc.stdout
    clip = re.search(r"averaged over \d+ frames: ([\d.]+) mm", proc.stdout)
    assert clip and float(clip[1]) < 3 * metrics["ee_mae_mm"], proc.stdout  # the overlay's frames: no nominal-kinematics offset

    # the nominal kinematics at the true angles are millimetres off on this configuration; its own are exact
    with open_dataset(data) as ds:
        ep = ds.episode(row, ["q_exact", "ee_pos"])
        mjcf = ds.config_mjcf(config)
    own = np.linalg.norm(predictor.fk(ep["q_exact"], config=mjcf) - ep["ee_pos"], axis=-1).max()
    nominal = np.linalg.norm(predictor.fk(ep["q_exact"]) - ep["ee_pos"], axis=-1).mean()
    assert own < 1e-9 and nominal > 1e-3
    assert np.allclose(predictor.fk(ep["q_exact"][:5], config=config), ep["ee_pos"][:5], atol=1e-9)  # by index into the training file


def test_predict_takes_batches(perturbed_run):
    data, run, row, _ = perturbed_run
    predictor = hybridmech.load_predictor(run)
    T, step = predictor.t_in, 10  # 100 Hz from the 1 kHz log
    with open_dataset(data) as ds:
        ep = ds.episode(row, ["q", "qd", "tau"])
    windows = [slice(s, s + (T - 1) * step + 1, step) for s in (0, 50, 300)]
    q, qd, tau = (np.stack([ep[name][w] for w in windows]) for name in ("q", "qd", "tau"))
    batch = predictor.predict(q, qd, tau)
    assert batch.shape == (3, predictor.horizon, q.shape[-1])
    for i in range(3):
        np.testing.assert_allclose(batch[i], predictor.predict(q[i], qd[i], tau[i]), atol=1e-6)
