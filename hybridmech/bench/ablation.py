"""Ablation beside the paper (seed-paper §V.A, Figs. 3 and 5): every registry model on the same data
with the same tuning budget, several seeds, end-effector RMSE/MAE with a 95 % bootstrap CI over
test episodes, the paper's numbers in their own column, per-joint errors and error vs horizon.

Data: one nominal-structure dataset (the ``disturbance`` suite trains on the same one and reuses
these runs), split by episode 8:1:1. Every learned model gets the recipe's model size and optimizer
with the same overrides (``Budget``): no hyperparameter search for anyone, the same epochs and
windows, the checkpoint chosen on validation EE RMSE; the test split is touched once, at the end.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hybridmech.bench.common import (
    PAPER_FIG3,
    TRIVIAL,
    boot_stats,
    clean,
    dataset,
    episode_sums,
    evaluate_detail,
    fmt_ci,
    paired_difference,
    pool_map,
    pyplot,
    resamples,
    significant_best,
    train_all,
)
from hybridmech.bench.result import Result
from hybridmech.bench.settings import AblationSettings, Data

# the ladder's steps, the external baseline and the trivial one: what the paired tests compare (a − b)
PAIRS = (("st", "transformer"), ("st-dgcn", "st"), ("full", "st-dgcn"), ("full", "lstm"), ("linear", "constant-velocity"))


def nominal_data(data: Data) -> Path:
    """The nominal-structure training dataset (the disturbance and physics suites train on it too)."""
    return dataset("nominal", dof=data.dof, episodes=data.episodes, duration_s=data.duration_s, seed=data.seed)


def _eval_one(task):
    import torch

    torch.set_num_threads(1)
    run, data, split, stride = task
    d = evaluate_detail(Path(run), [Path(data)], split, window_stride=stride)
    return {
        "metrics": d.metrics,
        "sums": episode_sums(d.e, d.episode),
        "episodes": np.unique(d.episode),
        "by_step_sq": (d.e**2).mean(0),
        "by_step_abs": d.e.mean(0),
        "joint_sq": np.array([(d.joint_e[:, :, j][d.mask[:, j]] ** 2).mean() for j in range(d.joint_e.shape[2])]),
        "joint_abs": np.array([d.joint_e[:, :, j][d.mask[:, j]].mean() for j in range(d.joint_e.shape[2])]),
        "joint_box": [d.joint_e[:, :, j][d.mask[:, j]].ravel()[::7] for j in range(d.joint_e.shape[2])],
        "joint_names": d.joint_names,
        "windows": len(d.e),
        "horizon": d.e.shape[1],
        "rate_hz": d.rate_hz,
    }


def run(settings: AblationSettings, *, out: Path, quick: bool) -> Result:
    models, seeds, workers = list(settings.models), list(settings.seeds), settings.workers
    budget = settings.budget
    data = nominal_data(settings.data)
    runs = train_all(models, seeds, budget, data, workers)
    tasks = [(str(runs[(m, s)]), str(data), "test", 1) for m in models for s in ([seeds[0]] if m in TRIVIAL else seeds)]
    evals = dict(zip([(Path(t[0]), t[1]) for t in tasks], pool_map(_eval_one, tasks, workers), strict=True))
    per = {m: [evals[(runs[(m, s)], str(data))] for s in seeds] for m in models}
    ref = per[models[0]][0]
    H, rate = ref["horizon"], ref["rate_hz"]
    for m in models:  # every model is scored on the same test episodes
        for r in per[m]:
            assert np.array_equal(r["episodes"], ref["episodes"]), "models were evaluated on different test episodes"
    draws = resamples(len(ref["episodes"]), settings.bootstrap, seed=settings.bootstrap_seed)
    stats = {m: boot_stats([r["sums"] for r in per[m]], draws) for m in models}
    best_rmse = significant_best({m: s["rmse"] for m, s in stats.items()}, {m: s["rmse_ci"] for m, s in stats.items()})
    best_mae = significant_best({m: s["mae"] for m, s in stats.items()}, {m: s["mae_ci"] for m, s in stats.items()})

    paired = [
        {"a": a, "b": b, **paired_difference([r["sums"] for r in per[a]], [r["sums"] for r in per[b]], settings.bootstrap, settings.bootstrap_seed)}
        for a, b in PAIRS
        if a in per and b in per
    ]
    n_seeds = len(seeds)
    caption = (
        f"Ablation (Fig. 3). End-effector position error e = ‖p̂ − p‖ per frame (Euclidean, mm; p̂ from forward kinematics of the predicted joint angles of "
        f"every joint, p the logged position); RMSE = sqrt(mean e²) and MAE = mean e over every test window and every horizon step k = 1..{H} "
        f"({H} frames at {rate:g} Hz = {1e3 * H / rate:.0f} ms ahead, T_in = {_t_in(runs[(models[0], seeds[0])])} input frames). "
        f"Mean ± std over {n_seeds} training seeds (parameter-free baselines have no seed); 95 % CI: percentile bootstrap over the "
        f"{len(ref['episodes'])} test episodes ({len(draws)} resamples, the same for every model), of the seed-mean. "
        "* = best, and its CI excludes the runner-up's value. Paper: seed-paper Fig. 3 (their data, their test set; not comparable in absolute terms)."
    )
    rows = []
    for m in models:
        s = stats[m]
        paper = PAPER_FIG3.get(m)
        rows.append(
            {
                "model": m,
                "params": f"{_params(runs[(m, seeds[0])]):,}",
                "RMSE [mm]": f"{s['rmse']:.3f} ± {s['rmse_std']:.3f}{' *' if best_rmse == m else ''}",
                "RMSE 95% CI": fmt_ci(s["rmse_ci"]),
                "MAE [mm]": f"{s['mae']:.3f} ± {s['mae_std']:.3f}{' *' if best_mae == m else ''}",
                "MAE 95% CI": fmt_ci(s["mae_ci"]),
                f"RMSE at k={H} [mm]": f"{np.mean([np.sqrt(r['by_step_sq'][-1]) for r in per[m]]):.3f}",
                "paper RMSE / MAE [mm]": f"{paper[0]:.2f} / {paper[1]:.2f}" if paper else "—",
            }
        )
    names = [n for n in ref["joint_names"] if not n.startswith("pad")]
    joint_caption = (
        "Per-joint position error (Fig. 5): RMSE over all test windows and horizon steps of the Euclidean error of each joint's anchor position "
        "(forward kinematics of the predicted angles), mm, mean over seeds. The paper's Fig. 5 reports medians of 1.42–1.84 mm for its joints 1–6 of another mechanism."
    )
    joint_rows = [{"model": m, **{n: f"{np.mean([np.sqrt(r['joint_sq'][j]) for r in per[m]]):.3f}" for j, n in enumerate(names)}} for m in models]

    plots = _plots(out, models, per, stats, names, H, rate)
    order = sorted(models, key=lambda m: stats[m]["rmse"])
    paper_order = sorted(PAPER_FIG3, key=lambda m: PAPER_FIG3[m][0])
    ours_of_paper = [m for m in order if m in PAPER_FIG3]
    summary = (
        f"Ablation on {len(ref['episodes'])} test episodes ({ref['windows']:,} windows) of a nominal 6-dof dataset, {n_seeds} seeds, equal budget "
        f"({budget.epochs} epochs × every {budget.window_stride}th training window, batch {budget.batch_size}, recipe {budget.recipe}, selection on validation). "
        f"Ranking by RMSE: {' < '.join(order)}. Paper's ranking of its six models: {' < '.join(paper_order)}; ours of the same six: {' < '.join(ours_of_paper)}. "
        + (
            f"{best_rmse} is best with a CI that excludes the runner-up."
            if best_rmse
            else "No model's CI excludes the runner-up: the best is not significantly best."
        )
    )
    data_out = {
        "dataset": str(data),
        "budget": budget.__dict__,
        "seeds": seeds,
        "test_episodes": ref["episodes"].tolist(),
        "models": {
            m: {
                **clean(stats[m]),
                "rmse_by_step_mm": np.mean([np.sqrt(r["by_step_sq"]) for r in per[m]], 0).tolist(),
                "mae_by_step_mm": np.mean([r["by_step_abs"] for r in per[m]], 0).tolist(),
                "joint_pos_rmse_mm": dict(zip(names, np.mean([np.sqrt(r["joint_sq"][: len(names)]) for r in per[m]], 0).tolist(), strict=True)),
                "joint_pos_mae_mm": dict(zip(names, np.mean([r["joint_abs"][: len(names)] for r in per[m]], 0).tolist(), strict=True)),
                "runs": [str(runs[(m, s)]) for s in seeds],
                "metrics_seed0": clean(per[m][0]["metrics"]),
                "paper_rmse_mae_mm": PAPER_FIG3.get(m),
            }
            for m in models
        },
        "significant_best": {"rmse": best_rmse, "mae": best_mae},
    }
    paired_caption = (
        "Paired differences: RMSE of a − RMSE of b (mm) with a 95 % bootstrap CI over seeds × test episodes, resampled together for a and b "
        "(seed i of a paired with seed i of b; a parameter-free model pairs with every seed). Resolved: the CI excludes 0."
    )
    paired_rows = [
        {
            "a − b": f"{p['a']} − {p['b']}",
            "difference [mm]": f"{p['diff_mm']:+.3f}",
            "95% CI": fmt_ci(p["ci"]),
            "resolved": "yes" if p["resolved"] else "no",
        }
        for p in paired
    ]
    data_out["paired"] = paired
    if paired:
        summary += (
            " Paired: "
            + "; ".join(f"{p['a']} − {p['b']} {p['diff_mm']:+.3f} mm {fmt_ci(p['ci'])}{'' if p['resolved'] else ' (not resolved)'}" for p in paired)
            + "."
        )
    return Result("ablation", summary, {caption: rows, paired_caption: paired_rows, joint_caption: joint_rows}, data_out, plots)


def _t_in(run: Path) -> int:
    import json

    return json.loads((run / "config.json").read_text())["spec"]["t_in"]


def _params(run: Path) -> int:
    import json

    return json.loads((run / "summary.json").read_text())["parameters"]


def _plots(out: Path, models, per, stats, names, H, rate) -> list[str]:
    plt = pyplot()
    ms = np.arange(1, H + 1) * 1e3 / rate
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for m in models:
        rmse_k = np.mean([np.sqrt(r["by_step_sq"]) for r in per[m]], 0)
        mae_k = np.mean([r["by_step_abs"] for r in per[m]], 0)
        style = "--" if m in TRIVIAL or m == "linear" else "-"
        axes[0].plot(ms, rmse_k, style, marker="o", ms=3, label=m)
        axes[1].plot(ms, mae_k, style, marker="o", ms=3, label=m)
    axes[0].set_title("EE RMSE at horizon step k (not averaged over 1..k)")
    axes[1].set_title("EE MAE at horizon step k")
    for ax in axes:
        ax.set_xlabel("horizon [ms]")
        ax.set_ylabel("end-effector error [mm]")
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ablation_error_vs_horizon.png", dpi=90)
    plt.close(fig)

    fig, axes = plt.subplots(1, 2, figsize=(12, 4), gridspec_kw={"width_ratios": [1.2, 1]})
    x = np.arange(len(models))
    rmse = [stats[m]["rmse"] for m in models]
    err = np.array([[stats[m]["rmse"] - stats[m]["rmse_ci"][0], stats[m]["rmse_ci"][1] - stats[m]["rmse"]] for m in models]).T
    axes[0].bar(x - 0.2, rmse, 0.4, yerr=err, capsize=3, label="ours: RMSE (95% CI over test episodes)")
    axes[0].bar(x + 0.2, [PAPER_FIG3.get(m, (np.nan,))[0] for m in models], 0.4, color="lightgray", label="paper Fig. 3 RMSE (their data)")
    axes[0].set_xticks(x, models, rotation=30, fontsize=8)
    axes[0].set_ylabel("EE RMSE [mm]")
    axes[0].legend(fontsize=7)
    axes[0].set_title("ablation (Fig. 3)")
    focus = "full" if "full" in models else models[-1]
    box = per[focus][0]["joint_box"][: len(names)]
    axes[1].boxplot(box, showfliers=False)
    axes[1].set_xticks(range(1, len(names) + 1), names, rotation=30, fontsize=8)
    axes[1].set_ylabel("joint position error [mm]")
    axes[1].set_title(f"per-joint error of {focus} (Fig. 5), seed 0, every step")
    fig.tight_layout()
    fig.savefig(out / "ablation_models_joints.png", dpi=90)
    plt.close(fig)
    return ["ablation_models_joints.png", "ablation_error_vs_horizon.png"]
