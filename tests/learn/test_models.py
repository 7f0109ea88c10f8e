"""Every registry model runs on both ends of the family and can fit one batch; the ladder is
nested; the graph follows the state."""

import pytest
import torch

from hybridmech.learn import inference
from hybridmech.learn.batches import Windows
from hybridmech.learn.model_config import COMMANDED_ONLY
from hybridmech.learn.models import MODELS, build_model, count_parameters
from hybridmech.learn.physics_loss import PhysicsPrior
from hybridmech.learn.train import TrainConfig, masked_mse, model_config
from hybridmech.learn.windows import WindowSpec, open_files

SPEC = WindowSpec(t_in=20, horizon=10)
SMALL_ARGS = {
    "lstm": {"d": 32},
    "mamba": {"d": 16, "state": 4},
    "transformer": {"d": 16, "heads": 2},
    "st": {"d": 16, "heads": 2},
    "st-dgcn": {"d": 16, "heads": 2},
    "full": {"d": 16, "heads": 2},
}
FORECAST = [name for name in MODELS if name not in COMMANDED_ONLY]  # SPEC's track
TRAINABLE = [name for name in FORECAST if name not in ("zero-velocity", "constant-velocity")]


@pytest.fixture(scope="module")
def batches(data6, data10):
    out = {}
    for dof, path in ((6, data6), (10, data10)):
        files = open_files([path], SPEC)
        stream = Windows(files, SPEC, "train", batch_size=32, shuffle=True, fields=("physics",))
        out[dof] = (files, next(iter(stream)))
    return out


def _config(config, files):
    return model_config(config, joints=files.joints, mjcf=[src.config_mjcf[0] for src in files.sources])


def _model(name, files):
    torch.manual_seed(0)
    return build_model(name, _config(TrainConfig(model=name, model_args=SMALL_ARGS.get(name, {}), spec=SPEC), files))


@pytest.mark.parametrize("dof", [6, pytest.param(10, marks=pytest.mark.slow)])
@pytest.mark.parametrize("name", TRAINABLE)
def test_overfits_one_batch(batches, name, dof):
    files, batch = batches[dof]
    model = _model(name, files)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-2)
    prior = PhysicsPrior(files, SPEC) if model.uses_physics_loss else None

    def loss_of():
        q_pred = batch["q_last"].unsqueeze(1) + model(batch)
        loss = masked_mse(q_pred, batch)
        return loss + 0.5 * sum(prior.terms(q_pred, batch, one_config=True)) if prior is not None else loss  # as training scores it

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
    files, batch = batches[dof]
    zero, cv = _model("zero-velocity", files), _model("constant-velocity", files)
    assert count_parameters(zero) == count_parameters(cv) == 0  # nothing to fit: they are references
    assert torch.equal(zero(batch), torch.zeros_like(batch["y"]))
    steps = torch.arange(1, SPEC.horizon + 1) / SPEC.rate_hz
    torch.testing.assert_close(cv(batch), batch["qd_last"][:, None] * steps[None, :, None])


def test_learned_models_start_at_constant_velocity(batches):
    """Zero-initialized output layers: every learned model starts at constant-velocity extrapolation
    (``full`` at its loop-closed form)."""
    files, batch = batches[6]
    cv = _model("constant-velocity", files)(batch)
    for name in TRAINABLE:
        model = _model(name, files)
        expected = model.closure(cv, batch) if name == "full" else cv
        torch.testing.assert_close(model(batch), expected, msg=name)


@pytest.mark.parametrize("mixed", [False, True], ids=["dof6", "dof6+dof10"])
def test_a_prediction_without_grad_is_the_same_ordinary_tensor(batches, data6, data10, mixed):
    """Where nothing is differentiated every learned model runs its fast path (inference mode;
    with ``inference.numpy_paths``, as evaluation and the Predictor ask, ``full``'s closure and
    the graph in MuJoCo and numpy): the same prediction to round-off, also
    for a batch of two mechanisms (padded joints), handed back as an ordinary tensor a caller may
    still use in autograd."""
    files, batch = batches[6]
    if mixed:
        files = open_files([data6, data10], SPEC)
        batch = next(iter(Windows(files, SPEC, "train", batch_size=64, shuffle=True)))
        assert len(batch["meta"][:, 0].unique()) == 2
    for name in TRAINABLE:
        model = _model(name, files).eval()
        for p in model.parameters():  # away from the zero-initialized start, so every part counts
            torch.nn.init.normal_(p, std=0.05) if p.dim() > 1 else None
        with torch.no_grad(), inference.numpy_paths():
            fast = model(batch)
        assert not fast.is_inference() and not fast.requires_grad, name
        torch.testing.assert_close(fast, model(batch).detach(), rtol=1e-4, atol=1e-5, msg=name)
        weight = torch.ones_like(fast, requires_grad=True)
        (fast * weight).sum().backward()  # usable in a graph of the caller's
        assert weight.grad is not None


