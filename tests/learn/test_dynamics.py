"""The torch rigid-body dynamics against MuJoCo itself, and the label-free residual built on it:
at its floor on the exact logged motion, far above it for a 0.1 rad/s² error or a 1 mrad loop
misalignment."""

from pathlib import Path

import dm_control
import mujoco
import numpy as np
import pytest
import torch

from hybridmech.core.errors import UserError
from hybridmech.data import open_dataset
from hybridmech.learn import residual as consistency
from hybridmech.learn.dynamics import Dynamics
from hybridmech.learn.kinematics import ForwardKinematics
from hybridmech.sim.mechanism import build

STATES = 64
STEP = 10  # 1 kHz cycles per 100 Hz frame
HORIZON = 25

FOUR_BAR = """
<mujoco model="four_bar">
  <option timestep="0.001" integrator="implicitfast"/>
  <default><joint axis="0 1 0" damping="0.03" armature="0.002"/><geom type="capsule" size="0.01" density="1000"/></default>
  <worldbody>
    <body name="crank" pos="0 0 0.2">
      <joint name="crank" stiffness="0.4" springref="0.3"/>
      <geom fromto="0 0 0 0.1 0 0"/>
      <body name="coupler" pos="0.1 0 0">
        <joint name="coupler"/>
        <geom fromto="0 0 0 0.25 0 0.1"/>
      </body>
    </body>
    <body name="rocker" pos="0.3 0 0.2">
      <joint name="rocker"/>
      <geom fromto="0 0 0 0.05 0 0.1"/>
    </body>
  </worldbody>
  <equality><connect body1="coupler" body2="rocker" anchor="0.25 0 0.1"/></equality>
</mujoco>
"""

SLIDER_CRANK = """
<mujoco model="slider_crank">
  <option timestep="0.002" integrator="implicitfast" gravity="0 -3 -9.81"/>
  <default><geom type="capsule" size="0.01" density="800"/></default>
  <worldbody>
    <body name="crank" pos="0 0 0.1" quat="0.8660254 0 -0.5 0">
      <joint name="crank" axis="0 1 0" damping="0.02"/>
      <geom fromto="0 0 0 0.08 0 0"/>
      <site name="pin" pos="0.08 0 0"/>
    </body>
    <body name="slider" pos="0.3 0 0.1">
      <joint name="slide" type="slide" axis="1 0 0" damping="0.5" stiffness="20" springref="0.01" armature="0.1"/>
      <geom type="box" size="0.02 0.02 0.02"/>
      <body name="rod">
        <joint name="rod" axis="0 1 0"/>
        <geom fromto="0 0 0 -0.26 0 0.069282032"/>
        <site name="rod_end" pos="-0.26 0 0.069282032"/>
      </body>
    </body>
  </worldbody>
  <equality><connect site1="pin" site2="rod_end"/></equality>
</mujoco>
"""

WELDED_CHAIN = """
<mujoco model="welded_chain">
  <default><joint damping="0.01"/><geom type="capsule" size="0.02" density="500"/></default>
  <worldbody>
    <body name="l1"><joint axis="0 0 1"/><geom fromto="0 0 0 0 0 0.2"/>
      <body name="l2" pos="0 0 0.2"><joint axis="0 1 0"/><geom fromto="0 0 0 0.2 0 0"/>
        <body name="l3" pos="0.2 0 0"><joint axis="1 0 0"/><geom fromto="0 0 0 0 0.2 0"/>
          <body name="l4" pos="0 0.2 0"><joint axis="0 1 0"/><geom fromto="0 0 0 0 0 0.2"/>
            <body name="l5" pos="0 0 0.2"><joint axis="0 0 1"/><geom fromto="0 0 0 0.2 0 0"/>
              <body name="l6" pos="0.2 0 0" quat="0.8 0.6 0 0"><joint axis="1 0 0"/><geom fromto="0 0 0 0 0.1 0"/>
                <body name="l7" pos="0 0.1 0"><joint axis="0 1 0"/><geom fromto="0 0 0 0 0 0.1"/><site name="tip" pos="0 0 0.1"/></body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>
  </worldbody>
  <equality><weld body1="l7" torquescale="2"/></equality>
</mujoco>
"""


def _jaco_model() -> mujoco.MjModel:
    path = Path(dm_control.__file__).parent / "third_party" / "kinova" / "jaco_arm.xml"
    if not path.is_file():
        pytest.skip(f"dm_control has no Jaco arm at {path}")
    return mujoco.MjModel.from_xml_path(str(path))


