"""Metrics in physical units (millimetres of end-effector error, radians of joint angle) and the plots a reader of the paper expects.

Every metric is computed on every window of the split (none dropped) and printed next to its
definition (``DEFINITIONS``). End-effector and joint positions come from forward kinematics of
the predicted angles with the kinematics of each episode's own structural configuration, against
the logged (exact) positions.
"""

from __future__ import annotations

import json
import re
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from hybridmech.core.errors import UserError
from hybridmech.learn import checkpoint, inference
from hybridmech.learn.batches import Windows
from hybridmech.learn.checks import check_data, check_distinct_episodes, episode_identities
from hybridmech.learn.kinematics import ForwardKinematics, matrix_to_quat
from hybridmech.learn.windows import Files, Normalizer, Source, WindowSpec, check_commanded

DEFINITIONS = {
    "ee_rmse_mm": "end-effector position error e = ‖p̂ − p‖ (Euclidean, per frame); RMSE = sqrt(mean e²) over all windows and horizon steps 1..H",
    "ee_mae_mm": "mean e over all windows and horizon steps 1..H",
    "ee_rmse_final_mm": "RMSE of e at the last horizon step k = H only",
    "ee_rmse_by_step_mm": "RMSE of e at each horizon step k = 1..H (not averaged over 1..k)",
    "joint_pos_rmse_mm": "per joint: RMSE of the Euclidean error of its anchor position (forward kinematics), all steps",
    "joint_pos_mae_mm": "per joint: mean Euclidean error of its anchor position, all steps",
    "joint_angle_rmse_deg": "per joint: RMSE of the joint angle, all steps",
    "joint_angle_mae_deg": "per joint: mean absolute joint-angle error, all steps",
    "loop_violation_mm": "mean over loops, windows and steps of the gap ‖s_a − s_b‖ between the two sites closing each loop, at the predicted angles",
    "loop_violation_max_mm": "largest loop gap at the predicted angles",
    "loop_violation_true_mm": "the same mean gap at the true angles (the simulator's own, µm level)",
    "smoothness_hf_ratio": "high-frequency energy of the predicted acceleration (second difference over the horizon, anchored at q(t); spectral bins above 1/4 of the sample rate) divided by that of the true acceleration; 1 = as smooth as the truth",
    "ee_orient_rmse_deg": "end-effector orientation error: geodesic angle 2·acos|⟨q̂, q⟩| between the predicted (forward kinematics) and logged orientation; RMSE over all windows and steps",
    "ee_orient_mae_deg": "mean of the same angle",
    "physics_residual": "label-free equation-of-motion residual L_eom of the predictions (physics_loss.py): the Lagrange equation at the predicted angles with the applied torque, projected on the loop-consistent directions, mean squared in the MSE term's units; needs no future state",
    "physics_residual_true": "the same residual of the true future (its finite-difference floor)",
    "parameters": "trainable parameters",
    "latency_ms": "median wall time of one prediction at batch 1 (input window to future angles), current torch threads",
    "windows": "windows evaluated (every window of the split; none dropped)",
}


@dataclass
class Predictions:
    q_pred: np.ndarray  # (N, H, J) rad
    q_true: np.ndarray  # (N, H, J) rad
    q_last: np.ndarray  # (N, J)
    q_anchor: np.ndarray | None  # (N, J) exact q(t)
    mask: np.ndarray  # (N, J)
    meta: np.ndarray  # (N, 4) file slot, config, episode, t
    ee_true: np.ndarray | None  # (N, H, 3)
    anchors_true: np.ndarray | None  # (N, H, J, 3)
    physics_pred: float = float("nan")
    physics_true: float = float("nan")
    ee_quat_true: np.ndarray | None = None  # (N, H, 4)


