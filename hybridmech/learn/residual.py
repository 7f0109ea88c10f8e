"""The label-free physics residual of a predicted trajectory, and its holonomic (loop-gap) term.

The residual needs only the predicted angles q̂ (B, K, J) on their instants, the model
(``Dynamics``) and the applied torque over the horizon (the closed loop's, known at training
time): it reads no future state label.

1. Discrete equation of motion. MuJoCo's semi-implicit step makes the second difference of the
   100 Hz positions an exact weighted sum of the 1 kHz accelerations,
   D2(q)_k = Σ_m w_m a_m / S_k (``stencil.stencil_average``; S_k = (T⁺ + T⁻)/2), and at every cycle
   (M + h·D) a_m = τ_m + f_passive,m + Jᵀλ_m − c_m. So, with the forces of the state frozen at the
   frame k over its 20 ms stencil,

       (M(q̂_k) + h·D) D2(q̂)_k + ρ_k·(c(q̂_k, q̂̇_k) − f_passive(q̂_k, q̂̇_k)) − τ̄_k = Jᵀλ̄_k

   with q̂̇, D2(q̂) the central differences on the real (jittered) instants
   (``stencil.second_difference``), τ̄_k = Σ_m w_m τ_m / S_k the actuation averaged with the same
   weights (``coarse_torque``, from the ``tau_exact`` channel), and ρ_k = Σ_m w_m / S_k
   (``coarse_weight``). ρ is 1 on a uniform clock but the fieldbus jitter moves it by up to
   1.3e-3, which against a gravity torque of ~10 N·m is a 0.01 N·m error: without ρ the floor
   below is 2.5–5× higher and a 0.1 rad/s² error on the slowest joint is only 6–8× above it.

2. Projection. The loop-closure forces Jᵀλ are unknown without labels; N(q̂_k)ᵀ removes them
   (J N = 0, ``Dynamics.null_basis``):

       r̂_k = N(q̂_k)ᵀ [ (M + h·D) D2(q̂)_k + ρ_k (c − f_passive) − τ̄_k ]     (B, K-2, J − rank)

   Joint-limit forces are not removed (their Jacobian rows are not in J): on frames where a joint
   presses on a limit the residual is not at its floor. Nor are contacts (the family has none)
   or friction loss (Jaco-like user models).

3. Normalization. The components of r̂ are torques along an arbitrary orthonormal basis of the
   free directions. ``reduced_acceleration_error`` turns them into the acceleration misfit along
   the mechanism's free coordinates, ẑ = (Nᵀ(M + h·D)N)⁻¹ r̂ in rad/s², which is comparable
   across joints and mechanisms and independent of the basis chosen (‖ẑ‖ is invariant under
   N → N·R). ``consistency_loss`` = mean (ẑ·Δ²/scale)², Δ = 1/rate, the position step per frame
   the misfit implies, in units of the output scale ``scale`` like the MSE term.

4. ``loop_gap_loss``: the mean squared loop gap of q̂ (``ForwardKinematics.loop_gaps``), the
   holonomic part of the constraint that the projection above does not see, in units of
   ``scale`` metres. ``PhysicsPrior`` sets the scale to the gap that an angle error of the output
   scale would open, ``lever × scale`` (``ForwardKinematics.loop_lever``: the RMS distance of the
   closure sites from the joint anchors), so both terms count errors in the MSE's units at every
   horizon (ℓ·s = 1.2 mm at H = 10 and 24 mm at H = 50 on the default dataset). Counted in fixed
   millimetres, the term held at H = 10 but outweighed the MSE ~10-fold at H = 50, where errors
   are ten times larger, and the trained model's end-effector error doubled (19.3 against 8.9 mm).

Measured (float64, the test datasets of ``tests/learn/conftest.py``: 10 episodes × 3 s, default
scenario; configuration 0, windows of 25 frames at 100 Hz anchored at the exact q(t), q_exact
decimated from 1 kHz; ``tests/learn/test_dynamics.py`` prints them):

    finite-difference floor on the exact logged future, RMS ẑ:  9.9e-4 rad/s² (dof 6),
        1.9e-3 rad/s² (dof 10), 2.3e-3 rad/s² (dof 10, configuration 3); r̂ ≈ 8e-5 N·m RMS.
        Float32 throughout: 1.0e-3 / 1.9e-3 rad/s². Without ρ: 4.8e-3 / 4.9e-3 rad/s².
    0.1 rad/s² error on one actuated joint over the horizon: RMS ẑ rises 33–82× (dof 6) and
        19–37× (dof 10) above the floor, depending on the joint.
    What is left of the floor is the damping term: the central difference is the trapezoid-rule
        value of the stencil-weighted mean velocity the damper integrates, off by ~T²·q⃛/12
        under the drives' 1 kHz torque changes (M's and c's change over the stencil contribute
        4e-5 and 1e-4 rad/s²).
    Loop gap: 1.6e-6 mm² (dof 6) and 1.2e-6 mm² (dof 10) on the exact data; 1 mrad on one passive
        joint gives 7.8e-3 – 0.25 mm², ≥ 4e3× the floor.
"""

