"""Physics consistency of the predictions (the paper's §V.D, Fig. 9): the same network trained with
(``full``) and without (``st-dgcn``) the Lagrangian physics loss; the ablation runs are reused.

Measured on every test window (definitions also in each table caption):

- predicted joint acceleration â_k = (q̂_{k+1} − 2 q̂_k + q̂_{k−1}) · rate², k = 1..H−1, with q̂_0 the
  exact q(t) (the anchor the physics loss uses); the true a_k the same of the exact future angles;
- the *episode spectrum*: for each horizon step k, â_k(t) over the windows t of one test episode is a
  100 Hz time series; its power spectrum (Hann window, mean removed) averaged over steps, joints and
  episodes; HF ratio = energy above ``cutoff_hz`` of the predictions / that of the truth (1 = as
  smooth as the truth, > 1 = jitter);
- ``smoothness_hf_ratio`` of ``hybridmech.learn.evaluate`` (the within-window spectrum of the
  second difference, bins above 1/4 of the sample rate, pred / true);
- the physics residual L_phy of the predictions and of the truth (the finite-difference floor),
  ``hybridmech.learn.stencil``;
- the loop-closure violation of the predicted angles (mean and max gap of each loop's two sites, mm)
  against the truth's;
- with ``lambda_phy``, the sweep of λ2 (the physics loss's weight, eq. 15) of ``full``: one cell per
  value (seed 0, the budget's sweep horizon, the chosen learning rate), its validation EE RMSE (the
  curve that would choose λ2) and its test metrics. λ2 = 0 is ``st-dgcn`` plus the loop closure.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from hybridmech.bench import cells as cellmod
from hybridmech.bench.ablation import nominal_data
from hybridmech.bench.cells import train_all
from hybridmech.bench.common import bootstrap_ci, evaluate_detail, pool_map, pyplot
from hybridmech.bench.result import Result
from hybridmech.bench.settings import PhysicsSettings, with_ablation_data


def accelerations(q_anchor: np.ndarray, q: np.ndarray, rate_hz: float) -> np.ndarray:
    """(N, J) anchor + (N, H, J) angles -> (N, H-1, J) second differences, rad/s²."""
    seq = np.concatenate([q_anchor[:, None], q], 1)
    return (seq[:, 2:] - 2 * seq[:, 1:-1] + seq[:, :-2]) * rate_hz**2


def episode_spectra(acc: np.ndarray, episode: np.ndarray, t: np.ndarray, mask: np.ndarray, rate_hz: float, min_len: int = 32):
    """Mean power spectrum (F,) over episodes, steps and real joints of â_k(t) series, its
    frequencies, and the per-episode spectra (E, F) (all episodes cut to the shortest length)."""
    series = []
    for ep in np.unique(episode):
        rows = np.flatnonzero(episode == ep)
        rows = rows[np.argsort(t[rows])]
        if len(rows) >= min_len:
            series.append(rows)
    n = min(len(r) for r in series)
    win = np.hanning(n)
    freqs = np.fft.rfftfreq(n, 1 / rate_hz)
    per_episode = []
    for rows in series:
        x = acc[rows[:n]]  # (n, H-1, J)
        x = x - x.mean(0, keepdims=True)
        p = np.abs(np.fft.rfft(x * win[:, None, None], axis=0)) ** 2  # (F, H-1, J)
        real = mask[rows[0]]
        per_episode.append(p[:, :, real].mean((1, 2)))
    per_episode = np.array(per_episode)
    return freqs, per_episode.mean(0), per_episode


def _eval(task):
    import torch

    torch.set_num_threads(1)
    run = task[0]
    d = evaluate_detail(Path(run), [Path(task[1])], "test", physics=True)
    return {
        "metrics": d.metrics,
        "q_anchor": d.q_anchor,
        "q_pred": d.q_pred,
        "q_true": d.q_true,
        "episode": d.episode,
        "t": d.t,
        "mask": d.mask,
        "names": d.joint_names,
        "rate": d.rate_hz,
    }


def run(settings: PhysicsSettings, *, out: Path, quick: bool) -> Result:
    models, seeds, workers = list(settings.models), list(settings.seeds), settings.workers
    settings = with_ablation_data(settings, quick)  # by default the ablation suite's data and budget, so its runs are reused
    data = nominal_data(settings.data)
    budget = settings.budget
    runs = train_all(models, seeds, budget, data, workers)
    tasks = [(str(runs[(m, s)]), str(data)) for m in models for s in seeds]
    results = dict(zip([(m, s) for m in models for s in seeds], pool_map(_eval, tasks, workers), strict=True))
    cutoff = settings.cutoff_hz
    rows, data_out, spectra = [], {"cutoff_hz": cutoff, "models": {}}, {}
    truth_spec = None
    for m in models:
        hf, hf_ep, keep = [], [], {}
        for s in seeds:
            r = results[(m, s)]
            a_pred = accelerations(r["q_anchor"], r["q_pred"], r["rate"])
            a_true = accelerations(r["q_anchor"], r["q_true"], r["rate"])
            freqs, p_pred, ep_pred = episode_spectra(a_pred, r["episode"], r["t"], r["mask"], r["rate"])
            _, p_true, ep_true = episode_spectra(a_true, r["episode"], r["t"], r["mask"], r["rate"])
            high = freqs > cutoff
            hf.append(p_pred[high].sum() / p_true[high].sum())
            hf_ep.append((ep_pred[:, high].sum(1), ep_true[:, high].sum(1)))
            if s == seeds[0]:
                keep = {"freqs": freqs, "p_pred": p_pred, "a_pred": a_pred, "a_true": a_true, "r": r}
                truth_spec = p_true
        spectra[m] = keep
        # CI of the HF ratio over test episodes (seed-mean; ratio of episode sums)
        num = np.mean([h[0] for h in hf_ep], 0)
        den = np.mean([h[1] for h in hf_ep], 0)
        ci = bootstrap_ci(num / den, den, n_boot=settings.bootstrap)
        met = [results[(m, s)]["metrics"] for s in seeds]

        def mean(key, met=met):
            return float(np.mean([x[key] for x in met]))

        def std(key, met=met):
            return float(np.std([x[key] for x in met], ddof=1)) if len(met) > 1 else 0.0

        data_out["models"][m] = {
            "hf_ratio_episode": float(np.mean(hf)),
            "hf_ratio_episode_per_seed": [float(h) for h in hf],
            "hf_ratio_episode_ci": list(ci),
            **{
                k: mean(k)
                for k in (
                    "smoothness_hf_ratio",
                    "physics_residual",
                    "physics_residual_true",
                    "loop_violation_mm",
                    "loop_violation_max_mm",
                    "loop_violation_true_mm",
                    "ee_rmse_mm",
                )
            },
            "std": {k: std(k) for k in ("smoothness_hf_ratio", "physics_residual", "loop_violation_mm", "ee_rmse_mm")},
            "runs": [str(runs[(m, s)]) for s in seeds],
        }
        d = data_out["models"][m]
        rows.append(
            {
                "model": m + (" (physics loss)" if m == "full" else " (no physics loss)" if m == "st-dgcn" else ""),
                f"HF ratio > {cutoff:g} Hz, episode spectrum": f"{d['hf_ratio_episode']:.3f} [{ci[0]:.3f}, {ci[1]:.3f}]",
                "HF ratio, within window (learn)": f"{d['smoothness_hf_ratio']:.3f} ± {d['std']['smoothness_hf_ratio']:.3f}",
                "physics residual L_phy (pred)": f"{d['physics_residual']:.4g} ± {d['std']['physics_residual']:.2g}",
                "L_phy of the truth (floor)": f"{d['physics_residual_true']:.2g}",
                "loop violation mean / max [mm]": f"{d['loop_violation_mm']:.4f} / {d['loop_violation_max_mm']:.4f}",
                "truth's loop gap [mm]": f"{d['loop_violation_true_mm']:.2g}",
                "EE RMSE [mm]": f"{d['ee_rmse_mm']:.3f} ± {d['std']['ee_rmse_mm']:.3f}",
            }
        )
    H = spectra[models[0]]["a_pred"].shape[1] + 1
    caption = (
        f"Physics consistency (Fig. 9), test split, mean over {len(seeds)} seed(s). Predicted joint acceleration â_k = second difference of "
        f"[q(t), q̂(t+1..t+{H})] at 100 Hz, k = 1..{H - 1}. Episode spectrum: â_k(t) over the consecutive windows t of a test episode, Hann-windowed power "
        f"spectrum averaged over k, joints and episodes; HF ratio = energy above {cutoff:g} Hz of the prediction / of the truth, [95 % bootstrap CI over test episodes]. "
        "Within-window HF ratio and L_phy: hybridmech.learn.evaluate / physics (L_phy = mean squared Lagrange residual in normalized position units; "
        "the truth's value is the finite-difference floor). Loop violation: gap between each loop's two closing sites at the predicted angles."
    )
    plots = _plots(out, models, spectra, truth_spec, cutoff)
    tables = {caption: rows}
    if settings.lambda_phy:
        sweep_caption, sweep_rows, data_out["lambda_phy"] = _lambda_sweep(settings, data, workers)
        tables[sweep_caption] = sweep_rows
        plots += _plot_sweep(out, data_out["lambda_phy"])
    if "full" in data_out["models"] and "st-dgcn" in data_out["models"]:
        f, g = data_out["models"]["full"], data_out["models"]["st-dgcn"]
        verdict = (
            f"With the physics loss (full) vs without (st-dgcn): episode HF ratio {f['hf_ratio_episode']:.3f} vs {g['hf_ratio_episode']:.3f}, "
            f"L_phy {f['physics_residual']:.4g} vs {g['physics_residual']:.4g} (truth {f['physics_residual_true']:.2g}), "
            f"loop violation {f['loop_violation_mm']:.4f} vs {g['loop_violation_mm']:.4f} mm."
        )
    else:
        verdict = ""
    summary = f"Acceleration smoothness, spectrum, physics residual and loop closure of {', '.join(models)} on the test split. " + verdict
    return Result("physics", summary, tables, data_out, plots)


def _lambda_sweep(settings: PhysicsSettings, data: Path, workers: int) -> tuple[str, list[dict], list[dict]]:
    """The λ2 curve of ``full`` (module docstring): (caption, table rows, data rows)."""
    from hybridmech.learn.train import load_recipe

    budget = settings.budget
    default = load_recipe(budget.recipe, "full").lambda_phy
    lr = cellmod.chosen_lrs(["full"], budget, data, workers)["full"]["lr"]
    wanted = {lam: cellmod.Cell("full", budget.sweep_horizon, 0, lr, lambda_phy=None if lam == default else lam) for lam in settings.lambda_phy}
    trained = cellmod.train_cells(list(wanted.values()), budget, data, workers)
    evals = pool_map(_eval, [(trained[c]["run"], str(data)) for c in wanted.values()], workers)
    points, rows = [], []
    for (lam, cell), ev in zip(wanted.items(), evals, strict=True):
        m = ev["metrics"]
        point = {
            "lambda_phy": lam,
            "cell": cell.name,
            "val_ee_rmse_mm": trained[cell]["best_val_ee_rmse_mm"],
            "test_ee_rmse_mm": m["ee_rmse_mm"],
            "physics_residual": m["physics_residual"],
            "loop_violation_mm": m["loop_violation_mm"],
            "stopped": cellmod.STOPPED.get(trained[cell]["stopped"], "time"),
        }
        points.append(point)
        rows.append(
            {
                "λ2": f"{lam:g}" + (" (recipe)" if lam == default else ""),
                "validation EE RMSE [mm]": f"{point['val_ee_rmse_mm']:.3f}",
                "test EE RMSE [mm]": f"{point['test_ee_rmse_mm']:.3f}",
                "physics residual L_phy": f"{point['physics_residual']:.4g}",
                "loop violation [mm]": f"{point['loop_violation_mm']:.4f}",
                "stopped": point["stopped"],
            }
        )
    best = min(points, key=lambda p: p["val_ee_rmse_mm"])["lambda_phy"]
    caption = (
        f"λ2 sweep of full (eq. 15, L = λ1·L_mse + λ2·L_phy, λ1 = 1): one cell per λ2, seed 0, H = {budget.sweep_horizon}, lr {lr:g}, "
        f"trained under the ablation's rule. Validation EE RMSE is the curve that chooses λ2 (best: {best:g}); test metrics for information. "
        "λ2 = 0 is st-dgcn plus the loop closure, without the physics loss."
    )
    return caption, rows, points


def _plot_sweep(out: Path, points: list[dict]) -> list[str]:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    lams = [p["lambda_phy"] for p in points]
    x = range(len(lams))
    ax.plot(x, [p["val_ee_rmse_mm"] for p in points], "o-", label="validation")
    ax.plot(x, [p["test_ee_rmse_mm"] for p in points], "s--", label="test")
    ax.set_xticks(list(x), [f"{lam:g}" for lam in lams])
    ax.set_xlabel("λ2 (weight of the physics loss)")
    ax.set_ylabel("EE RMSE [mm]")
    ax.set_title("full: the λ2 curve")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "physics_lambda.png", dpi=80)
    plt.close(fig)
    return ["physics_lambda.png"]


def _plots(out, models, spectra, truth_spec, cutoff) -> list[str]:
    plt = pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    ref = spectra[models[0]]
    r = ref["r"]
    ep = np.unique(r["episode"])[0]
    rows = np.flatnonzero(r["episode"] == ep)
    rows = rows[np.argsort(r["t"][rows])]
    k = ref["a_pred"].shape[1] // 2
    j = int(np.argmax(np.abs(ref["a_true"][rows, k]).std(0)))  # the joint that accelerates most in this episode
    time = r["t"][rows] / r["rate"]
    axes[0].plot(time, ref["a_true"][rows, k, j], color="black", lw=1.5, label="true")
    for m in models:
        axes[0].plot(time, spectra[m]["a_pred"][rows, k, j], lw=1, label=m)
    axes[0].set_xlabel("time [s]")
    axes[0].set_ylabel(f"acceleration of {r['names'][j]} [rad/s²]")
    axes[0].set_title(f"predicted acceleration {k + 1} steps ahead, test episode {ep}")
    axes[0].legend(fontsize=7)
    axes[1].semilogy(ref["freqs"], truth_spec, color="black", lw=1.5, label="true")
    for m in models:
        axes[1].semilogy(spectra[m]["freqs"], spectra[m]["p_pred"], lw=1, label=m)
    axes[1].axvline(cutoff, color="gray", ls="--", lw=0.8)
    axes[1].set_xlabel("frequency [Hz]")
    axes[1].set_ylabel("power of â_k(t) (mean over k, joints, episodes)")
    axes[1].set_title("acceleration spectrum")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "physics_acceleration.png", dpi=80)
    plt.close(fig)
    return ["physics_acceleration.png"]
