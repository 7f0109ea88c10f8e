"""Structural-disturbance robustness (the paper's §V.C, Fig. 8): train on the nominal
structure only, test on structures the models never saw, at graded severities chosen so that every
row changes what the mechanism does (``disturbance_rows``; grades set from the nominal training data):

- a loop link's length ±1 %, ±2 %, ±5 % (``link:NAME=1.01`` …; the loop link that enters the end
  effector's kinematics),
- a passive joint's range restricted to the central interval of its nominal motion that leaves out
  30 %, 40 %, 50 % of the nominal training frames (``range:JOINT=LO:HI``; "binds" reports the share
  of test frames at the new limits),
- a payload at the end effector of +10 %, +25 %, +50 % of the mechanism's *moving mass* (the summed
  mass of every body that carries a joint; 4.96 kg for the 6-dof mechanism), ``payload=KG``,
- every joint's damping raised by a graded share of its nominal value, and dry friction on every
  actuated joint of a graded share of its nominal RMS drive torque (``damping:J=…``, ``friction:J=…``),
- link, range and payload combined, at each of the three grades.

Paired design. A second *twin* file is generated with the same scenario and seed but every
variant replaced by the no-op ``payload=0``: episode i of the twin runs the same reference motion,
the same noise stream and the same controller as episode i of the test file, on the nominal
structure. The degradation ratio of a model for a perturbation is RMSE(perturbed episodes) /
RMSE(the same episodes' nominal twins), with a paired bootstrap over episodes.

Two scorings. "oracle": the predicted joint angles through each structure's own forward kinematics
(what ``evaluate_detail`` does). "nominal", for the link rows: through the *nominal* structure's
kinematics (configuration 0 of the test file), against the logged end effector of the perturbed
structure — what a deployed predictor that does not know of the change reports.

Leakage guard: ``assert_unseen`` checks, from each run's own checkpoint, that the compiled-model
hash (``config_id``) of every perturbed test structure differs from that of every structure in the
run's training and validation episodes; it raises ``LeakageError`` otherwise.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hybridmech.bench.ablation import nominal_data
from hybridmech.bench.cells import train_all
from hybridmech.bench.common import config_ids, dataset, evaluate_detail, pool_map, pyplot, rmse_mae
from hybridmech.bench.disturbance_rows import motion_shift, moving_mass, perturbations, range_binding
from hybridmech.bench.result import Result
from hybridmech.bench.settings import DisturbanceSettings, DisturbanceTest, with_ablation_data
from hybridmech.core.errors import UserError

__all__ = ["LeakageError", "assert_unseen", "moving_mass", "nominal_fk_error", "perturbations", "run", "training_config_ids"]
FAMILIES = ("link", "range", "payload", "damping", "friction", "combined")
CONTROLLERS = {
    "nominal": "the nominal-model controller (feed-forward and gains from the nominal structure: it does not know the drift)",
    "own": "each structure's own model (an oracle controller that knows the drift)",
}


class LeakageError(AssertionError):
    """A disturbance test structure appears in a model's training (or validation) data."""


def training_config_ids(run: Path) -> set[str]:
    """config_id of every structure in the train and val episodes the run was trained on (read
    from its checkpoint: its data files and its held-out configurations)."""
    from hybridmech.data import open_dataset
    from hybridmech.learn import checkpoint
    from hybridmech.learn.windows import Source

    ckpt = checkpoint.load(run)
    holdout = checkpoint.spec(ckpt).holdout_configs
    seen = set()
    for f in ckpt["data"]["files"]:
        src = Source.open(f["path"])
        rows = np.concatenate([src.episodes_of("train", holdout), src.episodes_of("val", holdout)])
        with open_dataset(f["path"]) as ds:
            for k in np.unique(src.episode_config[rows]):
                seen.add(ds.config_attrs(int(k))["config_id"])
    return seen


def assert_unseen(run: Path, test_file: Path, test_configs: list[int]) -> None:
    seen = training_config_ids(run)
    ids = config_ids(test_file)
    leaked = [k for k in test_configs if ids[k] in seen]
    if leaked:
        raise LeakageError(
            f"{run}: disturbance test configurations {leaked} of {test_file} (config_id {[ids[k] for k in leaked]}) appear in its training data"
        )


