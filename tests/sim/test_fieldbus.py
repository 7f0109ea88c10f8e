"""The compiled fieldbus loop (fieldbus.c) against the numpy loop on mujoco.batch, bit for bit.

As MuJoCo's rollout is tested against a plain mj_step loop: same scenario, same episodes, every
channel of every frame identical, the same episodes fail for the same reasons, and the
statistics agree to rounding (the C post sums frames in order, numpy pairwise).
"""

import dataclasses
import os
import subprocess
import sys
import zlib

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridmech.gen.plan import configurations
from hybridmech.sim.chunk import simulate_chunk
from hybridmech.sim.episodes import tasks_for
from hybridmech.sim.loop_kinematics import LoopKinematics
from hybridmech.sim.native import fieldbus
from hybridmech.sim.scenario import load
from tests.helpers.models import FOUR_BAR

pytestmark = pytest.mark.skipif(fieldbus.library() is None, reason=f"no compiled loop: {fieldbus.unavailable()}")


def scenario(episodes=5, duration_s=1.5, fieldbus=None, controller=None):
    sc = load().replace(episodes=episodes, duration_s=duration_s, chunk_episodes=episodes)
    sc = sc.replace(motion=dataclasses.replace(sc.motion, ramp_s=0.5))
    if fieldbus:
        sc = sc.replace(fieldbus=dataclasses.replace(sc.fieldbus, **fieldbus))
    if controller:
        sc = sc.replace(controller=dataclasses.replace(sc.controller, **controller))
    return sc


def both_loops(configs, sc):
    tasks = tasks_for(sc)
    return [simulate_chunk(configs, tasks, sc, compiled=compiled) for compiled in (False, True)]


def assert_same(reference, compiled):
    assert [r["status"] for r in compiled] == [r["status"] for r in reference]
    assert [r["reason"] for r in compiled] == [r["reason"] for r in reference]
    for e, (a, b) in enumerate(zip(reference, compiled, strict=True)):
        if a["status"] != "ok":
            continue
        assert a["channels"].keys() == b["channels"].keys()
        for name, value in a["channels"].items():
            assert np.array_equal(value, b["channels"][name]), (e, name)
        # statistics: the C post sums a block's frames in order, numpy pairwise — equal to rounding
        for name, stats in a["stats"].items():
            other = b["stats"][name]
            assert other["count"] == stats["count"], name
            for key in ("min", "max"):
                assert np.array_equal(stats[key], other[key]), (e, name, key)
            scale = np.maximum(np.abs(stats["min"]), np.abs(stats["max"]))
            np.testing.assert_allclose(other["mean"], stats["mean"], rtol=1e-12, atol=1e-13 * scale.max(initial=0), err_msg=f"{e} {name}")
            np.testing.assert_allclose(
                other["m2"], stats["m2"], rtol=1e-9, atol=1e-12 * stats["count"] * scale.max(initial=0) ** 2, err_msg=f"{e} {name}"
            )


CASES = {
    "default": (6, {}, {}),
    "dof10": (10, {}, {}),
    # substeps log the first substep's forces; no encoder grid; no latency; gravity only
    "substeps, exact encoder, no latency": (7, {"substeps": 3, "encoder_resolution_deg": 0.0, "latency_cycles": 0}, {"feedforward": "gravity"}),
    "long latency, many drops, no feed-forward": (8, {"latency_cycles": 4, "drop_probability": 0.2, "jitter_std_s": 0.0}, {"feedforward": "none"}),
    "feed-forward every 7 cycles": (9, {}, {"feedforward_period_cycles": 7}),
    # the controller's model is the nominal configuration's, whatever each episode runs
    "nominal-model controller, two substeps": (8, {"substeps": 2}, {"model": "nominal"}),
}


@pytest.mark.parametrize("case", list(CASES))
def test_compiled_loop_logs_the_numpy_loops_bits(case):
    dof, bus, controller = CASES[case]
    sc = scenario(fieldbus=bus, controller=controller)
    reference, compiled = both_loops(configurations(dof, None, sc), sc)
    assert all(r["status"] == "ok" for r in reference)
    assert_same(reference, compiled)


# the four-bar of test_user_model, its loop closed between a point of one body and another
# (connect body1/body2/anchor) rather than between two sites
BODY_FOUR_BAR = (
    FOUR_BAR.replace('<site name="s1" pos="0.4 0 0"/>', "")
    .replace('<site name="s2" pos="0 0 0.1"/>', "")
    .replace('<connect site1="s1" site2="s2"/>', '<connect body1="coupler" body2="rocker" anchor="0.4 0 0"/>')
)


