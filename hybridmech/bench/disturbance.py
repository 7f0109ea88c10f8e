"""Structural-disturbance robustness (seed-paper §V.C, Fig. 8; SPEC §8): train on the nominal
structure only, test on structures the models never saw, at graded severities.

Perturbations (``hybridmech/sim/perturb.py``), each a structural configuration of one test file:

- a loop link's length ±1 %, ±2 %, ±5 % (``link:NAME=1.01`` …; the link closing the loop),
- a passive joint's range −10 %, −25 %, −50 % of its width about its centre (``range:JOINT=0.9`` …),
- a payload at the end effector of +10 %, +25 %, +50 % of the mechanism's *moving mass* (the summed
  mass of every body that carries a joint; 4.96 kg for the 6-dof mechanism), ``payload=KG``,
- the three combined, at each of the three grades.

Paired design. A second *twin* file is generated with the same scenario and seed but every
variant replaced by the no-op ``payload=0``: episode i of the twin runs the same reference motion,
the same noise stream and the same controller as episode i of the test file, on the nominal
structure. The degradation ratio of a model for a perturbation is RMSE(perturbed episodes) /
RMSE(the same episodes' nominal twins), with a paired bootstrap over episodes.

Leakage guard: ``assert_unseen`` checks, from each run's own checkpoint, that the compiled-model
hash (``config_id``) of every perturbed test structure differs from that of every structure in the
run's training and validation episodes; it raises ``LeakageError`` otherwise.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from hybridmech.bench.ablation import nominal_data
from hybridmech.bench.common import config_ids, dataset, evaluate_detail, pool_map, pyplot, rmse_mae, train_all
from hybridmech.bench.result import Result
from hybridmech.bench.settings import DisturbanceSettings, DisturbanceTest, with_ablation_data
from hybridmech.core.errors import UserError


class LeakageError(AssertionError):
    """A disturbance test structure appears in a model's training (or validation) data."""


def training_config_ids(run: Path) -> set[str]:
    """config_id of every structure in the train and val episodes the run was trained on (read
    from its checkpoint: its data files and its held-out configurations)."""
    from hybridmech.data import open_dataset
    from hybridmech.learn import checkpoint
    from hybridmech.learn.windows import Source

    ckpt = checkpoint.load(run)
    holdout = ckpt["spec"].get("holdout_configs", [])
    seen = set()
    for f in ckpt["data"]["files"]:
        src = Source.open(f["path"])
        rows = np.concatenate([src.episodes_of("train", holdout), src.episodes_of("val", holdout)])
        with open_dataset(f["path"]) as ds:
            for k in np.unique(src.episode_config[rows]):
                seen.add(str(ds.file["configs"][str(int(k))].attrs["config_id"]))
    return seen


def assert_unseen(run: Path, test_file: Path, test_configs: list[int]) -> None:
    seen = training_config_ids(run)
    ids = config_ids(test_file)
    leaked = [k for k in test_configs if ids[k] in seen]
    if leaked:
        raise LeakageError(
            f"{run}: disturbance test configurations {leaked} of {test_file} (config_id {[ids[k] for k in leaked]}) appear in its training data"
        )


def moving_mass(dof: int) -> float:
    from hybridmech.sim.mechanism import build

    m = build(dof=dof).model
    return float(sum(m.body_mass[b] for b in range(m.nbody) if m.body_jntnum[b] > 0))