def nominal_fk_error(q_pred: np.ndarray, ee_true: np.ndarray, path: Path) -> np.ndarray:
    """Per-frame EE error (N, H) in mm of predicted angles (N, H, J) through the forward kinematics of
    the nominal structure (configuration 0 of ``path``) against the logged end effector (N, H, 3) m."""
    import torch

    from hybridmech.data import open_dataset
    from hybridmech.learn.kinematics import ForwardKinematics

    with open_dataset(path) as ds:
        fk = ForwardKinematics.from_mjcf(ds.config_mjcf(0), torch.float64)
    with torch.no_grad():
        ee = fk.ee_pos(torch.from_numpy(np.ascontiguousarray(q_pred[..., : fk.nq], dtype=np.float64))).numpy()
    return np.linalg.norm(ee - ee_true, axis=-1) * 1e3


def _eval(task):
    import torch

    torch.set_num_threads(1)
    run, path, stride, nominal = task
    d = evaluate_detail(Path(run), [Path(path)], "all", window_stride=stride)
    out = {
        "e": d.e.astype(np.float32),
        "episode": d.episode,
        "config": d.config,
        "t": d.t,
        "ee_pred": d.ee_pred.astype(np.float32),
        "ee_true": d.ee_true.astype(np.float32),
        "mask": d.mask,
    }
    if nominal:  # the perturbed file: the same predictions scored through the nominal kinematics
        out["e_nominal"] = nominal_fk_error(d.q_pred, d.ee_true, Path(path)).astype(np.float32)
    return out


def _test_files(dof: int, test: DisturbanceTest, tests: list[dict]) -> tuple[Path, Path, list[str]]:
    """The perturbed test file (nominal + every structure of ``tests``), its nominal twin, and the
    test file's config_ids."""
    n_cfg = 1 + len(tests)
    common = {
        "dof": dof,
        "episodes": n_cfg * test.episodes_per_config,
        "duration_s": test.duration_s,
        "seed": test.seed,
        "configurations": n_cfg,
        "controller": test.controller,
    }
    perturbed = dataset("disturbance", **common, variants=[tuple(t["perturb"]) for t in tests])
    twin = dataset("disturbance-twin", **common, variants=[("payload=0",)] * len(tests), repeated_configurations=True)
    ids, twin_ids = config_ids(perturbed), config_ids(twin)
    assert len(set(twin_ids)) == 1 and twin_ids[0] == ids[0], "the twin file must hold the nominal structure only"
    assert len(set(ids[1:])) == len(tests) and ids[0] not in ids[1:], "every perturbation must compile to a distinct, non-nominal structure"
    return perturbed, twin, ids


