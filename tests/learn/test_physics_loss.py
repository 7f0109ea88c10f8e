"""The physics loss of ``full`` as training sees it (``physics_loss.PhysicsPrior`` on real batches): at
its floor on the exact future, far above it for an acceleration error or an opened loop, and its
gradient leads back to the truth; the 100 Hz stencil needs every term of the equation of motion."""

import numpy as np
import pytest
import torch

from hybridmech.data import open_dataset
from hybridmech.learn import stencil as physics
from hybridmech.learn.batches import Windows
from hybridmech.learn.kinematics import compile_mjcf
from hybridmech.learn.physics_loss import PhysicsPrior
from hybridmech.learn.windows import WindowSpec, open_files

SPEC = WindowSpec(t_in=20, horizon=10)



def _channels(path) -> dict:
    """Every channel of the file at ``path``, read (and checked) through the dataset layer."""
    ds = open_dataset(path)
    return {c["name"]: ds.channel(c["name"]) for c in ds.schema}

def _setup(path):
    files = open_files([path], SPEC)
    batch = next(iter(Windows(files, SPEC, "train", batch_size=256, shuffle=True, fields=("physics",))))
    batch = {k: v.double() if v.is_floating_point() else v for k, v in batch.items()}
    return files, batch, PhysicsPrior(files, SPEC, torch.float64)


@pytest.mark.parametrize("dof", [6, 10])
def test_floor_on_the_truth_and_far_above_it_off_it(data6, data10, dof):
    files, batch, prior = _setup(data6 if dof == 6 else data10)
    eom_floor, loop_floor = (float(t) for t in prior.terms(batch["y"], batch))
    src = files.sources[0]
    actuated = np.flatnonzero(src.actuated)
    passive = np.flatnonzero(~np.asarray(src.actuated))
    t = batch["times"][:, 1:]  # (B, H) s since frame t
    print(f"dof{dof}: L_eom floor {eom_floor:.3g}, L_loop floor {loop_floor:.3g}")
    for j in actuated:  # 0.1 rad/s² of acceleration error on one actuated joint over the horizon
        q = batch["y"].clone()
        q[..., j] += 0.5 * 0.1 * t**2
        eom = float(prior.terms(q, batch)[0])
        assert eom >= 10 * eom_floor, (j, eom, eom_floor)
    for j in passive:  # a loop opened by 1 mrad on one passive joint
        q = batch["y"].clone()
        q[..., j] += 1e-3
        loop = float(prior.terms(q, batch)[1])
        assert loop >= 10 * loop_floor, (j, loop, loop_floor)
    assert loop_floor < 1e-4  # mm²: the logged motion closes its loops to µm


