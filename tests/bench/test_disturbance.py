"""The disturbance suite: its grid of graded structures, range restrictions that bind on simulated
data, and a tiny end-to-end run (both scorings of the link rows, every kind in ``summary_rows``)."""

import dataclasses
from pathlib import Path

import numpy as np

from hybridmech.bench.common import dataset, evaluate_detail
from hybridmech.bench.disturbance import nominal_fk_error, perturbations
from hybridmech.bench.disturbance_rows import nominal_motion, range_binding
from hybridmech.bench.settings import Budget, Data, DisturbanceSettings, DisturbanceTest, load

from .conftest import TINY_BUDGET, TINY_DATA

KINDS = {"link", "range", "payload", "damping", "friction", "combined"}


def test_disturbance_grid_has_every_grade():
    train = dataset("grid-train", episodes=10, duration_s=1.5, seed=1)
    grid = dataclasses.replace(
        load("disturbance", quick=True),
        link_pct=(1, 2, 5),
        range_pct=(30, 40, 50),
        payload_pct=(10, 25, 50),
        damping_pct=(100, 200, 400),
        friction_pct=(10, 20, 40),
        passive_joint="elbow_p",
    )
    tests, meta = perturbations(6, grid, train)
    families = [t["family"] for t in tests]
    assert [families.count(f) for f in ("link", "range", "payload", "damping", "friction", "combined")] == [6, 3, 3, 3, 3, 3]
    assert meta["link"] == "upper_arm" and meta["moving_mass_kg"] > 1  # the loop link on the end effector's chain
    assert tests[-1]["perturb"][0] == "link:upper_arm=1.05" and tests[-1]["perturb"][2] == f"payload={meta['moving_mass_kg'] * 0.5:.4g}"
    limits = [[float(v) for v in t["perturb"][0].split("=")[1].split(":")] for t in tests if t["family"] == "range"]
    assert all(t["perturb"][0].startswith("range:elbow_p=") for t in tests if t["family"] == "range")  # absolute limits
    assert [hi - lo for lo, hi in limits] == sorted((hi - lo for lo, hi in limits), reverse=True)  # narrower per grade
    lo, hi = meta["passive_envelope"]
    assert all(lo < a < b < hi for a, b in limits)  # inside the observed motion envelope
    damping = next(t for t in tests if t["family"] == "damping")["perturb"]
    assert "damping:base_yaw=0.1" in damping and "damping:elbow_p=0.04" in damping  # +100 % of 0.05 and 0.02
    friction = next(t for t in tests if t["family"] == "friction")["perturb"]
    assert [f.split(":")[1].split("=")[0] for f in friction] == ["base_yaw", "shoulder", "wrist_pitch", "crank"]  # the actuated joints
    assert all(float(f.split("=")[1]) > 0 for f in friction)


def test_a_range_restriction_from_the_nominal_envelope_binds_on_simulated_data():
    """The restricted range is chosen from the nominal training motion alone; on fresh episodes
    (another seed) the simulated passive joint sits at its new limits on ≥ 5 % of the frames."""
    train = dataset("bind-train", episodes=12, duration_s=3.0, seed=4)
    motion = nominal_motion(train)
    lo, hi = motion.interval("elbow_p", 30)
    x = motion.joint("elbow_p")
    assert abs(((x < lo) | (x > hi)).mean() - 0.30) < 0.01 and x.min() < lo < hi < x.max()
    grid = dataclasses.replace(load("disturbance", quick=True), range_pct=(30, 50), link_pct=(1, 2), payload_pct=(10, 20), passive_joint="elbow_p")
    tests = [t for t in perturbations(6, grid, train)[0] if t["family"] in ("range", "combined")]
    test = dataset(
        "bind-test", episodes=3 * (1 + len(tests)), duration_s=3.0, seed=9, configurations=1 + len(tests), variants=[t["perturb"] for t in tests]
    )
    binding = range_binding(test, tests, "elbow_p", 6)
    assert sorted(binding) == list(range(1, 1 + len(tests)))
    for k, b in binding.items():
        assert b["binds"] >= 0.05, (tests[k - 1]["name"], b)
        assert b["overshoot"] < 0.1 * (b["limits"][1] - b["limits"][0]) + 0.01  # soft limits: it sits at the stop, not through it


