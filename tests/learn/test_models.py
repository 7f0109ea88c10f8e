"""Every registry model runs on both ends of the family and can fit one batch."""

import pytest
import torch

from hybridmech.learn import physics
from hybridmech.learn.models import MODELS, build_model, count_parameters
from hybridmech.learn.train import TrainConfig, masked_mse, model_arguments
from hybridmech.learn.windows import WindowSpec, WindowStream, build_layout

SPEC = WindowSpec(t_in=20, horizon=10)
SMALL_ARGS = {
    "lstm": {"d": 32},
    "mamba": {"d": 16, "state": 4},
    "transformer": {"d": 32, "heads": 2},
    "st": {"d": 16, "heads": 2},
    "st-dgcn": {"d": 16, "heads": 2},
    "full": {"d": 16, "heads": 2},
}
TRAINABLE = [name for name in MODELS if name not in ("zero-velocity", "constant-velocity")]


@pytest.fixture(scope="module")
def batches(data6, data10):
    out = {}
    for dof, path in ((6, data6), (10, data10)):
        layout = build_layout([path], SPEC)
        stream = WindowStream(layout, SPEC, "train", batch_size=32, shuffle=True, fields=("physics",))
        out[dof] = (layout, next(iter(stream)))
    return out


def _model(name, layout):
    torch.manual_seed(0)
    return build_model(name, **model_arguments(TrainConfig(model=name, model_args=SMALL_ARGS.get(name, {}), spec=SPEC), layout))


@pytest.mark.parametrize("dof", [6, pytest.param(10, marks=pytest.mark.slow)])
@pytest.mark.parametrize("name", TRAINABLE)
def test_overfits_one_batch(batches, name, dof):
    layout, batch = batches[dof]
    model = _model(name, layout)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)

    def loss_of():
        q_pred = batch["q_last"].unsqueeze(1) + model(batch)
        loss = masked_mse(q_pred, batch)
        return loss + 0.5 * physics.physics_loss(q_pred, batch, SPEC.rate_hz) if model.uses_physics_loss else loss

    first = loss_of().item()
    for _ in range(600):
        optimizer.zero_grad()
        loss = loss_of()
        loss.backward()
        optimizer.step()
        if loss.item() < first / 15:
            break
    final = loss_of().item()
    print(f"{name} dof{dof}: loss {first:.4g} -> {final:.4g} ({count_parameters(model):,} parameters)")
    assert final < first / 10


@pytest.mark.parametrize("dof", [6, 10])
def test_parameter_free_baselines_are_what_they_say(batches, dof):
    layout, batch = batches[dof]
    zero, cv = _model("zero-velocity", layout), _model("constant-velocity", layout)
    assert count_parameters(zero) == count_parameters(cv) == 0  # nothing to fit: they are references
    assert torch.equal(zero(batch), torch.zeros_like(batch["y"]))
    steps = torch.arange(1, SPEC.horizon + 1) / SPEC.rate_hz
    torch.testing.assert_close(cv(batch), batch["qd_last"][:, None] * steps[None, :, None])


def test_learned_models_start_at_constant_velocity(batches):
    layout, batch = batches[6]
    cv = _model("constant-velocity", layout)(batch)
    for name in TRAINABLE:
        torch.testing.assert_close(_model(name, layout)(batch), cv, msg=name)


def test_dynamic_graph_is_state_dependent(batches):
    layout, batch = batches[6]
    model = _model("st-dgcn", layout)
    A = model.graph.adjacency(model.anchors(batch), batch["mask"])  # (B, T, J, J)
    assert (A - A[:, :1]).abs().amax() > 1e-4  # changes over time within a window
    assert (A - A[:1]).abs().amax() > 1e-3  # and between configurations
    assert (A >= 0).all()
    torch.testing.assert_close(A, A.transpose(-1, -2))


def test_paper_size(batches):
    from hybridmech.learn.train import load_recipe

    layout, _ = batches[6]
    config = load_recipe("paper", "full")
    model = build_model("full", **model_arguments(config, layout))
    assert 18e6 < count_parameters(model) < 22e6
