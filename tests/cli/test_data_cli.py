"""gen, info and verify as a user meets them: annotations in the user namespace keep a file
valid, a run in a log prints progress lines, the summary names a configuration without
episodes, a short --duration shortens the ramp, and brackets print as written."""

import shutil

import h5py
import numpy as np

from tests.helpers.cli import assert_one_line_error, run_cli


def test_user_annotations_keep_the_file_valid(dof6, tmp_path):
    data = tmp_path / "dof6 [annotated].h5"  # brackets in a path print as they are
    shutil.copy(dof6, data)
    with h5py.File(data, "r+") as f:
        f.attrs["user.note"] = "calibration run 3"
        f["data"]["q"].attrs["user.unit_checked"] = True
        f["configs"].attrs["user.by"] = "me"
        f.require_group("user").create_dataset("labels", data=np.arange(6))
    info = run_cli("info", data)
    assert info.returncode == 0, info.stderr
    assert str(data) in info.stdout
    assert "angle mean ± std [deg]" in info.stdout  # a table header keeps its unit
    verify = run_cli("verify", data, "--episodes", 2, "--frames", 5)
    assert verify.returncode == 0, verify.stderr
    assert "all checks passed" in verify.stdout and "pass" in verify.stdout and "[green]" not in verify.stdout
    with h5py.File(data, "r+") as f:  # outside the namespace a file stays immutable
        f.attrs["note"] = "not in the namespace"
    assert_one_line_error(run_cli("info", data), "corrupt", "user.*", "/user")


def test_annotations_do_not_change_the_digest(dof6, tmp_path):
    from hybridmech.data.schema import metadata_digest

    data = tmp_path / "d.h5"
    shutil.copy(dof6, data)
    with h5py.File(data, "r") as f:
        before = metadata_digest(f)
        stored = f["checksums"]["meta"][:].tobytes()
    assert before == stored  # the digest of a file without annotations is the one written with it
    with h5py.File(data, "r+") as f:
        f.attrs["user.a"] = 1
        f["user/deep/er"] = np.zeros(3)
    with h5py.File(data, "r") as f:
        assert metadata_digest(f) == before


def test_gen_in_a_log(tmp_path):
    """Under a pipe gen prints progress lines; 4 episodes over 5 configurations leave one empty
    (the summary says so); --duration 1 (the default ramp is 1 s) halves the ramp."""
    import os

    out = tmp_path / "short.h5"
    env = {**os.environ, "HYBRIDMECH_PROGRESS_EVERY_S": "0"}
    proc = run_cli("gen", "--dof", 6, "--episodes", 4, "--duration", 1, "--workers", 1, "--out", out, env=env)
    assert proc.returncode == 0, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.startswith("gen: episodes")]
    assert lines and lines[-1].startswith("gen: episodes 4/4"), proc.stderr
    assert "elapsed" in lines[-1] and "sim-steps/s" in lines[-1]
    assert "ramping in over 0.5 s" in proc.stderr
    assert "configuration 4 got no episode" in proc.stdout and "--episodes ≥ 5" in proc.stdout
    from hybridmech.data import open_dataset
    from hybridmech.sim.scenario import from_json

    with open_dataset(out) as ds:
        assert from_json(ds.attrs["scenario"]).motion.ramp_s == 0.5
        assert ds.episodes_per_config().tolist() == [1, 1, 1, 1, 0]


def test_a_ramp_longer_than_the_duration_names_both_keys(tmp_path):
    scenario = tmp_path / "s.toml"
    scenario.write_text("episodes = 1\nduration_s = 1.0\n[motion]\nramp_s = 2.0\n")
    assert_one_line_error(run_cli("gen", "--scenario", scenario, "--out", tmp_path / "x.h5"), "motion.ramp_s (2 s)", "duration_s (1 s)")
