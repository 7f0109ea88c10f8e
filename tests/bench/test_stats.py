"""The statistics of the suites: episode sums, the bootstrap over test episodes, the significance rule."""

import numpy as np
import pytest

from hybridmech.bench.common import boot_stats, bootstrap_ci, episode_sums, resamples, rmse_mae, significant_best


def test_episode_sums_give_pooled_rmse_and_mae():
    rng = np.random.default_rng(0)
    e = rng.random((50, 10))
    episode = np.repeat(np.arange(5), 10)
    sums = episode_sums(e, episode)
    assert sums.shape == (5, 3)
    rmse, mae = rmse_mae(sums)
    assert rmse == pytest.approx(np.sqrt((e**2).mean()))
    assert mae == pytest.approx(e.mean())


def test_bootstrap_ci_covers_the_mean_and_shrinks_with_more_episodes():
    rng = np.random.default_rng(1)
    few, many = rng.normal(2.0, 1.0, 10), rng.normal(2.0, 1.0, 1000)
    lo, hi = bootstrap_ci(few, n_boot=2000)
    assert lo < few.mean() < hi
    lo2, hi2 = bootstrap_ci(many, n_boot=2000)
    assert lo2 < 2.0 < hi2
    assert hi2 - lo2 < (hi - lo) / 3
    assert bootstrap_ci(few, n_boot=500, seed=4) == bootstrap_ci(few, n_boot=500, seed=4)  # seeded: reproducible


def test_boot_stats_resamples_episodes_not_windows():
    # two episodes, one easy and one hard: the CI over episodes spans both, however many windows each has
    e_easy, e_hard = np.full((1000, 10), 1.0), np.full((1000, 10), 3.0)
    sums = episode_sums(np.concatenate([e_easy, e_hard]), np.repeat([0, 1], 1000))
    stats = boot_stats([sums, sums], resamples(2, 2000))
    assert stats["rmse_ci"][0] == pytest.approx(1.0) and stats["rmse_ci"][1] == pytest.approx(3.0)
    assert stats["rmse_std"] == 0.0  # identical seeds
    assert stats["mae"] == pytest.approx(2.0)


def test_significance_mark_only_where_the_ci_excludes_the_runner_up():
    est = {"a": 1.0, "b": 1.5, "c": 3.0}
    assert significant_best(est, {"a": (0.8, 1.2), "b": (1.3, 1.7), "c": (2, 4)}) == "a"
    assert significant_best(est, {"a": (0.8, 1.6), "b": (1.3, 1.7), "c": (2, 4)}) is None  # b inside a's CI
    assert significant_best({"a": 1.0}, {"a": (0.9, 1.1)}) is None


def test_paired_difference_cancels_what_both_models_share():
    """Episodes of very different difficulty, shared by both models: an unpaired comparison of
    the two CIs could not separate a model whose error is 3 % lower on every episode; the paired
    difference resolves it, and finds nothing between a model and itself."""
    from hybridmech.bench.common import paired_difference

    rng = np.random.default_rng(0)
    difficulty = rng.uniform(0.3, 3.0, size=10)  # per test episode, mm
    seeds = [np.stack([(difficulty * (1 + 0.01 * rng.standard_normal(10))) ** 2 * 100, difficulty * 100, np.full(10, 100.0)], 1) for _ in range(5)]
    better = [s * np.array([0.97**2, 0.97, 1.0]) for s in seeds]  # 3 % lower error on every episode
    same = paired_difference(seeds, seeds, 500)
    assert same["diff_mm"] == 0 and same["ci"] == [0.0, 0.0] and not same["resolved"]
    diff = paired_difference(better, seeds, 500)
    assert diff["resolved"] and diff["ci"][1] < 0 and diff["diff_mm"] < 0
    one = paired_difference(better, seeds[:1], 500)  # a parameter-free model pairs with every seed
    assert one["ci"][1] < 0


def test_a_cell_is_keyed_by_the_code_its_model_depends_on(tmp_path):
    """Editing one model family's code retrains only its cells; editing shared learning code
    retrains all; editing a docstring or a comment retrains none."""
    import shutil
    from pathlib import Path

    import hybridmech.learn
    from hybridmech.bench.common import code_hash

    root = tmp_path / "learn"
    shutil.copytree(Path(hybridmech.learn.__file__).parent, root, ignore=shutil.ignore_patterns("__pycache__"))
    before = {m: code_hash(root, m) for m in ("baselines", "sequence", "spatiotemporal")}
    assert len(set(before.values())) == 3
    # docstrings, comments and formatting are not what a model computes: no key moves
    for path in (root / "models" / "sequence.py", root / "train.py", root / "windows.py"):
        text = path.read_text()
        first = text.index('"""') + 3
        path.write_text(text[:first] + "Reworded. " + text[first:].replace("\n\n\n", "\n\n\n\n", 1) + "\n# a comment\n")
    assert {m: code_hash(root, m) for m in before} == before
    with (root / "models" / "sequence.py").open("a") as f:
        f.write("\nAN_EDIT_OF_LSTM_AND_MAMBA = 1\n")
    after = {m: code_hash(root, m) for m in before}
    assert after["sequence"] != before["sequence"]
    assert after["spatiotemporal"] == before["spatiotemporal"] and after["baselines"] == before["baselines"]
    for edited in (root / "models" / "baselines.py", root / "train.py"):  # imported by every family; shared by all
        with edited.open("a") as f:
            f.write("\nAN_EDIT = 1\n")
        again = {m: code_hash(root, m) for m in before}
        assert all(again[m] != after[m] for m in before), edited.name
        after = again


def test_holm_adjusts_a_family_step_down():
    from hybridmech.bench.common import holm

    assert holm([0.01, 0.04, 0.03, 0.5]) == pytest.approx([0.04, 0.09, 0.09, 0.5])  # 4·0.01, max(3·0.03, ·), 2·0.04 → 0.09 (monotone), 0.5
    assert holm([0.2]) == [0.2] and holm([]) == []
    assert holm([0.6, 0.6]) == [1.0, 1.0]  # capped at 1


def test_paired_difference_gives_a_p_value_that_agrees_with_its_ci():
    from hybridmech.bench.common import paired_difference

    rng = np.random.default_rng(3)
    e = rng.random(1000) + 1.0  # 20 episodes × 50 windows
    episode = np.repeat(np.arange(20), 50)
    same = [episode_sums(e, episode)]
    clearly = paired_difference([episode_sums(e * 1.2, episode)], same, n_boot=2000)
    assert clearly["resolved"] and clearly["p"] == pytest.approx(2 / 2000)  # every draw on one side: the floor of 1 in n_boot
    unclear = paired_difference([episode_sums(rng.random(1000) + 1.0, episode)], same, n_boot=2000)  # another draw of the same errors
    assert not unclear["resolved"] and unclear["p"] > 0.05
