"""Suite mechanics on tiny settings: the leakage guard, the result-file header, a small ablation,
the strict settings files."""

import dataclasses
import json
import subprocess
import sys
from pathlib import Path

import pytest

from hybridmech.bench import Result, write
from hybridmech.bench.common import Budget, dataset, train_all
from hybridmech.bench.disturbance import LeakageError, assert_unseen, perturbations
from hybridmech.bench.settings import SETTINGS, AblationSettings, Data, GenSettings, LoaderSettings, load
from hybridmech.core.errors import UserError

from .conftest import TINY_BUDGET, TINY_DATA


def _trivial_run(data):
    return train_all(["zero-velocity"], [0], Budget(**TINY_BUDGET), data, workers=1)[("zero-velocity", 0)]


def test_leakage_guard_fires_when_a_test_structure_was_trained_on():
    leaky_train = dataset("leaky-train", episodes=10, duration_s=1.5, seed=1, configurations=2, variants=[("payload=0.3",)])
    test = dataset("leaky-test", episodes=4, duration_s=1.5, seed=2, configurations=2, variants=[("payload=0.3",)])
    run = _trivial_run(leaky_train)
    with pytest.raises(LeakageError, match="appear in its training data"):
        assert_unseen(run, test, [1])


def test_leakage_guard_passes_for_nominal_training():
    train = dataset("clean-train", episodes=10, duration_s=1.5, seed=1)
    test = dataset("clean-test", episodes=4, duration_s=1.5, seed=2, configurations=2, variants=[("payload=0.3",)])
    assert_unseen(_trivial_run(train), test, [1])
    with pytest.raises(LeakageError):  # but the nominal configuration 0 of the test file was seen
        assert_unseen(_trivial_run(train), test, [0, 1])


def test_disturbance_grid_has_every_grade():
    grid = dataclasses.replace(
        load("disturbance", quick=True), link_pct=(1, 2, 5), range_pct=(10, 25, 50), payload_pct=(10, 25, 50), passive_joint="elbow_p"
    )
    tests, meta = perturbations(6, grid, None)
    families = [t["family"] for t in tests]
    assert families.count("link") == 6 and families.count("range") == 3 and families.count("payload") == 3 and families.count("combined") == 3
    assert meta["link"] == "coupler" and meta["moving_mass_kg"] > 1
    assert tests[-1]["perturb"] == ["link:coupler=1.05", "range:elbow_p=0.5", f"payload={meta['moving_mass_kg'] * 0.5:.4g}"]


def test_result_files_start_with_command_versions_and_machine(tmp_path, monkeypatch):
    monkeypatch.setattr("sys.argv", ["hybridmech", "bench", "demo", "--quick"])
    write(Result("demo", "a summary", {"caption": [{"a": 1}]}, {"x": 1}, []), tmp_path, quick=True)
    header = json.loads((tmp_path / "demo.json").read_text())
    assert header["command"] == "hybridmech bench demo --quick"
    for key in ("cpu", "cores", "gpu", "python", "torch", "mujoco", "numpy", "hybridmech"):
        assert key in header["machine"]
    md = (tmp_path / "demo.md").read_text().splitlines()
    assert md[2] == "Command: `hybridmech bench demo --quick`"
    assert md[4].startswith("Machine: cpu ") and "torch" in md[4] and "mujoco" in md[4]


def test_tiny_ablation_end_to_end(tmp_path):
    from hybridmech.bench import ablation

    settings = AblationSettings(
        models=("zero-velocity", "constant-velocity", "linear"),
        seeds=(0, 1),
        workers=1,
        bootstrap=200,
        data=Data(**TINY_DATA),
        budget=Budget(**TINY_BUDGET),
    )
    result = ablation.run(settings, out=tmp_path, quick=True)
    write(result, tmp_path, quick=True)
    caption, rows = next(iter(result.tables.items()))
    assert "per frame" in caption and "k = 1..10" in caption and "bootstrap over the" in caption
    assert [r["model"] for r in rows] == list(settings.models)
    assert all(r["paper RMSE / MAE [mm]"] == "—" for r in rows)
    models = result.data["models"]
    assert models["zero-velocity"]["rmse"] > models["constant-velocity"]["rmse"]  # the task is not trivial
    assert models["linear"]["rmse_ci"][0] <= models["linear"]["rmse"] <= models["linear"]["rmse_ci"][1]
    (paired,) = result.data["paired"]  # of the five pairs only linear − constant-velocity is in this run
    assert (paired["a"], paired["b"]) == ("linear", "constant-velocity")
    assert paired["diff_mm"] == pytest.approx(models["linear"]["rmse"] - models["constant-velocity"]["rmse"])
    assert paired["ci"][0] <= paired["diff_mm"] <= paired["ci"][1]
    for plot in result.plots:
        assert (tmp_path / plot).stat().st_size > 1000
    again = ablation.run(settings, out=tmp_path, quick=True)  # cached runs: identical numbers
    assert again.data["models"]["linear"]["rmse"] == models["linear"]["rmse"]


def test_all_runs_every_suite_and_every_suite_has_both_forms():
    from hybridmech.bench import _suites

    assert list(_suites()) == ["gen", "loader", "train", "ablation", "disturbance", "physics", "latency"] == list(SETTINGS)
    for name in _suites():
        assert isinstance(load(name, quick=True), SETTINGS[name]) and isinstance(load(name, quick=False), SETTINGS[name])
    ablation = load("ablation", quick=True)
    assert len(ablation.seeds) >= 3 and len(load("ablation", quick=False).seeds) == 5
    assert ablation.budget == Budget(epochs=2) and ablation.data == Data(episodes=100, duration_s=3.0, seed=11, dof=6)


