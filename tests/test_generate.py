"""The generator end to end: real MuJoCo, real HDF5 files, the CLI as users run it."""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridmech.core.errors import UserError
from hybridmech.data import open_dataset
from hybridmech.data.verify import verify
from hybridmech.gen import generate
from hybridmech.gen.plan import chunk_sizes, configurations
from hybridmech.sim.chunk import simulate_chunk
from hybridmech.sim.episodes import tasks_for
from hybridmech.sim.scenario import load
from tests.conftest import assert_one_line_error, run_cli

SMALL = {"episodes": 6, "duration_s": 2.0, "chunk_episodes": 2}


def small(**changes):
    return load().replace(**{**SMALL, **changes})


@pytest.fixture(scope="module")
def dof6(tmp_path_factory):
    out = tmp_path_factory.mktemp("gen") / "dof6.h5"
    generate(dof=6, model=None, scenario=small(), out=out, workers=1)
    return out


def arrays(path):
    with h5py.File(path) as f:
        out = {f"data/{k}": f["data"][k][:] for k in f["data"]}
        out |= {f"episodes/{k}": f["episodes"][k][:] for k in f["episodes"]}
        out |= {f"stats/{c}/{k}": f["stats"][c][k][()] for c in f["stats"] for k in f["stats"][c]}
        out |= {f"splits/{k}": f["splits"][k][:] for k in f["splits"]}
    return out


def test_verify_passes_with_replay_thresholds(dof6):
    with open_dataset(dof6) as ds:
        checks = {c.name: c for c in verify(ds, episodes=6, frames=30)}
    assert all(c.passed for c in checks.values()), [c for c in checks.values() if not c.passed]
    assert checks["end-effector position (replay)"].value <= 1e-9
    assert checks["mass matrix M(q) (replay)"].value <= 1e-9
    assert checks["equation of motion r = Mq̈ + c − τ − passive − constraint"].value <= 1e-6
    # the finite-difference q̈ of the logged q̇ is not q̈: implicitfast treats damping implicitly
    fd = checks["same with finite-difference q̈ of the logged q̇ (RMS)"].value
    print(
        f"equation-of-motion residual: exact q̈ {checks['equation of motion r = Mq̈ + c − τ − passive − constraint'].value:.2e}, finite-difference q̈ {fd:.2e} of RMS torque"
    )
    assert fd > 100 * checks["equation of motion r = Mq̈ + c − τ − passive − constraint"].value
    assert checks["loop gap, all frames"].value <= 100e-6


def test_measured_signals_follow_the_fieldbus_model(dof6):
    sc = small()
    fb = sc.fieldbus
    with open_dataset(dof6) as ds:
        act = ds.actuated
        for row in range(len(ds.episodes.index)):
            ep = ds.episode(row)
            grid = np.deg2rad(fb.encoder_resolution_deg)
            np.testing.assert_allclose(ep["q"] / grid, np.rint(ep["q"] / grid), atol=1e-6)
            assert np.abs(ep["q"] - ep["q_exact"]).max() <= grid / 2 + 1e-12
            dt = np.diff(ep["time"])
            assert abs(dt.mean() - fb.cycle_s) < 5e-6
            assert 0.5 * fb.jitter_std_s < dt.std() < 1.5 * fb.jitter_std_s
            assert np.abs(dt - fb.cycle_s).max() <= 3 * fb.jitter_std_s + 1e-12
            # torque sensors: noise then resolution on actuated joints, none on passive ones
            error = (ep["tau"] - ep["tau_exact"])[:, act]
            expected = np.sqrt(fb.torque_noise_std**2 + fb.torque_resolution**2 / 12)
            assert 0.8 * expected < error.std() < 1.2 * expected
            assert (ep["tau"][:, ~act] == 0).all()
            # latency and dropped frames: the drive applies the command of `latency` cycles ago,
            # or holds its previous one when the frame is dropped
            cmd, applied, dropped = ep["ctrl_cmd"], ep["ctrl_applied"], ep["dropped"].astype(bool)
            L = fb.latency_cycles
            for k in range(L, len(cmd)):
                expect = applied[k - 1] if dropped[k] else cmd[k - L]
                assert np.array_equal(applied[k], expect), k
            # velocity as a drive derives it
            W = fb.velocity_window_cycles
            k = len(ep["time"]) // 2
            np.testing.assert_allclose(ep["qd"][k], (ep["q"][k] - ep["q"][k - W]) / (ep["time"][k] - ep["time"][k - W]), rtol=1e-12)


