"""Every built-in mechanism through the same checks (dm_control suite style)."""

import mujoco
import numpy as np
import pytest

from hybridmech.sim.control import hold_and_excite
from hybridmech.sim.family import DOFS, FAMILY
from hybridmech.sim.mechanism import build, loop_gaps


@pytest.fixture(scope="module", params=DOFS, ids=[f"dof{n}" for n in DOFS])
def mech(request):
    return build(dof=request.param)


def test_compiles_with_named_joints_links_and_ee(mech):
    m = mech.model
    assert m.njnt == mech.info.dof == m.nq
    assert all(m.joint(j).name for j in range(m.njnt))
    assert set(mech.info.joints) == set(mech.joint_names), "every joint is described"
    assert mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "ee") >= 0
    for link in mech.info.links:
        assert mech.link_lengths()[link.name] == pytest.approx(link.length, abs=1e-9)


def test_loops_closed_by_site_connects(mech):
    m = mech.model
    connects = [e for e in range(m.neq) if m.eq_type[e] == mujoco.mjtEq.mjEQ_CONNECT]
    assert len(connects) == (2 if mech.info.dof >= 8 else 1)
    assert all(m.eq_objtype[e] == mujoco.mjtObj.mjOBJ_SITE for e in connects)
    assert all(j.loop for j in mech.joints if not j.actuated), "every passive joint sits in a loop"


def test_mobility_is_the_documented_one(mech):
    assert mech.mobility == FAMILY[mech.info.dof].mobility
    assert mech.mobility == len(mech.actuated_dofs), "fully actuated"


def test_loop_gap_at_rest_and_moving(mech):
    assert loop_gaps(mech.model, mech.new_data()).max() < 1e-9, "assembled pose is on the manifold"
    at_rest = hold_and_excite(mech, seconds=0.5)
    assert at_rest.max() <= 10e-6
    moving = hold_and_excite(mech, seconds=2.0, amplitude=0.5, frequency_hz=1.0)
    assert moving.max() <= 100e-6
    assert np.isfinite(moving).all()


def test_excitation_really_moves(mech):
    """The moving check is only worth something if every joint, passive ones too, travels."""
    gaps, qpos = hold_and_excite(mech, seconds=2.0, amplitude=0.5, frequency_hz=1.0, return_qpos=True)
    assert gaps.shape == (2000, len(mech.loops))
    travel = qpos.max(axis=0) - qpos.min(axis=0)
    assert (travel > 0.05).all(), dict(zip(mech.joint_names, travel.round(3), strict=True))


def test_passive_joints_follow_the_loop_not_gravity():
    """Moving the crank alone turns the elbow through the parallelogram: j3 = j4 - j2."""
    mech = build(dof=6)
    m, d = mech.model, mujoco.MjData(mech.model)
    from hybridmech.sim.mechanism import assemble

    q = mech.home.copy()
    q[m.joint("crank").id] = 0.3
    q = assemble(m, d, q, mech.passive_dofs)
    assert q[m.joint("elbow_p").id] == pytest.approx(0.3, abs=1e-9)
    assert q[m.joint("coupler_p").id] == pytest.approx(-0.3, abs=1e-9)
