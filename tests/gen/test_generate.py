"""The generator end to end: chunks, workers, reruns, resume after kill -9, the journal's version,
diverged episodes, every built-in mechanism and a user model, the CLI as users run it."""

import json
import os
import signal
import subprocess
import sys
import time

import h5py
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from hybridmech.core.errors import UserError
from hybridmech.gen import generate
from hybridmech.gen.plan import chunk_sizes
from hybridmech.sim.scenario import load
from tests.helpers.cli import assert_one_line_error, run_cli
from tests.helpers.gen import SMALL, arrays, small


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


def test_bad_cli_input(tmp_path):
    assert_one_line_error(run_cli("gen", "--dof", "11", "--out", tmp_path / "x.h5"), "--dof 11")
    scenario = tmp_path / "typo.toml"
    scenario.write_text("episodes = 2\n[fieldbus]\nlatency_cycle = 1\n")
    assert_one_line_error(run_cli("gen", "--scenario", scenario, "--out", tmp_path / "x.h5"), "latency_cycle")
    assert_one_line_error(run_cli("gen", "--scenario", "nope"), "unknown generator", "default")
    assert_one_line_error(run_cli("gen", "--out", tmp_path / "missing" / "x.h5", "--episodes", "1"), "does not exist")


@pytest.mark.parametrize("dof", [7, 8, 9, 10])
def test_every_dof_generates_and_verifies(tmp_path, dof):
    out = tmp_path / f"dof{dof}.h5"
    proc = run_cli("gen", "--dof", dof, "--episodes", 3, "--duration", 2, "--out", out)
    assert proc.returncode == 0, proc.stderr
    proc = run_cli("verify", out)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_jaco_from_dm_control(tmp_path, jaco_xml):
    out = tmp_path / "jaco.h5"
    proc = run_cli("gen", "--mjcf", jaco_xml, "--episodes", 4, "--duration", 2, "--out", out)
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
