"""Ablation beside the paper (the paper's §V.A, Fig. 3): every registry model at horizons
H ∈ settings.horizons on the forecast track and the learned ones on the commanded track, trained
to convergence under one rule (``cells.Budget``: early stopping on validation, a learning rate
chosen per model on validation), several seeds; end-effector RMSE/MAE with 95 % bootstrap CIs,
differences paired over seeds × test episodes, and a data-scarce study (the first N training
episodes only, the same validation and test sets).

Data: one nominal-structure training file (the ``disturbance`` and ``physics`` suites train on it
too and reuse the H = 10 cells), split by episode 8:1:1 (its test split unused), and a separate
test file of longer episodes scored on windows whose input starts after the reference's 1 s
ramp from rest. Every cell is cached and resumable (``cells``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hybridmech.bench import cells as cellmod
from hybridmech.bench.common import PAPER_FIG3, TRIVIAL, boot_stats, clean, dataset, fmt_ci, holm, paired_difference, pyplot, resamples
from hybridmech.bench.result import Result
from hybridmech.bench.settings import AblationSettings, Data
from hybridmech.learn.model_config import COMMANDED_ONLY

# the ladder's steps, the external baseline and the trivial one: what the paired tests compare (a − b)
PAIRS = (("st", "transformer"), ("st-dgcn", "st"), ("full", "st-dgcn"), ("full", "lstm"), ("linear", "constant-velocity"), ("full", "reference"), ("linear", "reference"))


def nominal_data(data: Data) -> Path:
    """The nominal-structure training dataset (the disturbance and physics suites train on it too)."""
    return dataset("nominal", dof=data.dof, episodes=data.episodes, duration_s=data.duration_s, seed=data.seed)


def _train_episodes(data: Path) -> int:
    from hybridmech.learn.windows import Source

    return len(Source.open(str(data)).episodes_of("train", []))


def plan(settings: AblationSettings, lrs: dict, n_train: int) -> dict[str, list[tuple]]:
    """Every cell of the suite by section: (horizon, track, model, seed, cell) rows."""
    learned = [m for m in settings.models if m not in TRIVIAL]
    commanded = [m for m in settings.models if m not in TRIVIAL or m in COMMANDED_ONLY]  # the learned models and the track's own baseline
    rows = {"forecast": [], "commanded": [], "scarce": []}
    for H, n_seeds in zip(settings.horizons, settings.seeds_per_horizon, strict=True):
        for m in (m for m in settings.models if m not in COMMANDED_ONLY):
            for s in range(n_seeds):
                rows["forecast"].append((H, "forecast", m, s, cellmod.cell(m, H, s, lrs)))
    for H in settings.commanded_horizons:
        for m in commanded:
            for s in range(settings.commanded_seeds):
                rows["commanded"].append((H, "commanded", m, s, cellmod.cell(m, H, s, lrs, track="commanded")))
    for n in settings.scarce_episodes:
        for m in settings.scarce_models or learned:
            for s in range(settings.scarce_seeds):
                rows["scarce"].append(
                    (n, "forecast", m, s, cellmod.cell(m, settings.scarce_horizon, s, lrs, train_episodes=0 if n >= n_train else n))
                )
    return rows


def run(settings: AblationSettings, *, out: Path, quick: bool, only: str | None = None) -> Result:
    budget, workers = settings.budget, settings.workers
    data = nominal_data(settings.data)
    t = settings.test
    test = dataset("test", dof=settings.data.dof, episodes=t.episodes, duration_s=t.duration_s, seed=t.seed)
    skip = round(t.skip_s * _rate(budget))
    if only is None:
        lrs = cellmod.chosen_lrs(list(settings.models), budget, data, workers)
    else:  # one published cell, reproduced from its name (summary.json's `cells`): its learning rate is in it, no sweep
        lrs = {m: {"lr": cellmod.Cell.parse(only).lr, "val_ee_rmse_mm": {}} for m in settings.models}
    sections = plan(settings, lrs, _train_episodes(data))
    every = [row for rows in sections.values() for row in rows]
    if only is not None:
        every = [row for row in every if row[4].name == only]
        if not every:
            from hybridmech.core.errors import UserError

            raise UserError(f"no cell {only!r} in these settings: give a name from summary.json's `cells`, e.g. full-h50-forecast-s0-lr0.001")
        sections = {k: [r for r in v if r in every] for k, v in sections.items()}
    trained = cellmod.train_cells([row[4] for row in every], budget, data, workers)
    evals = cellmod.evaluate_cells([Path(trained[row[4]]["run"]) for row in every], test, skip, workers)
    view = _View(trained, evals, settings)

    table, summary_rows = [], []
    for (H, track), group in _groups(sections["forecast"] + sections["commanded"]).items():
        stats = {m: view.stats(cells) for m, cells in group.items()}
        for m, cells in group.items():
            summary_rows.append(view.summary_row(m, H, track, cells, stats[m]))
            table.append(view.table_row(m, H, track, cells, stats[m], lrs))
    paired_rows, paired_summary = _paired(_groups(sections["forecast"] + sections["commanded"]), view, settings)
    scarce_rows, scarce_summary = _scarce(sections, view, settings)

    caption, paired_caption, scarce_caption = _captions(settings, int(next(iter(evals.values()))["windows"]))
    resolved = [p for p in paired_summary if p["resolved_holm"]]
    summary = (
        f"Ablation at H = {', '.join(map(str, settings.horizons))} (forecast)"
        + (f" and {', '.join(map(str, settings.commanded_horizons))} (commanded)" if settings.commanded_horizons else "")
        + f", {len(every)} cells, every learned model early-stopped on validation. "
        + "; ".join(
            f"H = {H} {track}: {' < '.join(sorted(group, key=lambda m: view.stats(group[m])['rmse']))}"
            for (H, track), group in _groups(sections["forecast"] + sections["commanded"]).items()
        )
        + f". Paired differences resolved after Holm's correction over the {len(paired_summary)} tests: {len(resolved)}"
        + (
            ""
            if not resolved
            else " ("
            + "; ".join(f"{p['a']} − {p['b']} H={p['horizon']} {p['track']} {p['diff_mm']:+.3f} mm {fmt_ci(p['ci'])}" for p in resolved)
            + ")"
        )
        + "."
    )
    plots = _plots(out, sections, view, settings) if only is None else []
    data_out = {
        "dataset": str(data),
        "test_file": str(test),
        "skip_frames": skip,
        "budget": clean(budget.__dict__),
        "learning_rates": clean(lrs),
        "summary": {"ablation": summary_rows, "paired": paired_summary, "data_scarce": scarce_summary},
    }
    tables = {caption: table, paired_caption: paired_rows, scarce_caption: scarce_rows}
    return Result("ablation", summary, tables, data_out, plots)


def _paired(groups: dict, view, settings: AblationSettings) -> tuple[list[dict], list[dict]]:
    """The paired tests of every (horizon, track) group: the ladder's and baselines' ``PAIRS`` and
    the best model against its runner-up, with Holm's correction over the whole family (the
    number of tests is the number of chances for a false "resolved")."""
    tests = []
    for (H, track), group in groups.items():
        ranked = sorted(group, key=lambda m: view.stats(group[m])["rmse"])
        pairs = [(a, b) for a, b in PAIRS if a in group and b in group]
        if len(ranked) > 1 and not {tuple(ranked[:2]), tuple(ranked[1::-1])} & set(pairs):
            pairs.append((ranked[0], ranked[1]))  # the best against its runner-up
        for a, b in pairs:
            p = paired_difference(view.sums(group[a]), view.sums(group[b]), settings.bootstrap, settings.bootstrap_seed)
            tests.append({"a": a, "b": b, "horizon": H, "track": track, "best_vs_runner_up": (a, b) == tuple(ranked[:2]), **p})
    for t, adjusted in zip(tests, holm([t["p"] for t in tests]), strict=True):
        t |= {"p_holm": adjusted, "resolved_holm": bool(adjusted <= 0.05)}
    rows = [
        {
            "a − b": f"{t['a']} − {t['b']}" + (" (best − runner-up)" if t["best_vs_runner_up"] else ""),
            "H": t["horizon"],
            "track": t["track"],
            "difference [mm]": f"{t['diff_mm']:+.3f}",
            "95% CI": fmt_ci(t["ci"]),
            "resolved": "yes" if t["resolved"] else "no",
            "p (Holm)": f"{t['p_holm']:.3g}",
            "resolved after Holm": "yes" if t["resolved_holm"] else "no",
        }
        for t in tests
    ]
    return rows, tests


def _scarce(sections, view, settings: AblationSettings) -> tuple[list[dict], list[dict]]:
    """The data-scarce rows: (table rows, summary rows), per model and number of training episodes."""
    scarce_rows, scarce_summary = [], []
    for (n, _), group in _groups(sections["scarce"]).items():
        for m, cells in group.items():
            s = view.stats(cells)
            scarce_summary.append(
                {
                    "model": m,
                    "episodes": n,
                    "horizon": settings.scarce_horizon,
                    "seeds": len(cells),
                    "ee_rmse_mm": s["rmse"],
                    "ee_rmse_ci": s["rmse_ci"],
                }
            )
            scarce_rows.append(
                {
                    "model": m,
                    "training episodes": n,
                    "H": settings.scarce_horizon,
                    "seeds": len(cells),
                    "RMSE [mm]": f"{s['rmse']:.3f} ± {s['rmse_std']:.3f}",
                    "95% CI": fmt_ci(s["rmse_ci"]),
                }
            )
    return scarce_rows, scarce_summary


def _captions(settings: AblationSettings, windows: int) -> tuple[str, str, str]:
    """The captions of the main, paired and data-scarce tables: every definition and rule."""
    budget, t = settings.budget, settings.test
    caption = (
        "Ablation (Fig. 3). e = ‖p̂ − p‖ per frame, the Euclidean end-effector error (mm; p̂ from forward kinematics of the predicted angles of every joint, p the logged position); "
        f"RMSE = sqrt(mean e²), MAE = mean e over every test window whose input starts after the first {t.skip_s:g} s (the ramp from rest; {windows:,} windows of "
        f"{t.episodes} test episodes × {t.duration_s:g} s) and every horizon step 1..H at {_rate(budget):g} Hz. Mean ± std over seeds; 95 % CI: percentile bootstrap over "
        f"the test episodes ({settings.bootstrap} resamples) of the seed-mean. Training rule, the same for every learned model: recipe {budget.recipe}, batch {budget.batch_size}, "
        f"an epoch = every {budget.window_stride}th training window, early stopping after {budget.patience} epochs without a better validation EE RMSE (caps {budget.max_epochs} epochs, "
        f"{budget.max_minutes:g} min), the learning rate chosen from {list(budget.lrs)} on validation (seed 0, H = {budget.sweep_horizon}). orient = end-effector orientation RMSE over every window. "
        "The commanded track also sees the future reference angles q_ref of the horizon. Paper: its Fig. 3 (their data and test set; not comparable in absolute terms)."
    )
    paired_caption = (
        "Paired differences: RMSE of a − RMSE of b (mm) with a 95 % bootstrap CI over seeds × test episodes, resampled together for a and b "
        "(seed i of a with seed i of b; a parameter-free model pairs with every seed). Resolved: the CI excludes 0. p (Holm): the bootstrap p-value "
        "of no difference after Holm's correction over every test of the table (the ladder's steps, the baselines, and each group's best against its runner-up); "
        "resolved after Holm: p (Holm) ≤ 0.05, the claim to cite."
    )
    scarce_caption = (
        f"Data-scarce (H = {settings.scarce_horizon}, forecast): trained on the first N training episodes only, the same validation and test sets and training rule; "
        "RMSE as above, mean ± std over seeds, 95 % CI over test episodes."
    )
    return caption, paired_caption, scarce_caption


def _rate(budget) -> float:
    from hybridmech.learn.train import load_recipe

    return load_recipe(budget.recipe, "linear").spec.rate_hz


def _groups(rows: list[tuple]) -> dict[tuple, dict[str, list]]:
    """(key, track) -> model -> its cells (in seed order)."""
    out: dict[tuple, dict[str, list]] = {}
    for key, track, m, _, c in rows:
        out.setdefault((key, track), {}).setdefault(m, []).append(c)
    return out


class _View:
    """The numbers of trained and evaluated cells."""

    def __init__(self, trained: dict, evals: dict, settings: AblationSettings):
        self.trained, self.evals, self.settings = trained, evals, settings
        self.draws = None

    def result(self, c):
        return self.evals[Path(self.trained[c]["run"])]

    def sums(self, cells) -> list[np.ndarray]:
        return [self.result(c)["sums"] for c in dict.fromkeys(cells)]  # a parameter-free model: one cell for every seed

    def stats(self, cells) -> dict:
        sums = self.sums(cells)
        if self.draws is None:
            self.draws = resamples(len(sums[0]), self.settings.bootstrap, seed=self.settings.bootstrap_seed)
        return boot_stats(sums, self.draws)

    def _stopped(self, cells) -> str:
        reasons = {cellmod.STOPPED.get(self.trained[c]["stopped"], "time") for c in dict.fromkeys(cells)}
        return reasons.pop() if len(reasons) == 1 else "|".join(sorted(reasons))

    def summary_row(self, m, H, track, cells, s) -> dict:
        unique = list(dict.fromkeys(cells))
        return {
            "model": m,
            "horizon": H,
            "track": track,
            "seeds": len(unique) if m not in TRIVIAL else 0,
            "steps": int(np.mean([self._steps(c) for c in unique])),
            "stopped": None if m in TRIVIAL else self._stopped(cells),
            "lr": None if m in TRIVIAL else unique[0].lr,
            "ee_rmse_mm": s["rmse"],
            "ee_rmse_ci": s["rmse_ci"],
            "ee_mae_mm": s["mae"],
            "ee_mae_ci": s["mae_ci"],
            "orient_deg": float(np.mean([float(self.result(c)["orient_deg"]) for c in unique])),
            "per_seed_rmse_mm": s["per_seed_rmse"],
            "cells": [c.name for c in unique],
        }

    def _steps(self, c) -> int:
        history = Path(self.trained[c]["run"]) / "metrics.jsonl"
        if not history.exists():
            return 0
        lines = history.read_text().splitlines()
        return int(json.loads(lines[-1]).get("step", 0)) if lines else 0

    def table_row(self, m, H, track, cells, s, lrs) -> dict:
        unique = list(dict.fromkeys(cells))
        paper = PAPER_FIG3.get(m) if H == 10 and track == "forecast" else None
        epochs = [self.trained[c]["best_epoch"] for c in unique]
        return {
            "H": H,
            "track": track,
            "model": m,
            "params": f"{self.trained[unique[0]]['parameters']:,}",
            "seeds": len(unique) if m not in TRIVIAL else "—",
            "lr": f"{unique[0].lr:g}" if m not in TRIVIAL else "—",
            "best epoch (median)": f"{np.median(epochs):.0f}" if m not in TRIVIAL else "—",
            "stopped": self._stopped(cells) if m not in TRIVIAL else "—",
            "RMSE [mm]": f"{s['rmse']:.3f} ± {s['rmse_std']:.3f}",
            "RMSE 95% CI": fmt_ci(s["rmse_ci"]),
            "MAE [mm]": f"{s['mae']:.3f}",
            "orient [°]": f"{np.mean([float(self.result(c)['orient_deg']) for c in unique]):.3f}",
            "paper RMSE / MAE [mm]": f"{paper[0]:.2f} / {paper[1]:.2f}" if paper else "—",
        }


def _plots(out: Path, sections, view: _View, settings: AblationSettings) -> list[str]:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    forecast = _groups(sections["forecast"])
    for m in settings.models:
        pts = [(H, view.stats(g[m])) for (H, _), g in sorted(forecast.items()) if m in g]
        if not pts:
            continue
        x = np.array([p[0] for p in pts])
        y = np.array([p[1]["rmse"] for p in pts])
        err = np.array([[p[1]["rmse"] - p[1]["rmse_ci"][0], p[1]["rmse_ci"][1] - p[1]["rmse"]] for p in pts]).T
        axes[0].errorbar(x, y, yerr=err, marker="o", ms=3, capsize=2, label=m, ls="--" if m in TRIVIAL or m == "linear" else "-")
    axes[0].set(xlabel="horizon H [frames at 100 Hz]", ylabel="EE RMSE [mm]", yscale="log", title="forecast track: error vs horizon (95% CI)")
    axes[0].legend(fontsize=7)
    scarce = _groups(sections["scarce"])
    for m in dict.fromkeys(m for (_, _), g in scarce.items() for m in g):
        pts = sorted((n, view.stats(g[m])["rmse"]) for (n, _), g in scarce.items() if m in g)
        axes[1].plot([p[0] for p in pts], [p[1] for p in pts], marker="o", ms=3, label=m)
    axes[1].set(xlabel="training episodes", ylabel="EE RMSE [mm]", xscale="log", title=f"data-scarce, H = {settings.scarce_horizon}")
    if scarce:
        axes[1].legend(fontsize=7)
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "ablation_error_vs_horizon.png", dpi=90)
    plt.close(fig)
    return ["ablation_error_vs_horizon.png"]
