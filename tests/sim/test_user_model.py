import numpy as np

from hybridmech.sim.control import hold_and_excite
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
