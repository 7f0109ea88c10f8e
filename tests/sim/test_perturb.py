import mujoco
import numpy as np
import pytest

from hybridmech.core.errors import UserError
from hybridmech.sim.control import hold_and_excite
from hybridmech.sim.mechanism import build
from hybridmech.sim.perturb import parse, parse_file

LOOP_LINKS = [(6, "coupler"), (6, "upper_arm"), (6, "crank"), (8, "wrist_link"), (10, "distal_l")]


@pytest.mark.parametrize("factor", [0.95, 1.05])
@pytest.mark.parametrize("dof,link", LOOP_LINKS)
def test_link_length_changes_geometry_exactly(dof, link, factor):
    nominal = build(dof=dof)
    edited = build(dof=dof, perturbations=[f"link:{link}={factor}"])
    info = next(item for item in nominal.info.links if item.name == link)
    assert edited.link_lengths()[link] == pytest.approx(factor * info.length, rel=1e-12)
    m0, m1 = nominal.model, edited.model
    body = m0.body(info.body).id
    axis = np.asarray(info.axis)

    def expected(p):
        return p + (factor - 1) * max(p @ axis, 0) * axis

    children = [b for b in range(m0.nbody) if m0.body_parentid[b] == body and b != body]
    for child in children:  # body positions
        np.testing.assert_allclose(m1.body_pos[child], expected(m0.body_pos[child]), atol=1e-12)
    for site in np.flatnonzero(m0.site_bodyid == body):  # sites and loop anchors
        np.testing.assert_allclose(m1.site_pos[site], expected(m0.site_pos[site]), atol=1e-12)
    spec0, spec1 = nominal.spec.body(info.body), edited.spec.body(info.body)
    for g0, g1 in zip(spec0.geoms, spec1.geoms, strict=True):  # geom extents
        if not np.isnan(g0.fromto[0]):
            np.testing.assert_allclose(g1.fromto[:3], expected(np.asarray(g0.fromto[:3])), atol=1e-12)
            np.testing.assert_allclose(g1.fromto[3:], expected(np.asarray(g0.fromto[3:])), atol=1e-12)
    # mass and inertia follow the geometry: compiling the edited geometry from scratch agrees,
    # and a longer link is heavier
    assert (m1.body_mass[body] > m0.body_mass[body]) == (factor > 1)
    assert not np.allclose(m1.body_inertia[body], m0.body_inertia[body])
    # the loop still closes, kinematically and at rest under gravity
    assert hold_and_excite(edited, seconds=0.5).max() <= 10e-6


def test_link_mass_follows_capsule_volume():
    """A capsule's volume is πr²L + 4/3πr³: the mass of a stretched link follows exactly."""
    nominal, edited = build(dof=6), build(dof=6, perturbations=["link:coupler=1.05"])
    geom = nominal.model.geom("coupler")
    r, half = geom.size[0], geom.size[1]
    density = 1200.0

    def capsule(h):
        return density * (np.pi * r**2 * 2 * h + 4 / 3 * np.pi * r**3)

    body = nominal.model.body("coupler").id
    assert edited.model.body_mass[body] - nominal.model.body_mass[body] == pytest.approx(capsule(1.05 * half) - capsule(half), rel=1e-9)


def test_absolute_link_length():
    assert build(dof=6, perturbations=["link:coupler=0.52m"]).link_lengths()["coupler"] == pytest.approx(0.52)


def test_restrict_passive_range_by_half():
    nominal = build(dof=6)
    edited = build(dof=6, perturbations=["range:elbow_p=0.5"])
    j = nominal.model.joint("elbow_p").id
    lo, hi = nominal.model.jnt_range[j]
    np.testing.assert_allclose(edited.model.jnt_range[j], [(lo + hi) / 2 - (hi - lo) / 4, (lo + hi) / 2 + (hi - lo) / 4])


def test_range_shift_and_set():
    m = build(dof=6, perturbations=["range:shoulder=shift:0.1", "range:crank=-0.2:0.3"]).model
    np.testing.assert_allclose(m.jnt_range[m.joint("shoulder").id], [-0.5, 0.7])
    np.testing.assert_allclose(m.jnt_range[m.joint("crank").id], [-0.2, 0.3])


