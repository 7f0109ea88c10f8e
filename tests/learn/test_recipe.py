"""Recipes are read strictly: every table of training/ loads for every model, and a key a model's
constructor does not take is refused in one line that names it and lists the valid ones."""

import pytest

from hybridmech.core.errors import UserError
from hybridmech.learn.model_config import DATA_FIELDS as DATA_ARGUMENTS
from hybridmech.learn.model_config import recipe_fields as recipe_arguments
from hybridmech.learn.models import MODELS, build_model
from hybridmech.learn.train import load_recipe

ARGS = {"joints": 6, "t_in": 20, "horizon": 10, "rate_hz": 100.0, "commanded": False, "mjcf": None}


@pytest.mark.parametrize("recipe", ["cpu-small", "paper"])
def test_shipped_recipes_load_for_every_model(recipe):
    for name in MODELS:
        config = load_recipe(recipe, name)
        assert set(config.model_args) <= set(recipe_arguments(name)), name


def test_data_arguments_go_only_to_the_constructors_that_take_them():
    assert build_model("zero-velocity", **ARGS).horizon == 10
    build_model("constant-velocity", **ARGS)
    build_model("lstm", **ARGS, d=8, layers=1)


def test_a_key_no_constructor_takes_is_refused(tmp_path):
    with pytest.raises(UserError, match=r"unknown argument 'layerz'; valid ones are d, layers, heads, ffn, patch, dropout, loop_closure"):
        build_model("transformer", **ARGS, layerz=1)
    assert not set(recipe_arguments("full")) & set(DATA_ARGUMENTS)


@pytest.mark.parametrize(
    "text,words",
    [
        ("[models.transformer]\nlayerz = 1\n", ["[models.transformer]", "'layerz'", "known keys are d, layers, heads, ffn, patch, dropout, loop_closure"]),
        ("[models.transformer]\njoints = 3\n", ["'joints'"]),  # the data decides it, not the recipe
        ("[models.linear]\nd = 3\n", ["'d'", "known keys are loop_closure"]),  # linear has no width: only what every model may set
        ("[models.transfomer]\n", ["[models.transfomer]", "names no model"]),
        ("[train]\nepochz = 1\n", ["[train]", "'epochz'"]),
        ("[train]\nspec = {}\n", ["[train]", "'spec'"]),
        ("[window]\nt_inn = 1\n", ["[window]", "'t_inn'"]),
        ("[models.lstm.train]\nlr = 'fast'\n", ["[models.lstm.train]", "lr"]),
        ("[models.lstm]\nd = 1.5\n", ["[models.lstm]", "d must be a int"]),
        ("[trian]\n", ["'trian'"]),
        # numbers out of range, caught before any data is read
        ("[train]\nbatch_size = 0\n", ["batch_size", "≥ 1", "0"]),
        ("[train]\nlr = nan\n", ["lr", "finite", "nan"]),
        ("[train]\nlr = -1e-3\n", ["lr", "> 0"]),
        ('[train]\nepochs = "four"\n', ["epochs", "four"]),
        ("[train]\nthreads = -2\n", ["threads", "≥ 0"]),
        ("[train]\nwindow_stride = 0\n", ["window_stride", "≥ 1"]),
        ("[train]\nlambda_phy = inf\n", ["lambda_phy", "finite"]),
        ('[train]\nprecision = "fp16"\n', ["precision", "fp32, bf16"]),
        ('[train]\nin_memory = "maybe"\n', ["in_memory", "auto, always, never"]),
        ("[window]\nhorizon = 0\n", ["horizon", "≥ 3"]),
        ("[window]\nrate_hz = 0.0\n", ["rate_hz", "> 0"]),
    ],
)
def test_recipe_mistakes_are_refused_in_one_line(tmp_path, text, words):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(UserError) as err:
        load_recipe(str(path), "transformer")
    message = str(err.value)
    assert "\n" not in message
    for word in words:
        assert word in message, message


def test_per_model_overrides_win(tmp_path):
    path = tmp_path / "r.toml"
    path.write_text(
        "[train]\nepochs = 3\nlr = 1\n[window]\nhorizon = 5\n[models.lstm]\nd = 8\n[models.lstm.train]\nepochs = 4\n[models.lstm.window]\nhorizon = 7\n"
    )
    config = load_recipe(str(path), "lstm")
    assert (config.epochs, config.lr, config.spec.horizon, config.model_args) == (4, 1.0, 7, {"d": 8, "layers": 2, "dropout": 0.0, "loop_closure": False})  # the defaults filled in
    assert load_recipe(str(path), "full").epochs == 3
