"""Issue 7.4: simulations that diverge, from absurd gains, a control cycle far too long, and
perturbations at the edge of what the mechanism can assemble.

Diverged episodes are detected, never written, and counted (root attributes ``diverged`` and
``diverged_episodes``, and the run's summary); the run finishes; no NaN or Inf anywhere in the
file; MuJoCo's own warnings neither flood the terminal nor leave MUJOCO_LOG.TXT behind.
"""

from __future__ import annotations

import json
import re

import h5py
import pytest

from hybridmech.data import open_dataset
from tests.helpers.faults import assert_clean_failure, assert_no_nonfinite, gen_args, run, snapshot, write_scenario

UNSTABLE = {
    # PD at 20 Hz with no damping behind 3 cycles of latency: most episodes blow up
    "absurd-gains": "[controller]\nbandwidth_hz = 20.0\ndamping_ratio = 0.0\n[fieldbus]\nlatency_cycles = 3\n",
    # a 10 ms control cycle (and physics step): the loops open beyond tolerance
    "cycle-10ms": "[fieldbus]\ncycle_s = 0.01\nvelocity_window_cycles = 2\njitter_std_s = 0.0\n",
    # at the edge of assembly: 200 kg at the tool of configuration 1 (nominal configuration 0 is fine)
    "payload-200kg": '[structure]\nvariants = [["payload=200"]]\n',
    # at the edge of assembly: the coupler as long as it can be with the passive elbow in range
    "coupler-at-limit": '[structure]\nvariants = [["link:coupler=1.3193"]]\n',
}


def check_diverged_file(folder, proc, *, some: bool):
    assert proc.returncode == 0, proc.stderr
    out = folder / "data.h5"
    written, diverged = map(int, re.search(r"(\d+) written, (\d+) diverged", proc.stdout).groups())
    assert written + diverged == 8
    if some:
        assert 1 <= diverged <= 7, proc.stdout
    for text in (proc.stdout, proc.stderr):
        assert "WARNING" not in text and "Traceback" not in text, text
    assert not (folder / "MUJOCO_LOG.TXT").exists()
    assert sorted(p.name for p in folder.iterdir()) == ["data.h5", "s.toml"]
    with h5py.File(out) as f:
        rejected = json.loads(f.attrs["diverged_episodes"])
        assert f.attrs["diverged"] == diverged == len(rejected)
        assert all(r["reason"] for r in rejected)
        kept = set(f["episodes/index"][:].tolist())
        assert kept.isdisjoint(r["episode"] for r in rejected) and len(kept) == written
        assert (f["episodes/status"][:] == 1).all()
        assert f["data/q"].shape[0] == written * f.attrs["frames_per_episode"]
    assert_no_nonfinite(out)
    with open_dataset(out) as ds:
        ds.check_data()
    verify = run(["verify", "data.h5", "--episodes", "3", "--frames", "20"], folder)
    assert verify.returncode == 0, verify.stdout + verify.stderr
    return rejected


@pytest.mark.parametrize("case", list(UNSTABLE))
def test_diverging_episodes_are_detected_counted_and_not_written(tmp_path, case):
    write_scenario(tmp_path, "kill", UNSTABLE[case])
    proc = run(gen_args(workers=2 if case == "absurd-gains" else 1), tmp_path)
    rejected = check_diverged_file(tmp_path, proc, some=case != "coupler-at-limit")
    if case == "payload-200kg":
        assert {r["config"] for r in rejected} == {1}, "only the overloaded configuration diverges"


def test_every_episode_diverging_is_an_error_and_writes_nothing(tmp_path):
    """A 30 ms cycle: nothing survives. One line with the count and the first reason; the
    folder is left as it was (no empty dataset, no partial, no journal)."""
    write_scenario(tmp_path, "kill", "[fieldbus]\ncycle_s = 0.03\nvelocity_window_cycles = 2\njitter_std_s = 0.0\n")
    before = snapshot(tmp_path)
    proc = run(gen_args(), tmp_path)
    assert_clean_failure(proc, "data.h5", "all 8 episodes diverged", "nothing was written")
    assert snapshot(tmp_path) == before


@pytest.mark.parametrize(
    "variant,words",
    [
        ("link:coupler=1.3194", ["link:coupler=1.3194", "elbow_p", "outside its range"]),
        ("link:coupler=0.744", ["link:coupler=0.744", "parallelogram", "cannot close"]),
        ("link:upper_arm=1.265", ["link:upper_arm=1.265", "cannot close"]),
    ],
)
def test_just_beyond_the_edge_is_refused_before_anything_is_written(tmp_path, variant, words):
    write_scenario(tmp_path, "small", f'[structure]\nvariants = [["{variant}"]]\n')
    before = snapshot(tmp_path)
    assert_clean_failure(run(gen_args(), tmp_path), *words)
    assert snapshot(tmp_path) == before


def test_too_many_automatic_variants_is_refused_by_name(tmp_path):
    """The automatic variants grow with the number asked for; past the edge of assembly the
    message says which setting produced the edit the user never wrote."""
    write_scenario(tmp_path, "small", "[structure]\nconfigurations = 60\n")
    before = snapshot(tmp_path)
    assert_clean_failure(run(gen_args(), tmp_path), "structure.configurations = 60", "automatic variant", "cannot close", "fewer configurations")
    assert snapshot(tmp_path) == before
