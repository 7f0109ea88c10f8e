"""hybridmech: physically exact data of hybrid (serial + parallel) mechanisms, and a bench for
the trajectory predictors trained on it."""

import os as _os

# Headless by default: MuJoCo picks its GL backend when it is first imported.
if not _os.environ.get("DISPLAY") and not _os.environ.get("MUJOCO_GL"):
    _os.environ["MUJOCO_GL"] = "egl"
    _os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

__version__ = "0.1.0"