def test_tiny_disturbance_end_to_end(tmp_path):
    from hybridmech.bench import disturbance

    settings = DisturbanceSettings(
        models=("zero-velocity", "linear"),
        seeds=(0,),
        test=DisturbanceTest(episodes_per_config=2, duration_s=3.0, seed=5),  # longer than the training episodes: past the ramp from rest
        link_pct=(1, 5),
        range_pct=(30, 50),
        payload_pct=(10, 50),
        damping_pct=(5000, 10000),
        friction_pct=(50, 100),
        workers=1,
        bootstrap=200,
        window_stride=1,
        trajectory_model="linear",
        data=Data(**TINY_DATA),
        budget=Budget(**TINY_BUDGET),
    )
    result = disturbance.run(settings, out=tmp_path, quick=True)
    data = result.data
    rows = data["summary_rows"]
    schema = {"model", "kind", "severity", "binds", "scoring", "ratio", "ratio_ci"}
    assert all(set(r) == schema for r in rows)
    assert {r["kind"] for r in rows} == KINDS
    for m in settings.models:
        mine = [r for r in rows if r["model"] == m]
        link = [r for r in mine if r["kind"] == "link"]
        assert sorted(r["scoring"] for r in link) == ["nominal"] * 4 + ["oracle"] * 4  # ±1 %, ±5 %, each scored twice
        assert all(r["scoring"] == "oracle" for r in mine if r["kind"] != "link")
        assert len(mine) == 8 + 2 * 5
        for r in mine:
            assert r["ratio"] > 0 and r["ratio_ci"][0] <= r["ratio_ci"][1]
            assert (r["binds"] is None) == (r["kind"] not in ("range", "combined"))
            if r["kind"] in ("range", "combined"):
                assert r["binds"] >= 0.05, r
        # the nominal kinematics puts a 5 % longer upper arm's prediction centimetres off: it scores worse than the oracle
        five = {r["scoring"]: r["ratio"] for r in link if r["severity"] == 5}
        assert five["nominal"] > (2 if m == "linear" else 1.2) * five["oracle"]  # zero-velocity's own error is large already
    assert [r["severity"] for r in rows if r["model"] == "linear" and r["kind"] == "range"] == [-30, -50]
    assert data["link"] == "upper_arm" and data["leakage_check"].startswith("passed")
    shifts = data["true_ee_shift_mm"]
    assert all(v > 0 for v in shifts.values())
    # the test files run the nominal-model controller: an unknown payload moves the joints (the
    # controller that knew it left 0.04 mrad at +25 %), and every row says by how much
    assert data["controller"] == "nominal" and "nominal-model controller" in next(iter(result.tables))
    moved = data["motion_shift"]
    assert set(moved) == set(shifts) and all(m["joint_rms_mrad"] > 0 and m["torque_rms_nm"] > 0 for m in moved.values())
    payload = {name: m["joint_rms_mrad"] for name, m in moved.items() if name.startswith("payload")}
    assert len(payload) == 2 and min(payload.values()) > 0.4, payload
    caption, table = next(iter(result.tables.items()))
    assert "nominal" in caption and {r["scoring"] for r in table} == {"—", "oracle", "nominal"}
    for plot in result.plots:
        assert (tmp_path / plot).stat().st_size > 1000

    # the nominal scoring is the oracle scoring on the nominal structure (configuration 0 of the test file)
    test_file = Path(data["test_file"])
    d = evaluate_detail(Path(data["runs"]["linear"][0]), [test_file], "all")
    e_nominal = nominal_fk_error(d.q_pred, d.ee_true, test_file)
    nominal_rows = d.config == 0
    assert nominal_rows.any() and np.allclose(e_nominal[nominal_rows], d.e[nominal_rows], atol=1e-6)
    assert not np.allclose(e_nominal[~nominal_rows], d.e[~nominal_rows])