def perturbations(dof: int, settings: DisturbanceSettings, train_data: Path | None) -> tuple[list[dict], dict]:
    """The graded test structures: name, family, signed severity (%) and perturbation strings."""
    from hybridmech.sim.mechanism import build

    base = build(dof=dof)
    m = base.model
    in_loop = {m.body(m.jnt_bodyid[m.joint(j.name).id]).name for j in base.joints if j.loop}
    loop_links = [link.name for link in base.info.links if link.body in in_loop]
    link = loop_links[-1] if settings.link == "auto" else settings.link  # the link that closes the loop (the coupler of the 6-dof arm)
    joint = _most_used_passive(base, train_data) if settings.passive_joint == "auto" else settings.passive_joint
    mass = moving_mass(dof)
    out = []
    for pct in settings.link_pct:
        for sign in (-1, 1):
            out.append(
                {
                    "name": f"link {link} {sign * pct:+g}%",
                    "family": "link",
                    "severity": sign * pct,
                    "grade": settings.link_pct.index(pct) + 1,
                    "perturb": [f"link:{link}={1 + sign * pct / 100:g}"],
                }
            )
    for pct in settings.range_pct:
        out.append(
            {
                "name": f"range {joint} −{pct:g}%",
                "family": "range",
                "severity": -pct,
                "grade": settings.range_pct.index(pct) + 1,
                "perturb": [f"range:{joint}={1 - pct / 100:g}"],
            }
        )
    for pct in settings.payload_pct:
        out.append(
            {
                "name": f"payload +{pct:g}% ({mass * pct / 100:.2f} kg)",
                "family": "payload",
                "severity": pct,
                "grade": settings.payload_pct.index(pct) + 1,
                "perturb": [f"payload={mass * pct / 100:.4g}"],
            }
        )
    for g, (lp, rp, pp) in enumerate(zip(settings.link_pct, settings.range_pct, settings.payload_pct, strict=True)):
        out.append(
            {
                "name": f"combined grade {g + 1} (link +{lp:g}%, range −{rp:g}%, payload +{pp:g}%)",
                "family": "combined",
                "severity": g + 1,
                "grade": g + 1,
                "perturb": [f"link:{link}={1 + lp / 100:g}", f"range:{joint}={1 - rp / 100:g}", f"payload={mass * pp / 100:.4g}"],
            }
        )
    return out, {"link": link, "passive_joint": joint, "moving_mass_kg": mass}


def _most_used_passive(base, train_data: Path) -> str:
    """The passive joint whose nominal training motion uses the largest share of its range."""
    from hybridmech.data import open_dataset

    passive = [j for j in base.joints if not j.actuated and j.range is not None]
    with open_dataset(train_data) as ds:
        names = list(ds.joint_names)
        q = ds.file["data"]["q_exact"][::50]
    use = {j.name: np.abs(q[:, names.index(j.name)] - 0.5 * (j.range[0] + j.range[1])).max() / (0.5 * (j.range[1] - j.range[0])) for j in passive}
    return max(use, key=use.get)


def _eval(task):
    import torch

    torch.set_num_threads(1)
    run, path, stride = task
    d = evaluate_detail(Path(run), [Path(path)], "all", window_stride=stride)
    return {
        "e": d.e.astype(np.float32),
        "episode": d.episode,
        "config": d.config,
        "t": d.t,
        "ee_pred": d.ee_pred.astype(np.float32),
        "ee_true": d.ee_true.astype(np.float32),
        "q_true": d.q_true.astype(np.float32),
        "mask": d.mask,
    }


def _test_files(dof: int, test: DisturbanceTest, tests: list[dict]) -> tuple[Path, Path, list[str]]:
    """The perturbed test file (nominal + every structure of ``tests``), its nominal twin, and the
    test file's config_ids."""
    n_cfg = 1 + len(tests)
    common = {"dof": dof, "episodes": n_cfg * test.episodes_per_config, "duration_s": test.duration_s, "seed": test.seed, "configurations": n_cfg}
    perturbed = dataset("disturbance", **common, variants=[tuple(t["perturb"]) for t in tests])
    twin = dataset("disturbance-twin", **common, variants=[("payload=0",)] * len(tests))
    ids, twin_ids = config_ids(perturbed), config_ids(twin)
    assert len(set(twin_ids)) == 1 and twin_ids[0] == ids[0], "the twin file must hold the nominal structure only"
    assert len(set(ids[1:])) == len(tests) and ids[0] not in ids[1:], "every perturbation must compile to a distinct, non-nominal structure"
    return perturbed, twin, ids