def test_some_frames_are_dropped_and_flagged(tmp_path):
    out = tmp_path / "drops.h5"
    sc = small(episodes=2)
    sc = sc.replace(fieldbus=type(sc.fieldbus)(**{**sc.fieldbus.__dict__, "drop_probability": 0.05}))
    generate(dof=6, model=None, scenario=sc, out=out, workers=1)
    with open_dataset(out) as ds:
        dropped = ds.channel("dropped")[:].astype(bool)
        assert 0.03 < dropped.mean() < 0.07
        applied = ds.channel("ctrl_applied")[:]
        held = np.flatnonzero(dropped[1:]) + 1
        held = held[(held % ds.frames_per_episode) != 0]
        assert np.array_equal(applied[held], applied[held - 1])


def test_batch_fast_path_is_bit_identical_to_a_naive_mj_step_loop(dof6):
    """Replaying the logged commands with plain mj_step on each configuration's own model gives
    the logged states bit for bit (mujoco.batch plus per-simulation fields changes nothing)."""
    with open_dataset(dof6) as ds:
        for row in range(len(ds.episodes.index)):
            model = ds.config_model(int(ds.episodes.config[row]), source="mjb")
            data = mujoco.MjData(model)
            ep = ds.episode(row, ["time", "dt", "q_exact", "qd_exact", "ctrl_applied", "qfrc_constraint"])
            acts = ds.actuator_indices(model)
            data.qpos[:], data.qvel[:] = ep["q_exact"][0], ep["qd_exact"][0]
            mujoco.mj_forward(model, data)
            for k in range(len(ep["time"]) - 1):
                assert np.array_equal(data.qpos, ep["q_exact"][k]) and np.array_equal(data.qvel, ep["qd_exact"][k]), (row, k)
                data.ctrl[acts] = ep["ctrl_applied"][k]
                model.opt.timestep = ep["dt"][k]
                mujoco.mj_step(model, data)
                assert np.array_equal(data.qfrc_constraint, ep["qfrc_constraint"][k]), (row, k)


@pytest.mark.parametrize("loop", ["as gen picks it", "numpy"])
def test_the_loop_runs_without_mujocos_profiler_and_gives_the_callers_timer_back(tmp_path, loop):
    """MuJoCo's Python bindings switch its profiler on (a clock read at every stage of every
    step, 10–15 % of a step here); the generator's loops run without it — the numpy one too,
    whose mujoco.batch would refuse a Python timer — and a timer the caller set is in place
    again afterwards. (That the data do not depend on it, the replay above shows: the file is
    logged without the profiler, replayed with it, bit for bit.)"""
    reads = []
    mujoco.set_mjcb_time(lambda: float(len(reads.append(1) or reads)))
    try:
        if loop == "numpy":
            sc = small(episodes=2)
            simulate_chunk(configurations(6, None, sc), tasks_for(sc), sc, compiled=False)
        else:
            assert generate(dof=6, model=None, scenario=small(episodes=2), out=tmp_path / "x.h5", workers=1).sim_steps == 4000
        during = len(reads)
        model = mujoco.MjModel.from_xml_string("<mujoco><worldbody><body><joint/><geom size='.1'/></body></worldbody></mujoco>")
        mujoco.mj_step(model, mujoco.MjData(model))
        after = len(reads) - during
    finally:
        mujoco.set_mjcb_time(None)
    assert during < 4000  # set-up's calls (one mj_step reads the clock ~28 times), none of the loop's 4000 steps
    assert after > 0


def test_streamed_blocks_join_into_the_episodes_a_whole_run_would_log(dof6, monkeypatch):
    """Logs leave the simulator in blocks of BLOCK_CYCLES: the file holds whole episodes all the
    same — the drive's velocity window reaches across block edges, the statistics are exact over
    all frames, and the in-memory path (no writer), in blocks of another length, returns the very
    bytes of the file."""
    from hybridmech.sim import chunk as simulate
    from hybridmech.sim.measure import window_velocity
    from hybridmech.sim.stats import STATS_CHANNELS

    sc = small()
    assert sc.cycles > simulate.BLOCK_CYCLES  # the file's episodes were written in several blocks
    monkeypatch.setattr(simulate, "BLOCK_CYCLES", 300)  # the rerun's: 6 blocks and a shorter last one
    assert sc.cycles % 300
    with open_dataset(dof6) as ds:
        for row in range(len(ds.episodes.index)):
            ep = ds.episode(row, ["q", "qd", "time"])
            assert np.array_equal(ep["qd"], window_velocity(ep["q"], ep["time"], sc.fieldbus.velocity_window_cycles)), row
        with h5py.File(dof6) as f:
            for name in STATS_CHANNELS:
                x = ds.channel(name)[:]
                np.testing.assert_allclose(f["stats"][name]["mean"][()], x.mean(axis=0), rtol=1e-12, atol=1e-15)
                np.testing.assert_allclose(f["stats"][name]["std"][()], x.std(axis=0), rtol=1e-9, atol=1e-15)
                assert np.array_equal(f["stats"][name]["min"][()], x.min(axis=0)) and np.array_equal(f["stats"][name]["max"][()], x.max(axis=0)), name
        results = simulate_chunk(configurations(6, None, sc), tasks_for(sc)[: sc.chunk_episodes], sc)
        for row, result in enumerate(results):
            assert result["status"] == "ok"
            stored = ds.episode(row)
            for name, value in result["channels"].items():
                assert np.array_equal(value, stored[name]), (row, name)