def run(settings: DisturbanceSettings, *, out: Path, quick: bool) -> Result:
    models, seeds, workers = list(settings.models), list(settings.seeds), settings.workers
    settings = with_ablation_data(settings, quick)  # by default the ablation suite's data and budget, so its runs are reused
    train_data = nominal_data(settings.data)
    dof = settings.data.dof
    tests, meta = perturbations(dof, settings, train_data)
    test = settings.test
    n_cfg = 1 + len(tests)
    perturbed, twin, ids = _test_files(dof, test, tests)

    runs = train_all(models, seeds, settings.budget, train_data, workers)
    for run_path in set(runs.values()):  # the guard: no test structure in any run's training data
        assert_unseen(run_path, perturbed, list(range(1, n_cfg)))

    stride = settings.window_stride
    spec = json.loads((runs[(models[0], seeds[0])] / "config.json").read_text())["spec"]
    H = spec["horizon"]
    if H % stride:
        raise UserError(f"disturbance settings: `window_stride` {stride} must divide the horizon {H} (tiled trajectories)")
    keys = sorted({runs[(m, s)] for m in models for s in seeds})
    tasks = [(str(r), str(p), stride, p == perturbed) for r in keys for p in (perturbed, twin)]
    results = dict(zip([(Path(t[0]), t[1]) for t in tasks], pool_map(_eval, tasks, workers), strict=True))

    binding = range_binding(perturbed, tests, meta["passive_joint"], dof)
    shift = _true_shift(results[(keys[0], str(perturbed))], results[(keys[0], str(twin))], n_cfg)
    moved = motion_shift(perturbed, twin)
    curves, nominal = _score(models, seeds, runs, results, tests, perturbed, twin, settings)
    table, summary_rows = _table(models, tests, curves, nominal, shift, binding, moved)

    caption = (
        "Structural disturbance (Fig. 8). Models trained on the nominal structure only (the ablation runs); every test structure is unseen "
        "(asserted from each checkpoint's training data by compiled-model hash). RMSE: per-frame Euclidean end-effector error over every "
        f"{'' if stride == 1 else f'{stride}-th '}window and horizon steps 1..{H}, mean over {len(seeds)} seed(s). Scoring 'oracle': the predicted "
        "joint angles through each structure's own forward kinematics; 'nominal' (link rows): through the nominal structure's kinematics, against the "
        "perturbed structure's logged end effector (what a deployed predictor that does not know of the change reports). "
        "ratio = RMSE on the perturbed episodes / RMSE on their nominal twins (same reference motion, noise and controller, nominal structure), "
        f"[95 % paired bootstrap CI over the {test.episodes_per_config} episodes per structure]. Range: {meta['passive_joint']} restricted to the central "
        "interval of its nominal training motion that leaves out the stated share of frames (combined rows: shifted with the joint's home pose under "
        f"the link change). Payload grades are fractions of the moving mass ({meta['moving_mass_kg']:.2f} kg = the summed mass of every body that carries a joint); "
        "damping grades raise every joint's nominal damping; friction is dry friction on each actuated joint, a share of its nominal RMS drive torque. "
        f"Controller: {CONTROLLERS[test.controller]}. "
        "'true EE shift' = mean distance between the perturbed and twin true end-effector paths (how much the structure change moves the mechanism); "
        "'joint shift' and 'torque shift' = RMS change of the actuated joints' angles and of their joint torques against the twins; "
        "'range binds' = share of frames the restricted joint sits at (within 0.5 % of the new width) or beyond its new limit."
    )
    plots = _plots(out, models, tests, curves, results, runs, seeds, perturbed, twin, H, spec["rate_hz"], settings)
    worst = {m: max(curves[m], key=lambda name: curves[m][name]["ratio"]) for m in models}
    summary = (
        f"Trained on the nominal {dof}-dof structure, tested on {len(tests)} unseen structures ({test.episodes_per_config} episodes × {test.duration_s:g} s each, with nominal twins). "
        + "Largest degradation per model (each structure's own kinematics): "
        + "; ".join(f"{m} ×{curves[m][worst[m]]['ratio']:.2f} ({worst[m]})" for m in models)
        + "."
    )
    if settings.link_pct:
        link_nominal = {m: max(c["nominal"]["ratio"] for c in curves[m].values() if "nominal" in c) for m in models}
        summary += (
            f" Scored through the nominal kinematics, a ±{max(settings.link_pct):g} % change of {meta['link']} costs up to "
            + ", ".join(f"{m} ×{link_nominal[m]:.1f}" for m in models)
            + "."
        )
    loose = [tests[k - 1]["name"] for k, b in binding.items() if not b["binds"] >= 0.05]
    if loose:
        summary += f" Range restrictions binding on < 5 % of their frames (they barely change the motion): {'; '.join(loose)}."
    data = {
        "train_data": str(train_data),
        "test_file": str(perturbed),
        "twin_file": str(twin),
        "config_ids": ids,
        "structures": tests,
        **meta,
        "nominal_twin_rmse_mm": nominal,
        "curves": curves,
        "summary_rows": summary_rows,
        "controller": test.controller,
        "true_ee_shift_mm": {tests[k - 1]["name"]: shift[k] for k in range(1, n_cfg)},
        "motion_shift": {tests[k - 1]["name"]: moved[k] for k in range(1, n_cfg)},
        "range_binding_share": {tests[k - 1]["name"]: b["binds"] for k, b in binding.items()},
        "range_limits": {tests[k - 1]["name"]: b["limits"] for k, b in binding.items()},
        "range_overshoot": {tests[k - 1]["name"]: b["overshoot"] for k, b in binding.items()},
        "seeds": seeds,
        "runs": {m: [str(runs[(m, sd)]) for sd in seeds] for m in models},
        "leakage_check": "passed: no test config_id among the training/validation config_ids of any run",
    }
    return Result("disturbance", summary, {caption: table}, data, plots)


