"""The 100 Hz difference stencil and what the 1 kHz simulation puts into it: the shared numerics of
the physics loss (``physics_loss.py``, ``residual.py``) and of the physics benchmark.

1. Velocities and accelerations of a 100 Hz angle sequence by central differences on the *real*
   sample instants (the log's timestamps carry the fieldbus jitter), eq. 7–8:

       D2(q)_k = [ (q_{k+1} − q_k)/T⁺ − (q_k − q_{k−1})/T⁻ ] / ((T⁺ + T⁻)/2)

2. What the 1 kHz dynamics put into that stencil. At every cycle m MuJoCo integrates

       (M(q) + h·D) a_m = τ + qfrc_passive + Jᵀλ − c(q, q̇)

   (M with armature, c = ``qfrc_bias``, Jᵀλ = ``qfrc_constraint``, D the joint damping that
   implicitfast treats implicitly, h the step). Semi-implicit Euler makes the second difference
   of the decimated positions an exact weighted sum of the a_m; ``stencil_average`` applies those
   weights (derived from the timestamps) to any per-cycle quantity, ``coarse_acceleration`` to the
   accelerations. The result is what a 100 Hz difference of the logged motion sees, not the
   instantaneous q̈, which differs from it by ~70 % RMS because the drives' torque changes every
   millisecond (tests/learn/test_physics.py).
"""

from __future__ import annotations

import numpy as np
import torch


def coarse_acceleration(
    raw: dict[str, np.ndarray], step: int, n: int, timestep: float | None = None, damping: np.ndarray | None = None
) -> np.ndarray:
    """ā at every decimated frame (n, J) from the 1 kHz forces of one episode (see the module
    docstring, point 2); NaN at the first and last frame, where the stencil leaves the episode."""
    t = raw["time"].astype(np.float64)
    force = raw["tau_exact"] + raw["qfrc_passive"] + raw["qfrc_constraint"] - raw["qfrc_bias"]  # (K, J) generalized force
    M = raw["M"]
    if damping is not None and timestep is not None:
        M = M + timestep * np.diag(damping)  # implicitfast integrates with M + h·D
    a = np.linalg.solve(M, force[..., None])[..., 0]  # (K, J) Lagrange's equation solved for the acceleration
    return stencil_average(t, a, step, n)


def stencil_average(t: np.ndarray, values: np.ndarray, step: int, n: int) -> np.ndarray:
    """Σ_m w_m·values_m / ((T⁺ + T⁻)/2) over the 1 kHz cycles m of each decimated frame's
    central-difference stencil (n, J), with the weights w_m by which semi-implicit Euler turns
    the cycles' accelerations into the second difference of the decimated positions (module
    docstring, point 2); NaN at the first and last frame. ``t`` (K,) the 1 kHz instants,
    ``values`` (K, J) a per-cycle quantity (accelerations, forces), ``step`` cycles per frame.
    All frames at once: bit for bit the per-frame loop of the definition (tested), ~25× faster,
    which is most of what reading an episode with its physics fields costs."""
    h = np.diff(t)  # (K-1,) real cycle durations
    out = np.full((n, values.shape[1]), np.nan)
    inner = np.arange(1, n - 1)
    inner = inner[inner * step + step < len(values)]  # frames whose whole stencil was logged
    k = inner * step  # (I,) each frame's cycle
    fwd = k[:, None] + np.arange(step)  # (I, step) the cycles after it, k … k+step−1
    bwd = k[:, None] + np.arange(1 - step, 0)  # (I, step−1) the cycles before it, k−step+1 … k−1
    t_plus, t_minus = t[k + step] - t[k], t[k] - t[k - step]
    w_fwd = h[fwd] * (t[k + step][:, None] - t[fwd]) / t_plus[:, None]
    w_bwd = h[bwd] * (t[bwd] - t[k - step][:, None]) / t_minus[:, None]
    # one vector-matrix product per frame, as the loop's `w @ values[cycles]`: the same sums
    out[inner] = ((w_fwd[:, None] @ values[fwd])[:, 0] + (w_bwd[:, None] @ values[bwd])[:, 0]) / (0.5 * (t_plus + t_minus))[:, None]
    return out


def second_difference(q: torch.Tensor, times: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """q (B, H+1, J) on instants times (B, H+1) -> (velocity, acceleration) at the inner H-1 frames,
    both (B, H-1, J): central differences on a non-uniform grid (eq. 7–8)."""
    dt = (times[:, 1:] - times[:, :-1]).unsqueeze(-1)  # (B, H, 1)
    slope = (q[:, 1:] - q[:, :-1]) / dt  # (B, H, J)
    span = dt[:, 1:] + dt[:, :-1]  # (B, H-1, 1)
    acc = 2 * (slope[:, 1:] - slope[:, :-1]) / span
    vel = (q[:, 2:] - q[:, :-2]) / span
    return vel, acc
