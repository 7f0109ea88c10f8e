"""The Lagrangian physics loss of the ``full`` model (paper eq. 7–15), made exact on ground truth.

What it computes, for a predicted window q̂ (frames t+1 … t+H, anchored at the exact q(t)):

1. Predicted accelerations by the second difference of eq. 7–8, on the *real* sample instants
   (the log's timestamps carry the fieldbus jitter):

       D2(q)_k = [ (q_{k+1} − q_k)/T⁺ − (q_k − q_{k−1})/T⁻ ] / ((T⁺ + T⁻)/2),   k = t+1 … t+H−1

2. The acceleration the simulator's own equations of motion give over the same stencil. At every
   1 kHz cycle m the Lagrange equation of the closed-loop mechanism, as MuJoCo integrates it, is

       (M(q) + h·D) a_m = τ + qfrc_passive + Jᵀλ − c(q, q̇)

   with M the joint-space inertia (armature included), c = ``qfrc_bias`` (gravity, Coriolis and
   centrifugal terms), Jᵀλ = ``qfrc_constraint`` (the loop-closure and joint-limit forces),
   ``qfrc_passive`` the joint damping, D the joint damping and h the step (implicitfast's implicit
   damping). Semi-implicit Euler makes the second difference of the positions an exact weighted
   sum of these a_m (``coarse_acceleration`` derives the weights from the timestamps), so the
   target ā_k is what the 1 kHz dynamics produce at 100 Hz — not the instantaneous q̈, which
   differs from any 100 Hz difference by ~70 % RMS on this data because the drives' torque
   changes every millisecond.

3. The residual of the Lagrange equation at the predicted trajectory, linearized about the ground
   truth (M, c, Jᵀλ are taken at the true state; the velocity-dependent damping is kept to first
   order):

       r_k = M_k (D2(q̂)_k − ā_k) + D ⊙ (V(q̂)_k − V(q)_k),    V = central first difference

   On the ground truth r is zero up to the integrator's round-off: that is the finite-difference
   floor (≈1e-9 relative here; see the tests). What is approximated: M, c(q, q̇) and Jᵀλ are not
   re-evaluated at q̂ (their change is second order in the prediction error for the loss), and the
   Coriolis term's dependence on q̇ is frozen at the true velocity.

4. Units (the paper's λ weights mix N·m with rad²): each joint's residual is turned into the
   position step it implies over one frame, in the same normalized units as the MSE term,
   r̃_kj = r_kj · Δ² / (M_k,jj · s_j), with Δ = 1/rate and s_j the output scale of joint j. Then

       L_phy = mean_{k, j} r̃_kj²,    L = λ1 · L_mse + λ2 · L_phy   (λ1 = 1, λ2 = 0.5)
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
    h = np.diff(t)  # (K-1,) real cycle durations
    if damping is not None and timestep is not None:
        M = M + timestep * np.diag(damping)  # implicitfast integrates with M + h·D
    a = np.linalg.solve(M, force[..., None])[..., 0]  # (K, J) Lagrange's equation solved for the acceleration
    K, J = a.shape
    out = np.full((n, J), np.nan)
    for i in range(1, n - 1):
        k = i * step
        if k + step >= K:
            break
        fwd = np.arange(k, k + step)
        bwd = np.arange(k - step + 1, k)
        t_plus, t_minus = t[k + step] - t[k], t[k] - t[k - step]
        w_fwd = h[fwd] * (t[k + step] - t[fwd]) / t_plus
        w_bwd = h[bwd] * (t[bwd] - t[k - step]) / t_minus
        out[i] = (w_fwd @ a[fwd] + w_bwd @ a[bwd]) / (0.5 * (t_plus + t_minus))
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


def residual(q_pred: torch.Tensor, batch: dict[str, torch.Tensor]) -> torch.Tensor:
    """Lagrange residual r_k (B, H-1, J) in N·m of predicted angles q_pred (B, H, J)."""
    anchor = batch["q_anchor"].unsqueeze(1)  # (B, 1, J) exact q(t)
    times = batch["times"]
    vel_hat, acc_hat = second_difference(torch.cat([anchor, q_pred], 1), times)
    vel_true, _ = second_difference(torch.cat([anchor, batch["y"]], 1), times)
    inertial = torch.einsum("bkij,bkj->bki", batch["M"], acc_hat - batch["acc"])  # M (D2(q̂) − ā)
    damping = batch["damping"].unsqueeze(1) * (vel_hat - vel_true)  # first-order change of the passive force
    return inertial + damping


def physics_loss(q_pred: torch.Tensor, batch: dict[str, torch.Tensor], rate_hz: float) -> torch.Tensor:
    """L_phy (scalar): mean squared residual in normalized position units (module docstring, 4)."""
    r = residual(q_pred, batch)
    diag = torch.diagonal(batch["M"], dim1=-2, dim2=-1)  # (B, H-1, J)
    scaled = r / (diag * batch["dq_scale"].unsqueeze(1) * rate_hz**2)
    mask = batch["mask"].unsqueeze(1).expand_as(scaled)
    return (scaled[mask] ** 2).mean()