def run(settings: DisturbanceSettings, *, out: Path, quick: bool) -> Result:
    models, seeds, workers = list(settings.models), list(settings.seeds), settings.workers
    settings = with_ablation_data(settings, quick)  # by default the ablation suite's data and budget, so its runs are reused
    train_data = nominal_data(settings.data)
    budget = settings.budget
    dof = settings.data.dof
    tests, meta = perturbations(dof, settings, train_data)
    test = settings.test
    n_cfg = 1 + len(tests)
    perturbed, twin, ids = _test_files(dof, test, tests)

    runs = train_all(models, seeds, budget, train_data, workers)
    test_configs = list(range(1, n_cfg))
    for run_path in set(runs.values()):  # the guard: no test structure in any run's training data
        assert_unseen(run_path, perturbed, test_configs)

    stride = settings.window_stride
    H = json.loads((runs[(models[0], seeds[0])] / "config.json").read_text())["spec"]["horizon"]
    if H % stride:
        raise UserError(f"disturbance settings: `window_stride` {stride} must divide the horizon {H} (tiled trajectories)")
    keys = sorted({runs[(m, s)] for m in models for s in seeds})
    tasks = [(str(r), str(p), stride) for r in keys for p in (perturbed, twin)]
    results = dict(zip([(Path(t[0]), t[1]) for t in tasks], pool_map(_eval, tasks, workers), strict=True))

    from hybridmech.data import open_dataset

    with open_dataset(perturbed) as ds:
        episode_config = ds.episodes.config.copy()
    n_episodes = len(episode_config)
    spec = json.loads((runs[(models[0], seeds[0])] / "config.json").read_text())["spec"]
    binding = _range_binding(perturbed, twin, tests, meta["passive_joint"], dof)
    shift = _true_shift(results[(keys[0], str(perturbed))], results[(keys[0], str(twin))], n_cfg)

    rng_seed = settings.bootstrap_seed
    table, curves = [], {}
    nominal = {}
    for m in models:
        sums_twin = []
        for s in seeds:
            r = results[(runs[(m, s)], str(twin))]
            sums_twin.append(_sums(r, n_episodes))
        nominal[m] = float(np.mean([rmse_mae(x.sum(0, keepdims=True))[0] for x in sums_twin]))
    for k, t in enumerate(tests, start=1):
        counted = [_sums(results[(runs[(m, s)], str(f))], n_episodes)[:, 2] > 0 for m in models for s in seeds for f in (perturbed, twin)]
        rows_k = np.flatnonzero((episode_config == k) & np.logical_and.reduce(counted))  # episodes valid in both files
        row = {"perturbation": t["name"], "true EE shift [mm]": f"{shift[k]:.1f}"}
        if t["family"] in ("range", "combined"):
            row["range binds [% frames]"] = f"{100 * binding[k]:.1f}"
        else:
            row["range binds [% frames]"] = "—"
        for m in models:
            pert_sums = np.stack([_sums(results[(runs[(m, s)], str(perturbed))], n_episodes)[rows_k] for s in seeds])  # (S, E, 3)
            twin_sums = np.stack([_sums(results[(runs[(m, s)], str(twin))], n_episodes)[rows_k] for s in seeds])
            rp = np.mean([rmse_mae(p)[0] for p in pert_sums])
            rt = np.mean([rmse_mae(p)[0] for p in twin_sums])
            ratio = rp / rt
            lo, hi = _ratio_ci(pert_sums, twin_sums, settings.bootstrap, rng_seed)
            curves.setdefault(m, {})[t["name"]] = {
                "family": t["family"],
                "severity": t["severity"],
                "rmse_mm": rp,
                "rmse_twin_mm": rt,
                "ratio": ratio,
                "ratio_ci": [lo, hi],
                "episodes": len(rows_k),
            }
            row[f"{m} RMSE [mm]"] = f"{rp:.2f}"
            row[f"{m} ratio"] = f"{ratio:.2f} [{lo:.2f}, {hi:.2f}]"
        table.append(row)
    nominal_row = {"perturbation": "nominal twins (all test episodes)", "true EE shift [mm]": "0.0", "range binds [% frames]": "—"}
    for m in models:
        nominal_row[f"{m} RMSE [mm]"] = f"{nominal[m]:.2f}"
        nominal_row[f"{m} ratio"] = "1"
    table.insert(0, nominal_row)

    caption = (
        "Structural disturbance (Fig. 8). Models trained on the nominal structure only (the ablation runs); every test structure is unseen "
        "(asserted from each checkpoint's training data by compiled-model hash). RMSE: per-frame Euclidean end-effector error over every "
        f"{'' if stride == 1 else f'{stride}-th '}window and horizon steps 1..{H}, forward kinematics of each structure's own geometry, mean over {len(seeds)} seed(s). "
        "ratio = RMSE on the perturbed episodes / RMSE on their nominal twins (same reference motion, noise and controller, nominal structure), "
        f"[95 % paired bootstrap CI over the {test.episodes_per_config} episodes per structure]. Payload grades are fractions of the moving mass "
        f"({meta['moving_mass_kg']:.2f} kg = the summed mass of every body that carries a joint). 'true EE shift' = mean distance between the perturbed and "
        "twin true end-effector paths (how much the structure change moves the mechanism); 'range binds' = share of frames the restricted joint sits at its new limit (±0.5 %)."
    )
    plots = _plots(out, models, tests, curves, results, runs, seeds, perturbed, twin, H, spec["rate_hz"], settings)
    worst = {m: max(curves[m].values(), key=lambda c: c["ratio"]) for m in models}
    summary = (
        f"Trained on the nominal 6-dof structure, tested on {len(tests)} unseen structures ({test.episodes_per_config} episodes × {test.duration_s:g} s each, with nominal twins). "
        + "Largest degradation per model: "
        + "; ".join(f"{m} ×{worst[m]['ratio']:.2f} ({[t['name'] for t in tests if curves[m][t['name']] is worst[m]][0]})" for m in models)
        + "."
    )
    data = {
        "train_data": str(train_data),
        "test_file": str(perturbed),
        "twin_file": str(twin),
        "config_ids": ids,
        "structures": tests,
        **meta,
        "nominal_twin_rmse_mm": nominal,
        "curves": curves,
        "true_ee_shift_mm": {tests[k - 1]["name"]: shift[k] for k in range(1, n_cfg)},
        "range_binding_share": {tests[k - 1]["name"]: binding[k] for k in binding},
        "seeds": seeds,
        "leakage_check": "passed: no test config_id among the training/validation config_ids of any run",
    }
    return Result("disturbance", summary, {caption: table}, data, plots)


