"""Small real datasets for the learning and CLI tests, made by the real generator, and the tiny
training recipe they train with."""

from pathlib import Path

from hybridmech.gen import generate
from hybridmech.sim.scenario import load

SMALL = {"episodes": 10, "duration_s": 3.0}


def make_dataset(path: Path, dof: int, **changes) -> Path:
    scenario = load().replace(**{**SMALL, **changes})
    generate(dof=dof, model=None, scenario=scenario, out=path, workers=1)
    return path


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
