"""Suite mechanics on tiny settings: the leakage guard, the result-file header, a small ablation,
the strict settings files."""

import json
import statistics
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from hybridmech.bench import Result, write
from hybridmech.bench.cells import Budget, train_all
from hybridmech.bench.common import dataset
from hybridmech.bench.disturbance import LeakageError, assert_unseen
from hybridmech.bench.settings import SETTINGS, AblationSettings, Data, GenSettings, LoaderSettings, TestFile, load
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


def _tiny_ablation(**overrides) -> AblationSettings:
    settings = {
        "models": ("zero-velocity", "constant-velocity", "linear"),
        "horizons": (10, 25),
        "seeds_per_horizon": (2, 1),
        "commanded_horizons": (),
        "scarce_episodes": (4, 100),
        "scarce_horizon": 10,
        "scarce_seeds": 1,
        "workers": 1,
        "bootstrap": 200,
        "data": Data(**TINY_DATA),
        "test": TestFile(episodes=4, duration_s=2.0, seed=5, skip_s=0.5),
        "budget": Budget(**TINY_BUDGET),
    }
    return AblationSettings(**(settings | overrides))


def test_tiny_ablation_end_to_end(tmp_path):
    from hybridmech.bench import ablation, summary

    settings = _tiny_ablation()
    result = ablation.run(settings, out=tmp_path, quick=True)
    write(result, tmp_path, quick=True)
    caption, rows = next(iter(result.tables.items()))
    assert "per frame" in caption and "after the first 0.5 s" in caption and "bootstrap over" in caption
    assert [(r["H"], r["model"]) for r in rows] == [(H, m) for H in (10, 25) for m in settings.models]
    rows = result.data["summary"]["ablation"]
    by = {(r["model"], r["horizon"]): r for r in rows}
    assert by[("zero-velocity", 10)]["ee_rmse_mm"] > by[("constant-velocity", 10)]["ee_rmse_mm"]  # the task is not trivial
    assert by[("linear", 25)]["ee_rmse_mm"] > by[("linear", 10)]["ee_rmse_mm"]  # further ahead is harder
    for r in rows:
        assert r["ee_rmse_ci"][0] <= r["ee_rmse_mm"] <= r["ee_rmse_ci"][1] and r["track"] == "forecast"
    assert by[("linear", 10)]["seeds"] == 2 and by[("linear", 25)]["seeds"] == 1
    assert by[("linear", 10)]["stopped"] in ("patience", "max_steps") and by[("zero-velocity", 10)]["stopped"] is None
    paired = result.data["summary"]["paired"]  # of the five pairs only linear − constant-velocity is in this run, at each horizon
    assert [(p["a"], p["b"], p["horizon"]) for p in paired] == [("linear", "constant-velocity", 10), ("linear", "constant-velocity", 25)]
    p10 = paired[0]
    assert p10["diff_mm"] == pytest.approx(np.mean(by[("linear", 10)]["per_seed_rmse_mm"]) - by[("constant-velocity", 10)]["ee_rmse_mm"])
    assert p10["ci"][0] <= p10["diff_mm"] <= p10["ci"][1]
    scarce = {r["episodes"]: r for r in result.data["summary"]["data_scarce"]}
    assert set(scarce) == {4, 100} and scarce[100]["ee_rmse_mm"] == by[("linear", 10)]["per_seed_rmse_mm"][0]  # all of it: the H = 10 cell
    for plot in result.plots:
        assert (tmp_path / plot).stat().st_size > 1000
    summary.update(tmp_path / "summary.json", result)
    written = json.loads((tmp_path / "summary.json").read_text())
    assert set(written) >= {"ablation", "paired", "data_scarce"} and written["ablation"] == json.loads(json.dumps(rows))
    readme = tmp_path / "README.md"
    readme.write_text(f"intro\n{summary.BEGIN}\nstale\n{summary.END}\nrest\n")
    summary.rewrite_readme(tmp_path / "summary.json", readme)
    text = readme.read_text()
    assert "stale" not in text and text.startswith("intro\n") and text.endswith("rest\n")
    assert "| model | H = 10 forecast | H = 25 forecast | seeds | lr |" in text
    assert f"| linear | {by[('linear', 10)]['ee_rmse_mm']:.3f} [" in text and "| 2/1 | 0.001 |" in text
    again = ablation.run(settings, out=tmp_path, quick=True)  # cached cells and evaluations: identical numbers
    assert again.data["summary"] == result.data["summary"]


