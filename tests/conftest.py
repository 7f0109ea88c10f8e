"""Fixtures shared across the suite. Plain helpers live in the tests/helpers package."""

import os
import signal
from importlib import resources
from pathlib import Path

import pytest

# under a pipe every long command prints a progress line every 5 s; on a loaded machine a short
# run can pass 5 s, and a test reading "one line on stderr" would get two: tests that want the
# lines set the interval themselves (tests/cli/test_script_output.py)
os.environ.setdefault("HYBRIDMECH_PROGRESS_EVERY_S", "3600")

from hybridmech.gen import generate
from tests.helpers.gen import small
from tests.helpers.learn_data import TINY_RECIPE, make_dataset


def pytest_configure(config):
    """The fault tests stand for a user's Ctrl-C with SIGINT. A suite started with SIGINT ignored
    (under nohup, or as a background job of a non-interactive shell) would pass that on to every
    process it starts, and they would ignore it: restore the default, as an interactive shell
    gives it."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def jaco_xml() -> Path:
    return Path(str(resources.files("dm_control") / "third_party" / "kinova" / "jaco_arm.xml"))


@pytest.fixture(scope="session")
def dof6(tmp_path_factory) -> Path:
    """A small finished dataset of the 6-joint mechanism (``tests.helpers.gen.small()``, one
    worker), shared by the simulation, dataset and generator tests: read it or copy it, never
    change it."""
    out = tmp_path_factory.mktemp("gen") / "dof6.h5"
    generate(dof=6, model=None, scenario=small(), out=out, workers=1)
    return out


@pytest.fixture(scope="session")
def data6(tmp_path_factory) -> Path:
    """10 episodes × 3 s of the 6-joint mechanism (``tests.helpers.learn_data``), for training."""
    return make_dataset(tmp_path_factory.mktemp("data") / "dof6.h5", 6)


@pytest.fixture(scope="session")
def data10(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data") / "dof10.h5", 10)


@pytest.fixture(scope="session")
def tiny_recipe(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("recipes") / "tiny.toml"
    path.write_text(TINY_RECIPE)
    return path
