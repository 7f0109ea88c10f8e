"""The dataset layer on a real file (the session's ``dof6``): the verifier's replay and
equation-of-motion checks, and the one-line refusals of files that are incomplete, broken or of
another format version."""

import h5py
import pytest

from hybridmech.data import open_dataset
from hybridmech.data.verify import verify
from tests.helpers.cli import assert_one_line_error, run_cli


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
