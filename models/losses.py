"""Training cost (paper Sec. 3, "Training Cost"), with MS-SSIM written out.

* **Class-balanced cross-entropy**, per predicted frame: with ``occ = visible * target`` and
  ``free = visible * (1 - target)``,
  ``ce = 0.5 * (sum(occ * bce) / max(1, sum(occ)) + sum(free * bce) / max(1, sum(free)))``,
  i.e. the mean of the per-class means over visible cells (the visibility matrix multiplies the
  pixel-wise cost, and the normalisation by the number of occupied and free cells stops the
  majority class of free cells from dominating). ``bce`` is the binary cross-entropy of the
  logit, identical to the 2-class softmax cross-entropy of the paper's decoder.
* Diff models add ``l2_weight * mean(compensation ** 2)`` (a mean, not a sum, so the weight does
  not depend on the grid size) and ``msssim_weight * (1 - MS-SSIM(grid + compensation, target))``
  over the whole grid, where ``grid`` is the input of that step.
* Not in the paper, off by default (``difference_weight``): the compensation's own target,
  ``difference_weight * balanced mean((grid + compensation - target) ** 2)`` over cells visible in
  both the step's input and its target, the mean over cells that change (``|target - grid| >
  0.5``) and the mean over cells that do not, averaged. MS-SSIM asks the same of
  ``grid + compensation`` in principle, but its gradient on the 1 % of cells that change is
  small beside what the classifier can absorb (docs/EXPERIMENTS.md, "Why is the paper's
  compensation matrix uniform?"); balancing gives the changed cells half of the term whatever
  their share.
* Not in the paper, off by default (``dynamic_weight``): ``dynamic_weight *`` the class-balanced
  cross-entropy over the **dynamic cells** alone, the cells visible in both the target and the
  step's reference grid whose occupancy differs between them. The reference is the last
  observed grid before the target (the step's input in the init phase, the last observed grid
  in the prediction phase), the definition of ``ogm_evaluation.metrics``'s dynamic
  region. Those cells are about 1 % of the visible ones, so in the whole-grid cross-entropy they
  weigh almost nothing, and a model that repeats what it saw loses little; persistence is
  wrong on every one of them. ``dynamic_enter_share`` is the share of that term given to the
  cells a mover enters (occupied in the target, free in the reference); the rest goes to the
  cells it leaves. At the default 0.5 the two count alike. A model that only clears what moves
  away pays the entering cells' part, so a larger share asks it to place the mover where it goes.

MS-SSIM (Wang, Simoncelli, Bovik 2003): Gaussian window (11 cells, sigma 1.5, "valid"
convolution), ``C1 = (0.01 L)^2``, ``C2 = (0.03 L)^2`` with data range ``L = 1``, contrast-
structure terms at scales 1..M-1 and the full SSIM at scale M, 2x2 average pooling between
scales, the standard exponents (0.0448, 0.2856, 0.3001, 0.2363, 0.1333). Five scales with an
11-cell window need each side at least 11 * 2^4 = 176 cells after flooring; for smaller crops
use fewer scales: ``msssim_scales=None`` picks the most that fit (at most 5) and the first M
exponents are renormalised to sum to 1. Per-scale terms are clamped at a small positive value
before the fractional powers, since the unclamped sum ``grid + compensation`` can give negative
contrast-structure terms, whose fractional power is undefined.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ogm_infer.config_dict import DictConfig, from_dict
from ogm_infer.errors import ConfigError

from .options import option
from .retired import without_retired

MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)
# Removed options that recorded configurations may still carry, at their inert value.
RETIRED = {"msssim_observed_only": False}
_POW_FLOOR = 1e-6


def gaussian_kernel(size: int, sigma: float, dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None) -> Tensor:
    """Normalised 1-D Gaussian, ``(size,)``; the 2-D window is its outer product."""
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2.0
    g = torch.exp(-(x ** 2) / (2.0 * sigma ** 2))
    return g / g.sum()


def gaussian_window(size: int, sigma: float, dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None) -> Tensor:
    """Normalised 2-D Gaussian, ``(1, 1, size, size)``."""
    g = gaussian_kernel(size, sigma, dtype, device)
    return (g[:, None] * g[None, :])[None, None]


def _band(n: int, kernel: Tensor) -> Tensor:
    """``(n - k + 1, n)`` matrix whose row i holds ``kernel`` at columns ``i..i + k - 1``: a valid
    1-D convolution (correlation) as a matrix product."""
    k = kernel.numel()
    m = n - k + 1
    cols = torch.arange(m, device=kernel.device)[:, None] + torch.arange(k, device=kernel.device)
    return torch.zeros(m, n, dtype=kernel.dtype, device=kernel.device).scatter_(
        1, cols, kernel.expand(m, k))


def _blur(images: Tensor, kernel: Tensor) -> Tensor:
    """Valid Gaussian blur of ``(N, 1, H, W)`` images as two matrix products with banded matrices
    (column pass, row pass): the same sums as a 2-D convolution with the separable window. As
    convolutions, oneDNN ran these one-channel 11-tap filters (and their backward) at a small
    fraction of its matrix speed: half of a reduced-scale Diff.2 Ext2 training step."""
    rows, cols = images.shape[-2:]
    return _band(rows, kernel) @ images @ _band(cols, kernel).T


def ssim_terms(x: Tensor, y: Tensor, kernel: Tensor, data_range: float = 1.0) -> tuple[Tensor, Tensor]:
    """Mean SSIM and mean contrast-structure over the valid windows, per image: ``(N,)`` each
    for ``(N, 1, H, W)`` inputs; ``kernel`` is the 1-D Gaussian (:func:`gaussian_kernel`)."""
    c1 = (0.01 * data_range) ** 2
    c2 = (0.03 * data_range) ** 2
    n = x.shape[0]
    # One blur call for all five local statistics.
    mu_x, mu_y, exx, eyy, exy = _blur(torch.cat([x, y, x * x, y * y, x * y]), kernel).split(n)
    sxx = exx - mu_x ** 2
    syy = eyy - mu_y ** 2
    sxy = exy - mu_x * mu_y
    cs = (2.0 * sxy + c2) / (sxx + syy + c2)
    lum = (2.0 * mu_x * mu_y + c1) / (mu_x ** 2 + mu_y ** 2 + c1)
    return (lum * cs).mean(dim=(1, 2, 3)), cs.mean(dim=(1, 2, 3))


def max_scales(rows: int, cols: int, window: int = 11, limit: int = 5) -> int:
    """The most MS-SSIM scales (at most ``limit``) whose coarsest image still holds a window."""
    s = 0
    while s < limit and min(rows, cols) >= window:
        s += 1
        rows, cols = rows // 2, cols // 2
    return s


def ssim(x: Tensor, y: Tensor, window: int = 11, sigma: float = 1.5,
         data_range: float = 1.0) -> Tensor:
    """Mean SSIM per image, ``(N,)`` for ``(N, 1, H, W)``."""
    return ms_ssim(x, y, scales=1, window=window, sigma=sigma, data_range=data_range)


def ms_ssim(x: Tensor, y: Tensor, scales: int | None = 5, window: int = 11, sigma: float = 1.5,
            data_range: float = 1.0) -> Tensor:
    """Multi-scale SSIM per image, ``(N,)`` for ``(N, 1, H, W)`` (see the module docstring)."""
    if x.shape != y.shape or x.ndim != 4 or x.shape[1] != 1:
        raise ValueError(f"ms_ssim needs two (N, 1, H, W) tensors of one shape, got "
                         f"{tuple(x.shape)} and {tuple(y.shape)}")
    rows, cols = x.shape[-2:]
    fit = max_scales(rows, cols, window)
    if scales is None:
        scales = fit
    if not 1 <= scales <= len(MS_SSIM_WEIGHTS):
        raise ValueError(f"MS-SSIM scales must be 1..{len(MS_SSIM_WEIGHTS)}, got {scales}")
    if scales > fit:
        raise ValueError(f"{scales}-scale MS-SSIM with a {window}-cell window needs sides of at "
                         f"least {window * 2 ** (scales - 1)}, got {rows}x{cols} (use at most "
                         f"{fit} scales)")
    w = torch.tensor(MS_SSIM_WEIGHTS[:scales], dtype=x.dtype, device=x.device)
    w = w / w.sum()
    win = gaussian_kernel(window, sigma, x.dtype, x.device)
    result = torch.ones(x.shape[0], dtype=x.dtype, device=x.device)
    for s in range(scales):
        full, cs = ssim_terms(x, y, win, data_range)
        term = full if s == scales - 1 else cs
        result = result * term.clamp(min=_POW_FLOOR) ** w[s]
        if s < scales - 1:
            x = F.avg_pool2d(x, 2)
            y = F.avg_pool2d(y, 2)
    return result


def balanced_bce(logits: Tensor, target: Tensor, visible: Tensor,
                 occupied_share: float = 0.5) -> Tensor:
    """Class-balanced, visibility-masked BCE averaged over frames (``(..., H, W)`` inputs): the
    mean over occupied cells weighs ``occupied_share``, the mean over free cells the rest."""
    bce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    occ = visible * target
    free = visible * (1.0 - target)
    occ_term = (bce * occ).sum(dim=(-2, -1)) / occ.sum(dim=(-2, -1)).clamp(min=1.0)
    free_term = (bce * free).sum(dim=(-2, -1)) / free.sum(dim=(-2, -1)).clamp(min=1.0)
    return (occupied_share * occ_term + (1.0 - occupied_share) * free_term).mean()


@dataclass(frozen=True)
class LossConfig(DictConfig):
    """Weights of the cost's terms (the module docstring defines each)."""

    l2_weight: float = option(0.1, help="weight of a Diff model's L2 term on its compensation")
    msssim_weight: float = option(1.0, help="weight of a Diff model's 1 - MS-SSIM term")
    msssim_scales: int | None = option(None, help="MS-SSIM scales, 1..5 (default: as many as "
                                                  "the crop allows)")
    msssim_window: int = option(11, help="MS-SSIM's Gaussian window, cells (odd)")
    difference_weight: float = option(
        0.0, help="weight of the compensation's balanced difference target (not in the paper)")
    dynamic_weight: float = option(
        0.0, help="weight of the class-balanced cross-entropy over the dynamic cells, those "
                  "whose occupancy differs from the last observed grid (not in the paper)")
    dynamic_enter_share: float = option(
        0.5, help="share of the dynamic-cell term given to the cells a mover enters, the rest "
                  "to those it leaves")

    def __post_init__(self) -> None:
        if min(self.l2_weight, self.msssim_weight, self.difference_weight,
               self.dynamic_weight) < 0:
            raise ConfigError(f"loss weights must be non-negative, got {self}")
        if not 0.0 <= self.dynamic_enter_share <= 1.0:
            raise ConfigError(f"dynamic_enter_share must be in [0, 1], got {self.dynamic_enter_share}")
        if self.msssim_scales is not None and not 1 <= self.msssim_scales <= 5:
            raise ConfigError(f"msssim_scales must be 1..5 or null, got {self.msssim_scales}")
        if self.msssim_window <= 0 or self.msssim_window % 2 == 0:
            raise ConfigError(f"msssim_window must be a positive odd number, got {self.msssim_window}")

    @classmethod
    def from_dict(cls, d: Any) -> LossConfig:
        return from_dict(cls, without_retired(d, RETIRED, cls.__name__))