@torch.no_grad()
def run_model(model, stream, device: torch.device, rate_hz: float, with_physics: bool = False) -> Predictions:
    """Every window of ``stream`` through ``model``; with ``with_physics`` (a stream with the
    "physics" fields) also the label-free residual of the predictions and of the truth."""
    model.eval()
    parts: dict[str, list] = {k: [] for k in ("q_pred", "q_true", "q_last", "q_anchor", "mask", "meta", "ee", "ee_quat", "anchors")}
    phy_pred = phy_true = 0.0
    count = 0
    prior = None
    if with_physics:
        from hybridmech.learn.physics_loss import PhysicsPrior

        prior = PhysicsPrior(stream.files, stream.spec, torch.float64).to(device)
    for batch in stream:
        batch = {k: v.to(device) for k, v in batch.items()}
        with inference.numpy_paths():  # evaluation: the numpy paths where a model has them
            q_pred = batch["q_last"].unsqueeze(1) + model(batch)
        if prior is not None and "tau_bar" in batch:
            n = len(q_pred)
            phy_pred += prior.terms(q_pred.double(), batch)[0].item() * n
            phy_true += prior.terms(batch["y"].double(), batch)[0].item() * n
            count += n
        parts["q_pred"].append(q_pred.double().cpu().numpy())
        parts["q_true"].append(batch["y"].double().cpu().numpy())
        parts["q_last"].append(batch["q_last"].double().cpu().numpy())
        parts["mask"].append(batch["mask"].cpu().numpy())
        parts["meta"].append(batch["meta"].cpu().numpy())
        for key in ("q_anchor", "ee", "ee_quat", "anchors"):
            if key in batch:
                parts[key].append(batch[key].double().cpu().numpy())
    if not parts["q_pred"]:
        raise UserError(f"the {stream.split} split has no windows (episodes shorter than t_in + horizon?)")
    cat = {k: np.concatenate(v) if v else None for k, v in parts.items()}
    return Predictions(
        cat["q_pred"],
        cat["q_true"],
        cat["q_last"],
        cat["q_anchor"],
        cat["mask"],
        cat["meta"],
        cat["ee"],
        cat["anchors"],
        phy_pred / max(count, 1) if count else float("nan"),
        phy_true / max(count, 1) if count else float("nan"),
        cat["ee_quat"],
    )


def config_kinematics(files: Files) -> list[ForwardKinematics]:
    """Float64 forward kinematics of every structural configuration, in the stream's global config order."""
    return [ForwardKinematics.from_mjcf(xml, torch.float64) for src in files.sources for xml in src.config_mjcf]


def kinematics_of(pred: Predictions, fks: list[ForwardKinematics], q: np.ndarray) -> dict[str, np.ndarray]:
    """FK of angles q (N, H, J) per window's configuration: ee (N, H, 3), ee_quat (N, H, 4),
    anchors (N, H, J, 3), gaps (N, H, L)."""
    N, H, J = q.shape
    ee = np.zeros((N, H, 3))
    ee_quat = np.zeros((N, H, 4))
    anchors = np.zeros((N, H, J, 3))
    loops = max(len(fk.loop_pairs) for fk in fks)
    gaps = np.full((N, H, loops), np.nan)
    for c in np.unique(pred.meta[:, 1]):
        rows = np.flatnonzero(pred.meta[:, 1] == c)
        fk = fks[c]
        qt = torch.from_numpy(q[rows][..., : fk.nq])
        out = fk(qt)
        ee[rows] = out["sites"][..., fk.ee_site, :].numpy()
        ee_quat[rows] = matrix_to_quat(out["site_rot"][..., fk.ee_site, :, :]).numpy()
        anchors[rows, :, : fk.njnt] = out["anchors"].numpy()
        if fk.loop_pairs:
            gaps[rows, :, : len(fk.loop_pairs)] = fk.loop_gaps(qt, out).numpy()
    return {"ee": ee, "ee_quat": ee_quat, "anchors": anchors, "gaps": gaps}


def orientation_error_deg(quat_pred: np.ndarray, quat_true: np.ndarray) -> np.ndarray:
    """Geodesic angle (..., ) in degrees between unit quaternions (..., 4), sign-invariant."""
    dot = np.abs(np.sum(quat_pred * quat_true, -1) / (np.linalg.norm(quat_pred, axis=-1) * np.linalg.norm(quat_true, axis=-1)))
    return np.rad2deg(2 * np.arccos(np.clip(dot, 0.0, 1.0)))


