"""A script sees the same exit code with and without ``--debug``, on every error path of ``main``:
a user error (2), a file-system error on a path the user gave (2), a usage error (2), no
command (2), SIGINT (130) and SIGTERM (143). ``--debug`` adds the traceback above the one line."""

import os
import sys

import pytest

from tests.helpers.cli import ROOT, assert_one_line_error, run_cli
from tests.helpers.faults import INJECT

LONG_NAME = "a" * 300  # longer than any file system's name limit: an OSError from the OS itself


CASES = {
    "user error": (["info", "missing.h5"], 2, "no such dataset"),
    "os error": (["export", "DATA", "--to", "lerobot", "--out", LONG_NAME], 2, "file name too long"),
    "usage error": (["export", "DATA", "--to", "parquet"], 2, "choose one of: minari, lerobot"),
    "unknown option": (["gen", "--bogus"], 2, "no such option"),
    "no command": ([], 2, "missing command"),
}


@pytest.mark.parametrize("case", CASES, ids=str)
def test_same_exit_code_with_and_without_debug(case, dof6, tmp_path):
    args, code, words = CASES[case]
    args = [str(dof6) if a == "DATA" else a for a in args]
    plain = run_cli(*args, cwd=tmp_path) if args else run_cli("--debug", cwd=tmp_path)
    if args:
        assert_one_line_error(plain, words)
    assert plain.returncode == code, plain.stderr
    debug = run_cli("--debug", *args, cwd=tmp_path)
    assert debug.returncode == code, debug.stderr
    last = debug.stderr.strip().splitlines()[-1]
    assert last.startswith("hybridmech: error: ") and words in last.lower(), debug.stderr
    if case in ("user error", "os error"):  # errors of the command itself: --debug shows where they came from
        assert "Traceback" in debug.stderr, debug.stderr


def test_debug_given_as_a_value_is_no_flag(tmp_path):
    """Only the root option turns --debug on: a path named --debug gets the plain one line."""
    assert_one_line_error(run_cli("info", "--", "--debug", cwd=tmp_path), "--debug: no such dataset")


@pytest.mark.parametrize("signal_name, code", [("INT", 130), ("TERM", 143)])
def test_interrupts_keep_their_code_under_debug(signal_name, code, dof6, tmp_path):
    import subprocess

    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    for debug in ([], ["--debug"]):
        out = tmp_path / f"packed{len(debug)}.h5"
        command = [sys.executable, str(INJECT), "pack-channel:2", signal_name, "--", *debug, "pack", str(dof6), "--out", str(out)]
        proc = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
        assert proc.returncode == code, (debug, proc.stderr)
        assert proc.stderr.strip().splitlines()[-1] == "hybridmech: error: interrupted", proc.stderr
        assert not out.exists()
