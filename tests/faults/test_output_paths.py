"""File-system errors on the paths a user gives, for every command that reads or writes one: one
line naming the path, a non-zero exit, no traceback (gen's own output checks are in
test_gen_inputs.py)."""

import os

import pytest

from tests.helpers.cli import assert_one_line_error, run_cli


@pytest.fixture(scope="module")
def run_dir(dof6, tmp_path_factory):
    out = tmp_path_factory.mktemp("paths") / "run"
    proc = run_cli("train", dof6, "--model", "zero-velocity", "--out", out)
    assert proc.returncode == 0, proc.stderr
    return out


def _blocked(tmp_path):
    """A path under a regular file: no command can create anything there."""
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    return blocker / "sub" / "out"


def test_train_and_eval_outputs_that_cannot_be_created(dof6, run_dir, tmp_path):
    assert_one_line_error(run_cli("train", dof6, "--model", "linear", "--epochs", "1", "--out", _blocked(tmp_path)), "a-file", "check the path")
    assert_one_line_error(run_cli("eval", run_dir, "--out", _blocked(tmp_path)), "a-file", "check the path")


def test_inputs_that_are_not_dataset_files(tmp_path):
    fifo = tmp_path / "pipe.h5"
    os.mkfifo(fifo)  # opening it for reading would block for ever
    for command in ("info", "verify"):
        assert_one_line_error(run_cli(command, fifo, timeout=60), "not a regular file")
    assert_one_line_error(run_cli("info", tmp_path), "not a regular file")