def test_one_published_cell_reproduces_in_a_fresh_work_folder(tmp_path, monkeypatch):
    from hybridmech.bench import ablation

    settings = _tiny_ablation(horizons=(10,), seeds_per_horizon=(1,), scarce_episodes=())
    first = {r["model"]: r for r in ablation.run(settings, out=tmp_path, quick=True).data["summary"]["ablation"]}
    monkeypatch.setenv("HYBRIDMECH_BENCH_WORK", str(tmp_path / "elsewhere"))
    (cell,) = first["linear"]["cells"]
    again = ablation.run(settings, out=tmp_path, quick=True, only=cell).data["summary"]["ablation"]
    assert [r["model"] for r in again] == ["linear"] and again[0]["ee_rmse_mm"] == first["linear"]["ee_rmse_mm"]  # deterministic training
    with pytest.raises(UserError, match="'nope' is no cell name"):
        ablation.run(settings, out=tmp_path, quick=True, only="nope")
    with pytest.raises(UserError, match="no cell 'linear-h50-forecast-s0-lr0.001' in these settings"):
        ablation.run(settings, out=tmp_path, quick=True, only="linear-h50-forecast-s0-lr0.001")


def test_an_interrupted_cell_resumes_from_its_last_checkpoint():
    from hybridmech.bench import cells

    data = dataset("nominal", episodes=TINY_DATA["episodes"], duration_s=TINY_DATA["duration_s"], seed=TINY_DATA["seed"])
    budget = Budget(**(TINY_BUDGET | {"max_epochs": 3, "patience": 3}))
    cell = cells.Cell("linear", 10, 7, 1e-3)
    done = cells.train_cell((cell, budget, data))
    run = Path(done["run"])
    (run / "summary.json").unlink()  # killed after its last epoch's checkpoint, before the summary
    again = cells.train_cell((cell, budget, data))
    assert again["resumed"] and not again["cached"] and again["best_val_ee_rmse_mm"] == done["best_val_ee_rmse_mm"]
    assert cells.train_cell((cell, budget, data))["cached"]


def test_all_runs_every_suite_and_every_suite_has_both_forms():
    from hybridmech.bench import _suites

    assert list(_suites()) == ["gen", "loader", "train", "ablation", "disturbance", "physics", "latency"] == list(SETTINGS)
    for name in _suites():
        assert isinstance(load(name, quick=True), SETTINGS[name]) and isinstance(load(name, quick=False), SETTINGS[name])
    full = load("ablation", quick=False)
    assert dict(zip(full.horizons, full.seeds_per_horizon, strict=True)) == {10: 3, 25: 3, 50: 5}  # issue #19's matrix
    assert full.commanded_horizons == (50,) and len(full.scarce_episodes) >= 3 and len(full.budget.lrs) >= 3
    from hybridmech.learn.model_config import NAMES

    assert full.models == NAMES and load("ablation", quick=True).horizons == full.horizons  # every registry model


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
    nested = _misspelt(tmp_path, "ablation", "warmup_steps = 20", "warmup_stepz = 20")
    with pytest.raises(UserError, match=r"\[quick\] \[budget\]: unknown key 'warmup_stepz'; known keys are recipe, batch_size"):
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


