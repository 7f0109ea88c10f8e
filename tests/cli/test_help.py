"""The CLI shows what it means: brackets print as written, every enumerated flag lists its
choices (the registries' names), flags show no ``<bool>``, completion works."""

import os
import re
import sys

import pytest

from tests.helpers.cli import assert_one_line_error, run_cli

COMMANDS = [["gen"], ["info"], ["verify"], ["train"], ["eval"], ["render"], ["report"], ["bench"], ["model", "show"], []]


def help_of(*command):
    proc = run_cli(*command, "--help")
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def test_gen_help_keeps_its_brackets_and_lists_its_choices():
    text = help_of("gen")
    assert "hybridmech[cluster]" in text
    assert "<local|ray>" in text
    assert "auto" in text and "RAY_ADDRESS" in text  # --address
    assert "default" in text  # the shipped scenarios


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "root")
def test_no_help_shows_bool_or_a_box(command):
    text = help_of(*command)
    assert "<bool>" not in text
    assert "╭" not in text  # the plain help (no rich panels: what it prints is what it means)


def test_train_and_eval_list_their_choices_and_share_the_device_default():
    train, evaluate = help_of("train"), help_of("eval")
    assert "<zero-velocity|constant-velocity|reference|linear|lstm|mamba|transformer|st|st-dgcn|full>" in re.sub(r"\s+", "", train).replace("--model", "")
    assert "<forecast|commanded>" in train
    assert "<auto|tensorboard|none>" in train
    assert "<auto|cpu|cuda>" in train and "<auto|cpu|cuda>" in evaluate
    assert re.search(r"--device <auto\|cpu\|cuda>.*\[default: auto\]", evaluate, re.S)
    assert "cpu-small" in train and "paper" in train  # the shipped recipes


def test_bench_lists_its_suites():
    text = re.sub(r"\s+", " ", help_of("bench"))
    for suite in ("ablation", "disturbance", "gen", "latency", "loader", "physics", "all"):
        assert suite in text


def test_the_choices_are_the_registries():
    from hybridmech.cli import common
    from hybridmech.core.errors import UserError
    from hybridmech.gen.run import RUNNERS
    from hybridmech.learn import logging_choice
    from hybridmech.learn.models import MODELS
    from hybridmech.learn.recipe import resolve_device
    from hybridmech.learn.windows import TRACKS

    assert tuple(MODELS) == common.MODEL_NAMES
    assert common.Track.__args__ == TRACKS
    assert common.Backend.__args__ == tuple(RUNNERS)
    assert common.Logger.__args__ == logging_choice.LOGGERS
    with pytest.raises(UserError, match=f"choose one of: {', '.join(common.Device.__args__)}$"):
        resolve_device("gpu")
    assert set(common.shipped("benchmarks")) == set(__import__("hybridmech.bench", fromlist=["_suites"])._suites())


def test_a_value_outside_the_choices_is_one_line_naming_them(tmp_path):
    assert_one_line_error(run_cli("train", tmp_path / "d.h5", "--track", "past"), "unknown track 'past'", "forecast", "commanded")
    assert_one_line_error(run_cli("eval", tmp_path, "--device", "gpu"), "unknown device 'gpu'", "auto, cpu, cuda")
    assert_one_line_error(run_cli("gen", "--backend", "slurm"), "unknown backend", "local, ray")


def test_shell_completion_offers_the_names():
    script = os.path.join(os.path.dirname(sys.executable), "hybridmech")
    if not os.path.exists(script):
        pytest.skip("no hybridmech entry point next to this python")
    import subprocess

    def complete(words: str) -> list[str]:
        env = {**os.environ, "_HYBRIDMECH_COMPLETE": "complete_bash", "COMP_WORDS": words, "COMP_CWORD": str(len(words.split(" ")) - 1)}
        proc = subprocess.run([script], env=env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        return proc.stdout.split()

    assert complete("hybridmech train --model st") == ["st", "st-dgcn"]
    assert "physics" in complete("hybridmech bench ")
    assert "--install-completion" in help_of()


def test_errors_start_with_the_error_line(tmp_path):
    """No blank line (a transient progress bar's) before a one-line error."""
    for args in (["train", tmp_path / "none.h5"], ["report", tmp_path / "none"], ["render", tmp_path / "none.h5"]):
        proc = run_cli(*args)
        assert proc.returncode != 0
        assert proc.stderr.startswith("hybridmech: error: "), repr(proc.stderr)


def every_command(group=None, path=()):
    """Every command path of the CLI (``("model", "show")``, …), groups included, read from the app."""
    import typer

    from hybridmech.cli import app

    group = group if group is not None else typer.main.get_command(app)
    yield list(path)
    for name, command in getattr(group, "commands", {}).items():
        yield from every_command(command, (*path, name))


# what typer prints of a value's Python type: <int>, <path>, <list[Path]>, <class 'int'>, typing.X, NoneType
PYTHON_TYPES = re.compile(r"<(int|float|str|bool|path|file|dir|list\[|tuple\[|dict\[|class )|typing\.|NoneType|Optional\[|Literal\[|\[Path\]")


def test_every_help_names_values_not_python_types():
    """Usage lines show DATA / DATA... (no {DATA}); options show INTEGER, PATH, … or their choices."""
    from tests.helpers.faults import cli

    commands = list(every_command())
    assert ["export"] in commands and ["model", "show"] in commands and len(commands) >= 13
    for command in commands:
        proc = cli(*command, "--help")
        assert proc.returncode == 0, (command, proc.stderr)
        text = proc.stdout
        assert "{" not in text and "}" not in text, (command, text)
        assert not PYTHON_TYPES.search(text), (command, PYTHON_TYPES.search(text), text)
    train, data = cli("train", "--help").stdout, cli("info", "--help").stdout
    assert "train [OPTIONS] DATA...\n" in train and re.search(r"^  DATA\.\.\.\s+Dataset", train, re.M)
    assert "--holdout-config INTEGER" in train and "--out PATH" in train
    assert "info [OPTIONS] DATA\n" in data and re.search(r"^  DATA\s+A dataset", data, re.M)
    assert "-p, --perturb TEXT" in cli("model", "show", "--help").stdout
