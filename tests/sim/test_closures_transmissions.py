"""User models beyond connect loops and joint motors: weld loops, tendon actuators, other
transmissions, keyframes, integrators other than Euler/implicitfast, the recorded timestep."""

import dataclasses

import mujoco
import numpy as np
import pytest

from hybridmech.core.errors import UserError
from hybridmech.gen.plan import configurations
from hybridmech.sim.chunk import simulate_chunk
from hybridmech.sim.episodes import tasks_for
from hybridmech.sim.loops import loop_jacobian
from hybridmech.sim.mechanism import build
from hybridmech.sim.native import fieldbus
from hybridmech.sim.scenario import load
from tests.helpers.models import FOUR_BAR

# a planar four-bar with a fourth hinge at the rocker's tip, closed by a weld: planar, the weld
# removes three dofs (x, z, rotation about y), so the mobility is 4 - 3 = 1 (a connect would leave 2)
WELD_FOUR_BAR = """
<mujoco>
  <option timestep="0.001" integrator="implicitfast"><flag contact="disable"/></option>
  <default><equality solref="0.002 1" solimp="0.99 0.999 0.0001"/><geom type="capsule" size="0.02" density="1000"/></default>
  <worldbody>
    <body name="crank" pos="0 0 1"><joint name="a" axis="0 1 0" range="-0.4 0.4"/><geom fromto="0 0 0 0 0 0.1"/>
      <body name="coupler" pos="0 0 0.1"><joint name="b" axis="0 1 0"/><geom fromto="0 0 0 0.4 0 0"/><site name="s1" pos="0.4 0 0"/></body>
    </body>
    <body name="rocker" pos="0.4 0 1"><joint name="c" axis="0 1 0"/><geom fromto="0 0 0 0 0 0.1"/>
      <body name="tip" pos="0 0 0.1"><joint name="d" axis="0 1 0"/><geom size="0.01" fromto="0 0 0 0 0 0.01"/><site name="s2"/></body>
    </body>
  </worldbody>
  <equality><weld site1="s1" site2="s2"/></equality>
  <actuator><motor joint="a" ctrlrange="-20 20"/></actuator>
</mujoco>
"""

TENDON_PAIR = """
<mujoco>
  <option><flag contact="disable"/></option>
  <worldbody>
    <body name="cart"><joint name="x" type="slide" axis="1 0 0"/><joint name="y" type="slide" axis="0 1 0"/>
      <geom type="sphere" size="0.05" mass="1"/></body>
  </worldbody>
  <tendon><fixed name="tx"><joint joint="x" coef="2"/><joint joint="y" coef="0"/></fixed></tendon>
  <actuator><motor name="push" tendon="tx" gear="3"/></actuator>
  KEYFRAME
</mujoco>
"""


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def _scenario(duration_s=0.3, episodes=2):
    base = load()
    return base.replace(
        episodes=episodes, duration_s=duration_s, chunk_episodes=episodes,
        structure=dataclasses.replace(base.structure, configurations=1), motion=dataclasses.replace(base.motion, ramp_s=0.1),
    )  # fmt: skip


def test_a_weld_closes_a_loop_with_its_rotational_rows(tmp_path):
    mech = build(path=_write(tmp_path, "weld.xml", WELD_FOUR_BAR))
    assert mech.loops and mech.mobility == 1
    assert [j.actuated for j in mech.joints] == [True, False, False, False]
    _, jac = loop_jacobian(mech.model, mech.new_data())
    assert jac.shape == (6, 4)  # translation and rotation rows


def test_the_weld_residual_is_mujocos(tmp_path):
    """The loop residual of a weld is MuJoCo's own constraint violation (efc_pos), off the manifold."""
    model = mujoco.MjModel.from_xml_path(str(_write(tmp_path, "weld.xml", WELD_FOUR_BAR)))
    data = mujoco.MjData(model)
    data.qpos[:] = [0.1, -0.2, 0.3, 0.05]
    mujoco.mj_forward(model, data)
    residual, _ = loop_jacobian(model, data)
    efc = data.efc_pos[data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY]
    assert np.allclose(residual[:3], efc[:3], atol=1e-12)
    assert np.isclose(np.linalg.norm(residual[3:]), 2 * np.arcsin(np.linalg.norm(efc[3:6])), atol=1e-9)


