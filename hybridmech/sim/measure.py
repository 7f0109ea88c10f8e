"""What a drive measures: positions on the encoder grid, velocities over a window of them.

The compiled loop (``native/fieldbus.c``) computes the same numbers with the same operations
(rint(x · (1/res)) · res), so both give identical bits.
"""

from __future__ import annotations

import numpy as np

from hybridmech.sim.mechanism import Mechanism
from hybridmech.sim.scenario import Scenario

SLIDE_RESOLUTION = 1e-5  # m: encoder grid of slide joints


def encoder_resolution(mech: Mechanism, scenario: Scenario) -> np.ndarray:
    hinge = np.deg2rad(scenario.fieldbus.encoder_resolution_deg)
    return np.array([SLIDE_RESOLUTION if j.kind == "slide" else hinge for j in mech.joints])


def quantize(x: np.ndarray, resolution) -> np.ndarray:
    """Round to the nearest multiple of ``resolution`` (as rint(x · (1/res)) · res, the same
    operations the live loop uses, so both give identical bits); 0 leaves x unquantized."""
    resolution = np.asarray(resolution, dtype=float)
    if np.all(resolution > 0):
        return np.rint(x * (1.0 / resolution)) * resolution
    safe = np.where(resolution > 0, resolution, 1.0)
    return np.where(resolution > 0, np.rint(x * (1.0 / safe)) * safe, x)


def window_velocity(q_meas: np.ndarray, time: np.ndarray, window: int) -> np.ndarray:
    """(K, ...) velocity a drive derives from quantized positions: (q[k] − q[k−W]) / (t[k] − t[k−W]),
    with k − W clipped to 0 at the start (0 at k = 0). The live loop computes the same values."""
    past = np.maximum(np.arange(len(time)) - window, 0)
    dt = time - time[past]
    dt = dt.reshape(dt.shape + (1,) * (q_meas.ndim - 1))
    return np.where(dt > 0, (q_meas - q_meas[past]) / np.where(dt > 0, dt, 1.0), 0.0)


class LiveWindowVelocity:
    """``window_velocity`` one sample at a time, as a drive derives it live: a ring of the last
    W + 1 readings and their timestamps; the same operations, so the same bits."""

    def __init__(self, window: int, shape: tuple[int, ...]):
        self.window = window
        self.q, self.t = np.zeros((window + 1, *shape)), np.zeros(window + 1)

    def __call__(self, k: int, q: np.ndarray, t: float) -> np.ndarray:
        """The velocity at sample k of readings ``q`` taken at time ``t`` (0 at k = 0)."""
        W = self.window
        self.q[k % (W + 1)], self.t[k % (W + 1)] = q, t
        if not k:
            return np.zeros_like(q)
        past = max(k - W, 0) % (W + 1)
        return (q - self.q[past]) / (t - self.t[past])