def test_the_cli_refuses_a_cell_outside_the_ablation_or_a_malformed_one_in_one_line(tmp_path):
    for args, message in (
        (["gen", "--cell", "full-h10-forecast-s0-lr0.001"], "reproduces one cell of the ablation suite"),
        (["ablation", "--cell", "full-h10"], "'full-h10' is no cell name"),
    ):
        done = subprocess.run([sys.executable, "-m", "hybridmech", "bench", *args, "--out", str(tmp_path)], capture_output=True, text=True)
        lines = done.stderr.strip().splitlines()
        assert done.returncode != 0 and len(lines) == 1 and message in lines[0] and "Traceback" not in done.stderr
    assert not list(tmp_path.iterdir())  # nothing written


def test_an_unknown_suite_is_refused_with_the_choices():
    from hybridmech.bench import run

    with pytest.raises(UserError, match="unknown benchmark suite 'genn'; choose one of: gen, loader"):
        run("genn", quick=True, out=Path("unused"))


def test_tiny_loader_suite_measures_both_paths_and_memory_per_size(tmp_path):
    from hybridmech.bench import loader

    settings = LoaderSettings(
        episodes=6, duration_s=1.5, sizes=(1, 2), models=("linear",), steps=4, rounds=2, memory_model="linear", memory_steps=5, min_round_s=0
    )
    result = loader.run(settings, out=tmp_path, quick=True)
    r = result.data["overhead"]["linear"]
    assert r["step_s_loader"] > 0 and r["step_s_in_memory"] > 0 and r["steps"] == 4
    assert len(r["round_ratios"]) == 2 and r["ratio"] == statistics.median(r["round_ratios"])  # the median round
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

    settings = TrainSpeedSettings(
        episodes=6, duration_s=3.0, models=("linear", "st"), paper_models=(), steps=2, rounds=1, batch_size=32, min_round_s=0
    )
    result = train_speed.run(settings, out=tmp_path, quick=True)
    for name in ("linear", "st"):
        cell = result.data[f"{name}@cpu-small"]
        assert cell["in_memory"]["data_path"] == "memory" and cell["lazy"]["data_path"] == "lazy"
        for path in cell.values():
            assert path["windows_per_s"] > 0 and path["ratio"] == path["round_ratios"][0] and path["steps"] == 2
            assert path["peak_rss_mb"] > 50  # a real process with torch in it
    assert "linear" in result.summary and "st" in result.summary


@pytest.mark.slow
def test_tiny_physics_suite_sweeps_lambda_on_its_own_cells(tmp_path):
    """The physics suite compares st-dgcn with full and sweeps full's λ2: the recipe's value is the
    ablation's own cell, every other value a cell of its own trained with that weight."""

    from hybridmech.bench import physics
    from hybridmech.bench.cells import Cell
    from hybridmech.bench.settings import PhysicsSettings

    settings = PhysicsSettings(
        models=("st-dgcn", "full"), seeds=(0,), workers=1, lambda_phy=(0.0, 0.5), data=Data(**TINY_DATA), budget=Budget(**TINY_BUDGET)
    )
    result = physics.run(settings, out=tmp_path, quick=True)
    write(result, tmp_path, quick=True)
    sweep = result.data["lambda_phy"]
    assert [p["lambda_phy"] for p in sweep] == [0.0, 0.5]
    assert sweep[1]["cell"] == "full-h10-forecast-s0-lr0.001" and sweep[0]["cell"] == "full-h10-forecast-s0-lr0.001-phy0"
    assert Cell.parse(sweep[0]["cell"]).lambda_phy == 0.0 and Cell.parse(sweep[1]["cell"]).lambda_phy is None
    assert sweep[1]["test_ee_rmse_mm"] == pytest.approx(result.data["models"]["full"]["ee_rmse_mm"])  # the same cell
    assert sweep[0]["test_ee_rmse_mm"] != sweep[1]["test_ee_rmse_mm"]  # a different weight trains a different model
    (run,) = Path(result.data["models"]["full"]["runs"][0]).parent.glob("full-h10-forecast-s0-lr0.001-phy0-*")
    assert json.loads((run / "config.json").read_text())["lambda_phy"] == 0.0
    assert "λ2 sweep of full" in (tmp_path / "physics.md").read_text() and (tmp_path / "physics_lambda.png").stat().st_size > 1000
