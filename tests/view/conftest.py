import pytest

import hybridmech  # noqa: F401  (headless GL: EGL when there is no display)
from tests.helpers.cli import run_cli


@pytest.fixture(scope="session")
def small_data(tmp_path_factory):
    """A real 3-episode, 1.5 s dataset of the 6-joint mechanism."""
    out = tmp_path_factory.mktemp("view") / "dof6.h5"
    proc = run_cli("gen", "--dof", "6", "--episodes", "3", "--duration", "1.5", "--out", out)
    assert proc.returncode == 0, proc.stderr
    return out