from __future__ import annotations

import numpy as np
import torch

from hybridmech.learn.dynamics import Dynamics
from hybridmech.learn.kinematics import ForwardKinematics
from hybridmech.learn.stencil import second_difference, stencil_average


def coarse_torque(raw: dict[str, np.ndarray], step: int, n: int) -> np.ndarray:
    """τ̄ (n, J): the applied generalized actuation ``tau_exact`` of one episode averaged over every
    decimated frame's stencil with ``coarse_acceleration``'s weights; NaN at the first/last frame."""
    return stencil_average(raw["time"].astype(np.float64), raw["tau_exact"].astype(np.float64), step, n)


def coarse_weight(raw: dict[str, np.ndarray], step: int, n: int) -> np.ndarray:
    """ρ (n,): the sum of the stencil weights over the stencil's span, Σ_m w_m / ((T⁺ + T⁻)/2) — 1
    on a uniform clock, off by up to ~1e-3 under the fieldbus jitter; NaN at the first/last frame."""
    t = raw["time"].astype(np.float64)
    return stencil_average(t, np.ones((len(t), 1)), step, n)[:, 0]


def _terms(
    dyn: Dynamics, q_hat: torch.Tensor, times: torch.Tensor, tau_bar: torch.Tensor, weight: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(r̂ (B, K-2, R), N (B, K-2, J, R), (M + h·D) (B, K-2, J, J)) at the inner frames."""
    vel, acc = second_difference(q_hat, times)  # (B, K-2, J) each, on the real instants
    q_mid = q_hat[:, 1:-1]
    tree = dyn.tree(q_mid)
    inertia = dyn.mass_matrix(q_mid, tree) + torch.diag_embed(dyn.timestep * dyn.implicit_damping).expand(*q_mid.shape, -1)
    state_force = dyn.bias(q_mid, vel, tree) - dyn.passive(q_mid, vel)  # c − f_passive at the frame
    if weight is not None:
        state_force = weight.unsqueeze(-1) * state_force  # what the stencil sums of a force constant over it
    force = torch.einsum("...ij,...j->...i", inertia, acc) + state_force - tau_bar
    basis = dyn.null_basis(q_mid)  # (B, K-2, J, R), no gradient
    return torch.einsum("...jr,...j->...r", basis, force), basis, inertia


def residual(dyn: Dynamics, q_hat: torch.Tensor, times: torch.Tensor, tau_bar: torch.Tensor, weight: torch.Tensor | None = None) -> torch.Tensor:
    """r̂ (B, K-2, J−rank) in N·m: the equation of motion at the predicted angles q_hat (B, K, J) on
    instants times (B, K), with τ̄ (B, K-2, J) (``coarse_torque``) and ρ (B, K-2) (``coarse_weight``;
    None: 1), projected on the loop-consistent directions (module docstring)."""
    return _terms(dyn, q_hat, times, tau_bar, weight)[0]


def reduced_acceleration_error(
    dyn: Dynamics, q_hat: torch.Tensor, times: torch.Tensor, tau_bar: torch.Tensor, weight: torch.Tensor | None = None
) -> torch.Tensor:
    """ẑ (B, K-2, J−rank) in rad/s²: the residual as the acceleration misfit along the mechanism's
    free coordinates, ẑ = (Nᵀ(M + h·D)N)⁻¹ r̂ (module docstring, normalization)."""
    r, basis, inertia = _terms(dyn, q_hat, times, tau_bar, weight)
    reduced = basis.transpose(-1, -2) @ inertia @ basis
    return torch.linalg.solve(reduced, r[..., None])[..., 0]


def consistency_loss(
    dyn: Dynamics,
    q_hat: torch.Tensor,
    times: torch.Tensor,
    tau_bar: torch.Tensor,
    rate_hz: float,
    weight: torch.Tensor | None = None,
    scale: float = 1.0,
) -> torch.Tensor:
    """Mean squared residual in position units: (ẑ·Δ²/scale)², Δ = 1/rate_hz, ``scale`` in rad."""
    z = reduced_acceleration_error(dyn, q_hat, times, tau_bar, weight)
    return ((z / (rate_hz**2 * scale)) ** 2).mean()


def loop_gap_loss(fk: ForwardKinematics, q_hat: torch.Tensor, scale: float = 1e-3) -> torch.Tensor:
    """Mean squared loop gap of q_hat (..., J) in units of ``scale`` metres (default: mm²;
    ``ForwardKinematics.loop_gaps``: the site-form connects, as the built-in family closes its
    loops; body-form connects and welds are not in it); 0 without loops."""
    gaps = fk.loop_gaps(q_hat)
    if not gaps.shape[-1]:
        return gaps.sum()
    return ((gaps / scale) ** 2).mean()