def ee_error_mm(pred: Predictions, fks) -> np.ndarray:
    """Per-frame Euclidean end-effector error e (N, H) in mm."""
    ee = kinematics_of(pred, fks, pred.q_pred)["ee"]
    return np.linalg.norm(ee - pred.ee_true, axis=-1) * 1e3


def _hf_energy(q_seq: np.ndarray) -> np.ndarray:
    """(N, H+1, J) -> high-frequency energy of the second difference, per window (N,)."""
    acc = q_seq[:, 2:] - 2 * q_seq[:, 1:-1] + q_seq[:, :-2]  # (N, H-1, J)
    spectrum = np.abs(np.fft.rfft(acc - acc.mean(1, keepdims=True), axis=1)) ** 2  # (N, F, J)
    freqs = np.fft.rfftfreq(acc.shape[1])  # cycles per sample, 0..0.5
    return spectrum[:, freqs > 0.25].sum((1, 2))


def compute_metrics(pred: Predictions, fks, joint_names: list[str], model=None, latency_batch=None) -> dict:
    mask = pred.mask
    kin = kinematics_of(pred, fks, pred.q_pred)
    kin_true_gaps = kinematics_of(pred, fks, pred.q_true)["gaps"]
    e = np.linalg.norm(kin["ee"] - pred.ee_true, axis=-1) * 1e3  # (N, H) mm
    joint_e = np.linalg.norm(kin["anchors"] - pred.anchors_true, axis=-1) * 1e3  # (N, H, J) mm
    angle_e = np.rad2deg(np.abs(pred.q_pred - pred.q_true))  # (N, H, J) deg
    J = len(joint_names)
    per_joint = lambda a, f: [float(f(a[:, :, j][mask[:, j]])) for j in range(J)]  # noqa: E731
    rms = lambda a: np.sqrt(np.mean(a**2))  # noqa: E731
    anchor = pred.q_anchor if pred.q_anchor is not None else pred.q_last
    hf_pred = _hf_energy(np.concatenate([anchor[:, None], pred.q_pred], 1))
    hf_true = _hf_energy(np.concatenate([anchor[:, None], pred.q_true], 1))
    metrics = {
        "windows": int(len(e)),
        "ee_rmse_mm": float(rms(e)),
        "ee_mae_mm": float(e.mean()),
        "ee_rmse_final_mm": float(rms(e[:, -1])),
        "ee_rmse_by_step_mm": [float(rms(e[:, k])) for k in range(e.shape[1])],
        "ee_mae_by_step_mm": [float(e[:, k].mean()) for k in range(e.shape[1])],
        "joint_pos_rmse_mm": dict(zip(joint_names, per_joint(joint_e, rms), strict=True)),
        "joint_pos_mae_mm": dict(zip(joint_names, per_joint(joint_e, np.mean), strict=True)),
        "joint_angle_rmse_deg": dict(zip(joint_names, per_joint(angle_e, rms), strict=True)),
        "joint_angle_mae_deg": dict(zip(joint_names, per_joint(angle_e, np.mean), strict=True)),
        "loop_violation_mm": float(np.nanmean(kin["gaps"]) * 1e3) if np.isfinite(kin["gaps"]).any() else 0.0,
        "loop_violation_max_mm": float(np.nanmax(kin["gaps"]) * 1e3) if np.isfinite(kin["gaps"]).any() else 0.0,
        "loop_violation_true_mm": float(np.nanmean(kin_true_gaps) * 1e3) if np.isfinite(kin_true_gaps).any() else 0.0,
        "smoothness_hf_ratio": float(hf_pred.sum() / max(hf_true.sum(), 1e-300)),
        **_orientation_metrics(kin["ee_quat"], pred.ee_quat_true),
        "physics_residual": pred.physics_pred,
        "physics_residual_true": pred.physics_true,
    }
    if model is not None:
        from hybridmech.learn.models import count_parameters

        metrics["parameters"] = count_parameters(model)
        if latency_batch is not None:
            metrics["latency_ms"] = latency_ms(model, latency_batch)
    return metrics, {"ee_error": e, "joint_error": joint_e, "ee_pred": kin["ee"]}


