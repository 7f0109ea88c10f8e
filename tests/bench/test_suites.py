"""Suite mechanics on tiny settings: the leakage guard, the result-file header, a small ablation."""

import json

import pytest

from hybridmech.bench import Result, write
from hybridmech.bench.common import Budget, dataset, train_all
from hybridmech.bench.disturbance import LeakageError, assert_unseen, perturbations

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
    tests, meta = perturbations(6, {"link_pct": [1, 2, 5], "range_pct": [10, 25, 50], "payload_pct": [10, 25, 50], "passive_joint": "elbow_p"}, None)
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

    settings = {
        "models": ["zero-velocity", "constant-velocity", "linear"],
        "seeds": [0, 1],
        "workers": 1,
        "bootstrap": 200,
        "data": TINY_DATA,
        "budget": TINY_BUDGET,
    }
    result = ablation.run(settings, out=tmp_path, quick=True)
    write(result, tmp_path, quick=True)
    caption, rows = next(iter(result.tables.items()))
    assert "per frame" in caption and "k = 1..10" in caption and "bootstrap over the" in caption
    assert [r["model"] for r in rows] == settings["models"]
    assert all(r["paper RMSE / MAE [mm]"] == "—" for r in rows)
    models = result.data["models"]
    assert models["zero-velocity"]["rmse"] > models["constant-velocity"]["rmse"]  # the task is not trivial
    assert models["linear"]["rmse_ci"][0] <= models["linear"]["rmse"] <= models["linear"]["rmse_ci"][1]
    for plot in result.plots:
        assert (tmp_path / plot).stat().st_size > 1000
    again = ablation.run(settings, out=tmp_path, quick=True)  # cached runs: identical numbers
    assert again.data["models"]["linear"]["rmse"] == models["linear"]["rmse"]


def test_all_runs_every_suite_and_every_suite_has_both_forms():
    from hybridmech.bench import _suites, settings

    assert list(_suites()) == ["gen", "loader", "ablation", "disturbance", "physics", "latency"]
    for name in _suites():
        assert settings(name, quick=True) and settings(name, quick=False)
    ablation = settings("ablation", quick=True)
    assert len(ablation["seeds"]) >= 3 and len(settings("ablation", quick=False)["seeds"]) == 5


def test_tiny_loader_suite_measures_both_paths_and_memory_per_size(tmp_path):
    from hybridmech.bench import loader

    settings = {
        "episodes": 6,
        "duration_s": 1.5,
        "sizes": [1, 2],
        "models": ["linear"],
        "steps": 4,
        "rounds": 1,
        "memory_model": "linear",
        "memory_steps": 5,
    }
    result = loader.run(settings, out=tmp_path, quick=True)
    r = result.data["overhead"]["linear"]
    assert r["step_s_loader"] > 0 and r["step_s_in_memory"] > 0 and r["ratio"] == r["step_s_loader"] / r["step_s_in_memory"]
    memory = result.data["memory"]
    assert set(memory) == {"1", "2"} and memory["2"]["train_windows"] > memory["1"]["train_windows"]
    assert all(m["steps"] == 5 and m["peak_rss_mb"] > 50 for m in memory.values())  # a real process with torch in it
    assert "linear" in result.summary and "2× larger" in result.summary


def test_tiny_gen_suite_reports_both_baselines_from_the_runs_it_keeps(tmp_path):
    from hybridmech.bench import gen

    settings = {"dofs": [6], "episodes": 4, "duration_s": 2.0, "chunk_episodes": 2, "repeats": 1, "bare_s": 0.05, "default_run": False}
    result = gen.run(settings, out=tmp_path, quick=True)
    r = result.data["dof6"]
    assert r["sim_steps"] == 4 * 2000 and r["gen_runs_steps_per_s"] == [r["gen_steps_per_s"]]
    assert len(r["bare_runs_steps_per_s"]) == len(r["bare_profiler_off_runs_steps_per_s"]) == 5
    assert r["bare_steps_per_s"] == max(r["bare_runs_steps_per_s"]) and r["ratio"] == r["gen_steps_per_s"] / r["bare_steps_per_s"]
    assert r["ratio_profiler_off"] == r["gen_steps_per_s"] / r["bare_profiler_off_steps_per_s"]
    assert "dof6:" in result.summary and "profiler off in both" in result.summary
