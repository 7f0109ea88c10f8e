"""hybridmech: physically exact data of hybrid (serial + parallel) mechanisms, and a bench for
the trajectory predictors trained on it.

The public face, each loaded on first use (generating data needs no torch, reading it no
MuJoCo): ``build`` a mechanism, ``load_scenario``, ``generate`` a dataset, ``open_dataset``,
``load_predictor`` of a trained run, ``WindowDataset`` (a map-style torch Dataset of
training windows) and its ``collate_windows``, ``FieldbusEnv`` (a gymnasium environment over
gen's fieldbus cycle; importing it registers ``hybridmech/Fieldbus-v0``). The layers behind them are the subpackages ``core``,
``sim``, ``data``, ``gen``, ``learn``, ``bench``, ``view`` and ``cli`` (README, "The code").
"""

import importlib as _importlib
import os as _os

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
    "load_predictor": ("hybridmech.learn.predictor", "load_predictor"),
    "WindowDataset": ("hybridmech.learn.dataset", "WindowDataset"),
    "collate_windows": ("hybridmech.learn.dataset", "collate_windows"),
    "FieldbusEnv": ("hybridmech.gen.env", "FieldbusEnv"),
}
__all__ = ["__version__", *_PUBLIC]


def __getattr__(name):
    if name in _PUBLIC:
        module, attribute = _PUBLIC[name]
        return getattr(_importlib.import_module(module), attribute)
    raise AttributeError(f"module 'hybridmech' has no attribute {name!r}")