def _close_loops(model: mujoco.MjModel, data: mujoco.MjData, q: np.ndarray, free: np.ndarray) -> np.ndarray | None:
    """Gauss-Newton on MuJoCo's own equality residual (efc_pos) moving only the ``free`` dofs; the
    closed pose, or None where it does not close to 1e-12."""
    q = q.copy()
    for _ in range(50):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        rows = data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        gap, jac = data.efc_pos[rows], data.efc_J.reshape(data.nefc, model.nv)[rows]
        if np.abs(gap).max() < 1e-12:
            return q
        q[free] -= np.linalg.lstsq(jac[:, free], gap, rcond=None)[0]
    return None


def _states(model: mujoco.MjModel, home: np.ndarray, free: np.ndarray, rng, count: int = STATES):
    """``count`` (q, q̇) near ``home``: every dof not in ``free`` moved by ~0.1 rad, then the loops
    closed again by moving the ``free`` dofs (so J N = 0 is meaningful)."""
    data = mujoco.MjData(model)
    driven = np.setdiff1d(np.arange(model.nv), free)
    qs = []
    for _ in range(20 * count):
        if len(qs) == count:
            break
        q = home.copy()
        q[driven] += 0.1 * rng.standard_normal(len(driven))
        q = _close_loops(model, data, q, free) if model.neq else q
        if q is not None:  # else this draw cannot close its loops: draw again
            qs.append(q)
    assert len(qs) == count, "the loops do not close near home"
    return np.array(qs), rng.standard_normal((count, model.nv))


def _family(dof: int):
    mech = build(dof=dof)
    return mech.model, Dynamics.from_mjcf(mech.xml), mech.home, mech.passive_dofs


def _user(text: str):
    model = mujoco.MjModel.from_xml_string(text)
    return model, Dynamics.from_mjcf(text), model.qpos0.copy(), np.arange(1, model.nv)


def _jaco():
    model = _jaco_model()
    home = np.where(model.jnt_limited.astype(bool), model.jnt_range.mean(axis=1), 0.0)
    return model, Dynamics(model), home, np.zeros(0, dtype=int)


CASES = {**{f"dof{d}": (lambda d=d: _family(d)) for d in (6, 7, 8, 9, 10)}}
CASES |= {"four_bar": lambda: _user(FOUR_BAR), "slider_crank": lambda: _user(SLIDER_CRANK), "jaco": _jaco}


def _relative(ours: np.ndarray, reference: np.ndarray) -> float:
    return float(np.abs(ours - reference).max() / max(np.abs(reference).max(), 1e-300))


@pytest.mark.parametrize("case", list(CASES))
def test_dynamics_match_mujoco(case):
    model, dyn, home, free = CASES[case]()
    qs, qds = _states(model, home, free, np.random.default_rng(len(case)))
    q = torch.from_numpy(qs).view(8, 8, model.nv)  # batched over (batch, time)
    qd = torch.from_numpy(qds).view(8, 8, model.nv)
    mass, bias, passive = (
        dyn.mass_matrix(q).reshape(-1, model.nv, model.nv),
        dyn.bias(q, qd).reshape(-1, model.nv),
        dyn.passive(q, qd).reshape(-1, model.nv),
    )
    jac, basis = dyn.loop_jacobian(q).flatten(0, 1), dyn.null_basis(q).flatten(0, 1)
    assert basis.shape == (STATES, model.nv, model.nv - dyn.rank)
    data = mujoco.MjData(model)
    full = np.zeros((model.nv, model.nv))
    for i in range(STATES):
        data.qpos[:], data.qvel[:] = qs[i], qds[i]
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, full)
        assert _relative(mass[i].numpy(), full) <= 1e-9
        assert _relative(bias[i].numpy(), data.qfrc_bias) <= 1e-9
        np.testing.assert_allclose(passive[i].numpy(), data.qfrc_passive, rtol=1e-12, atol=1e-12)
        rows = data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        np.testing.assert_allclose(jac[i].numpy(), data.efc_J.reshape(data.nefc, model.nv)[rows], atol=1e-9, rtol=0)
        np.testing.assert_allclose(jac[i].numpy() @ basis[i].numpy(), 0.0, atol=1e-9)
        np.testing.assert_allclose(basis[i].T.numpy() @ basis[i].numpy(), np.eye(model.nv - dyn.rank), atol=1e-12)
    if case == "four_bar":
        assert dyn.rank == 2 and np.abs(dyn.stiffness.numpy()).max() > 0  # planar loop: 2 of its 3 rows independent
    opened = qs + 0.05 * np.random.default_rng(7).standard_normal(qs.shape)  # off the loop manifold
    residual, jac_opened = dyn.loop_residual(torch.from_numpy(opened))
    for i in range(0, STATES, 8):
        data.qpos[:] = opened[i]
        mujoco.mj_forward(model, data)
        rows = data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY
        np.testing.assert_allclose(residual[i].numpy(), data.efc_pos[rows], atol=1e-12, rtol=1e-9)
        np.testing.assert_allclose(jac_opened[i].numpy(), data.efc_J.reshape(data.nefc, model.nv)[rows], atol=1e-9, rtol=0)