def _orientation_metrics(quat_pred: np.ndarray, quat_true: np.ndarray | None) -> dict:
    if quat_true is None:
        return {}
    angle = orientation_error_deg(quat_pred, quat_true)  # (N, H)
    return {"ee_orient_rmse_deg": float(np.sqrt(np.mean(angle**2))), "ee_orient_mae_deg": float(angle.mean())}


@torch.no_grad()
@inference.numpy_paths()
def latency_ms(model, batch: dict, repeats: int = 50) -> float:
    """Median batch-1 latency of the model's forward pass as a Predictor runs it, in ms."""
    one = {k: v[:1] for k, v in batch.items()}
    for _ in range(5):
        model(one)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        model(one)
        times.append(time.perf_counter() - t0)
    return float(np.median(times) * 1e3)


# ---------------------------------------------------------------------------------------------
# evaluating a run


def eval_files(ckpt: dict, data: list[str] | None, spec: WindowSpec, allow_changed_data: bool = False) -> Files:
    """The files of the evaluation files, mapped onto the model's training files; a one-line
    error when a file's joints differ from every training file's and the model cannot handle it,
    and (unless ``allow_changed_data``) when a training file has changed since the run read it
    (its fingerprint, as ``train --resume`` checks): regenerated with more episodes at the same
    path, its test split would hold episodes the model trained on."""
    trained = ckpt["data"]["files"]
    normalizers = [Normalizer(**n) for n in ckpt["data"]["normalizers"]]
    for n in normalizers:
        check_commanded(n, spec, ckpt.get("path", "checkpoint"))
    paths = data or [f["path"] for f in trained]
    resolved = [str(Path(p).resolve()) for p in paths]
    twice = sorted({p for p in resolved if resolved.count(p) > 1})
    if twice:
        raise UserError(f"{twice[0]} is given twice; give each dataset once (its windows would count twice in every metric)")
    sources = [Source.open(p) for p in paths]
    if not allow_changed_data:
        check_unchanged(ckpt, sources)
    check_distinct_episodes(sources, spec, "evaluate")  # an episode in two of the files would count twice
    check_data(sources, spec)  # every episode of the channels a window reads, whichever split it is in
    slots, norms = [], []
    joint_agnostic = checkpoint.model_name(ckpt) in ("zero-velocity", "constant-velocity")
    for src in sources:
        match = [k for k, f in enumerate(trained) if f["joint_names"] == src.joint_names]
        if match:
            slots.append(match[0])
            norms.append(normalizers[match[0]])
        elif joint_agnostic:  # parameter-free, per joint: any mechanism works (normalization only feeds x)
            slots.append(0)
            norms.append(
                Normalizer.fit(
                    src,
                    src.episodes_of("train", spec.holdout_configs)
                    if len(src.episodes_of("train", spec.holdout_configs))
                    else src.episodes_of("all", []),
                    spec,
                )
            )
        else:
            want = " / ".join(",".join(f["joint_names"]) for f in trained)
            raise UserError(
                f"{src.path}: its joints ({','.join(src.joint_names)}) differ from the joints model {checkpoint.model_name(ckpt)} was trained on ({want}); evaluate on a dataset of the same mechanism or retrain"
            )
    joints = (
        max([len(f["joint_names"]) for f in trained] + [s.joints for s in sources]) if joint_agnostic else max(len(f["joint_names"]) for f in trained)
    )
    return Files(sources, norms, slots, joints)


def check_unchanged(ckpt: dict, sources: list[Source]) -> None:
    """A one-line UserError for an evaluation file at the path of one of the run's training files
    whose fingerprint is no longer the one the run was trained on."""
    trained = {f["path"]: f.get("fingerprint") for f in ckpt["data"]["files"]}
    for src in sources:
        then = trained.get(str(Path(src.path).resolve()))
        if then is not None and then != src.fingerprint:
            raise UserError(
                f"{src.path}: the data {ckpt.get('path', 'this run')} was trained on has changed since (another fingerprint: regenerated or replaced), "
                "so its splits may now put the run's training episodes in the one evaluated; restore the file, evaluate other data with `data`, "
                "or pass `allow_changed_data` to evaluate it anyway"
            )


