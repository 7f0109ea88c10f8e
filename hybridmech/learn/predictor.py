"""Deployment API: ``hybridmech.load_predictor(RUN)`` predicts the future from raw measurements.

    predictor = hybridmech.load_predictor("runs/full")
    q_future = predictor.predict(q, qd, tau)        # (T_in, J) rad, rad/s, N·m -> (H, J) rad
    q_future = predictor.predict(Q, QD, TAU)        # a batch: (B, T_in, J) -> (B, H, J)
    q_future = predictor.predict(q, qd, tau, future_ref=q_ref)  # commanded track: + the next H reference angles
    q_future = predictor.predict(batch)             # a batch of hybridmech.WindowDataset -> (B, H, J) tensor
    ee_future = predictor.fk(q_future, config=k)    # (H, 3) m, with configuration k's own kinematics
    errors = predictor.episode_errors("data/dof6.h5", row)  # an episode's EE error in mm, as eval computes it

The window is normalized with the training statistics stored in the checkpoint, so callers pass
what the drives measured at the training rate (``predictor.rate_hz``), oldest frame first.

Forward kinematics takes the structural configuration the motion ran on: an index into the
configurations of the training file (stored in the checkpoint) or any configuration's MJCF text
(``Dataset.config_mjcf(k)`` of the file being predicted). A perturbed configuration's end
effector sits millimetres away from the nominal one at the same angles, so measuring errors with
the nominal kinematics (``config=None`` falls back to configuration 0) would mostly measure that.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from hybridmech.core.errors import UserError
from hybridmech.learn import checkpoint, inference
from hybridmech.learn.kinematics import ForwardKinematics
from hybridmech.learn.windows import Normalizer, check_commanded

EPISODE_BATCH = 512  # windows per forward pass in ``episode_errors`` (eval's batch size)


class InputError(UserError, ValueError):
    """What ``Predictor.predict`` raises for input it cannot predict from (a wrong shape, a NaN
    or infinity): a ``UserError`` (one line in the CLI) and a ``ValueError`` (what Python callers
    expect of a bad argument)."""


def _check_finite(name: str, values: np.ndarray) -> None:
    bad = ~np.isfinite(values)
    if bad.any():
        first = tuple(int(i) for i in np.argwhere(bad)[0])
        raise InputError(
            f"predict: {name} holds {int(bad.sum())} non-finite value(s) (first {values[first]} at index {first}); a NaN or infinity in one frame would make every predicted angle NaN: give finite measurements (drop or fill the bad frames)"
        )


class Predictor:
    def __init__(self, ckpt: dict, device: str = "cpu"):
        self.ckpt = ckpt
        self.spec = checkpoint.spec(ckpt)
        self.model = checkpoint.rebuild_model(ckpt).to(device)
        self.device = torch.device(device)
        first = ckpt["data"]["files"][0]
        self.joint_names: list[str] = list(first["joint_names"])
        self.config_mjcf: list[str] = list(first["config_mjcf"])  # the training file's configurations
        normalizer = Normalizer(**ckpt["data"]["normalizers"][0])
        check_commanded(normalizer, self.spec, ckpt.get("path", "checkpoint"))
        self.normalizer = normalizer.arrays()
        self.actuated = np.array(first["actuated"], bool)  # (J,) the joints with a reference (q_ref's columns)
        self.joints_padded = checkpoint.model_config(ckpt).joints
        self._kinematics: dict[str, ForwardKinematics] = {}

    @property
    def horizon(self) -> int:
        return self.spec.horizon

    @property
    def t_in(self) -> int:
        return self.spec.t_in

    @property
    def rate_hz(self) -> float:
        return self.spec.rate_hz

    @property
    def kinematics(self) -> ForwardKinematics:
        """The nominal configuration's kinematics (configuration 0 of the training file)."""
        return self.kinematics_of(0)

    def kinematics_of(self, config: int | str) -> ForwardKinematics:
        """Float64 forward kinematics of a configuration: an index into the training file's
        configurations, or a configuration's MJCF text."""
        if isinstance(config, str):
            mjcf = config
        else:
            if not 0 <= int(config) < len(self.config_mjcf):
                raise UserError(
                    f"configuration {config} is out of range: the run's training file has {len(self.config_mjcf)} (0…{len(self.config_mjcf) - 1}); pass the configuration's MJCF text for another file"
                )
            mjcf = self.config_mjcf[int(config)]
        if mjcf not in self._kinematics:
            self._kinematics[mjcf] = ForwardKinematics.from_mjcf(mjcf, torch.float64)
        return self._kinematics[mjcf]

    @torch.no_grad()
    def predict(self, q, qd=None, tau=None, future_ref=None):
        """Raw windows of measured angle [rad], velocity [rad/s] and torque [N·m], (T_in, J) or a
        batch (B, T_in, J) -> the next H joint angles, (H, J) or (B, H, J) [rad]. On the commanded
        track ``future_ref`` is required: the reference angles [rad] of the last input frame and the
        next H frames (the dataset's ``q_ref`` at those frames), (H+1, A) or (B, H+1, A) over the
        actuated joints in joint order (q_ref's columns), or (H+1, J) / (B, H+1, J) over all joints
        (passive joints' entries are ignored). A batch of ``hybridmech.WindowDataset`` (a dict of tensors, already
        normalized) may be passed alone: it returns the (B, H, J) tensor of predicted angles."""
        if isinstance(q, Mapping):
            batch = {k: v.to(self.device) for k, v in q.items()}
            for key in ("x", "q_last", "qd_last", "q_hist", "cmd"):
                if key in batch and batch[key].is_floating_point() and not bool(torch.isfinite(batch[key]).all()):
                    _check_finite(f"batch[{key!r}]", batch[key].detach().cpu().numpy())
            with inference.numpy_paths():  # a prediction: the numpy paths where a model has them
                return batch["q_last"].unsqueeze(1) + self.model(batch)
        T, J = self.spec.t_in, len(self.joint_names)
        if qd is None or tau is None:
            raise InputError(f"predict takes q, qd and tau, each of shape ({T}, {J}) or (B, {T}, {J}), or one batch of hybridmech.WindowDataset")
        shapes = [np.shape(a) for a in (q, qd, tau)]
        if len(set(shapes)) != 1:
            raise InputError(f"predict expects q, qd, tau of one shape, ({T}, {J}) or (B, {T}, {J}); got {', '.join(map(str, shapes))}")
        single = np.ndim(q) == 2
        try:
            hist = np.stack([np.asarray(a, np.float64) for a in (q, qd, tau)], -1)  # (B, T, J, 3)
        except (TypeError, ValueError) as exc:
            raise InputError(f"predict expects numbers in q, qd, tau ({exc})") from None
        if single:
            hist = hist[None]
        if hist.ndim != 4 or hist.shape[1:] != (T, J, 3):
            raise InputError(
                f"predict expects q, qd, tau of shape ({T}, {J}) or (B, {T}, {J}) (T_in frames of {', '.join(self.joint_names)}), got {np.shape(q)}"
            )
        for name, a in zip(("q", "qd", "tau"), np.moveaxis(hist, -1, 0), strict=True):
            _check_finite(name, a)
        B, Jp = len(hist), self.joints_padded
        pad = ((0, 0), (0, Jp - J))
        x = np.zeros((B, T, Jp, 3), np.float32)
        x[:, :, :J] = (hist - self.normalizer["mean"].T) / self.normalizer["std"].T
        batch = {
            "x": torch.from_numpy(x),
            "q_hist": torch.from_numpy(np.pad(hist[..., 0], ((0, 0), *pad)).astype(np.float32)),
            "q_last": torch.from_numpy(np.pad(hist[:, -1, :, 0], pad).astype(np.float32)),
            "qd_last": torch.from_numpy(np.pad(hist[:, -1, :, 1], pad).astype(np.float32)),
            "mask": torch.from_numpy(np.broadcast_to(np.arange(Jp) < J, (B, Jp)).copy()),
            "dq_scale": torch.from_numpy(np.tile(np.pad(self.normalizer["dq_scale"], (0, Jp - J), constant_values=1), (B, 1))),
            "meta": torch.zeros(B, 4, dtype=torch.int64),
        }
        if self.spec.track == "commanded":
            cmd, ref = (np.pad(a, ((0, 0), (0, 0), (0, Jp - J))).astype(np.float32) for a in self._reference(future_ref, single, B))
            batch |= {"cmd": torch.from_numpy(cmd), "ref": torch.from_numpy(ref), "actuated": torch.from_numpy(np.tile(np.pad(self.actuated, (0, Jp - J)), (B, 1)))}
        batch = {k: v.to(self.device) for k, v in batch.items()}
        with inference.numpy_paths():
            dq = self.model(batch)[:, :, :J].double().cpu().numpy()
        out = hist[:, -1, None, :, 0] + dq
        return out[0] if single else out

    def _reference(self, future_ref, single: bool, B: int) -> tuple[np.ndarray, np.ndarray]:
        """``future_ref`` (the reference at the last input frame and the next H) as the commanded
        track's inputs, joint space, 0 on passive joints: the normalized future (B, H, J) and the
        raw reference (B, H+1, J)."""
        H, J, act = self.horizon, len(self.joint_names), self.actuated
        lead = () if single else (B,)
        shape = np.shape(future_ref) if future_ref is not None else None
        if shape not in ((*lead, H + 1, int(act.sum())), (*lead, H + 1, J)):
            got = "none" if shape is None else f"shape {shape}"
            raise UserError(
                f"this predictor is on the commanded track: pass future_ref, the reference angles of the last input frame and the next {H} frames, of shape {(*lead, H + 1, int(act.sum()))} (actuated joints) or {(*lead, H + 1, J)} (all joints), not {got}"
            )
        given = np.asarray(future_ref, np.float64).reshape(B, H + 1, shape[-1])
        _check_finite("future_ref", given)
        ref = np.zeros((B, H + 1, J))
        ref[..., act] = given[..., act] if shape[-1] == J else given
        return ((ref[:, 1:] - self.normalizer["cmd_mean"]) / self.normalizer["cmd_std"]) * act, ref

    def fk(self, q, config: int | str | None = None) -> np.ndarray:
        """End-effector positions (..., 3) [m] of joint angles (..., J), with the kinematics of
        ``config`` (a training-file configuration index or MJCF text; None: the nominal one)."""
        fk = self.kinematics_of(0 if config is None else config)
        return fk.ee_pos(torch.as_tensor(np.asarray(q, np.float64))).numpy()

    @torch.no_grad()
    def episode_errors(self, data: str | Path, row: int) -> dict:
        """The end-effector error of episode-table row ``row`` of dataset ``data`` exactly as
        ``hybridmech eval`` computes it: every window of the episode at the training rate, each
        predicted angle put through the forward kinematics of the episode's own configuration,
        against the logged end-effector position. Returns ``windows``, ``config``, ``ee_mae_mm``
        and ``ee_rmse_mm`` (None for an episode shorter than one window)."""
        from hybridmech.learn.batches import Frames
        from hybridmech.learn.evaluate import Predictions, config_kinematics, ee_error_mm, eval_files

        files = eval_files(self.ckpt, [str(data)], self.spec)
        src = files.sources[0]
        if not 0 <= row < len(src.episode_start):
            raise UserError(f"episode row {row} is out of range: {data} has {len(src.episode_start)} episodes")
        config = int(src.episode_config[row])
        windows = (int(src.episode_length[row]) - 1) // src.decimation(self.spec.rate_hz) + 1 - self.spec.t_in - self.spec.horizon + 1
        if windows <= 0 or src.episode_length[row] == 0:
            return {"windows": 0, "config": config, "ee_mae_mm": None, "ee_rmse_mm": None}
        frames = Frames(files, self.spec, [(0, row, windows)], fields=("kinematics",))
        self.model.eval()
        parts = []
        for ids in torch.arange(windows).split(EPISODE_BATCH):
            batch = frames.gather(ids)
            q_pred = self.predict(batch)
            parts.append({"q": q_pred.double().cpu().numpy(), "meta": batch["meta"].numpy(), "ee": batch["ee"].double().numpy()})
        cat = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        pred = Predictions(cat["q"], cat["q"], cat["q"][:, 0], None, np.ones((len(cat["q"]), cat["q"].shape[2]), bool), cat["meta"], cat["ee"], None)
        e = ee_error_mm(pred, config_kinematics(files))
        return {"windows": int(len(e)), "config": config, "ee_mae_mm": float(e.mean()), "ee_rmse_mm": float(np.sqrt(np.mean(e**2)))}


def load_predictor(run: str | Path, device: str = "cpu") -> Predictor:
    """The best checkpoint of a run folder (or a checkpoint file) as a Predictor."""
    return Predictor(checkpoint.load(Path(run)), device)