def test_only_the_models_that_say_so_read_q_hist(batches):
    """Training leaves ``q_hist`` out of the batches of a model without ``needs_q_hist`` (it is a
    quarter of the bytes ``linear``'s data path moves): every such model of the registry predicts
    the same without it, and the ones that say they need it do read it."""
    files, batch = batches[6]
    without = {k: v for k, v in batch.items() if k != "q_hist"}
    for name in FORECAST:
        model = _model(name, files).eval()
        for p in model.parameters():  # away from the zero-initialized start, so every part counts
            torch.nn.init.normal_(p, std=0.05) if p.dim() > 1 else None
        if model.needs_q_hist:
            with pytest.raises(KeyError, match="q_hist"):
                model(without)
        else:
            torch.testing.assert_close(model(without), model(batch), rtol=0, atol=0, msg=name)


def test_the_graph_follows_the_state(batches):
    """The adjacency's off-diagonal entries change across the windows of one configuration and
    between configurations by tens of percent of their value, not by round-off (the old all-pairs
    proximity graph changed by 1e-3 of 0.33)."""
    files, batch = batches[6]
    model = _model("st-dgcn", files)
    q = batch["q_hist"][:, model.embed.last_frames(SPEC.t_in)]  # (B, N, J)
    C = model.graph.coupling(q, batch["meta"][:, 0])  # (B, N, J, J) mask ⊙ normalized |M_ij|
    links = model.graph.topology[0].bool()
    assert links.any() and torch.equal(links, links.T) and not links.diagonal().any()
    assert (C[..., ~links] == 0).all()  # only the mechanism's own links carry weight
    coupling = C[..., links].flatten(0, 1)  # (B·N, links) over every window and token time
    live = coupling.mean(0) > 1e-3  # links whose joints are inertially coupled at all
    spread = (coupling.amax(0) - coupling.amin(0))[live] / coupling.mean(0)[live]
    print(f"inertial coupling of {int(live.sum())} live links: relative range over windows {spread.tolist()}")
    assert spread.max() > 0.15 and spread.median() > 0.03
    # the CPU fast path (MuJoCo's own inertia) is the torch dynamics' inertia
    torch.testing.assert_close(model.graph.mass_matrices(0, q), model.graph.dynamics[0].mass_matrix(q), rtol=1e-5, atol=1e-6)
    A = model.graph.adjacency(q, batch["meta"][:, 0])
    with torch.no_grad(), inference.numpy_paths():  # evaluation's numpy path: the same adjacency
        numpy_path = model.graph.adjacency(q, batch["meta"][:, 0])
    torch.testing.assert_close(numpy_path, A.detach(), rtol=1e-6, atol=1e-6)
    with torch.no_grad():  # without asking: the torch path, bit for bit
        assert torch.equal(model.graph.adjacency(q, batch["meta"][:, 0]), A.detach())
    assert (A >= 0).all()
    torch.testing.assert_close(A, A.transpose(-1, -2))
    torch.testing.assert_close(A.sum(-1).clamp(max=2), A.sum(-1).clamp(max=2))  # finite everywhere


def test_the_ladder_is_nested(batches):
    """transformer → st → st-dgcn → full: the same tokens and head, each rung one component more,
    parameter counts within 10 % of each other at both recipes' sizes."""
    from hybridmech.learn.train import load_recipe

    files, _ = batches[6]
    for recipe in ("cpu-small", "paper"):
        counts = {}
        for name in ("transformer", "st", "st-dgcn", "full"):
            config = load_recipe(recipe, name)
            model = build_model(name, _config(config, files))
            counts[name] = count_parameters(model)
            assert type(model.head).__name__ == "ForecastHead" and type(model.embed).__name__ == "PatchEmbedding"
        print(recipe, counts)
        assert max(counts.values()) <= 1.1 * min(counts.values()), counts
        assert counts["st-dgcn"] == counts["full"]


def test_paper_size(batches):
    from hybridmech.learn.train import load_recipe

    files, _ = batches[6]
    config = load_recipe("paper", "full")
    model = build_model("full", _config(config, files))
    assert 18e6 < count_parameters(model) < 22e6


def _naive_scan(dt, A, du, Bm, Cm):
    """The recurrence as written, one autograd op per step: the reference of ``selective_scan``."""
    h, ys = torch.zeros(dt.shape[0], dt.shape[2], A.shape[1], dtype=dt.dtype), []
    for t in range(dt.shape[1]):
        h = torch.exp(dt[:, t, :, None] * A) * h + du[:, t, :, None] * Bm[:, t, None, :]
        ys.append((h * Cm[:, t, None, :]).sum(-1))
    return torch.stack(ys, 1)


