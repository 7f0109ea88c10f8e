"""Rotations as the logs store them."""

from __future__ import annotations

import numpy as np


def mat_to_quat(xmat: np.ndarray) -> np.ndarray:
    """(K, 9) row-major rotation matrices to (K, 4) unit quaternions (w, x, y, z), w ≥ 0.

    Shepperd's method: take the largest of w, x, y, z from the diagonal for stability.
    """
    r = xmat.reshape(-1, 3, 3)
    t = np.stack(
        [
            r[:, 0, 0] + r[:, 1, 1] + r[:, 2, 2],
            r[:, 0, 0] - r[:, 1, 1] - r[:, 2, 2],
            -r[:, 0, 0] + r[:, 1, 1] - r[:, 2, 2],
            -r[:, 0, 0] - r[:, 1, 1] + r[:, 2, 2],
        ],
        axis=1,
    )
    pick = np.argmax(t, axis=1)
    s = np.sqrt(np.maximum(1.0 + t[np.arange(len(t)), pick], 1e-300)) * 2  # 4·|component|
    w = np.select(
        [pick == 0, pick == 1, pick == 2, pick == 3],
        [s / 4, (r[:, 2, 1] - r[:, 1, 2]) / s, (r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 1, 0] - r[:, 0, 1]) / s],
    )
    x = np.select(
        [pick == 0, pick == 1, pick == 2, pick == 3],
        [(r[:, 2, 1] - r[:, 1, 2]) / s, s / 4, (r[:, 0, 1] + r[:, 1, 0]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s],
    )
    y = np.select(
        [pick == 0, pick == 1, pick == 2, pick == 3],
        [(r[:, 0, 2] - r[:, 2, 0]) / s, (r[:, 0, 1] + r[:, 1, 0]) / s, s / 4, (r[:, 1, 2] + r[:, 2, 1]) / s],
    )
    z = np.select(
        [pick == 0, pick == 1, pick == 2, pick == 3],
        [(r[:, 1, 0] - r[:, 0, 1]) / s, (r[:, 0, 2] + r[:, 2, 0]) / s, (r[:, 1, 2] + r[:, 2, 1]) / s, s / 4],
    )
    quat = np.stack([w, x, y, z], axis=1)
    quat /= np.sqrt(w * w + x * x + y * y + z * z)[:, None]  # summed in this order, as fieldbus.c does
    return quat * np.where(quat[:, :1] < 0, -1.0, 1.0)
