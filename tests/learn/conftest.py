"""Small real datasets made by the real generator, shared by the learning tests."""

from pathlib import Path

import pytest
import torch

from hybridmech.gen import generate
from hybridmech.sim.scenario import load

SMALL = {"episodes": 10, "duration_s": 3.0}

# One compute thread: the tests run beside other processes on a 2-core machine, and oversubscribed
# OpenMP threads slow small models down by an order of magnitude.
torch.set_num_threads(1)


def make_dataset(path: Path, dof: int, **changes) -> Path:
    scenario = load().replace(**{**SMALL, **changes})
    generate(dof=dof, model=None, scenario=scenario, out=path, workers=1)
    return path


@pytest.fixture(scope="session")
def data6(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data") / "dof6.h5", 6)


@pytest.fixture(scope="session")
def data10(tmp_path_factory) -> Path:
    return make_dataset(tmp_path_factory.mktemp("data") / "dof10.h5", 10)


TINY_RECIPE = """
[window]
t_in = 20
horizon = 10
rate_hz = 100.0

[train]
epochs = 2
batch_size = 64
lr = 2e-3
warmup_steps = 5
patience = 5
window_stride = 2
threads = 1

[models.lstm]
d = 16
layers = 1

[models.mamba]
d = 16
layers = 1
state = 4

[models.transformer]
d = 16
layers = 1
heads = 2

[models.st]
d = 16
layers = 1
heads = 2

[models.st-dgcn]
d = 16
layers = 1
heads = 2
graph_layers = 1

[models.full]
d = 16
layers = 1
heads = 2
graph_layers = 1
"""


@pytest.fixture(scope="session")
def tiny_recipe(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("recipes") / "tiny.toml"
    path.write_text(TINY_RECIPE)
    return path
