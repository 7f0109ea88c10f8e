"""The commanded track's baseline and the loop closure as an option of any model: ``reference``
predicts the future reference plus the present offset and closes the passive joints onto the
loops; every learned model on that track starts exactly there; ``loop_closure = true`` closes any
model's predictions."""

import json

import numpy as np
import pytest
import torch

from hybridmech.core.errors import UserError
from hybridmech.data import open_dataset
from hybridmech.learn.batches import Windows
from hybridmech.learn.dynamics import Dynamics
from hybridmech.learn.models import build_model
from hybridmech.learn.recipe import TrainConfig, model_config
from hybridmech.learn.windows import WindowSpec, open_files

SPEC = WindowSpec(t_in=20, horizon=10, track="commanded")


@pytest.fixture(scope="module")
def setup(data6):
    files = open_files([data6], SPEC)
    batch = next(iter(Windows(files, SPEC, "val", batch_size=64, shuffle=False)))
    return files, batch


def _model(name, files, spec=SPEC, **args):
    config = TrainConfig(model=name, model_args=args, spec=spec)
    return build_model(name, model_config(config, joints=files.joints, mjcf=[s.config_mjcf[0] for s in files.sources])).eval()


def _gap(files, q, batch):
    """(B, H, J) -> RMS [m] of the loops' violation beyond the measured mechanism's own (its
    nominal violation over the last measured frames: what the closure keeps)."""
    dyn = Dynamics.from_mjcf(files.sources[0].config_mjcf[0], torch.float64)
    own = dyn.loop_residual(batch["q_hist"][:, -5:].double())[0].mean(1, keepdim=True)
    return float((dyn.loop_residual(q.double())[0] - own).pow(2).mean().sqrt())


def test_reference_is_the_future_reference_plus_the_present_offset(data6, setup):
    files, batch = setup
    with open_dataset(data6) as ds:
        act = ds.actuated
        start = ds.episodes.start
        columns = [ds.joint_names.index(n) for n in json.loads(ds.attrs["actuator_joints"])]
        with torch.no_grad():
            q_pred = (batch["q_last"].unsqueeze(1) + _model("reference", files)(batch)).double().numpy()
        for i, (_, _, row, t) in enumerate(batch["meta"].numpy()[:8]):
            s = start[row]
            q_ref = np.zeros((SPEC.horizon + 1, ds.joints))
            q_ref[:, columns] = ds.channel("q_ref")[s + 10 * t : s + 10 * (t + SPEC.horizon + 1) : 10]
            q_now = ds.channel("q")[s + 10 * t]
            expected = q_ref[1:] + (q_now - q_ref[0])  # q_ref(t+k) + q(t) − q_ref(t)
            np.testing.assert_allclose(q_pred[i][:, act], expected[:, act], atol=2e-6)  # float32 frames
    cv = batch["q_last"].unsqueeze(1) + _model("constant-velocity", files)(batch)
    assert _gap(files, torch.from_numpy(q_pred), batch) < 0.3 * _gap(files, cv, batch)  # the passive joints closed onto the loops


def test_learned_models_on_the_commanded_track_start_at_the_reference(setup):
    files, batch = setup
    with torch.no_grad():
        unclosed = _model("reference", files, loop_closure=False)(batch)
        for name in ("linear", "lstm", "transformer"):
            torch.testing.assert_close(_model(name, files)(batch), unclosed, rtol=0, atol=0, msg=name)  # a zero head adds nothing


def test_the_loop_closure_is_an_option_of_any_model(setup):
    files, batch = setup
    plain, closed = _model("linear", files), _model("linear", files, loop_closure=True)
    assert type(closed).__name__ == "Closed" and closed.needs_q_hist and not plain.needs_q_hist
    with torch.no_grad():
        q_plain, q_closed = (batch["q_last"].unsqueeze(1) + m(batch) for m in (plain, closed))
    act = batch["actuated"][0]
    assert torch.equal(q_plain[..., act], q_closed[..., act])  # the actuated joints stay where the model put them
    assert _gap(files, q_closed, batch) < 0.3 * _gap(files, q_plain, batch)


def test_reference_needs_the_commanded_track(setup):
    files, _ = setup
    with pytest.raises(UserError, match=r"commanded track") as err:
        _model("reference", files, spec=WindowSpec(t_in=20, horizon=10))
    assert "\n" not in str(err.value)