def test_loops_closed_between_bodies_alike(tmp_path):
    # the C loop's feed-forward takes the loop points from body poses; numpy post-processes
    path = tmp_path / "four_bar.xml"
    path.write_text(BODY_FOUR_BAR)
    sc = scenario(episodes=3)
    configs = configurations(None, str(path), sc)
    assert configs[0].loops and not any(site >= 0 for ends in LoopKinematics(configs[0]).points for site, _, _ in ends)
    reference, compiled = both_loops(configs, sc)
    assert all(r["status"] == "ok" for r in reference), [r["reason"] for r in reference]
    assert_same(reference, compiled)


def test_diverging_episodes_fail_alike():
    # stiff undamped gains behind two cycles of latency: some episodes go unstable, not all
    sc = scenario(episodes=6, duration_s=2.0, fieldbus={"latency_cycles": 2}, controller={"bandwidth_hz": 30.0, "damping_ratio": 0.0})
    reference, compiled = both_loops(configurations(6, None, sc), sc)
    assert 0 < sum(r["status"] == "diverged" for r in reference) < 6
    assert_same(reference, compiled)


def test_checks_reject_alike():
    # a loop-gap limit between the episodes' largest gaps: some episodes are rejected, mid-run
    sc = scenario(episodes=6)
    configs = configurations(6, None, sc)
    reference, _ = both_loops(configs, sc)
    worst = sorted(float(r["stats"]["loop_gap"]["max"].max()) for r in reference)
    sc = sc.replace(checks=dataclasses.replace(sc.checks, max_loop_gap=(worst[2] + worst[3]) / 2))
    reference, compiled = both_loops(configs, sc)
    assert sum(r["reason"].startswith("loop gap") for r in reference) == 3, [r["reason"] for r in reference]
    assert_same(reference, compiled)


def test_mujoco_errors_fail_the_episode_alike():
    """An engine error fails its episode with MuJoCo's message instead of ending the process:
    here the arena is too small for the constraint solver once diverging joints reach their
    limits."""
    sc = scenario(episodes=6, duration_s=2.0, fieldbus={"latency_cycles": 2}, controller={"bandwidth_hz": 30.0, "damping_ratio": 0.0})
    cramped = []
    for config in configurations(6, None, sc):
        spec = mujoco.MjSpec.from_string(config.xml)
        spec.memory = 2560  # bytes: enough to compile and to step within the limits
        cramped.append(dataclasses.replace(config, model=spec.compile()))
    reference, compiled = both_loops(cramped, sc)
    assert any(r["reason"].startswith("MuJoCo error") and "mj_stackAlloc" in r["reason"] for r in reference), reference
    assert_same(reference, compiled)


def test_without_a_compiler_gen_runs_the_numpy_loop(tmp_path):
    env = {**os.environ, "CC": "/bin/false", "XDG_CACHE_HOME": str(tmp_path / "cache")}
    probe = "from hybridmech.sim.native import fieldbus; print(fieldbus.library() is None, fieldbus.unavailable())"
    done = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True, check=True)
    assert done.stdout.startswith("True /bin/false failed"), done.stdout
    out = tmp_path / "numpy.h5"
    gen = [sys.executable, "-m", "hybridmech", "gen", "--dof", "6", "--episodes", "2", "--out", str(out)]
    done = subprocess.run(gen, env=env, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "numpy loop" in done.stderr and "Traceback" not in done.stderr
    assert subprocess.run([sys.executable, "-m", "hybridmech", "verify", str(out)], capture_output=True).returncode == 0


@pytest.mark.parametrize("kind", [kind for _, kind in fieldbus.crc32_functions()])
def test_every_crc32_at_hand_is_zlibs(kind):
    """libdeflate's CRC-32 where the system has it, zlib's otherwise: the file's checksums are
    the same either way (verify recomputes them with Python's zlib)."""
    rng = np.random.default_rng(kind)
    block = rng.normal(size=(3, 250, 7))  # 3 episodes' frames of one channel
    out = np.zeros((3, 1000, 7))  # in memory: fd -1, the offset is the address
    crcs = np.full((3, 1), 12345, np.uint32)
    function = next(f for f in fieldbus.crc32_functions() if f[1] == kind)
    sink = fieldbus.sink(-1, [(block, out.ctypes.data)], 1000, crc32=function)
    fieldbus.write_block(sink, np.arange(3), np.arange(3), 250, 250, crcs)
    assert np.array_equal(out[:, 250:500], block)
    assert crcs[:, 0].tolist() == [zlib.crc32(block[e].tobytes(), 12345) for e in range(3)]


@settings(max_examples=300, deadline=None)
@given(values=st.lists(st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True), max_size=40))
def test_the_finiteness_check_finds_every_nan_and_infinity(values):
    """The C checks' scan (bit arithmetic, so that it vectorizes) agrees with np.isfinite on every
    kind of double: NaN, ±inf, the largest finite, subnormals, -0. No scenario reaches it first
    (the state's divergence check fires before), so it is tested on its own."""
    x = np.array(values + [np.finfo(float).max, -0.0], dtype=float)
    assert fieldbus.library().hm_any_nonfinite(x.ctypes.data, len(x)) == (not np.isfinite(x).all())
