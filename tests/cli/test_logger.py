"""train --logger: auto (TensorBoard where installed), tensorboard (a one-line error naming the
extra where it is missing), none."""

import os

import pytest

from hybridmech.core.errors import UserError
from hybridmech.learn import logging_choice
from tests.helpers.cli import assert_one_line_error, run_cli


@pytest.fixture
def no_tensorboard(tmp_path):
    """An environment in which ``import tensorboard`` fails, installed or not."""
    shim = tmp_path / "shim" / "tensorboard"
    shim.mkdir(parents=True)
    (shim / "__init__.py").write_text("raise ImportError('tensorboard hidden by the test')\n")
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(shim.parent), os.environ.get("PYTHONPATH", "")])}


def test_a_missing_tensorboard_is_a_one_line_error_naming_the_extra(dof6, tmp_path, no_tensorboard):
    proc = run_cli("train", dof6, "--model", "zero-velocity", "--logger", "tensorboard", "--out", tmp_path / "run", env=no_tensorboard)
    assert_one_line_error(proc, "--logger tensorboard", "not installed", "hybridmech[tensorboard]")
    assert not (tmp_path / "run").exists()  # refused before anything is read or written


def test_the_choice_resolves(monkeypatch, tmp_path):
    monkeypatch.setattr(logging_choice, "_summary_writer", lambda: None)
    assert logging_choice.check("auto") == "none" and logging_choice.writer(tmp_path, "auto") is None
    assert logging_choice.check("none") == "none"
    with pytest.raises(UserError, match=r"hybridmech\[tensorboard\]"):
        logging_choice.check("tensorboard")
    with pytest.raises(UserError, match="choose one of: auto, tensorboard, none"):
        logging_choice.check("wandb")

    class Writer:
        def __init__(self, path):
            self.path = path

    monkeypatch.setattr(logging_choice, "_summary_writer", lambda: Writer)
    assert logging_choice.check("auto") == "tensorboard"
    assert logging_choice.writer(tmp_path, "auto").path == str(tmp_path / "tensorboard")
    assert logging_choice.writer(tmp_path, "none") is None
    assert logging_choice.check("tensorboard") == "tensorboard"
