"""The physics loss: at its finite-difference floor on ground truth, far above it on noisy angles,
and it needs the Coriolis/gravity and closed-loop constraint terms to get there."""

import numpy as np
import torch

from hybridmech.data.reader import bulk
from hybridmech.learn import physics
from hybridmech.learn.windows import WindowSpec, WindowStream, build_layout


def _batch(path, dof_fields=("physics",)):
    spec = WindowSpec(t_in=20, horizon=10)
    layout = build_layout([path], spec)
    stream = WindowStream(layout, spec, "train", batch_size=512, shuffle=True, fields=dof_fields)
    return next(iter(stream)), layout


def test_physics_loss_floor_vs_noisy(data6, data10):
    for path in (data6, data10):
        batch, _ = _batch(path)
        floor = physics.physics_loss(batch["y"].double(), {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}, 100.0).item()
        noisy_q = batch["y"] + 1e-3 * torch.randn(batch["y"].shape, generator=torch.Generator().manual_seed(0))  # 0.06° of noise
        noisy = physics.physics_loss(noisy_q, batch, 100.0).item()
        encoder = physics.physics_loss(batch["y"] + np.deg2rad(0.01) * torch.randn_like(batch["y"]), batch, 100.0).item()  # one encoder count
        print(f"{path.name}: L_phy ground truth {floor:.3e}, with 1e-3 rad noise {noisy:.3e} ({noisy / floor:.1e}×), with 0.01° noise {encoder:.3e}")
        assert floor < 1e-8  # the floor: the integrator's round-off through a 1/Δt² stencil
        assert noisy >= 100 * floor
        assert encoder >= 100 * floor


def test_residual_needs_the_constraint_and_bias_forces(data6):
    """Drop a term of the equation of motion and the truth is no longer at the floor: the loss
    really contains the closed-loop constraint forces and the Coriolis/centrifugal/gravity terms."""
    batch, layout = _batch(data6)
    src = layout.sources[0]
    f = bulk(src.path)
    n = int(src.episode_length[0])
    raw = {k: f[k][:n] for k in ("time", "M", "tau_exact", "qfrc_passive", "qfrc_constraint", "qfrc_bias")}
    timestep, damping = src.dynamics(int(src.episode_config[0]))
    q = f["q_exact"][:n:10]
    times = torch.from_numpy(raw["time"][::10][None])
    _, acc_fd = physics.second_difference(torch.from_numpy(q[None]), times)

    def misfit(**drop):
        terms = {k: (np.zeros_like(v) if k in drop else v) for k, v in raw.items()}
        acc = physics.coarse_acceleration(terms, 10, len(q), timestep, damping)[1:-1]
        return float(np.sqrt(np.mean((acc_fd[0].numpy() - acc) ** 2)))

    full = misfit()
    assert full < 1e-4
    assert misfit(qfrc_constraint=True) > 1e3 * full
    assert misfit(qfrc_bias=True) > 1e3 * full
    # instantaneous accelerations instead of the stencil-consistent ones: a much higher "floor"
    qdd = f["qdd_exact"][:n:10][1:-1]
    assert np.sqrt(np.mean((acc_fd[0].numpy() - qdd) ** 2)) > 100 * full


def test_physics_loss_gradient_points_back_to_the_truth(data6):
    batch, _ = _batch(data6)
    q = (batch["y"] + 1e-3 * torch.randn_like(batch["y"])).requires_grad_(True)
    before = physics.physics_loss(q, batch, 100.0)
    before.backward()
    with torch.no_grad():
        stepped = q - 1e-7 * q.grad / q.grad.abs().max()
    assert physics.physics_loss(stepped, batch, 100.0) < before