@settings(max_examples=300, deadline=None)
@given(episodes=st.integers(1, 3000), size=st.integers(1, 64))
def test_chunks_cover_every_episode_once_and_taper_towards_the_end(episodes, size):
    """The run's chunks (its units of resume): in episode order, none larger than the scenario's
    chunk_episodes, the big ones first and the last a single episode, so that no worker idles
    through another's last full chunk."""
    sizes = chunk_sizes(episodes, size)
    assert sum(sizes) == episodes and all(1 <= n <= size for n in sizes)
    assert sizes == sorted(sizes, reverse=True)
    assert sizes[-1] == 1
    if episodes >= 8 * size:
        assert sizes[0] == size  # a long run is mostly full chunks
        assert sum(n < size for n in sizes) <= 2 * size.bit_length() + 6  # the taper shrinks geometrically (by ¾)


def test_same_seed_same_arrays_whatever_the_workers(tmp_path, dof6):
    two = tmp_path / "two.h5"
    generate(dof=6, model=None, scenario=small(), out=two, workers=2)
    a, b = arrays(dof6), arrays(two)
    assert a.keys() == b.keys()
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    other = tmp_path / "other.h5"
    generate(dof=6, model=None, scenario=small(seed=1), out=other, workers=1)
    assert not np.array_equal(arrays(other)["data/q_exact"], a["data/q_exact"])


def test_rerun_of_a_finished_command_changes_nothing(dof6):
    before = arrays(dof6)
    summary = generate(dof=6, model=None, scenario=small(), out=dof6, workers=1)
    assert summary.already_complete
    assert all(np.array_equal(v, arrays(dof6)[k]) for k, v in before.items())
    with pytest.raises(UserError, match="another dataset"):
        generate(dof=6, model=None, scenario=small(seed=7), out=dof6, workers=1)


