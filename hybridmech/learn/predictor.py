"""Deployment API: ``hybridmech.load_predictor(RUN)`` predicts the future from raw measurements.

    predictor = hybridmech.load_predictor("runs/full")
    q_future = predictor.predict(q, qd, tau)        # (T_in, J) rad, rad/s, N·m -> (H, J) rad
    ee_future = predictor.fk(q_future)               # (H, 3) m, nominal kinematics

The window is normalized with the training statistics stored in the checkpoint, so callers pass
what the drives measured at the training rate (``predictor.rate_hz``), oldest frame first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from hybridmech.core.errors import UserError
from hybridmech.learn import checkpoint
from hybridmech.learn.kinematics import ForwardKinematics
from hybridmech.learn.windows import Normalizer, WindowSpec


class Predictor:
    def __init__(self, ckpt: dict, device: str = "cpu"):
        self.spec = WindowSpec(**ckpt["spec"])
        self.model = checkpoint.rebuild_model(ckpt).to(device)
        self.device = torch.device(device)
        first = ckpt["data"]["files"][0]
        self.joint_names: list[str] = list(first["joint_names"])
        self.normalizer = Normalizer(**ckpt["data"]["normalizers"][0]).arrays()
        self.joints_padded = int(ckpt["model"]["args"]["joints"])
        self.kinematics = ForwardKinematics.from_mjcf(first["config_mjcf"][0], torch.float64)

    @property
    def horizon(self) -> int:
        return self.spec.horizon

    @property
    def t_in(self) -> int:
        return self.spec.t_in

    @property
    def rate_hz(self) -> float:
        return self.spec.rate_hz

    @torch.no_grad()
    def predict(self, q, qd, tau, future_cmd=None) -> np.ndarray:
        """Raw windows (T_in, J) of measured angle [rad], velocity [rad/s] and torque [N·m] -> the
        next H joint angles (H, J) [rad]. ``future_cmd`` (H, J) joint-space motor commands [N·m] is
        required on the commanded track (0 on passive joints)."""
        T, J = self.spec.t_in, len(self.joint_names)
        hist = np.stack([np.asarray(a, np.float64) for a in (q, qd, tau)], -1)  # (T, J, 3)
        if hist.shape != (T, J, 3):
            raise UserError(f"predict expects q, qd, tau of shape ({T}, {J}) (T_in frames of {', '.join(self.joint_names)}), got {np.shape(q)}")
        Jp = self.joints_padded
        x = np.zeros((1, T, Jp, 3), np.float32)
        x[0, :, :J] = (hist - self.normalizer["mean"].T) / self.normalizer["std"].T
        batch = {
            "x": torch.from_numpy(x),
            "q_hist": torch.from_numpy(np.pad(hist[..., 0], ((0, 0), (0, Jp - J)))[None].astype(np.float32)),
            "q_last": torch.from_numpy(np.pad(hist[-1, :, 0], (0, Jp - J))[None].astype(np.float32)),
            "qd_last": torch.from_numpy(np.pad(hist[-1, :, 1], (0, Jp - J))[None].astype(np.float32)),
            "mask": torch.from_numpy(np.arange(Jp)[None] < J),
            "dq_scale": torch.from_numpy(np.pad(self.normalizer["dq_scale"], (0, Jp - J), constant_values=1)[None]),
            "meta": torch.zeros(1, 4, dtype=torch.int64),
        }
        if self.spec.track == "commanded":
            if future_cmd is None or np.shape(future_cmd) != (self.horizon, J):
                raise UserError(f"this predictor is on the commanded track: pass future_cmd of shape ({self.horizon}, {J})")
            cmd = (np.asarray(future_cmd, np.float64) - self.normalizer["cmd_mean"]) / self.normalizer["cmd_std"]
            batch["cmd"] = torch.from_numpy(np.pad(cmd, ((0, 0), (0, Jp - J)))[None].astype(np.float32))
        batch = {k: v.to(self.device) for k, v in batch.items()}
        dq = self.model(batch)[0, :, :J].double().cpu().numpy()
        return hist[-1, :, 0] + dq

    def fk(self, q) -> np.ndarray:
        """End-effector positions (..., 3) [m] of joint angles (..., J), nominal kinematics."""
        return self.kinematics.ee_pos(torch.as_tensor(np.asarray(q, np.float64))).numpy()


def load_predictor(run: str | Path, device: str = "cpu") -> Predictor:
    """The best checkpoint of a run folder (or a checkpoint file) as a Predictor."""
    return Predictor(checkpoint.load(Path(run)), device)