def _score(models, seeds, runs, results, tests, perturbed, twin, settings) -> tuple[dict, dict]:
    """Per model and structure: RMSE on the perturbed episodes and on their twins, the ratio and its
    paired bootstrap CI (link rows also through the nominal kinematics) over the episodes valid in
    both files; and each model's RMSE over every nominal twin."""
    from hybridmech.data import open_dataset

    with open_dataset(perturbed) as ds:
        episode_config = ds.episodes.config.copy()
    n = len(episode_config)
    sums = {}  # (model, seed, "oracle" | "nominal" | "twin") -> (episodes, 3)
    for m in models:
        for sd in seeds:
            P, T = results[(runs[(m, sd)], str(perturbed))], results[(runs[(m, sd)], str(twin))]
            sums[(m, sd, "oracle")], sums[(m, sd, "nominal")], sums[(m, sd, "twin")] = _sums(P, n), _sums(P, n, "e_nominal"), _sums(T, n)
    nominal = {m: float(np.mean([rmse_mae(sums[(m, sd, "twin")])[0] for sd in seeds])) for m in models}
    counted = np.logical_and.reduce([sums[(m, sd, f)][:, 2] > 0 for m in models for sd in seeds for f in ("oracle", "twin")])
    curves = {}
    for k, t in enumerate(tests, start=1):
        rows = np.flatnonzero((episode_config == k) & counted)  # episodes valid in both files
        for m in models:
            twin_sums = np.stack([sums[(m, sd, "twin")][rows] for sd in seeds])  # (S, E, 3)
            rt = float(np.mean([rmse_mae(p)[0] for p in twin_sums]))
            scored = {}
            for scoring in ("oracle", "nominal") if t["family"] == "link" else ("oracle",):
                pert_sums = np.stack([sums[(m, sd, scoring)][rows] for sd in seeds])
                rp = float(np.mean([rmse_mae(p)[0] for p in pert_sums]))
                lo, hi = _ratio_ci(pert_sums, twin_sums, settings.bootstrap, settings.bootstrap_seed)
                scored[scoring] = {"rmse_mm": rp, "ratio": rp / rt, "ratio_ci": [lo, hi]}
            curve = {"family": t["family"], "severity": t["severity"], **scored["oracle"], "rmse_twin_mm": rt, "episodes": len(rows)}
            if "nominal" in scored:
                curve["nominal"] = scored["nominal"]
            curves.setdefault(m, {})[t["name"]] = curve
    return curves, nominal


def _table(models, tests, curves, nominal, shift, binding, moved) -> tuple[list[dict], list[dict]]:
    """The markdown rows (one per structure and scoring, the nominal twins first) and ``summary_rows``."""
    head = {
        "perturbation": "nominal twins (all test episodes)",
        "scoring": "—",
        "true EE shift [mm]": "0.0",
        "joint shift [mrad]": "0",
        "torque shift [N·m]": "0",
        "range binds [% frames]": "—",
    }
    table = [{**head, **{k: v for m in models for k, v in ((f"{m} RMSE [mm]", f"{nominal[m]:.2f}"), (f"{m} ratio", "1"))}}]
    summary_rows = []
    for k, t in enumerate(tests, start=1):
        binds = binding[k]["binds"] if k in binding else None
        for scoring in ("oracle", "nominal") if t["family"] == "link" else ("oracle",):
            row = {
                "perturbation": t["name"],
                "scoring": scoring,
                "true EE shift [mm]": f"{shift[k]:.1f}" if shift[k] >= 0.1 else f"{shift[k]:.2f}",
                "joint shift [mrad]": f"{moved[k]['joint_rms_mrad']:.3g}",
                "torque shift [N·m]": f"{moved[k]['torque_rms_nm']:.3g}",
                "range binds [% frames]": "—" if binds is None else f"{100 * binds:.1f}",
            }
            for m in models:
                c = curves[m][t["name"]] if scoring == "oracle" else curves[m][t["name"]]["nominal"]
                row[f"{m} RMSE [mm]"] = f"{c['rmse_mm']:.2f}"
                row[f"{m} ratio"] = f"{c['ratio']:.2f} [{c['ratio_ci'][0]:.2f}, {c['ratio_ci'][1]:.2f}]"
                summary_rows.append(
                    {
                        "model": m,
                        "kind": t["family"],
                        "severity": float(t["severity"]),
                        "binds": None if binds is None else float(binds),
                        "scoring": scoring,
                        "ratio": float(c["ratio"]),
                        "ratio_ci": [float(c["ratio_ci"][0]), float(c["ratio_ci"][1])],
                    }
                )
            table.append(row)
    return table, summary_rows


def _sums(r: dict, n: int, key: str = "e") -> np.ndarray:
    """(episodes of the file, 3) sums of e², e, count of the error ``key``, indexed by episode row."""
    out = np.zeros((n, 3))
    flat = r[key].reshape(len(r[key]), -1).astype(np.float64)
    np.add.at(out[:, 0], r["episode"], (flat**2).sum(1))
    np.add.at(out[:, 1], r["episode"], flat.sum(1))
    np.add.at(out[:, 2], r["episode"], flat.shape[1])
    return out


def _ratio_ci(pert: np.ndarray, twin: np.ndarray, n_boot: int, seed: int) -> tuple[float, float]:
    """Paired bootstrap over episodes of the seed-mean RMSE ratio perturbed / twin."""
    E = pert.shape[1]
    draws = np.random.default_rng(seed).integers(0, E, size=(n_boot, E))
    bp, bt = pert[:, draws].sum(2), twin[:, draws].sum(2)  # (S, B, 3)
    ratio = np.sqrt(bp[..., 0] / bp[..., 2]).mean(0) / np.sqrt(bt[..., 0] / bt[..., 2]).mean(0)
    return float(np.percentile(ratio, 2.5)), float(np.percentile(ratio, 97.5))


