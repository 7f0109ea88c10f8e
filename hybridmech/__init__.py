"""hybridmech: physically exact data of hybrid (serial + parallel) mechanisms, and a bench for
the trajectory predictors trained on it.

The public face, each loaded on first use (generating data needs no torch, reading it no
MuJoCo): ``build`` a mechanism, ``load_scenario``, ``generate`` a dataset, ``open_dataset``,
``verify`` it against its embedded physics, ``pack`` it; ``load_recipe`` and ``train`` a
predictor, ``evaluate`` a run, ``load_predictor`` of a trained run; ``WindowDataset`` (a
map-style torch Dataset of training windows) and its ``collate_windows``; ``export`` to Minari
or LeRobot; ``FieldbusEnv``, a gymnasium environment over gen's fieldbus cycle (importing it
registers ``hybridmech/Fieldbus-v0``). ``docs/library.md`` walks them end to end. The layers
behind them are the subpackages ``core``, ``sim``, ``data``, ``gen``, ``learn``, ``bench``,
``view``, ``export`` and ``cli`` (README, "The code").
"""

import importlib as _importlib
import os as _os
from typing import TYPE_CHECKING

# Headless by default: MuJoCo picks its GL backend when it is first imported.
if not _os.environ.get("DISPLAY") and not _os.environ.get("MUJOCO_GL"):
    _os.environ["MUJOCO_GL"] = "egl"
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"

_PUBLIC = {
    "build": ("hybridmech.sim.mechanism", "build"),
    "load_scenario": ("hybridmech.sim.scenario", "load"),
    "generate": ("hybridmech.gen.run", "generate"),
    "open_dataset": ("hybridmech.data.reader", "open_dataset"),
    "verify": ("hybridmech.data.verify", "verify"),
    "pack": ("hybridmech.data.pack", "pack"),
    "load_recipe": ("hybridmech.learn.recipe", "load_recipe"),
    "train": ("hybridmech.learn.train", "train"),
    "evaluate": ("hybridmech.learn.evaluate", "evaluate_run"),
    "load_predictor": ("hybridmech.learn.predictor", "load_predictor"),
    "WindowDataset": ("hybridmech.learn.dataset", "WindowDataset"),
    "collate_windows": ("hybridmech.learn.dataset", "collate_windows"),
    "export": ("hybridmech.export", "export"),
    "FieldbusEnv": ("hybridmech.gen.env", "FieldbusEnv"),
}
__all__ = [  # spelled out for the tools that read it statically; the same names as _PUBLIC
    "__version__", "build", "load_scenario", "generate", "open_dataset", "verify", "pack", "load_recipe", "train",
    "evaluate", "load_predictor", "WindowDataset", "collate_windows", "export",
    "FieldbusEnv",
]  # fmt: skip
assert __all__[1:] == list(_PUBLIC)

if TYPE_CHECKING:  # what IDEs and type checkers see; at run time each loads on first use
    from hybridmech.data.pack import pack
    from hybridmech.data.reader import open_dataset
    from hybridmech.data.verify import verify
    from hybridmech.export import export
    from hybridmech.gen.env import FieldbusEnv
    from hybridmech.gen.run import generate
    from hybridmech.learn.dataset import WindowDataset, collate_windows
    from hybridmech.learn.evaluate import evaluate_run as evaluate
    from hybridmech.learn.predictor import load_predictor
    from hybridmech.learn.recipe import load_recipe
    from hybridmech.learn.train import train
    from hybridmech.sim.mechanism import build
    from hybridmech.sim.scenario import load as load_scenario


def __getattr__(name):
    if name in _PUBLIC:
        module, attribute = _PUBLIC[name]
        return getattr(_importlib.import_module(module), attribute)
    raise AttributeError(f"module 'hybridmech' has no attribute {name!r}")