@dataclass
class LossTerms:
    total: Tensor
    ce: Tensor
    l2: Tensor | None
    msssim: Tensor | None   # the MS-SSIM value (the cost term is 1 - msssim)
    difference: Tensor | None = None
    dynamic: Tensor | None = None

    def as_floats(self) -> dict[str, float]:
        return {k: float(v.detach()) for k, v in (("loss", self.total), ("ce", self.ce),
                                                   ("l2", self.l2), ("msssim", self.msssim),
                                                   ("difference", self.difference),
                                                   ("dynamic", self.dynamic))
                if v is not None}


def difference_term(inputs: Tensor, compensation: Tensor, target: Tensor, both_visible: Tensor) -> Tensor:
    """Balanced squared error of ``inputs + compensation`` against ``target`` on ``both_visible``
    cells: the mean over changed cells (``|target - inputs| > 0.5``) and the mean over unchanged
    ones, averaged per frame, then over frames (all ``(..., H, W)``)."""
    err = (inputs + compensation - target).square()
    changed = both_visible * ((target - inputs).abs() > 0.5).to(err.dtype)
    unchanged = both_visible - changed
    ch = (err * changed).sum(dim=(-2, -1)) / changed.sum(dim=(-2, -1)).clamp(min=1.0)
    un = (err * unchanged).sum(dim=(-2, -1)) / unchanged.sum(dim=(-2, -1)).clamp(min=1.0)
    return (0.5 * (ch + un)).mean()


