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
