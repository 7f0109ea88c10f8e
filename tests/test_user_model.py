import numpy as np

from hybridmech.sim.control import hold_and_excite
from hybridmech.sim.mechanism import build

FOUR_BAR = """
<mujoco>
  <option timestep="0.001" integrator="implicitfast"><flag contact="disable"/></option>
  <default><equality solref="0.002 1" solimp="0.99 0.999 0.0001"/><geom type="capsule" size="0.02" density="1000"/></default>
  <worldbody>
    <body name="crank" pos="0 0 1"><joint name="a" axis="0 1 0" range="-0.4 0.4"/><geom fromto="0 0 0 0 0 0.1"/>
      <body name="coupler" pos="0 0 0.1"><joint name="b" axis="0 1 0"/><geom fromto="0 0 0 0.4 0 0"/><site name="s1" pos="0.4 0 0"/></body>
    </body>
    <body name="rocker" pos="0.4 0 1"><joint name="c" axis="0 1 0"/><geom fromto="0 0 0 0 0 0.1"/><site name="s2" pos="0 0 0.1"/></body>
  </worldbody>
  <equality><connect site1="s1" site2="s2"/></equality>
  <actuator><motor joint="a" ctrlrange="-20 20"/></actuator>
</mujoco>
"""


def test_jaco_gets_motors_on_every_joint(jaco_xml):
    mech = build(path=jaco_xml)
    assert mech.model.nu == mech.model.njnt == 6
    assert mech.mobility == 6 and not mech.loops
    data = mech.new_data()
    assert np.isfinite(data.qacc).all()


def test_user_loop_with_a_passive_joint(tmp_path):
    path = tmp_path / "four_bar.xml"
    path.write_text(FOUR_BAR)
    mech = build(path=path)
    # b and c sit in the loop without a motor and stay passive: a alone drives the four-bar
    assert [j.actuated for j in mech.joints] == [True, False, False]
    assert mech.loops and mech.mobility == 1
    assert hold_and_excite(mech, seconds=0.5).max() < 10e-6
    assert hold_and_excite(mech, seconds=2.0, amplitude=0.5).max() < 100e-6


def test_user_loop_without_actuators_gets_independent_motors(tmp_path):
    path = tmp_path / "bare.xml"
    path.write_text(FOUR_BAR.replace('<actuator><motor joint="a" ctrlrange="-20 20"/></actuator>', ""))
    mech = build(path=path)
    assert sum(j.actuated for j in mech.joints) == mech.mobility == 1
    assert hold_and_excite(mech, seconds=2.0, amplitude=0.5).max() < 100e-6