@pytest.mark.parametrize("compiled", [False, True])
def test_a_weld_loop_runs_closed(tmp_path, compiled):
    if compiled and fieldbus.library() is None:
        pytest.skip(fieldbus.unavailable())
    sc = _scenario()
    configs = configurations(None, _write(tmp_path, "weld.xml", WELD_FOUR_BAR), sc)
    results = simulate_chunk(configs, tasks_for(sc), sc, compiled=compiled)
    assert [r["status"] for r in results] == ["ok", "ok"], [r["reason"] for r in results]
    assert results[0]["channels"]["loop_gap"].max() < 50e-6


def test_a_tendon_motor_is_kept_and_drives_its_joint(tmp_path):
    mech = build(path=_write(tmp_path, "tendon.xml", TENDON_PAIR.replace("KEYFRAME", "")))
    push = mech.model.actuator("push").id
    assert push in mech.actuator_of_dof  # kept, not replaced
    x = list(mech.actuated_dofs).index(mech.model.joint("x").dofadr[0])
    assert mech.actuator_of_dof[x] == push and mech.gear[x] == pytest.approx(6.0)  # gear × coefficient
    assert mech.model.nu == 2  # and y got a motor of its own


@pytest.mark.parametrize(
    ("actuator", "words"),
    [
        ('<motor name="s" site="tip" gear="1 0 0 0 0 0"/>', ["'s'", "site"]),
        ('<position name="p" tendon="tx" kp="10"/>', ["'p'", "servo", "tendon"]),
    ],
)
def test_other_transmissions_are_refused_by_name(tmp_path, actuator, words):
    text = TENDON_PAIR.replace('<motor name="push" tendon="tx" gear="3"/>', actuator).replace("KEYFRAME", "")
    text = text.replace('mass="1"/>', 'mass="1"/><site name="tip"/>')
    with pytest.raises(UserError) as err:
        build(path=_write(tmp_path, "other.xml", text))
    for word in words:
        assert word in str(err.value)


def test_the_first_keyframe_is_the_home_pose(tmp_path):
    text = TENDON_PAIR.replace("KEYFRAME", '<keyframe><key name="home" qpos="0.25 -0.1"/></keyframe>')
    mech = build(path=_write(tmp_path, "key.xml", text))
    assert np.allclose(mech.home, [0.25, -0.1])


def test_the_stored_model_records_the_physics_step(tmp_path):
    """A model's own timestep is replaced by the cycle over its substeps, and the MJCF says so."""
    sc = _scenario()
    sc = sc.replace(fieldbus=dataclasses.replace(sc.fieldbus, substeps=2))
    (mech,) = configurations(None, _write(tmp_path, "fb.xml", FOUR_BAR.replace('timestep="0.001"', 'timestep="0.01"')), sc)
    assert mech.model.opt.timestep == sc.fieldbus.cycle_s / 2
    assert mujoco.MjModel.from_xml_string(mech.xml).opt.timestep == sc.fieldbus.cycle_s / 2


@pytest.mark.parametrize("integrator", ["RK4", "Euler"])
def test_labels_belong_to_the_sample_whatever_the_integrator(tmp_path, integrator):
    """Every logged field equals MuJoCo's mj_forward at the logged state, and both loops agree."""
    path = _write(tmp_path, "m.xml", FOUR_BAR.replace('integrator="implicitfast"', f'integrator="{integrator}"'))
    sc = _scenario()
    configs = configurations(None, path, sc)
    loops = [False] + ([True] if fieldbus.library() is not None else [])
    runs = [simulate_chunk(configs, tasks_for(sc), sc, compiled=c) for c in loops]
    channels = runs[0][0]["channels"]
    model, data = configs[0].model, mujoco.MjData(configs[0].model)
    for k in (1, 57, len(channels["time"]) - 1):
        data.qpos[:], data.qvel[:] = channels["q_exact"][k], channels["qd_exact"][k]
        data.ctrl[configs[0].actuator_of_dof] = channels["ctrl_applied"][k]
        model.opt.timestep = channels["dt"][k]
        mujoco.mj_forward(model, data)
        assert np.allclose(data.site_xpos[model.site("ee").id], channels["ee_pos"][k], atol=1e-12, rtol=0)
        assert np.allclose(data.qfrc_bias, channels["qfrc_bias"][k], atol=1e-9, rtol=1e-9)
        assert np.allclose(data.qacc, channels["qdd_exact"][k], rtol=1e-6, atol=1e-6)
    for other in runs[1:]:
        for name, value in channels.items():
            assert np.array_equal(value, other[0]["channels"][name]), name