def _misspelt(tmp_path: Path, suite: str, old: str, new: str) -> Path:
    shipped = Path(__file__).resolve().parents[2] / "benchmarks" / f"{suite}.toml"
    text = shipped.read_text()
    assert old in text
    path = tmp_path / f"my-{suite}.toml"
    path.write_text(text.replace(old, new, 1))
    return path


def test_a_misspelt_key_in_a_settings_file_is_refused_in_one_line(tmp_path):
    path = _misspelt(tmp_path, "gen", "\nrepeats = 3", "\nrepeatz = 3")  # the first table of gen.toml is [full]
    with pytest.raises(UserError, match=r"\[full\]: unknown key 'repeatz'; known keys are dofs, episodes, duration_s"):
        load(str(path), quick=False)
    assert load(str(path), quick=True) == load("gen", quick=True)  # [quick] is untouched
    nested = _misspelt(tmp_path, "ablation", "warmup_steps = 10", "warmup_stepz = 10")
    with pytest.raises(UserError, match=r"\[quick\] \[budget\]: unknown key 'warmup_stepz'; known keys are recipe, epochs"):
        load(str(nested), quick=True)
    wrong_type = _misspelt(tmp_path, "loader", "\nsteps = 20", '\nsteps = "20"')
    with pytest.raises(UserError, match="steps must be a int"):
        load(str(wrong_type), quick=False)
    top = _misspelt(tmp_path, "latency", "description =", "descripton =")
    with pytest.raises(UserError, match="unknown key 'descripton'; known keys are name, description, quick, full"):
        load(str(top), quick=True)


def test_the_cli_refuses_a_misspelt_settings_file_in_one_line_before_running(tmp_path):
    path = _misspelt(tmp_path, "gen", "\nrepeats = 3", "\nrepeatz = 3")
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "hybridmech", "bench", str(path), "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown key 'repeatz'" in lines[0] and str(path) in lines[0]
    assert not out.exists()  # refused before anything ran


def test_an_unknown_suite_is_refused_with_the_choices():
    from hybridmech.bench import run

    with pytest.raises(UserError, match="unknown benchmark suite 'genn'; choose one of: gen, loader"):
        run("genn", quick=True, out=Path("unused"))


def test_tiny_loader_suite_measures_both_paths_and_memory_per_size(tmp_path):
    from hybridmech.bench import loader

    settings = LoaderSettings(episodes=6, duration_s=1.5, sizes=(1, 2), models=("linear",), steps=4, rounds=1, memory_model="linear", memory_steps=5)
    result = loader.run(settings, out=tmp_path, quick=True)
    r = result.data["overhead"]["linear"]
    assert r["step_s_loader"] > 0 and r["step_s_in_memory"] > 0 and r["ratio"] == r["step_s_loader"] / r["step_s_in_memory"]
    memory = result.data["memory"]
    assert set(memory) == {"1", "2"} and memory["2"]["train_windows"] > memory["1"]["train_windows"]
    assert all(m["steps"] == 5 and m["peak_rss_mb"] > 50 for m in memory.values())  # a real process with torch in it
    assert "linear" in result.summary and "2× larger" in result.summary


def test_tiny_gen_suite_reports_both_baselines_from_the_runs_it_keeps(tmp_path):
    from hybridmech.bench import gen

    settings = GenSettings(dofs=(6,), episodes=4, duration_s=2.0, chunk_episodes=2, repeats=1, bare_s=0.05, default_run=False)
    result = gen.run(settings, out=tmp_path, quick=True)
    r = result.data["dof6"]
    assert r["sim_steps"] == 4 * 2000 and r["gen_runs_steps_per_s"] == [r["gen_steps_per_s"]]
    assert len(r["bare_runs_steps_per_s"]) == len(r["bare_profiler_off_runs_steps_per_s"]) == 5
    assert r["bare_steps_per_s"] == max(r["bare_runs_steps_per_s"]) and r["ratio"] == r["gen_steps_per_s"] / r["bare_steps_per_s"]
    assert r["ratio_profiler_off"] == r["gen_steps_per_s"] / r["bare_profiler_off_steps_per_s"]
    assert "dof6:" in result.summary and "profiler off in both" in result.summary


def test_tiny_train_suite_times_every_path_in_fresh_processes(tmp_path):
    from hybridmech.bench import train_speed
    from hybridmech.bench.settings import TrainSpeedSettings

    settings = TrainSpeedSettings(episodes=6, duration_s=3.0, models=("linear", "st"), paper_models=(), steps=2, rounds=1, batch_size=32)
    result = train_speed.run(settings, out=tmp_path, quick=True)
    for name in ("linear", "st"):
        cell = result.data[f"{name}@cpu-small"]
        assert cell["in_memory"]["data_path"] == "WindowCache" and cell["lazy"]["data_path"] == "WindowStream"
        for path in cell.values():
            assert path["windows_per_s"] > 0 and path["ratio"] == path["step_s_loader"] / path["step_s_in_memory"]
            assert path["peak_rss_mb"] > 50  # a real process with torch in it
    assert "linear" in result.summary and "st" in result.summary
