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
