"""The real ``lerobot`` for the export tests (``require_lerobot``), with a stand-in for the one
import it cannot make here: the PyPI torchvision wheel links CUDA's libtorch and does not load
beside this project's CPU torch, while LeRobot's dataset and policy-configuration modules import it
at the top without using it for state-only data. The stand-in is installed only where the real
torchvision does not import; any real use of it raises. tools/install-test-deps.sh installs
lerobot (``--no-deps``: it pins an older torch) and the modules it imports."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.machinery
import os
import sys
import types

import pytest

MISSING = "torchvision is not loadable beside this CPU torch: hybridmech's tests stand in for its import only"


class _Stub(types.ModuleType):
    def __getattr__(self, attr):  # what LeRobot would really use (images, video): absent, saying why
        raise AttributeError(f"{MISSING} ({self.__name__}.{attr})")  # hasattr and `from … import` read it as absent


class _Finder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Every ``torchvision[.…]`` an empty package (any submodule path LeRobot imports resolves)."""

    def find_spec(self, name, path=None, target=None):
        if name != "torchvision" and not name.startswith("torchvision."):
            return None
        return importlib.machinery.ModuleSpec(name, self, is_package=True)

    def create_module(self, spec):
        return _Stub(spec.name)

    def exec_module(self, module):
        module.__path__ = []
        if module.__name__ == "torchvision":
            module.__version__ = "0.0+hybridmech-test-stand-in"
        elif module.__name__ == "torchvision.transforms.v2":
            import torch

            class Transform(torch.nn.Module):  # the base LeRobot's image transforms subclass at import
                pass

            module.Transform = Transform


def install() -> bool:
    """Put the stand-in first on the import path unless the real torchvision imports; True if it did."""
    if any(isinstance(f, _Finder) for f in sys.meta_path):
        return True
    try:
        importlib.import_module("torchvision")
        return False
    except Exception:  # ImportError, or the RuntimeError of a CUDA build's missing operators
        for name in [n for n in sys.modules if n == "torchvision" or n.startswith("torchvision.")]:
            del sys.modules[name]
    sys.meta_path.insert(0, _Finder())
    return True


def require_lerobot():
    """``lerobot``, imported with the stand-in where needed; a skip where it is not installed,
    a failure under CI (the CI command installs it: the LeRobot test must run there)."""
    install()
    try:
        return importlib.import_module("lerobot")
    except ImportError as e:
        message = f"lerobot is not installed ({e}): run `bash tools/install-test-deps.sh`"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
