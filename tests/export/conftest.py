"""The export tests' dataset: 6 episodes of dof7 (5 configurations; configuration 0 has two
training episodes, so it can be held out), made by the real ``gen`` once per session."""

import pytest

from tests.helpers.cli import run_cli


@pytest.fixture(scope="session")
def dof7(tmp_path_factory):
    out = tmp_path_factory.mktemp("export") / "dof7.h5"
    proc = run_cli("gen", "--dof", "7", "--episodes", "6", "--duration", "1.5", "--workers", "1", "--out", out)
    assert proc.returncode == 0, proc.stderr
    return out
