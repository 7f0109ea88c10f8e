"""Fixtures of the fault suite: the uninterrupted runs that damaged and resumed runs are held
to (the helpers are in tests/helpers/faults.py)."""

from pathlib import Path

import pytest

from tests.helpers.faults import gen_args, run, write_scenario


@pytest.fixture(scope="session")
def reference_kill(tmp_path_factory) -> Path:
    """The uninterrupted run that every killed-and-resumed run must equal."""
    folder = tmp_path_factory.mktemp("reference")
    write_scenario(folder, "kill")
    proc = run(gen_args(), folder)
    assert proc.returncode == 0, proc.stderr
    return folder / "data.h5"


@pytest.fixture(scope="session")
def small_data(tmp_path_factory) -> Path:
    """A small finished dataset to damage (copies of it, never itself)."""
    folder = tmp_path_factory.mktemp("small")
    write_scenario(folder, "small")
    proc = run(gen_args(), folder)
    assert proc.returncode == 0, proc.stderr
    return folder / "data.h5"


@pytest.fixture(scope="session")
def trained_run(tmp_path_factory, small_data) -> Path:
    """A finished training run of ``small_data`` (the zero-velocity model: one quick epoch), with
    an eval of its test split; copy it before writing into it."""
    folder = tmp_path_factory.mktemp("trained")
    proc = run(["train", small_data, "--model", "zero-velocity", "--logger", "none", "--out", "run"], folder, timeout=300)
    assert proc.returncode == 0, proc.stderr
    proc = run(["eval", "run"], folder, timeout=300)
    assert proc.returncode == 0, proc.stderr
    return folder / "run"