@pytest.mark.parametrize("case", ["dof8", "slider_crank", "jaco"])
def test_dynamics_float32_and_gradients(case):
    model, dyn64, home, free = CASES[case]()
    dyn32 = Dynamics(model, torch.float32)
    qs, qds = _states(model, home, free, np.random.default_rng(1), count=8)
    q = torch.from_numpy(qs).requires_grad_(True)
    qd = torch.from_numpy(qds).requires_grad_(True)
    total = dyn64.mass_matrix(q).square().sum() + dyn64.bias(q, qd).square().sum() + dyn64.passive(q, qd).square().sum()
    grad_q, grad_qd = torch.autograd.grad(total, (q, qd))
    for grad in (grad_q, grad_qd):
        assert torch.isfinite(grad).all() and grad.abs().max() > 0
    q32, qd32 = q.detach().float(), qd.detach().float()
    assert _relative(dyn32.mass_matrix(q32).double().numpy(), dyn64.mass_matrix(q.detach()).numpy()) < 1e-5
    assert _relative(dyn32.bias(q32, qd32).double().numpy(), dyn64.bias(q.detach(), qd.detach()).numpy()) < 1e-5
    assert dyn32.null_basis(q32).dtype == torch.float32


def test_weld_rows_match_mujoco_up_to_sign():
    """A 7-joint chain welded to the world: 6 rows (3 position, 3 rotation with torquescale); the
    rotation rows' sign follows MuJoCo's quaternion arithmetic, so compare row by row up to sign."""
    model = mujoco.MjModel.from_xml_string(WELDED_CHAIN)
    dyn = Dynamics.from_mjcf(WELDED_CHAIN)
    data = mujoco.MjData(model)
    qs = model.qpos0 + 0.2 * np.random.default_rng(3).standard_normal((16, model.nq))
    residual, jac = dyn.loop_residual(torch.from_numpy(qs))  # the weld violated: random states
    basis = dyn.null_basis(torch.from_numpy(qs))
    assert dyn.rank == 6 and basis.shape[-1] == 1
    for i, q in enumerate(qs):
        data.qpos[:] = q
        mujoco.mj_forward(model, data)
        ref = data.efc_J.reshape(data.nefc, model.nv)[data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY]
        ours = jac[i].numpy()
        assert ours.shape == ref.shape == (6, model.nv)
        misfit = np.minimum(np.abs(ours - ref).max(axis=1), np.abs(ours + ref).max(axis=1))
        assert misfit.max() < 1e-9
        gap, ref_gap = residual[i].numpy(), data.efc_pos[data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY]
        assert np.minimum(np.abs(gap - ref_gap), np.abs(gap + ref_gap)).max() < 1e-9 and np.abs(ref_gap).max() > 1e-3
        assert np.abs(ours @ basis[i].numpy()).max() < 1e-9


@pytest.mark.parametrize(
    ("joint", "kind"),
    [('<freejoint name="floating"/>', "free"), ('<joint name="shoulder_ball" type="ball"/>', "ball")],
)
def test_unsupported_joints_are_refused_by_name(joint, kind):
    xml = f'<mujoco><worldbody><body name="b">{joint}<geom size="0.1"/></body></worldbody></mujoco>'
    with pytest.raises(UserError) as err:
        Dynamics.from_mjcf(xml)
    message = str(err.value)
    assert "\n" not in message and kind in message and ("floating" in message or "shoulder_ball" in message)


