"""The twelve networks: build, forward/backward, state contract, sequence timing."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from ogm_infer.features import FarnebackParams, motion_features
from ogm_models.config import ConfigError, ModelConfig
from ogm_models.nets import build_model
from ogm_models.rollout import RolloutError, rollout

KINDS = ("ed", "ed_di", "diff1", "diff2")
FEATURES = ("none", "farneback", "diff")
ALL = list(itertools.product(KINDS, FEATURES))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny(kind: str, features: str, **kw) -> ModelConfig:
    return ModelConfig(kind=kind, features=features, grid_rows=32, grid_cols=32,
                       encoder_channels=(4, 8), core_channels=8, classifier_channels=4,
                       tau_i=3, tau_p=3, **kw)


def moving_box(n: int = 2, t: int = 6, size: int = 32) -> torch.Tensor:
    g = torch.zeros(n, t, size, size)
    for i in range(n):
        for k in range(t):
            r = 4 + 2 * k + i
            g[i, k, r:r + 5, 10:16] = 1.0
    return g


@pytest.mark.parametrize("kind,features", ALL)
def test_forward_backward_and_state_shapes(kind, features):
    torch.manual_seed(0)
    cfg = tiny(kind, features)
    model = build_model(cfg)
    grids = moving_box()
    out = model(grids)
    assert out.logits.shape == (2, 5, 32, 32)
    assert out.probs.shape == (2, 5, 32, 32)
    assert torch.all((out.probs >= 0) & (out.probs <= 1))
    if cfg.is_diff:
        assert out.compensation.shape == (2, 5, 32, 32)
        assert out.compensation.abs().max() <= 1.0
    else:
        assert out.compensation is None
    out.logits.square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert any(p.grad.abs().sum() > 0 for p in model.parameters())

    for name, step in model.step_modules().items():
        state = step.init_state(2, grid_shape=(32, 32))
        assert len(state) == len(step.state_names())
        assert [tuple(s.shape[1:]) for s in state] == list(step.state_shapes(32, 32))
        assert tuple(s.shape for s in out.final_state[name]) == tuple(s.shape for s in state)
        assert step.input_names()[0] == "grid"
        assert ("features" in step.input_names()) == (name != "classifier" and cfg.uses_features)
        assert step.output_names()[1:] == tuple(f"new_{n}" for n in step.state_names())


def test_state_names_and_resolution():
    ed = build_model(tiny("ed_di", "diff"))
    assert ed.net.state_names() == ("h_0", "c_0", "h_1", "c_1", "h_2", "c_2", "h_3", "c_3")
    assert ed.net.state_shapes(32, 32)[0] == (8, 8, 8)  # grid / 4
    assert [c.conv.dilation[0] for c in ed.net.core.cells] == [1, 2, 3, 4]
    assert [c.conv.dilation[0] for c in build_model(tiny("ed", "diff")).net.core.cells] == [1, 1, 1, 1]
    d2 = build_model(tiny("diff2", "none"))
    assert d2.classifier.state_names() == ("h_0", "c_0")
    assert d2.classifier.state_shapes(32, 32) == ((4, 32, 32),) * 2  # full resolution
    assert d2.diff_learner.output_names()[0] == "compensation"
    assert build_model(tiny("diff1", "none")).classifier.state_names() == ()


def test_paper_default_sizes():
    m = build_model(ModelConfig(kind="ed", features="farneback"))
    x = torch.zeros(1, 1, 256, 256)
    assert m.net.encoder(x).shape == (1, 32, 64, 64)
    assert m.net.feature_encoder(torch.zeros(1, 2, 256, 256)).shape == (1, 32, 64, 64)


@pytest.mark.parametrize("kind,features", [("ed", "none"), ("ed_di", "farneback"), ("diff2", "diff")])
def test_sequence_timing(kind, features):
    torch.manual_seed(1)
    cfg = tiny(kind, features)
    model = build_model(cfg)
    grids = moving_box()
    with torch.no_grad():
        out = model(grids)
        assert torch.equal(out.inputs[:, :3], grids[:, :3])
        if cfg.feedback == "prediction":
            assert torch.allclose(out.inputs[:, 3:], out.probs[:, 2:4])
        else:
            assert torch.count_nonzero(out.inputs[:, 3:]) == 0
        # Frames after tau_i are targets only: changing them changes nothing.
        other = grids.clone()
        other[:, 3:] = torch.rand_like(other[:, 3:])
        assert torch.equal(model(other).logits, out.logits)

        # The same steps by hand, features from ogm_infer on the grids actually given.
        state = model.init_state(2, grid_shape=(32, 32))
        prev = None
        for j in range(5):
            x = out.inputs[:, j]
            f = None
            if cfg.uses_features:
                f = torch.from_numpy(np.stack([
                    motion_features(features, None if prev is None else prev[i], x[i].numpy(),
                                    FarnebackParams()) for i in range(2)]))
                if j == 0:
                    assert torch.count_nonzero(f) == 0
            prev = x.numpy()
            res = model.step(x[:, None], f, state)
            state = res.state
            assert torch.allclose(res.logit[:, 0], out.logits[:, j], atol=1e-6)


def test_feedback_gradient_decision():
    model = build_model(tiny("diff1", "diff"))
    grids = moving_box()
    assert model(grids).inputs[:, 3].requires_grad
    assert not model(grids, detach_feedback=True).inputs[:, 3].requires_grad


def test_fully_convolutional_on_other_sizes():
    model = build_model(tiny("diff2", "farneback"))
    out = model(torch.zeros(1, 5, 48, 40), tau_i=2)
    assert out.probs.shape == (1, 4, 48, 40)
    assert out.final_state["diff_learner"][0].shape == (1, 8, 12, 10)


def test_bad_inputs():
    model = build_model(tiny("ed", "none"))
    with pytest.raises(RolloutError, match="multiples of 4"):
        model(torch.zeros(1, 5, 30, 32))
    with pytest.raises(RolloutError, match="tau_i"):
        model(torch.zeros(1, 3, 32, 32), tau_i=3)
    with pytest.raises(RolloutError, match="floating"):
        rollout(model, torch.zeros(1, 5, 32, 32, dtype=torch.uint8))
    with pytest.raises(ConfigError, match="kind"):
        ModelConfig(kind="lstm")
    with pytest.raises(ConfigError, match="multiple of 4"):
        ModelConfig(grid_rows=30)
    with pytest.raises(ConfigError, match="odd"):
        ModelConfig(kernel_size=4)
    with pytest.raises(ConfigError, match="unknown"):
        ModelConfig.from_dict({"kind": "ed", "widths": 3})


def test_config_round_trip_and_names():
    cfg = tiny("diff2", "farneback")
    d = cfg.to_dict()
    assert ModelConfig.from_dict(d) == cfg
    import json
    assert ModelConfig.from_dict(json.loads(json.dumps(d))) == cfg
    assert cfg.name == "Diff.2 Ext1"
    assert ModelConfig(kind="ed_di", features="none").feedback == "blank"
    assert ModelConfig(kind="ed", features="diff").feedback == "prediction"
    assert ModelConfig(kind="diff1", features="none").feedback == "prediction"


def test_diff_classifier_sees_unclamped_grid_plus_compensation():
    torch.manual_seed(2)
    model = build_model(tiny("diff2", "none"))
    grid = moving_box(1, 1)[:, :1]
    state = model.init_state(1, grid_shape=(32, 32))
    with torch.no_grad():
        res = model.step(grid, None, state)
        comp, *_ = model.diff_learner(grid, *state["diff_learner"])
        logit, *_ = model.classifier(grid + comp, *state["classifier"])
    assert torch.equal(res.compensation, comp) and torch.equal(res.logit, logit)
    assert (grid + comp).max() > 1.0 or (grid + comp).min() < 0.0  # not clamped to [0, 1]


def test_learner_skip_is_a_diff_option_that_round_trips():
    cfg = tiny("diff2", "diff", learner_skip=True)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    # Checkpoints written before the option existed read as the paper's learner.
    d = tiny("diff2", "diff").to_dict()
    d.pop("learner_skip")
    assert ModelConfig.from_dict(d).learner_skip is False
    with pytest.raises(ConfigError, match="learner_skip"):
        tiny("ed", "diff", learner_skip=True)


@pytest.mark.parametrize("kind,features", [("diff1", "none"), ("diff2", "diff")])
def test_skip_learner_runs_the_same_contract(kind, features):
    torch.manual_seed(0)
    model = build_model(tiny(kind, features, learner_skip=True))
    out = model(moving_box())
    assert out.compensation.shape == (2, 5, 32, 32) and out.compensation.abs().max() <= 1.0
    out.logits.square().mean().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name


def _fit_one_cell_motion(skip: bool, steps: int = 80) -> float:
    """Train a learner alone to continue each cell's motion by one cell (a signed field one cell
    wide, from the grid and its difference features); the final loss over the target's own
    mean square."""
    torch.manual_seed(0)
    learner = build_model(tiny("diff1", "diff", learner_skip=skip)).diff_learner
    opt = torch.optim.Adam(learner.parameters(), lr=3e-3)
    state = learner.init_state(8, grid_shape=(32, 32))
    g = torch.Generator().manual_seed(1)
    for _ in range(steps):
        grid = (torch.rand(8, 1, 32, 32, generator=g) < 0.1).float()
        prev = torch.roll(grid, 1, dims=3)
        features = torch.cat([(grid - prev).clamp(min=0), (prev - grid).clamp(min=0)], 1)
        target = torch.roll(grid, -1, dims=3) - grid
        comp, *_ = learner(grid, features, *state)
        loss = (comp - target).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return loss.item() / target.square().mean().item()


def test_skip_learner_can_place_a_signed_field_one_cell_wide():
    # Why the option exists (docs/TRAINING.md): behind the stride-4 encoder alone the learner
    # cannot beat a zero field on this task; with the skip it fits most of it.
    assert _fit_one_cell_motion(skip=False) > 0.9
    assert _fit_one_cell_motion(skip=True) < 0.3


def test_a_plain_model_warm_starts_a_skip_learner():
    from ogm_models.nets import load_into_skip_learner

    torch.manual_seed(0)
    plain = build_model(tiny("diff2", "diff"))
    skip = build_model(tiny("diff2", "diff", learner_skip=True))
    fresh = load_into_skip_learner(skip, plain)
    assert fresh and all(n.startswith("diff_learner.decoder.") for n in fresh)
    own = skip.state_dict()
    for name, value in plain.state_dict().items():
        name = name.replace("decoder.layers.0.", "decoder.up.0.")
        if name in own and name not in fresh:
            assert torch.equal(own[name], value), name
    assert torch.equal(own["classifier.cell.conv.weight"], plain.state_dict()["classifier.cell.conv.weight"])
    with pytest.raises(ValueError, match="learner_skip"):
        load_into_skip_learner(build_model(tiny("diff1", "diff", learner_skip=True)), plain)


def test_advected_features_hand_a_fed_back_step_constant_velocitys_change():
    from ogm_evaluation.baselines import constant_velocity
    from ogm_infer.features import two_channel_difference

    torch.manual_seed(0)
    model = build_model(tiny("diff2", "diff", fed_back_features="advected")).eval()
    seen: list[torch.Tensor] = []
    model.diff_learner.register_forward_pre_hook(lambda m, args: seen.append(args[1].clone()))
    grids = moving_box(t=8)
    with torch.no_grad():
        out = rollout(model, grids)
    tau_i = model.config.tau_i
    for k in range(tau_i + 1, grids.shape[1]):   # fed-back steps: input frame k, target k + 1
        torch.testing.assert_close(out.inputs[:, k - 1], out.probs[:, k - 2])  # still eq. 8
        for i in range(len(grids)):
            cv = constant_velocity(grids[i, :tau_i].numpy(), grids.shape[1] - tau_i)
            # constant_velocity's index m is frame m + 2 (frame tau_i is the last observed grid).
            frame = (lambda f: grids[i, tau_i - 1].numpy() if f == tau_i else cv[f - 2])
            np.testing.assert_allclose(seen[k - 1][i].numpy(),
                                       two_channel_difference(frame(k), frame(k + 1)), atol=1e-6)
    assert any(float(seen[k - 1].abs().sum()) > 0 for k in range(tau_i + 1, grids.shape[1]))
    with pytest.raises(ConfigError, match="fed_back_features"):
        tiny("diff2", "none", fed_back_features="advected")


def test_a_constant_velocity_prior_is_added_to_the_learned_field_on_every_step_after_the_first():
    from ogm_infer.advection import ConstantVelocity
    from ogm_models.losses import LossConfig
    from ogm_models.batch_loss import segment_loss

    torch.manual_seed(0)
    plain = build_model(tiny("diff2", "diff")).eval()
    model = build_model(tiny("diff2", "diff", compensation_prior="constant_velocity")).eval()
    model.load_state_dict(plain.state_dict())
    learned: list[torch.Tensor] = []
    model.diff_learner.register_forward_hook(lambda m, a, out: learned.append(out[0][:, 0].clone()))
    grids = moving_box(t=8)
    with torch.no_grad():
        out = rollout(model, grids)
    tau_i, steps = model.config.tau_i, grids.shape[1] - 1
    for j in range(steps):
        for i in range(len(grids)):
            if j == 0:
                want = np.zeros(grids.shape[-2:], np.float32)
            elif j < tau_i:   # observed: the step's input moved one frame by its own last flow
                want = ConstantVelocity(grids[i, j].numpy(), grids[i, j - 1].numpy()).delta(0)
            else:             # fed back: from the last observed pair
                want = ConstantVelocity(grids[i, tau_i - 1].numpy(),
                                        grids[i, tau_i - 2].numpy()).delta(j + 1 - tau_i)
            np.testing.assert_allclose(out.prior[i, j].numpy(), want, atol=1e-6)
            np.testing.assert_allclose(out.compensation[i, j].numpy(),
                                       np.clip(learned[j][i].numpy() + want, -1, 1), atol=1e-6)
    assert float(out.prior[:, 1:].abs().sum()) > 0
    # The L2 term is the learner's share: the prior alone costs nothing.
    terms = segment_loss(out, grids, torch.ones_like(grids), LossConfig(l2_weight=1.0), tau_i)
    share = (out.compensation - out.prior).square().mean()
    torch.testing.assert_close(terms.l2, share)
    with pytest.raises(ConfigError, match="compensation_prior"):
        tiny("ed", "diff", compensation_prior="constant_velocity")