def _true_shift(pert: dict, twin: dict, n_cfg: int) -> dict[int, float]:
    shift = {}
    for k in range(1, n_cfg):
        rows = pert["config"] == k
        shift[k] = float(np.linalg.norm(pert["ee_true"][rows] - twin["ee_true"][rows], axis=-1).mean() * 1e3)
    return shift


def _plots(out, models, tests, curves, results, runs, seeds, perturbed, twin, H, rate, settings) -> list[str]:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(FAMILIES), figsize=(3.4 * len(FAMILIES), 3.6))
    titles = {
        "link": "loop-link length",
        "range": "passive-joint range",
        "payload": "payload (of moving mass)",
        "damping": "joint damping",
        "friction": "dry friction",
        "combined": "combined",
    }
    xlabels = {
        "link": "length change [%]",
        "range": "nominal frames cut [%] (negative)",
        "payload": "payload [%]",
        "damping": "damping increase [%]",
        "friction": "of RMS drive torque [%]",
        "combined": "grade",
    }
    for ax, fam in zip(axes, FAMILIES, strict=True):
        for i, m in enumerate(models):
            for scoring, style in (("oracle", "-"), ("nominal", "--")):
                cs = [c if scoring == "oracle" else c.get("nominal") for c in curves[m].values() if c["family"] == fam]
                if not cs or any(c is None for c in cs):
                    continue
                sev = [c["severity"] for c in curves[m].values() if c["family"] == fam]
                pts = sorted([(x, c["ratio"], *c["ratio_ci"]) for x, c in zip(sev, cs, strict=True)] + [(0.0, 1.0, 1.0, 1.0)])
                x, y, lo, hi = (np.array(v) for v in zip(*pts, strict=True))
                label = m if scoring == "oracle" else f"{m} (nominal FK)"
                ax.errorbar(x, y, yerr=[y - lo, hi - y], fmt=style, marker="o", ms=3, capsize=2, color=f"C{i}", label=label)
        ax.axhline(1.0, color="gray", lw=0.8)
        if fam == "link":
            ax.set_yscale("log")
        ax.set_title(titles[fam])
        ax.set_xlabel(xlabels[fam])
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("RMSE ratio perturbed / nominal twin")
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "disturbance_vs_severity.png", dpi=80)
    plt.close(fig)

    # Fig. 8: one episode of the hardest combined structure, true / nominal prediction / perturbed prediction
    focus = settings.trajectory_model
    focus = focus if focus in models else models[-1]
    k = len(tests)  # the last structure: combined, highest grade
    P, T = results[(runs[(focus, seeds[0])], str(perturbed))], results[(runs[(focus, seeds[0])], str(twin))]
    rows = np.flatnonzero(P["config"] == k)
    episode = P["episode"][rows[0]]
    sel = rows[P["episode"][rows] == episode]
    sel = sel[np.argsort(P["t"][sel])]
    sel = sel[(P["t"][sel] - P["t"][sel][0]) % H == 0]
    t = (P["t"][sel][:, None] + np.arange(1, H + 1)).reshape(-1) / rate
    fig, axes = plt.subplots(3, 1, figsize=(8, 6), sharex=True)
    for i, axis in enumerate("xyz"):
        axes[i].plot(t, P["ee_true"][sel, :, i].reshape(-1) * 1e3, color="black", lw=1.5, label="true (perturbed structure)")
        axes[i].plot(t, P["ee_pred"][sel, :, i].reshape(-1) * 1e3, "--", color="tab:red", label=f"{focus}: prediction on the perturbed structure")
        axes[i].plot(t, T["ee_true"][sel, :, i].reshape(-1) * 1e3, color="gray", lw=1, alpha=0.7, label="true (nominal twin)")
        axes[i].plot(t, T["ee_pred"][sel, :, i].reshape(-1) * 1e3, ":", color="tab:blue", label=f"{focus}: prediction on the nominal twin")
        axes[i].set_ylabel(f"{axis} [mm]")
    axes[0].legend(fontsize=7, ncol=2)
    axes[-1].set_xlabel("time [s] (tiled 100 ms forecasts)")
    fig.suptitle(f"{tests[k - 1]['name']}, episode {episode}")
    fig.tight_layout()
    fig.savefig(out / "disturbance_trajectory.png", dpi=80)
    plt.close(fig)
    return ["disturbance_vs_severity.png", "disturbance_trajectory.png"]
