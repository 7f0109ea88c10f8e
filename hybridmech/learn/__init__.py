"""Learning from hybridmech datasets: windows, models, training, evaluation.

Reading order, data to prediction:

1. ``windows``  what a window is (``WindowSpec``), the files it comes from (``Source``,
   ``read_episode``, ``Normalizer``, ``Files``, opened by ``open_files``), a split's window index
2. ``batches``  the one gather (``Frames`` → ``Batch``, the batch every model takes) and an
   epoch of batches (``Windows``, storage "memory" or "lazy"); ``dataset``: the same windows as
   a map-style torch Dataset
3. ``model_config`` each model's config and the registry's names (torch-free); ``models/`` the
   models, one config each: baselines, sequence models, the spatio-temporal ladder, its graph
   and loop closure
4. ``kinematics``, ``dynamics``  differentiable forward kinematics and rigid-body dynamics built
   from the MJCF; ``physics_loss``, ``residual``, ``coarse_torque`` the physics loss of eq. 7–15
5. ``recipe``  ``TrainConfig``, the recipes of training/, ``override``; ``train`` the loop;
   ``resume``, ``checkpoint`` what a run stores and continues from
6. ``evaluate``  metrics in mm; ``predictor`` a trained run as a callable
"""

import importlib as _importlib

_PUBLIC = {
    "WindowSpec": "windows",
    "open_files": "windows",
    "Windows": "batches",
    "Batch": "batches",
    "WindowDataset": "dataset",
    "ModelConfig": "model_config",
    "TrainConfig": "recipe",
    "load_recipe": "recipe",
    "override": "recipe",
    "train": "train",
    "evaluate_run": "evaluate",
    "Predictor": "predictor",
    "load_predictor": "predictor",
}
__all__ = list(_PUBLIC)


def __getattr__(name):  # torch loads with the first name that needs it, not with the package
    if name in _PUBLIC:
        return getattr(_importlib.import_module(f"hybridmech.learn.{_PUBLIC[name]}"), name)
    raise AttributeError(f"module 'hybridmech.learn' has no attribute {name!r}")