def _sums(r: dict, n: int) -> np.ndarray:
    """(episodes of the file, 3) sums of e², e, count, indexed by episode row."""
    out = np.zeros((n, 3))
    flat = r["e"].reshape(len(r["e"]), -1).astype(np.float64)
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


def _range_binding(perturbed: Path, twin: Path, tests: list[dict], joint: str, dof: int) -> dict[int, float]:
    """Share of frames at which the restricted passive joint is within 0.5 % of its new limits."""
    from hybridmech.data import open_dataset
    from hybridmech.sim.mechanism import build

    out = {}
    with open_dataset(perturbed) as ds:
        names = list(ds.joint_names)
        j = names.index(joint)
        q = ds.file["data"]["q_exact"][:, j]
        start, length, config = ds.episodes.start, ds.episodes.length, ds.episodes.config
    for k, t in enumerate(tests, start=1):
        ranges = [p for p in t["perturb"] if p.startswith("range:")]
        if not ranges:
            continue
        mech = build(dof=dof, perturbations=ranges)
        lo, hi = next(jj.range for jj in mech.joints if jj.name == joint)
        tol = 0.005 * (hi - lo)
        frames = np.concatenate([q[start[e] : start[e] + length[e]] for e in np.flatnonzero(config == k)])
        out[k] = float(((frames <= lo + tol) | (frames >= hi - tol)).mean())
    return out


def _plots(out, models, tests, curves, results, runs, seeds, perturbed, twin, H, rate, settings) -> list[str]:
    plt = pyplot()
    families = ["link", "range", "payload", "combined"]
    fig, axes = plt.subplots(1, 4, figsize=(15, 3.6), sharey=True)
    for ax, fam in zip(axes, families, strict=True):
        for m in models:
            pts = sorted((c["severity"], c["ratio"], *c["ratio_ci"]) for c in curves[m].values() if c["family"] == fam)
            pts = [(0.0, 1.0, 1.0, 1.0)] + pts if fam != "link" else sorted(pts + [(0.0, 1.0, 1.0, 1.0)])
            x, y, lo, hi = (np.array(v) for v in zip(*pts, strict=True))
            ax.errorbar(x, y, yerr=[y - lo, hi - y], marker="o", ms=3, capsize=2, label=m)
        ax.axhline(1.0, color="gray", lw=0.8)
        ax.set_title({"link": "loop-link length", "range": "passive-joint range", "payload": "payload (of moving mass)", "combined": "combined"}[fam])
        ax.set_xlabel({"link": "length change [%]", "range": "range change [%]", "payload": "payload [%]", "combined": "grade"}[fam])
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("RMSE ratio perturbed / nominal twin")
    axes[-1].legend(fontsize=7)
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