def test_the_gradient_leads_back_to_the_truth(data6):
    """Noisy angles descend towards the truth under the physics terms alone (no labels)."""
    _, batch, prior = _setup(data6)
    noise = 2e-4 * torch.randn(batch["y"].shape, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    q = (batch["y"] + noise).requires_grad_()
    first = sum(prior.terms(q, batch))
    optimizer = torch.optim.Adam([q], lr=2e-5)
    for _ in range(100):
        optimizer.zero_grad()
        loss = sum(prior.terms(q, batch))
        loss.backward()
        optimizer.step()
    assert float(loss) < 0.5 * float(first)


def test_one_configuration_per_step_is_an_unbiased_estimate(data6):
    """Training scores the configuration of the batch's first window only; over the windows that
    estimate averages to the full-batch loss (each configuration weighted by its share)."""
    _, batch, prior = _setup(data6)
    q = batch["y"] + 1e-4
    full = prior.terms(q, batch)
    configs = batch["meta"][:, 1]
    estimates = []
    for c in torch.unique(configs).tolist():
        first = int(torch.nonzero(configs == c)[0])
        order = torch.cat([torch.tensor([first]), torch.arange(len(configs))[torch.arange(len(configs)) != first]])
        share = float((configs == c).double().mean())
        estimates.append([share * float(t) for t in prior.terms(q[order], {k: v[order] for k, v in batch.items()}, one_config=True)])
    np.testing.assert_allclose(np.sum(estimates, 0), [float(t) for t in full], rtol=1e-9)


def test_the_100hz_stencil_needs_the_constraint_and_bias_forces(data6):
    """Drop a term of the equation of motion and the logged motion no longer balances over the
    100 Hz stencil: the closed-loop constraint forces and the Coriolis/centrifugal/gravity terms
    are really in it, and the instantaneous accelerations are not what a 100 Hz difference sees."""
    files = open_files([data6], SPEC)
    src = files.sources[0]
    f = _channels(src.path)
    n = int(src.episode_length[0])
    raw = {k: f[k][:n] for k in ("time", "M", "tau_exact", "qfrc_passive", "qfrc_constraint", "qfrc_bias")}
    model = compile_mjcf(src.config_mjcf[int(src.episode_config[0])])
    q = f["q_exact"][:n:10]
    times = torch.from_numpy(raw["time"][::10][None])
    _, acc_fd = physics.second_difference(torch.from_numpy(q[None]), times)

    def misfit(**drop):
        terms = {k: (np.zeros_like(v) if k in drop else v) for k, v in raw.items()}
        acc = physics.coarse_acceleration(terms, 10, len(q), float(model.opt.timestep), model.dof_damping.copy())[1:-1]
        return float(np.sqrt(np.mean((acc_fd[0].numpy() - acc) ** 2)))

    full = misfit()
    assert full < 1e-4
    assert misfit(qfrc_constraint=True) > 1e3 * full
    assert misfit(qfrc_bias=True) > 1e3 * full
    qdd = f["qdd_exact"][:n:10][1:-1]
    assert np.sqrt(np.mean((acc_fd[0].numpy() - qdd) ** 2)) > 100 * full


def test_posture_error_is_zero_on_the_truth_and_measures_a_rotation(data6):
    """The orientation error eval reports: forward kinematics of the exact angles reproduces the
    logged end-effector orientation, and a known rotation of the wrist shows up as its angle."""
    from hybridmech.learn.evaluate import config_kinematics, orientation_error_deg

    files = open_files([data6], SPEC)
    batch = next(iter(Windows(files, SPEC, "val", batch_size=64, shuffle=False, fields=("kinematics",))))
    fk = config_kinematics(files)[int(batch["meta"][0, 1])]
    rows = batch["meta"][:, 1] == batch["meta"][0, 1]
    q = batch["y"][rows].double()
    _, quat = fk.ee(q)
    logged = batch["ee_quat"][rows].double()
    assert orientation_error_deg(quat.numpy(), logged.numpy()).max() < 1e-3  # float32 storage of the log
    wrist = files.sources[0].joint_names.index("wrist_pitch")
    turned = q.clone()
    turned[..., wrist] += np.deg2rad(2.0)
    _, quat_turned = fk.ee(turned)
    np.testing.assert_allclose(orientation_error_deg(quat_turned.numpy(), logged.numpy()), 2.0, atol=1e-2)


def _stencil_average_per_frame(t, values, step, n):
    """The definition of ``stencil.stencil_average``, one frame at a time: its reference."""
    h = np.diff(t)
    out = np.full((n, values.shape[1]), np.nan)
    for i in range(1, n - 1):
        k = i * step
        if k + step >= len(values):
            break
        fwd, bwd = np.arange(k, k + step), np.arange(k - step + 1, k)
        t_plus, t_minus = t[k + step] - t[k], t[k] - t[k - step]
        w_fwd = h[fwd] * (t[k + step] - t[fwd]) / t_plus
        w_bwd = h[bwd] * (t[bwd] - t[k - step]) / t_minus
        out[i] = (w_fwd @ values[fwd] + w_bwd @ values[bwd]) / (0.5 * (t_plus + t_minus))
    return out


@pytest.mark.parametrize("dof", [6, 10])
def test_the_stencil_average_is_its_per_frame_definition_bit_for_bit(data6, data10, dof):
    """τ̄ and ρ of every frame at once equal the per-frame loop exactly (NaN ends included), on
    jittered 1 kHz clocks, at the training rate and at 1 kHz (a stencil of one cycle), and on an
    episode cut short of its last stencil."""
    src = open_files([data6 if dof == 6 else data10], SPEC).sources[0]
    f = _channels(src.path)
    for row in src.rows("train", SPEC)[:3]:
        s, length = int(src.episode_start[row]), int(src.episode_length[row])
        t, tau = f["time"][s : s + length].astype(np.float64), f["tau_exact"][s : s + length].astype(np.float64)
        for step, cut in ((src.decimation(SPEC.rate_hz), 0), (1, 0), (10, 7)):
            n = (length - cut - 1) // step + 1
            for values in (tau[: length - cut], np.ones((length - cut, 1))):
                fast, slow = (
                    physics.stencil_average(t[: length - cut], values, step, n),
                    _stencil_average_per_frame(t[: length - cut], values, step, n),
                )
                assert np.array_equal(fast, slow, equal_nan=True), (row, step, cut)
                assert np.isnan(fast[[0, -1]]).all() and np.isfinite(fast[1:-1]).all()
