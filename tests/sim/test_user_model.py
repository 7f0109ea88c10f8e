import mujoco
import numpy as np
import pytest

from hybridmech.core.errors import UserError
from hybridmech.sim.control import hold_and_excite
from hybridmech.sim.loops import mobility
from hybridmech.sim.mechanism import build
from tests.helpers.models import FOUR_BAR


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


JOINT_COUPLED = """
<mujoco>
  <default><geom type="capsule" size="0.02" density="1000"/></default>
  <worldbody>
    <body name="l1" pos="0 0 1"><joint name="h1" axis="0 1 0"/><geom fromto="0 0 0 0.3 0 0"/>
      <body name="l2" pos="0.3 0 0"><joint name="h2" axis="0 1 0"/><geom fromto="0 0 0 0.3 0 0"/>
        <body name="l3" pos="0.3 0 0"><joint name="h3" axis="0 1 0"/><geom fromto="0 0 0 0.2 0 0"/></body>
      </body>
    </body>
  </worldbody>
  <equality><EQUALITY/></equality>
</mujoco>
"""


def test_mobility_counts_joint_and_tendon_equalities_and_refuses_the_coupling_it_cannot_drive(tmp_path):
    tendon = '<tendon><fixed name="t"><joint joint="h1" coef="1"/><joint joint="h2" coef="1"/></fixed></tendon>'
    cases = {
        "joint": ('<joint name="tie" joint1="h2" joint2="h1" polycoef="0 -1 0 0 0"/>', ""),
        "tendon": ('<tendon name="tie" tendon1="t"/>', tendon),
    }
    for kind, (equality, extra) in cases.items():
        text = JOINT_COUPLED.replace("<EQUALITY/>", equality).replace("</worldbody>", "</worldbody>" + extra)
        model = mujoco.MjModel.from_xml_string(text)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        assert mobility(model, data) == 2, kind  # three hinges, one tied: not 3
        (tmp_path / f"{kind}.xml").write_text(text)
        with pytest.raises(UserError, match=f"{kind} equality 'tie' ties joints together"):
            build(path=tmp_path / f"{kind}.xml")
    inactive = JOINT_COUPLED.replace("<EQUALITY/>", '<joint joint1="h2" joint2="h1" active="false"/>')
    (tmp_path / "inactive.xml").write_text(inactive)
    assert build(path=tmp_path / "inactive.xml").mobility == 3  # an inactive equality ties nothing


def test_motors_on_more_joints_than_the_loops_leave_free_are_refused(tmp_path):

    path = tmp_path / "m.xml"
    path.write_text(FOUR_BAR.replace('<motor joint="a" ctrlrange="-20 20"/>', '<motor joint="a"/><motor joint="b"/><motor joint="c"/>'))
    with pytest.raises(UserError, match=r"3 joints are driven \(a, b, c\) but the mechanism has 1 degree"):
        build(path=path)