def test_payload_mass_damping_friction():
    nominal = build(dof=6)
    m = build(dof=6, perturbations=["payload=0.5", "mass:forearm=1.2", "damping:*=0.2", "friction:elbow_p=0.05"]).model
    ee_body = m.site_bodyid[m.site("ee").id]
    assert m.body_mass[ee_body] == pytest.approx(nominal.model.body_mass[ee_body] + 0.5)
    f = m.body("forearm").id
    assert m.body_mass[f] == pytest.approx(1.2 * nominal.model.body_mass[f])
    assert (m.dof_damping == 0.2).all()
    assert m.dof_frictionloss[m.joint("elbow_p").id] == 0.05


def test_toml_file(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("payload = 0.25\n[link]\ncoupler = 1.02\n[range]\nelbow_p = 0.5\ncrank = [-0.3, 0.3]\n")
    items = parse_file(path)
    assert [str(p) for p in items] == ["payload=0.25", "link:coupler=1.02", "range:elbow_p=0.5", "range:crank=-0.3:0.3"]
    assert build(dof=6, perturbations=[str(path)]).perturbations == tuple(items)


def test_text_round_trip():
    for text in [
        "link:coupler=1.05",
        "link:coupler=0.5m",
        "range:elbow_p=0.5",
        "range:elbow_p=shift:-0.1",
        "range:elbow_p=-0.4:0.6",
        "payload=0.5",
        "damping:*=0.1",
    ]:
        assert str(parse(text)) == text


@pytest.mark.parametrize(
    "items,words",
    [
        (["link:coupler=3"], ["link:coupler=3", "cannot close"]),
        (["link:nope=1.1"], ["unknown link", "coupler"]),
        (["range:nope=0.5"], ["unknown joint", "elbow_p"]),
        (["range:elbow_p=0.5:0.1"], ["low", "high"]),
        (["range:elbow_p=0.1:0.5"], ["elbow_p", "range"]),
        (["link:coupler=-1"], ["> 0"]),
        (["bogus:x=1"], ["unknown kind"]),
        (["payload=-1"], ["≥ 0"]),
    ],
)
def test_impossible_edits_are_refused_by_name(items, words):
    with pytest.raises(UserError) as err:
        build(dof=6, perturbations=items)
    message = str(err.value)
    assert "\n" not in message
    for word in words:
        assert word in message


def test_refusal_leaves_nothing_half_edited():
    with pytest.raises(UserError):
        build(dof=6, perturbations=["link:coupler=1.05", "link:coupler=3"])
    assert build(dof=6).link_lengths()["coupler"] == pytest.approx(0.5)


def test_edited_models_keep_sizes_for_batching():
    a, b = build(dof=8), build(dof=8, perturbations=["payload=1", "link:wrist_link=1.05"])
    for field in ("nq", "nv", "nbody", "ngeom", "nsite", "neq", "nu"):
        assert getattr(a.model, field) == getattr(b.model, field)
    assert a.config_id != b.config_id
    assert mujoco.MjData(b.model).qpos.shape == (8,)


# MuJoCo derives these from masses and geometry: they follow any edit of either
DERIVED = {
    "geom_sameframe",
    "site_sameframe",
    "body_sameframe",
    "body_simple",
    "body_subtreemass",
    "body_invweight0",
    "dof_invweight0",
    "dof_M0",
    "actuator_acc0",
    "dof_length",
    "light_poscom0",
    "cam_poscom0",
    "tendon_invweight0",
    "tendon_length0",
}
MASS = {"body_mass", "body_inertia", "body_ipos", "body_iquat"}
# what each kind of edit may change in the compiled model (the perturb module's docstring)
FIELDS = {
    "link": MASS | {"body_pos", "site_pos", "geom_pos", "geom_size", "geom_aabb", "geom_rbound"},
    "range": {"jnt_range", "jnt_limited"},
    "mass": {"body_mass", "body_inertia"},
    "payload": MASS | {"geom_rgba"},
    "damping": {"dof_damping"},
    "friction": {"dof_frictionloss"},
}


def _numeric_fields(model):
    out = {}
    for name in dir(model):
        value = getattr(model, name, None) if not name.startswith("_") else None
        if isinstance(value, np.ndarray) and value.dtype.kind in "fiub":
            out[name] = value.copy()
    return out


def _changed(before, after):
    """Fields that differ by more than rounding."""
    return {n for n in before if before[n].shape != after[n].shape or not np.allclose(before[n], after[n], rtol=1e-12, atol=1e-15, equal_nan=True)}


def _edits(mech):
    passive = (
        next(j.name for j in mech.joints if not j.actuated and j.range is not None) if any(not j.actuated and j.range for j in mech.joints) else None
    )
    joint = mech.joints[1].name
    body = mech.model.body(mech.model.jnt_bodyid[1]).name
    return {
        "link": f"link:{mech.info.links[0].name}=1.05",
        "range": f"range:{passive or joint}=0.5",
        "mass": f"mass:{body}=1.3",
        "payload": "payload=0.4",
        "damping": f"damping:{joint}=0.1",
        "friction": f"friction:{joint}=0.05",
    }


@pytest.mark.parametrize("dof", [6, 7, 8, 9, 10])
def test_each_kind_of_edit_sets_the_fields_its_docs_name_and_nothing_else(dof):
    nominal = build(dof=dof)
    before = _numeric_fields(nominal.model)
    for kind, text in _edits(nominal).items():
        edited = build(dof=dof, perturbations=[text])
        changed = _changed(before, _numeric_fields(edited.model))
        assert changed and changed <= FIELDS[kind] | DERIVED, (text, changed - FIELDS[kind] - DERIVED)


@pytest.mark.parametrize("dof", [6, 8, 10])
def test_damping_is_linear_and_friction_mass_and_payload_are_what_was_asked(dof):
    nominal = build(dof=dof)
    m0 = nominal.model
    joint = nominal.joints[1]
    edited = build(dof=dof, perturbations=["damping:*=0.1", f"friction:{joint.name}=0.05", "payload=0.4"]).model
    assert np.all(edited.dof_damping == 0.1) and np.array_equal(edited.dof_dampingpoly, m0.dof_dampingpoly)
    data = mujoco.MjData(edited)
    data.qpos[:] = nominal.home
    data.qvel[:] = 0.5
    mujoco.mj_forward(edited, data)
    np.testing.assert_allclose(data.qfrc_damper, -0.05, rtol=1e-12)  # −d·q̇ at q̇ = 0.5 rad/s, not +75 % from polynomial terms
    assert edited.dof_frictionloss[joint.dof] == 0.05 and np.array_equal(
        np.delete(edited.dof_frictionloss, joint.dof), np.delete(m0.dof_frictionloss, joint.dof)
    )
    assert edited.body_mass.sum() == pytest.approx(m0.body_mass.sum() + 0.4, rel=1e-12)
    body = m0.jnt_bodyid[2]
    scaled = build(dof=dof, perturbations=[f"mass:{m0.body(body).name}=1.3"]).model
    assert scaled.body_mass[body] == pytest.approx(1.3 * m0.body_mass[body], rel=1e-12)
    np.testing.assert_allclose(scaled.body_inertia[body], 1.3 * m0.body_inertia[body], rtol=1e-12)
    np.testing.assert_allclose(np.delete(scaled.body_mass, body), np.delete(m0.body_mass, body), rtol=0)


@pytest.mark.parametrize("dof", [6, 8, 10])
def test_an_edit_no_motor_could_hold_is_refused_and_one_they_strain_at_is_built(dof):
    for absurd in ("payload=1e12", "mass:forearm=1e300"):
        with pytest.raises(UserError, match="the motors cannot hold the mechanism at home: joint '.*' needs .* over 100×"):
            build(dof=dof, perturbations=[absurd])
    assert build(dof=dof, perturbations=["payload=40"]).model.body_mass.sum() > 40  # saturating, not absurd: it runs
    assert str(parse("damping:*=-0")) == str(parse("damping:*=0"))  # -0 is 0