def dynamic_cells(target: Tensor, visible: Tensor, reference: Tensor,
                  reference_visible: Tensor) -> Tensor:
    """1.0 on the cells visible in both grids whose occupancy differs, else 0.0: the torch twin
    of ``ogm_evaluation.metrics.dynamic_mask``, so that training and scoring agree."""
    changed = (target > 0.5) != (reference > 0.5)
    return visible * reference_visible * changed.to(visible.dtype)


def ogm_loss(logits: Tensor, target: Tensor, visible: Tensor, inputs: Tensor | None = None,
             compensation: Tensor | None = None, config: LossConfig = LossConfig(),
             input_visible: Tensor | None = None, reference: Tensor | None = None, reference_visible: Tensor | None = None,
             prior: Tensor | None = None) -> LossTerms:
    """The paper's cost for one rollout: ``logits``, ``target``, ``visible`` (and for Diff
    models ``inputs``, ``compensation``; with ``difference_weight``, ``input_visible``, the
    visibility of each step's input frame; with ``dynamic_weight``, ``reference`` and
    ``reference_visible``, each step's last observed grid) all ``(N, S, H, W)``, step ``j``
    predicting ``target[:, j]``. ``prior``: the compensation prior inside ``compensation``
    (``ModelConfig.compensation_prior``); the L2 term then covers the learner's share alone."""
    if not (logits.shape == target.shape == visible.shape):
        raise ValueError(f"logits {tuple(logits.shape)}, target {tuple(target.shape)} and visible "
                         f"{tuple(visible.shape)} must have one shape")
    ce = balanced_bce(logits, target, visible)
    dynamic = None
    if config.dynamic_weight > 0:
        if (reference is None or reference_visible is None or reference.shape != target.shape
                or reference_visible.shape != target.shape):
            raise ValueError("the dynamic-cell term needs reference and reference_visible "
                             "shaped like the target")
        dynamic = balanced_bce(logits, target,
                               dynamic_cells(target, visible, reference, reference_visible),
                               occupied_share=config.dynamic_enter_share)
    extra = 0.0 if dynamic is None else config.dynamic_weight * dynamic
    if compensation is None:
        return LossTerms(ce + extra, ce, None, None, dynamic=dynamic)
    if inputs is None or inputs.shape != compensation.shape or compensation.shape != target.shape:
        raise ValueError("Diff losses need inputs and compensation shaped like the target")
    # The L2 term keeps the learner's own field small, not a prior it is handed.
    l2 = (compensation if prior is None else compensation - prior).square().mean()
    shown = inputs + compensation
    n, s, h, w = target.shape
    value = ms_ssim(shown.reshape(n * s, 1, h, w), target.reshape(n * s, 1, h, w),
                    scales=config.msssim_scales, window=config.msssim_window).mean()
    total = ce + extra + config.l2_weight * l2 + config.msssim_weight * (1.0 - value)
    difference = None
    if config.difference_weight > 0:
        if input_visible is None or input_visible.shape != target.shape:
            raise ValueError("the difference term needs input_visible shaped like the target")
        difference = difference_term(inputs, compensation, target, input_visible * visible)
        total = total + config.difference_weight * difference
    return LossTerms(total, ce, l2, value, difference, dynamic)
