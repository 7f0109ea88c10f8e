"""Differentiable forward kinematics against MuJoCo itself."""

import mujoco
import numpy as np
import pytest
import torch

from hybridmech.data import open_dataset
from hybridmech.learn.kinematics import ForwardKinematics
from hybridmech.sim.mechanism import build


def _random_configurations(model, count, rng):
    lo, hi = model.jnt_range[:, 0].copy(), model.jnt_range[:, 1].copy()
    unlimited = ~model.jnt_limited.astype(bool)
    lo[unlimited], hi[unlimited] = -np.pi, np.pi
    return rng.uniform(lo, hi, size=(count, model.nq))


@pytest.mark.parametrize("dof", [6, 7, 8, 9, 10])
@pytest.mark.parametrize(("dtype", "tolerance"), [(torch.float64, 1e-10), (torch.float32, 1e-5)])
def test_fk_matches_mujoco_on_random_configurations(dof, dtype, tolerance):
    model = build(dof=dof).model
    data = mujoco.MjData(model)
    fk = ForwardKinematics(model, dtype)
    qs = _random_configurations(model, 64, np.random.default_rng(dof))
    q = torch.as_tensor(qs, dtype=dtype).view(8, 8, model.nq)  # batched over (batch, time)
    out = fk(q)
    ee_pos, ee_quat = fk.ee(q)
    for i, qpos in enumerate(qs):
        data.qpos[:] = qpos
        mujoco.mj_kinematics(model, data)
        b, t = divmod(i, 8)
        np.testing.assert_allclose(out["anchors"][b, t].double().numpy(), data.xanchor, atol=tolerance, rtol=0)
        np.testing.assert_allclose(out["sites"][b, t].double().numpy(), data.site_xpos, atol=tolerance, rtol=0)
        np.testing.assert_allclose(out["body_pos"][b, t].double().numpy(), data.xpos, atol=tolerance, rtol=0)
        np.testing.assert_allclose(ee_pos[b, t].double().numpy(), data.site_xpos[fk.ee_site], atol=tolerance, rtol=0)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, data.site_xmat[fk.ee_site])
        quat *= 1 if quat[0] >= 0 else -1
        np.testing.assert_allclose(ee_quat[b, t].double().numpy(), quat, atol=10 * tolerance, rtol=0)
        gaps = [np.linalg.norm(data.site_xpos[a] - data.site_xpos[c]) for a, c in fk.loop_pairs]
        np.testing.assert_allclose(fk.loop_gaps(q)[b, t].double().numpy(), gaps, atol=tolerance, rtol=0)


def test_fk_is_differentiable():
    model = build(dof=8).model
    q = torch.zeros(3, model.nq, dtype=torch.float64, requires_grad=True)
    ForwardKinematics(model).ee_pos(q).sum().backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


def test_fk_reproduces_the_logged_positions(data6):
    with open_dataset(data6) as ds:
        fk = ForwardKinematics(ds.config_model(int(ds.episodes.config[3])))
        ep = ds.episode(3, ["q_exact", "ee_pos", "joint_pos"])
    out = fk(torch.from_numpy(ep["q_exact"][::50]))
    np.testing.assert_allclose(out["sites"][:, fk.ee_site].numpy(), ep["ee_pos"][::50], atol=1e-10)
    np.testing.assert_allclose(out["anchors"].numpy(), ep["joint_pos"][::50], atol=1e-10)
