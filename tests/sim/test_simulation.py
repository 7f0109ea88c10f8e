"""The simulation of a chunk, real MuJoCo: the measured signals follow the fieldbus model, frames
drop and are flagged, the logged reference is the motion family's and the one each cycle's
controller used, a plain mj_step replay gives the logged states bit for bit, the loops run
without MuJoCo's profiler, and streamed blocks join into whole episodes. (The two loops against
each other, bit for bit: test_fieldbus.py.)"""

import dataclasses
import json

import h5py
import mujoco
import numpy as np
import pytest

from hybridmech.data import open_dataset
from hybridmech.gen import generate
from hybridmech.gen.plan import configurations
from hybridmech.sim.chunk import simulate_chunk
from hybridmech.sim.control import pd_gains
from hybridmech.sim.episodes import episode_rng, tasks_for
from hybridmech.sim.motion import reference
from hybridmech.sim.native import fieldbus
from hybridmech.sim.scenario import from_json
from tests.helpers.gen import small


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


def test_the_logged_reference_is_the_motion_familys_at_the_logged_cycle_times(dof6):
    """q_ref, qd_ref, qdd_ref (A) of a generated file: the family's reference (``motion.reference``,
    drawn from the episode's own stream after the jitter, as ``DRAW_ORDER`` says) at the logged
    sample times, over the actuated joints; qd_ref and qdd_ref its derivatives."""
    with open_dataset(dof6) as ds:
        assert ds.has_reference and ds.format_minor == 1
        sc = from_json(ds.attrs["scenario"])
        act = [ds.joint_names.index(name) for name in json.loads(ds.attrs["actuator_joints"])]
        units = {c["name"]: c["unit"] for c in ds.schema if c["name"] in ("q_ref", "qd_ref", "qdd_ref")}
        assert units == {"q_ref": "rad|m", "qd_ref": "rad/s|m/s", "qdd_ref": "rad/s²|m/s²"}
        families = set()
        for row in range(len(ds.episodes.index)):
            ep = ds.episode(row, ["time", "q_ref", "qd_ref", "qdd_ref"])
            assert all(ep[name].shape == (ds.frames_per_episode, len(act)) for name in ("q_ref", "qd_ref", "qdd_ref"))
            config, family = int(ds.episodes.config[row]), ds.episodes.family[row]
            families.add(family)
            model = ds.config_model(config, source="mjb")
            home = ds.config_home(config)
            lo, hi = model.jnt_range[act].T
            limited = model.jnt_limited[act].astype(bool)
            rng = episode_rng(sc, int(ds.episodes.index[row]))
            if sc.fieldbus.jitter_std_s > 0:
                rng.normal(0.0, sc.fieldbus.jitter_std_s, ds.frames_per_episode)  # the jitter's draws come first
            expected = reference(family, ep["time"], home[act], np.where(limited, lo, -np.inf), np.where(limited, hi, np.inf), sc.motion, rng)
            for name, want in zip(("q_ref", "qd_ref", "qdd_ref"), expected, strict=True):
                # the logged times are MuJoCo's sum of the jittered steps, the reference's their cumsum: equal to rounding
                np.testing.assert_allclose(ep[name], want, rtol=0, atol=1e-11, err_msg=f"{row} {name}")
            # the derivatives: central differences over the (jittered) logged times
            t = ep["time"]
            for x, dx in (("q_ref", "qd_ref"), ("qd_ref", "qdd_ref")):
                fd = (ep[x][2:] - ep[x][:-2]) / (t[2:] - t[:-2])[:, None]
                scale = np.abs(ep[dx]).max()
                assert scale > 0, (row, dx)
                assert np.abs(fd - ep[dx][1:-1]).max() < 2e-3 * scale, (row, dx)
        assert len(families) > 1  # the file runs more than one family (episode i: family i // configurations)


def test_each_cycle_logs_the_reference_its_controller_used():
    """ctrl_cmd[k] is the PD command of q_ref[k] and qd_ref[k] against that cycle's measurement,
    whatever the latency and the drops do to what the drive applies: with no feed-forward,
    recomputing it from the logged channels gives the logged command (a reference one cycle off
    misses it by tens of N·m)."""
    sc = small(episodes=3, duration_s=1.2, chunk_episodes=3)
    sc = sc.replace(
        fieldbus=dataclasses.replace(sc.fieldbus, latency_cycles=3, drop_probability=0.2),
        controller=dataclasses.replace(sc.controller, feedforward="none"),
    )
    configs = configurations(6, None, sc)
    tasks = tasks_for(sc)
    for compiled in (False, True) if fieldbus.library() else (False,):
        for task, result in zip(tasks, simulate_chunk(configs, tasks, sc, compiled=compiled), strict=True):
            assert result["status"] == "ok"
            ch, mech = result["channels"], configs[task.config]
            act = mech.actuated_dofs
            kp, kd = pd_gains(mech, sc.controller)
            tau = 0.0 + kp * (ch["q_ref"] - ch["q"][:, act]) + kd * (ch["qd_ref"] - ch["qd"][:, act])  # 0: no feed-forward
            limit = mech.torque_limit
            cmd = np.minimum(np.maximum(tau, -limit), limit) * (1.0 / mech.gear)
            assert np.array_equal(ch["ctrl_cmd"], cmd), compiled  # bit for bit: the loop's operations, in its order
            assert ch["dropped"].any() and not np.array_equal(ch["ctrl_applied"], ch["ctrl_cmd"])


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


def test_a_nominal_model_controller_does_not_know_the_drift():
    """controller.model = "nominal": feed-forward and gains from configuration 0, as a real drive's.
    Episodes of configuration 0 log the very bits of the default ("own") controller; a payload the
    controller does not know moves the joints, where the controller that knows it cancels it."""
    base = small(episodes=4, duration_s=1.5, chunk_episodes=4)
    base = base.replace(structure=dataclasses.replace(base.structure, configurations=2, variants=(("payload=0.5",),)))
    runs = {}
    for model in ("own", "nominal"):
        sc = base.replace(controller=dataclasses.replace(base.controller, model=model))
        runs[model] = simulate_chunk(configurations(6, None, sc), tasks_for(sc), sc)
    by_config = {0: [], 1: []}
    for task, own, nominal in zip(tasks_for(base), runs["own"], runs["nominal"], strict=True):
        assert own["status"] == nominal["status"] == "ok"
        by_config[task.config].append((own["channels"], nominal["channels"]))
    for own, nominal in by_config[0]:
        assert all(np.array_equal(own[name], nominal[name]) for name in own)
    nominal_home = configurations(6, None, base)[0]
    for own, nominal in by_config[1]:
        act = nominal_home.actuated_dofs
        tracking = {k: np.sqrt(np.mean((c["q_exact"][:, act] - c["q_ref"]) ** 2)) for k, c in (("own", own), ("nominal", nominal))}
        assert tracking["nominal"] > 10 * tracking["own"], tracking  # the unknown payload sags the arm