# ---------------------------------------------------------------------------------------------
# the residual on generated data


def _windows(path: Path, config: int):
    """Horizon windows (anchor + HORIZON frames at 100 Hz) of the exact motion of every episode of
    one configuration, with their τ̄ and ρ; and the configuration's MJCF and actuated mask."""
    with open_dataset(path) as ds:
        rows = [r for r in np.flatnonzero(ds.episodes.valid) if ds.episodes.config[r] == config]
        mjcf, actuated = ds.config_mjcf(config), ds.actuated
        episodes = [ds.episode(r, ["time", "q_exact", "tau_exact"]) for r in rows]
    q_windows, t_windows, tau_windows, weight_windows = [], [], [], []
    for ep in episodes:
        n = len(ep["time"][::STEP])
        tau, weight = consistency.coarse_torque(ep, STEP, n), consistency.coarse_weight(ep, STEP, n)
        q, t = ep["q_exact"][::STEP], ep["time"][::STEP].astype(np.float64)
        for start in range(1, n - HORIZON - 1, HORIZON):
            frames = slice(start - 1, start + HORIZON)
            q_windows.append(q[frames])
            t_windows.append(t[frames])
            tau_windows.append(tau[frames][1:-1])
            weight_windows.append(weight[frames][1:-1])
    as_tensor = lambda a: torch.from_numpy(np.array(a))  # noqa: E731
    return mjcf, actuated, as_tensor(q_windows), as_tensor(t_windows), as_tensor(tau_windows), as_tensor(weight_windows)


def _rms(x: torch.Tensor) -> float:
    return float(x.square().mean().sqrt())


@pytest.mark.parametrize("fixture", ["data6", "data10"])
def test_residual_floor_and_acceleration_error(fixture, request):
    path = request.getfixturevalue(fixture)
    mjcf, actuated, q, t, tau, weight = _windows(path, 0)
    dyn = Dynamics.from_mjcf(mjcf)
    assert not torch.isnan(tau).any() and q.shape[1] == HORIZON + 1
    floor = _rms(consistency.reduced_acceleration_error(dyn, q, t, tau, weight))
    unweighted = _rms(consistency.reduced_acceleration_error(dyn, q, t, tau))
    raised = []
    for j in np.flatnonzero(actuated):
        error = torch.zeros_like(q)
        error[..., j] = 0.5 * 0.1 * (t - t[:, :1]) ** 2  # 0.1 rad/s² on joint j from the anchor on
        raised.append(_rms(consistency.reduced_acceleration_error(dyn, q + error, t, tau, weight)))
    print(f"{fixture}: floor {floor:.2e} rad/s² (without ρ {unweighted:.2e}); 0.1 rad/s² error: {np.round(np.array(raised) / floor, 1)}×")
    assert floor < 5e-3
    assert min(raised) >= 10 * floor
    assert unweighted > 2 * floor  # the fieldbus jitter's weight sum matters against gravity
    # N·m form and the loss
    r = consistency.residual(dyn, q, t, tau, weight)
    assert r.shape == (q.shape[0], HORIZON - 1, dyn.nv - dyn.rank)
    loss = consistency.consistency_loss(dyn, q, t, tau, 100.0, weight)
    assert loss < 1e-12


def test_residual_is_differentiable(data6):
    mjcf, _, q, t, tau, weight = _windows(data6, 0)
    dyn = Dynamics.from_mjcf(mjcf)
    q_hat = (q[:4] + 1e-4 * torch.randn_like(q[:4])).requires_grad_(True)
    loss = consistency.consistency_loss(dyn, q_hat, t[:4], tau[:4], 100.0, weight[:4])
    (grad,) = torch.autograd.grad(loss, q_hat)
    assert torch.isfinite(grad).all() and grad.abs().max() > 0


def test_loop_gap_floor_vs_passive_offset(data6, data10):
    for path in (data6, data10):
        mjcf, actuated, q, *_ = _windows(path, 0)
        fk = ForwardKinematics.from_mjcf(mjcf)
        floor = float(consistency.loop_gap_loss(fk, q))
        for j in np.flatnonzero(~actuated):
            offset = torch.zeros_like(q)
            offset[..., j] = 1e-3  # 1 mrad on one passive joint
            assert float(consistency.loop_gap_loss(fk, q + offset)) >= 10 * floor
        assert floor < 1e-4  # mm²: the logged motion closes its loops to ~µm