def test_kill_9_then_rerun_resumes_to_the_same_file(tmp_path, dof6):
    out = tmp_path / "killed.h5"
    scenario = tmp_path / "small.toml"
    scenario.write_text(f"episodes = {SMALL['episodes']}\nduration_s = {SMALL['duration_s']}\nchunk_episodes = {SMALL['chunk_episodes']}\n")
    cmd = [sys.executable, "-m", "hybridmech", "gen", "--dof", "6", "--scenario", str(scenario), "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    journal = tmp_path / "killed.h5.partial.journal"
    deadline = time.time() + 120
    while time.time() < deadline and (not journal.exists() or len(journal.read_text().splitlines()) < 2):
        time.sleep(0.002)  # the last chunks are single 2 s episodes, ~10 ms each: kill right after the first
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not out.exists(), "a killed run never leaves a file under the final name"
    partial = tmp_path / "killed.h5.partial"
    assert partial.exists()
    assert_one_line_error(run_cli("info", partial), "incomplete")
    assert_one_line_error(run_cli("verify", partial), "incomplete")
    done_before = len(journal.read_text().splitlines()) - 1
    assert 1 <= done_before < len(chunk_sizes(SMALL["episodes"], SMALL["chunk_episodes"]))  # killed mid-way
    rerun = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr
    assert "resumed" in rerun.stdout
    a, b = arrays(dof6), arrays(out)
    for key in a:
        assert np.array_equal(a[key], b[key]), key
    assert not partial.exists() and not journal.exists()


def test_a_journal_of_another_version_is_refused_and_left_as_it_was(tmp_path):
    """A partial run journaled by an older version (statistics as lists, no version in the
    header) is not resumed: one line says to delete it, and neither file is touched; with this
    version's header the same command resumes it."""
    scenario = tmp_path / "small.toml"
    scenario.write_text(f"episodes = {SMALL['episodes']}\nduration_s = {SMALL['duration_s']}\nchunk_episodes = {SMALL['chunk_episodes']}\n")
    out = tmp_path / "x.h5"

    def stop_after_the_first_chunk(episodes, total, steps):
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        generate(dof=6, model=None, scenario=load(scenario), out=out, workers=1, on_progress=stop_after_the_first_chunk)
    partial, journal = tmp_path / "x.h5.partial", tmp_path / "x.h5.partial.journal"
    header, *entries = journal.read_text().splitlines()
    old = json.loads(header)
    del old["journal"]
    journal.write_text("\n".join([json.dumps(old), *entries]) + "\n")
    before = partial.read_bytes(), journal.read_bytes()
    proc = run_cli("gen", "--dof", 6, "--scenario", scenario, "--workers", 1, "--out", out)
    assert_one_line_error(proc, "belongs to another run", "delete it")
    assert (partial.read_bytes(), journal.read_bytes()) == before and not out.exists()
    journal.write_text("\n".join([header, *entries]) + "\n")  # this version's header: the same command resumes
    proc = run_cli("gen", "--dof", 6, "--scenario", scenario, "--workers", 1, "--out", out)
    assert proc.returncode == 0 and "resumed 1 chunks" in proc.stdout, proc.stderr


def test_a_file_marked_incomplete_is_refused(tmp_path, dof6):
    copy = tmp_path / "copy.h5"
    copy.write_bytes(dof6.read_bytes())
    with h5py.File(copy, "r+") as f:
        f["complete"][()] = 0
    assert_one_line_error(run_cli("info", copy), "incomplete")


@pytest.mark.parametrize("how", ["truncate", "corrupt", "not_hdf5"])
def test_broken_files_give_one_line(tmp_path, dof6, how):
    bad = tmp_path / f"{how}.h5"
    raw = dof6.read_bytes()
    if how == "truncate":
        bad.write_bytes(raw[: len(raw) // 3])
    elif how == "corrupt":
        bad.write_bytes(raw[:64] + bytes(b ^ 0xFF for b in raw[64:4096]) + raw[4096:])
    else:
        bad.write_text("hello")
    for command in ("info", "verify"):
        assert_one_line_error(run_cli(command, bad), str(bad.name))


def test_other_format_version_is_refused(tmp_path, dof6):
    copy = tmp_path / "v0.h5"
    copy.write_bytes(dof6.read_bytes())
    with h5py.File(copy, "r+") as f:
        f.attrs["format_version"] = 0
    assert_one_line_error(run_cli("info", copy), "format version 0")


def test_bad_cli_input(tmp_path):
    assert_one_line_error(run_cli("gen", "--dof", "11", "--out", tmp_path / "x.h5"), "--dof 11")
    scenario = tmp_path / "typo.toml"
    scenario.write_text("episodes = 2\n[fieldbus]\nlatency_cycle = 1\n")
    assert_one_line_error(run_cli("gen", "--scenario", scenario, "--out", tmp_path / "x.h5"), "latency_cycle")
    assert_one_line_error(run_cli("gen", "--scenario", "nope"), "unknown generator", "default")
    assert_one_line_error(run_cli("gen", "--out", tmp_path / "missing" / "x.h5", "--episodes", "1"), "does not exist")


def test_diverging_episodes_are_counted_not_written(tmp_path):
    out = tmp_path / "diverge.h5"
    sc = small(episodes=6, chunk_episodes=3)
    # stiff undamped gains behind two cycles of latency: some episodes go unstable, not all
    sc = sc.replace(
        controller=type(sc.controller)(bandwidth_hz=30.0, damping_ratio=0.0),
        fieldbus=type(sc.fieldbus)(**{**sc.fieldbus.__dict__, "latency_cycles": 2}),
    )
    summary = generate(dof=6, model=None, scenario=sc, out=out, workers=1)
    assert 0 < summary.diverged < 6 and summary.episodes == 6 - summary.diverged
    with h5py.File(out) as f:
        assert f.attrs["diverged"] == summary.diverged
        assert len(__import__("json").loads(f.attrs["diverged_episodes"])) == summary.diverged
        for name in f["data"]:  # the whole file: no NaN or Inf anywhere
            assert np.isfinite(f["data"][name][:].astype(float)).all(), name
        assert len(f["episodes"]["index"]) == summary.episodes
        assert f["data"]["q"].shape[0] == summary.episodes * f.attrs["frames_per_episode"]
    proc = run_cli("verify", out)
    assert proc.returncode == 0, proc.stdout


@pytest.mark.parametrize("dof", [7, 8, 9, 10])
def test_every_dof_generates_and_verifies(tmp_path, dof):
    out = tmp_path / f"dof{dof}.h5"
    proc = run_cli("gen", "--dof", dof, "--episodes", 3, "--duration", 2, "--out", out)
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("verify", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_jaco_from_dm_control(tmp_path, jaco_xml):
    out = tmp_path / "jaco.h5"
    proc = run_cli("gen", "--model", jaco_xml, "--episodes", 4, "--duration", 2, "--out", out)
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("verify", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.slow
def test_default_gen_dof6_and_verify(tmp_path):
    """`hybridmech gen --dof 6` as the README runs it (its time is measured by `bench gen`)."""
    proc = run_cli("gen", "--dof", 6, cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    out = tmp_path / "data" / "dof6.h5"
    assert "64 written" in proc.stdout
    proc = run_cli("verify", out)
    assert proc.returncode == 0, proc.stdout
    proc = run_cli("info", out)
    assert proc.returncode == 0 and "Table 1" in proc.stdout
