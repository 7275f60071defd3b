"""Losses: MS-SSIM against known values and a direct SSIM formula; the balanced cross-entropy."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from ogm_models.config import ConfigError
from ogm_models.losses import (MS_SSIM_WEIGHTS, LossConfig, balanced_bce, max_scales, ms_ssim,
                               ogm_loss, ssim)

C1, C2 = 0.01 ** 2, 0.03 ** 2


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def gauss(size=11, sigma=1.5):
    x = np.arange(size) - (size - 1) / 2
    g = np.exp(-x ** 2 / (2 * sigma ** 2))
    g /= g.sum()
    return np.outer(g, g)


def direct_terms(a: np.ndarray, b: np.ndarray, size=11):
    """SSIM and cs written out window by window (float64 loops)."""
    w = gauss(size)
    ss, cs = [], []
    for i in range(a.shape[0] - size + 1):
        for j in range(a.shape[1] - size + 1):
            pa, pb = a[i:i + size, j:j + size], b[i:i + size, j:j + size]
            ma, mb = (w * pa).sum(), (w * pb).sum()
            va = (w * (pa - ma) ** 2).sum()
            vb = (w * (pb - mb) ** 2).sum()
            cov = (w * (pa - ma) * (pb - mb)).sum()
            c = (2 * cov + C2) / (va + vb + C2)
            ss.append((2 * ma * mb + C1) / (ma ** 2 + mb ** 2 + C1) * c)
            cs.append(c)
    return float(np.mean(ss)), float(np.mean(cs))


def t(a):
    return torch.from_numpy(np.asarray(a, dtype=np.float64))[None, None]


def test_identical_images_score_one():
    x = torch.rand(3, 1, 180, 176, dtype=torch.float64)
    assert torch.allclose(ms_ssim(x, x), torch.ones(3, dtype=torch.float64))
    assert torch.allclose(ssim(x, x), torch.ones(3, dtype=torch.float64))


def test_ssim_matches_direct_formula():
    rng = np.random.default_rng(0)
    a = rng.random((20, 17))
    b = np.clip(a + 0.3 * rng.standard_normal(a.shape), 0, 1)
    expected, _ = direct_terms(a, b)
    assert float(ssim(t(a), t(b))) == pytest.approx(expected, rel=1e-9)
    assert 0.0 < expected < 0.95


def test_two_scale_ms_ssim_matches_direct_formula():
    rng = np.random.default_rng(1)
    a = (rng.random((24, 26)) > 0.7).astype(float)
    b = np.clip(a + 0.4 * rng.standard_normal(a.shape), 0, 1)
    _, cs1 = direct_terms(a, b)
    pool = lambda z: z[:24, :26].reshape(12, 2, 13, 2).mean(axis=(1, 3))
    s2, _ = direct_terms(pool(a), pool(b))
    w = np.array(MS_SSIM_WEIGHTS[:2]) / sum(MS_SSIM_WEIGHTS[:2])
    assert cs1 > 0 and s2 > 0
    expected = cs1 ** w[0] * s2 ** w[1]
    assert float(ms_ssim(t(a), t(b), scales=2)) == pytest.approx(expected, rel=1e-9)


def test_constant_images_closed_form():
    # sigma = 0 everywhere, so cs = 1 at every scale and MS-SSIM = luminance ** w_last.
    a, b = 0.2, 0.6
    lum = (2 * a * b + C1) / (a * a + b * b + C1)
    x = torch.full((1, 1, 176, 176), a, dtype=torch.float64)
    y = torch.full((1, 1, 176, 176), b, dtype=torch.float64)
    assert float(ms_ssim(x, y)) == pytest.approx(lum ** (MS_SSIM_WEIGHTS[-1] / sum(MS_SSIM_WEIGHTS)))
    assert float(ssim(x, y)) == pytest.approx(lum)


def test_scales_need_large_enough_images():
    assert max_scales(176, 176) == 5
    assert max_scales(160, 256) == 4      # the paper's 5 scales need sides over 160
    assert max_scales(64, 64) == 3
    x = torch.rand(1, 1, 64, 64)
    with pytest.raises(ValueError, match="at least 176"):
        ms_ssim(x, x, scales=5)
    y = torch.rand(1, 1, 64, 64)
    assert torch.allclose(ms_ssim(x, y, scales=None), ms_ssim(x, y, scales=3))


def test_ms_ssim_gradient_is_finite_for_out_of_range_inputs():
    x = (torch.rand(2, 1, 48, 48) * 3 - 1).requires_grad_()  # like grid + compensation
    y = (torch.rand(2, 1, 48, 48) > 0.5).float()
    ms_ssim(x, y, scales=None).sum().backward()
    assert torch.isfinite(x.grad).all()


def test_balanced_bce_by_hand():
    logits = torch.tensor([[[2.0, -1.0], [0.5, 3.0]]])
    target = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    visible = torch.tensor([[[1.0, 1.0], [1.0, 0.0]]])  # the last cell is hidden
    sp = lambda z: math.log1p(math.exp(z))                # softplus
    occ = sp(-2.0)                                      # one occupied cell
    free = (sp(-1.0) + sp(0.5)) / 2                     # two visible free cells
    assert float(balanced_bce(logits, target, visible)) == pytest.approx(0.5 * (occ + free), rel=1e-6)
    # Invisible cells never count; an all-free frame has no occupied term.
    assert float(balanced_bce(logits, torch.zeros_like(target), torch.zeros_like(visible))) == 0.0


def test_balancing_weights_the_rare_class_up():
    target = torch.zeros(1, 1, 32, 32)
    target[..., 0, 0] = 1.0
    visible = torch.ones_like(target)
    miss_occ = torch.full_like(target, -3.0)            # everything predicted free
    uniform = torch.nn.functional.binary_cross_entropy_with_logits(miss_occ, target)
    assert float(balanced_bce(miss_occ, target, visible)) > 10 * float(uniform)


def test_ogm_loss_terms():
    torch.manual_seed(0)
    target = (torch.rand(2, 3, 32, 32) > 0.8).float()
    visible = torch.ones_like(target)
    logits = torch.randn_like(target)
    plain = ogm_loss(logits, target, visible)
    assert plain.l2 is None and plain.msssim is None and torch.equal(plain.total, plain.ce)
    comp = torch.zeros_like(target)
    cfg = LossConfig(l2_weight=0.5, msssim_weight=2.0)
    perfect = ogm_loss(logits, target, visible, inputs=target, compensation=comp, config=cfg)
    assert float(perfect.msssim) == pytest.approx(1.0) and float(perfect.l2) == 0.0
    assert float(perfect.total) == pytest.approx(float(plain.ce))
    comp = torch.full_like(target, 0.5)
    off = ogm_loss(logits, target, visible, inputs=target, compensation=comp, config=cfg)
    assert float(off.l2) == pytest.approx(0.25)
    assert float(off.total) == pytest.approx(float(off.ce) + 0.5 * 0.25 + 2.0 * (1 - float(off.msssim)))
    with pytest.raises(ConfigError):
        LossConfig(msssim_scales=6)
    assert LossConfig.from_dict(cfg.to_dict()) == cfg


def test_difference_term_balances_changed_and_unchanged_cells():
    from ogm_models.losses import difference_term
    inputs = torch.zeros(1, 1, 32, 32)
    target = torch.zeros(1, 1, 32, 32)
    target[..., 0, 0] = 1.0                      # one cell changes, 1023 do not
    both = torch.ones_like(target)
    zero = torch.zeros_like(target)
    # No compensation: the one changed cell is wholly wrong, so half the term is 1.
    assert float(difference_term(inputs, zero, target, both)) == pytest.approx(0.5)
    # The paper's field (target - input) scores 0; a uniform field cannot do well on both halves.
    assert float(difference_term(inputs, target - inputs, target, both)) == 0.0
    uniform = torch.full_like(target, 0.5)
    assert float(difference_term(inputs, uniform, target, both)) == pytest.approx(0.25)
    # Cells not visible in both frames do not count.
    hidden = both.clone()
    hidden[..., 0, 0] = 0.0
    assert float(difference_term(inputs, zero, target, hidden)) == 0.0
    cfg = LossConfig(difference_weight=2.0)
    logits = torch.zeros_like(target)
    terms = ogm_loss(logits, target, both, inputs=inputs, compensation=zero, config=cfg,
                     input_visible=both)
    assert float(terms.difference) == pytest.approx(0.5)
    no_diff = ogm_loss(logits, target, both, inputs=inputs, compensation=zero,
                       config=LossConfig())
    assert float(terms.total) == pytest.approx(float(no_diff.total) + 2.0 * 0.5)
    with pytest.raises(ValueError, match="input_visible"):
        ogm_loss(logits, target, both, inputs=inputs, compensation=zero, config=cfg)


def test_dynamic_term_scores_only_cells_that_change_from_the_reference():
    from ogm_models.losses import dynamic_cells
    reference = torch.zeros(1, 2, 16, 16)
    reference[..., 4, 4] = 1.0                   # left by its occupant in the target
    target = torch.zeros_like(reference)
    target[..., 4, 5] = 1.0                      # entered
    visible = torch.ones_like(target)
    mask = dynamic_cells(target, visible, reference, visible)
    assert mask.sum() == 4 and mask[0, 0, 4, 4] == 1 and mask[0, 0, 4, 5] == 1
    # Persistence (the reference, as near-certain logits) is wrong on both classes of dynamic
    # cell; the whole-grid cross-entropy barely sees them, the dynamic term is all about them.
    persistence = 12.0 * (2 * reference - 1)
    cfg = LossConfig(dynamic_weight=1.0)
    terms = ogm_loss(persistence, target, visible, config=cfg, reference=reference,
                     reference_visible=visible)
    assert float(terms.dynamic) == pytest.approx(12.0, rel=1e-3)
    assert float(terms.total) == pytest.approx(float(terms.ce) + float(terms.dynamic))
    right = ogm_loss(12.0 * (2 * target - 1), target, visible, config=cfg, reference=reference,
                     reference_visible=visible)
    assert float(right.dynamic) < 1e-4
    # A cell hidden in the reference is not dynamic; no reference, no term.
    hidden = visible.clone()
    hidden[..., 4, 4] = 0.0
    assert dynamic_cells(target, visible, reference, hidden).sum() == 2
    with pytest.raises(ValueError, match="reference"):
        ogm_loss(persistence, target, visible, config=cfg)
    # The Diff models' cost adds it the same way.
    diff = ogm_loss(persistence, target, visible, inputs=reference,
                    compensation=torch.zeros_like(target), config=cfg, reference=reference,
                    reference_visible=visible)
    plain = ogm_loss(persistence, target, visible, inputs=reference,
                     compensation=torch.zeros_like(target))
    assert float(diff.total) == pytest.approx(float(plain.total) + float(diff.dynamic))


def test_dynamic_enter_share_weighs_the_cells_a_mover_enters():
    reference = torch.zeros(1, 2, 16, 16)
    reference[..., 4, 4] = 1.0                   # left
    target = torch.zeros_like(reference)
    target[..., 4, 5] = 1.0                      # entered
    visible = torch.ones_like(target)
    # A model that clears what moves away and does not place it where it goes: right on the
    # cell left, persistence on the cell entered.
    clears_only = torch.full_like(target, -12.0)
    wrong_on_entered = 12.0
    def term(share):
        cfg = LossConfig(dynamic_weight=1.0, dynamic_enter_share=share)
        return float(ogm_loss(clears_only, target, visible, config=cfg, reference=reference,
                              reference_visible=visible).dynamic)
    assert term(0.5) == pytest.approx(0.5 * wrong_on_entered, rel=1e-3)
    assert term(0.8) == pytest.approx(0.8 * wrong_on_entered, rel=1e-3)
    assert term(0.0) < 1e-4
    with pytest.raises(ConfigError, match="dynamic_enter_share"):
        LossConfig(dynamic_enter_share=1.5)