def check_not_trained_on(ckpt: dict, files: Files, spec: WindowSpec, split: str) -> None:
    """A one-line UserError when the evaluated split (val, test or ood) holds an episode the run
    trained on: the same seed stream and configuration as one of the training episodes of its
    training files (read from those files where they are still there and unchanged). A file
    generated from the training file's seed with more episodes at another path is such data."""
    if split not in ("val", "test", "ood"):
        return  # train, all and config:K include the training episodes by what they ask
    seen: dict[tuple[int, str], tuple[str, int]] = {}
    for f in ckpt["data"]["files"]:
        path = Path(f["path"])
        if not path.is_file():
            continue
        try:
            src = Source.open(path)
        except UserError:
            continue
        if src.fingerprint != f.get("fingerprint"):
            continue  # changed since (check_unchanged refuses it unless allowed): what it trained on is not known
        identities = episode_identities(src)
        for row in src.rows("train", spec) if identities else ():
            seen.setdefault(identities[row], (src.path, int(row)))
    if not seen:
        return
    for src in files.sources:
        identities = episode_identities(src)
        for row in src.rows(split, spec) if identities else ():
            hit = seen.get(identities[row])
            if hit is not None:
                raise UserError(
                    f"{src.path}: episode {int(row)} of the {split} split is training episode {hit[1]} of {hit[0]} (the same seed stream and configuration), "
                    "so the model would be scored on what it trained on; evaluate on data generated with another seed"
                )


@dataclass
class Evaluation:
    """What an evaluation drew its metrics from, for plots."""

    out: Path
    pred: Predictions
    detail: dict  # ``compute_metrics``' per-window errors
    spec: WindowSpec
    joint_names: list[str]
    model: str


def evaluate_run(
    run: str | Path,
    data: list[str] | None = None,
    split: str = "test",
    out: Path | None = None,
    device: str = "cpu",
    plots: Callable[[Evaluation], None] | None = None,
    allow_changed_data: bool = False,
) -> dict:
    """Metrics of the run's checkpoint on ``split`` of ``data`` (default: its training files,
    refused when they changed since the run read them unless ``allow_changed_data``), written to
    ``out``/metrics.json; ``plots`` (``hybridmech.view.evaluation.write_plots``) draws from them."""
    run = Path(run)
    ckpt = checkpoint.load(run)
    spec = checkpoint.spec(ckpt)
    files = eval_files(ckpt, data, spec, allow_changed_data)
    if not allow_changed_data:
        check_not_trained_on(ckpt, files, spec, split)
    model = checkpoint.rebuild_model(ckpt).to(device)
    stream = Windows(files, spec, split, batch_size=512, shuffle=False, storage="lazy", fields=("physics", "kinematics"))
    if stream.windows == 0:
        raise UserError(f"split {split!r} of {', '.join(s.path for s in files.sources)} has no windows")
    pred = run_model(model, stream, torch.device(device), spec.rate_hz, with_physics=True)
    fks = config_kinematics(files)
    first = next(iter(Windows(files, spec, split, batch_size=1, shuffle=False, storage="lazy")))
    metrics, detail = compute_metrics(pred, fks, _joint_names(files), model, {k: v.to(device) for k, v in first.items()})
    metrics |= {
        "model": checkpoint.model_name(ckpt),
        "split": split,
        "data": [s.path for s in files.sources],
        "checkpoint": ckpt["path"],
        "track": spec.track,
        "horizon": spec.horizon,
        "rate_hz": spec.rate_hz,
    }
    # RUN/eval-SPLIT beside a checkpoint file too; a split name never becomes a path elsewhere
    out = Path(out) if out else (run if run.is_dir() else run.parent) / f"eval-{re.sub(r'[^A-Za-z0-9_-]', '-', split)}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps({"definitions": DEFINITIONS, **metrics}, indent=2))
    if plots is not None:
        plots(Evaluation(out, pred, detail, spec, _joint_names(files), checkpoint.model_name(ckpt)))
    metrics["out"] = str(out)
    return metrics


def _joint_names(files: Files) -> list[str]:
    widest = max(files.sources, key=lambda s: s.joints)
    names = list(widest.joint_names)
    return names + [f"pad{j}" for j in range(len(names), files.joints)]
