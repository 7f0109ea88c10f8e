"""hybridmech: physically exact data of hybrid (serial + parallel) mechanisms, and a bench for
the trajectory predictors trained on it."""

import os as _os

# Headless by default: MuJoCo picks its GL backend when it is first imported.
if not _os.environ.get("DISPLAY") and not _os.environ.get("MUJOCO_GL"):
    _os.environ["MUJOCO_GL"] = "egl"
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"


def __getattr__(name):
    # hybridmech.load_predictor without importing torch for everyone who only generates data
    if name == "load_predictor":
        from hybridmech.learn.predictor import load_predictor

        return load_predictor
    raise AttributeError(f"module 'hybridmech' has no attribute {name!r}")