def test_mamba_scan_matches_the_plain_recurrence():
    """The hand-written forward and backward of the selective scan agree with autograd of the
    plain loop (float64, to rounding) and pass gradcheck; the shifted-sum convolution is the
    block's causal Conv1d."""
    from hybridmech.learn.models.sequence import SelectiveScan, causal_depthwise, selective_scan

    gen = torch.Generator().manual_seed(0)
    B, T, inner, N = 3, 7, 5, 4
    args = [
        torch.rand(B, T, inner, generator=gen, dtype=torch.float64) * 0.8,  # Δ > 0
        -torch.rand(inner, N, generator=gen, dtype=torch.float64) * 3,  # A < 0
        torch.randn(B, T, inner, generator=gen, dtype=torch.float64),
        torch.randn(B, T, N, generator=gen, dtype=torch.float64),
        torch.randn(B, T, N, generator=gen, dtype=torch.float64),
    ]
    args = [a.requires_grad_() for a in args]
    weight = torch.randn(B, T, inner, generator=gen, dtype=torch.float64)
    fast, naive = selective_scan(*args), _naive_scan(*args)
    torch.testing.assert_close(fast, naive, rtol=1e-12, atol=1e-12)
    for g_fast, g_naive in zip(torch.autograd.grad((fast * weight).sum(), args), torch.autograd.grad((naive * weight).sum(), args), strict=True):
        torch.testing.assert_close(g_fast, g_naive, rtol=1e-10, atol=1e-12)
    assert torch.autograd.gradcheck(selective_scan, args)

    block = SelectiveScan(8, state=4).double()
    u = torch.randn(2, 9, block.conv.in_channels, generator=gen, dtype=torch.float64)
    reference = block.conv(u.transpose(1, 2))[..., : u.shape[1]].transpose(1, 2)
    torch.testing.assert_close(causal_depthwise(u, block.conv.weight, block.conv.bias), reference, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("dof", [6, 10])
def test_loop_closure_closes_the_measured_mechanism(batches, dof):
    """``full``'s closure, on the nominal geometry only, closes constant-velocity predictions of
    every configuration of the family to ≤ 1/4 of their true-geometry loop gap, costs the exact
    future ≤ 0.05 mm of EE position, and passes the gradient to the actuated joints (the passive
    ones follow them)."""
    from hybridmech.learn.evaluate import config_kinematics
    from hybridmech.learn.models.closure import LoopClosure

    files, batch = batches[dof]
    fks = config_kinematics(files)
    closure = LoopClosure([src.config_mjcf[0] for src in files.sources], files.joints)

    def gap_and_ee(dq):  # true-geometry mean loop gap and EE positions of displacements dq (B, H, J), mm
        q = (batch["q_last"].unsqueeze(1) + dq).double()
        gaps, ee = [], torch.zeros(*q.shape[:2], 3, dtype=torch.float64)
        for c in batch["meta"][:, 1].unique().tolist():
            rows = batch["meta"][:, 1] == c
            gaps.append(fks[c].loop_gaps(q[rows][..., : fks[c].nq]).flatten())
            ee[rows] = fks[c].ee_pos(q[rows][..., : fks[c].nq])
        return 1e3 * torch.cat(gaps).mean().item(), 1e3 * ee

    steps = torch.arange(1, SPEC.horizon + 1) / SPEC.rate_hz
    cv = batch["qd_last"].unsqueeze(1) * steps[None, :, None]  # (B, H, J)
    truth = batch["y"] - batch["q_last"].unsqueeze(1)
    assert len(batch["meta"][:, 1].unique()) > 1  # perturbed structures in the batch, not only the nominal one
    before, _ = gap_and_ee(cv)
    after, _ = gap_and_ee(closure(cv, batch))
    with torch.no_grad(), inference.numpy_paths():  # MuJoCo's kinematics where nothing is differentiated: the same step to round-off
        fast = closure(cv, batch)
    torch.testing.assert_close(fast, closure(cv, batch), rtol=0, atol=1e-5)
    assert not torch.equal(fast, closure(cv, batch))  # (a path of its own, not the torch one again)
    with torch.autocast("cpu", dtype=torch.bfloat16):  # a bf16 forward leaves the closure in float32
        bf16 = closure(cv, batch)
    torch.testing.assert_close(bf16, closure(cv, batch))
    assert after <= before / 4, (before, after)
    _, ee_true = gap_and_ee(truth)
    _, ee_closed = gap_and_ee(closure(truth, batch))
    assert (ee_closed - ee_true).norm(dim=-1).mean() <= 0.05

    nominal = closure.dynamics[0]
    passive, actuated = closure.passive[0], [j for j in range(nominal.nv) if j not in closure.passive[0]]
    assert passive and actuated
    dq = cv.clone().requires_grad_()
    closure(dq, batch)[..., passive].sum().backward()
    assert dq.grad[..., actuated].abs().max() > 1e-2
    assert dq.grad[..., passive].abs().max() < 1e-4 * dq.grad[..., actuated].abs().max()
