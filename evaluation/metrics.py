"""Accuracy and calibration metrics of OGM predictions (the measures of the paper's Table 2).

numpy and OpenCV only: the runtime and the service use this module too.

Definitions
-----------
A segment holds frames ``1..T`` (``T = 20``) in the frame of ``t0`` (frame ``tau_I = 10``, index
``t0_index = 9``). A prediction is a stack of occupancy probabilities ``p`` for target frames
``2..T`` (a whole rollout, ``T - 1`` grids) or ``t0 + 1..T`` (a forecast, ``tau_P`` grids). For a
target frame ``k`` let ``o_k`` be its occupancy (``ogm``), ``v_k`` its visibility and
``t_k = o_k & v_k`` (the model input encoding: unknown cells count as free).

* **Thresholding.** A cell is predicted occupied when ``p >= 0.5`` (the step function ``u`` of
  the paper's eq. 8 applied to ``p - 0.5``).
* **Regions** (the cells a measure is taken over, per target frame ``k``):
  ``all`` = ``v_k``, the visible target cells ("Whole OGM");
  ``objects`` = ``v_k & objects_k`` when the segment has ``objects`` masks ("Objects only";
  segments without masks contribute no cells);
  ``dynamic`` = ``v_k & v_r & (o_k != o_r)``, the label-free measure for real drives, where
  ``r = min(k - 1, t0)`` is the last grid observed before frame ``k`` was predicted. On the
  prediction frames ``k > t0`` that is the last observed grid ``t0`` (frame 10); on the
  init-phase frames it is the previous frame. Persistence is wrong on every dynamic cell by
  construction, so this region isolates exactly what a static-world predictor cannot do.
* **%TP** = ``100 TP / (TP + FN)`` and **%TN** = ``100 TN / (TN + FP)``, the confusion counts taken
  over the region's cells with ``t_k`` as the truth.
* **S100** = ``100 x`` the mean of the SSIM map over the region's cells. The SSIM map is computed
  once per frame between the thresholded prediction ``(p >= 0.5) & v_k`` and ``t_k`` (like %TP
  and %TN it scores the predicted grid; how good the probabilities themselves are is what NLL,
  Brier and the reliability diagram measure; invisible cells set to 0 in both images so they
  agree there) with the standard constants of Wang et al. 2004:
  Gaussian window 11 x 11, sigma 1.5, ``C1 = (0.01 L)^2``, ``C2 = (0.03 L)^2``, data range
  ``L = 1``; local statistics use reflected borders (``cv2.BORDER_REFLECT``, scipy's "reflect") so
  the map covers every cell. Unlike the paper, which masks both images with the tracklet boxes and
  averages SSIM over the whole image, object (and dynamic) S100 averages the map over the region's
  cells only, which does not reward the empty background.
* **NLL** = mean over the region's cells of ``-[t log p + (1 - t) log(1 - p)]`` in nats, ``p``
  clipped to ``[1e-6, 1 - 1e-6]`` (hard 0/1 baselines get a finite ``13.8`` nats per wrong cell).
  **Brier** = mean of ``(p - t)^2``. **Reliability**: 10 equal-width bins of ``p`` (the last one
  closed), per bin the cell count, mean ``p`` and observed frequency of ``t``; **ECE** =
  ``sum_b (n_b / N) |mean p_b - freq_b|``.
* **Compensation measure** (Diff models; the paper's claim that the compensation matrix marks
  what moves, its Figure 7). Over init-phase steps ``k`` (input ``x_k`` the observed grid of frame
  ``k``, target frame ``k + 1``, both known), take the cells visible in both frames; a cell is
  *changed* when its occupancy differs between them, *unchanged* otherwise. ``ratio`` = mean
  ``|compensation|`` on changed cells / mean ``|compensation|`` on unchanged cells, reported with
  ``changed_mean`` (the numerator) so that a near-zero field cannot score well. A uniform field
  gives 1; a field that is zero on static cells and a signed pair on movers gives a large ratio.
  Pooled like every other measure (sums of ``|compensation|`` and cell counts over steps and
  segments), with the same bootstrap over segments.
* **Horizons.** "Whole sequence" = target frames ``2..T`` (19 frames, init-phase and prediction);
  "prediction sequence" = frames ``t0 + 1..T`` (11..20, the ``tau_P`` predicted frames).

Pooling
-------
Counts are pooled: every measure is a ratio of sums over all frames of the horizon and all
segments (``TP``, ``FN``, SSIM-map sums, cell counts, ...), so each cell weighs the same. A mean of
per-segment rates was rejected because a segment with a handful of occupied object or dynamic
cells (or none: the rate is undefined) would weigh as much as a busy one.

Confidence intervals: percentile bootstrap over segments (cells of one segment are strongly
correlated, segments are the independent samples). Each of ``B = 1000`` resamples draws segments
with replacement (``numpy.random.default_rng(seed=0)``), sums their counts and recomputes every
measure; the interval is the 2.5 and 97.5 percentiles. Resamples in which a measure is undefined
(no cells of its kind) are left out of that measure's percentiles. All measures share the same
resamples.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import cv2
import numpy as np

from ogm_infer.config_dict import DictConfig
from ogm_infer.errors import InputError
FIELDS = ("tp", "fn", "tn", "fp", "cells", "ssim_sum", "nll_sum", "brier_sum")
REGIONS = ("all", "objects", "dynamic")
HORIZONS = ("whole", "prediction")
MEASURES = ("tp", "tn", "s100", "nll", "brier", "ece")
# Per horizon, from the measures above: the whole grid's TP + TN + S100 (the one-region share of
# the paper's Ord. sum) and the dynamic cells' balanced accuracy (TP + TN) / 2, which unlike
# %TP or %TN alone cannot be won by calling every changing cell occupied (or free).
DERIVED = ("sum_all", "dynamic_balanced")
_F = {name: i for i, name in enumerate(FIELDS)}


class MetricsInputError(InputError):
    """A prediction or segment that the metrics cannot be computed on (shape, range, keys)."""


@dataclass(frozen=True)
class MetricsConfig(DictConfig):
    """Every constant of the measures (defaults are the definitions in the module docstring)."""

    threshold: float = 0.5
    ssim_window: int = 11
    ssim_sigma: float = 1.5
    ssim_k1: float = 0.01
    ssim_k2: float = 0.03
    data_range: float = 1.0
    prob_eps: float = 1e-6
    reliability_bins: int = 10
    bootstrap_resamples: int = 1000
    confidence: float = 0.95
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.threshold < 1.0:
            raise ValueError(f"threshold must lie in (0, 1), got {self.threshold}")
        if self.ssim_window < 1 or self.ssim_window % 2 == 0:
            raise ValueError(f"ssim_window must be a positive odd number, got {self.ssim_window}")
        if not self.ssim_sigma > 0 or not self.data_range > 0:
            raise ValueError("ssim_sigma and data_range must be positive")
        if not 0.0 < self.prob_eps < 0.5:
            raise ValueError(f"prob_eps must lie in (0, 0.5), got {self.prob_eps}")
        if self.reliability_bins < 1 or self.bootstrap_resamples < 1:
            raise ValueError("reliability_bins and bootstrap_resamples must be at least 1")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence must lie in (0, 1), got {self.confidence}")

# --- per-cell building blocks ----------------------------------------------------------------


def ssim_map(x: np.ndarray, y: np.ndarray, config: MetricsConfig = MetricsConfig()) -> np.ndarray:
    """SSIM of two ``(H, W)`` images at every cell (float64), Gaussian-weighted local statistics."""
    if x.shape != y.shape or x.ndim != 2:
        raise MetricsInputError(f"ssim_map needs two (H, W) images of one shape, got {x.shape} and {y.shape}")
    x = x.astype(np.float64)
    y = y.astype(np.float64)
    w = config.ssim_window

    def blur(a: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(a, (w, w), config.ssim_sigma, sigmaY=config.ssim_sigma,
                                borderType=cv2.BORDER_REFLECT)

    mx, my = blur(x), blur(y)
    sxx = blur(x * x) - mx * mx
    syy = blur(y * y) - my * my
    sxy = blur(x * y) - mx * my
    c1 = (config.ssim_k1 * config.data_range) ** 2
    c2 = (config.ssim_k2 * config.data_range) ** 2
    return ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))


def dynamic_mask(target_occ: np.ndarray, target_vis: np.ndarray,
                 ref_occ: np.ndarray, ref_vis: np.ndarray) -> np.ndarray:
    """Cells visible in both grids whose occupancy differs between them."""
    return target_vis & ref_vis & (target_occ.astype(bool) != ref_occ.astype(bool))


def confusion_counts(pred_occ: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> tuple[int, int, int, int]:
    """``(TP, FN, TN, FP)`` of boolean predictions against boolean truth over ``mask`` cells."""
    p = pred_occ[mask]
    t = truth[mask]
    tp = int(np.count_nonzero(p & t))
    fn = int(np.count_nonzero(~p & t))
    tn = int(np.count_nonzero(~p & ~t))
    fp = int(np.count_nonzero(p & ~t))
    return tp, fn, tn, fp


def log_loss(p: np.ndarray, t: np.ndarray, eps: float) -> np.ndarray:
    """Per-cell negative log-likelihood (nats) of the truth ``t`` under probabilities ``p``."""
    q = np.clip(p.astype(np.float64), eps, 1.0 - eps)
    return -np.where(t, np.log(q), np.log1p(-q))


def reliability_counts(p: np.ndarray, t: np.ndarray, bins: int) -> np.ndarray:
    """``(bins, 3)``: per probability bin the cell count, sum of ``p`` and sum of ``t``."""
    p = p.astype(np.float64).ravel()
    t = t.astype(np.float64).ravel()
    idx = np.minimum((p * bins).astype(np.int64), bins - 1)
    return np.stack([np.bincount(idx, minlength=bins).astype(np.float64),
                     np.bincount(idx, weights=p, minlength=bins),
                     np.bincount(idx, weights=t, minlength=bins)], axis=1)


# --- one segment ------------------------------------------------------------------------------

@dataclass(frozen=True)
class SegmentCounts:
    """Sufficient statistics of one segment's prediction, from which every measure is pooled.

    ``counts[f, r]`` holds :data:`FIELDS` for target frame ``frames[f]`` (1-based) and region
    :data:`REGIONS` ``[r]``; ``reliability[f, r]`` the ``(bins, 3)`` reliability counts.
    """

    frames: np.ndarray
    t0_frame: int
    num_frames: int
    has_objects: bool
    counts: np.ndarray
    reliability: np.ndarray

    def horizon_frames(self, horizon: str) -> np.ndarray:
        """Boolean selector over ``frames`` for ``horizon`` ("whole" or "prediction")."""
        if horizon == "whole":
            if self.frames[0] != 2 or self.frames[-1] != self.num_frames:
                raise MetricsInputError(
                    f"the whole-sequence horizon needs target frames 2..{self.num_frames}, "
                    f"these counts cover {self.frames[0]}..{self.frames[-1]}")
            return np.ones(len(self.frames), dtype=bool)
        if horizon == "prediction":
            return self.frames > self.t0_frame
        raise MetricsInputError(f"unknown horizon {horizon!r}; expected one of {HORIZONS}")

    def horizons(self) -> tuple[str, ...]:
        return HORIZONS if self.frames[0] == 2 else ("prediction",)


def _field(segment: Any, name: str) -> Any:
    if isinstance(segment, Mapping) or hasattr(segment, "files"):
        return segment[name] if name in segment else None
    return getattr(segment, name, None)


def segment_arrays(segment: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, int]:
    """``(ogm bool, visible bool, objects bool | None, t0_index)`` of a segment given as a mapping
    (``dict``, ``np.load`` result of a segment ``.npz``) or an object with those attributes."""
    ogm, visible = _field(segment, "ogm"), _field(segment, "visible")
    if ogm is None or visible is None:
        raise MetricsInputError("a segment needs 'ogm' and 'visible' arrays")
    ogm, visible = np.asarray(ogm), np.asarray(visible)
    if ogm.ndim != 3 or visible.shape != ogm.shape:
        raise MetricsInputError(f"segment ogm {ogm.shape} and visible {visible.shape} must be one (T, H, W) shape")
    objects = _field(segment, "objects")
    if objects is not None:
        objects = np.asarray(objects).astype(bool)
        if objects.shape != ogm.shape:
            raise MetricsInputError(f"segment objects {objects.shape} does not match ogm {ogm.shape}")
    t0 = _field(segment, "t0_index")
    t0_index = int(np.asarray(t0)) if t0 is not None else 9
    if not 0 <= t0_index < ogm.shape[0] - 1:
        raise MetricsInputError(f"t0_index {t0_index} is outside a {ogm.shape[0]}-frame segment")
    return ogm.astype(bool), visible.astype(bool), objects, t0_index


def evaluate_predictions(probs: np.ndarray, segment: Any, config: MetricsConfig = MetricsConfig(),
                         start_frame: int | None = None) -> SegmentCounts:
    """Counts of one segment's prediction (see the module docstring for every definition).

    ``probs``: ``(F, H, W)`` occupancy probabilities for target frames ``start_frame..T``.
    Without ``start_frame`` the length decides: ``T - 1`` grids are a rollout (frames 2..T),
    ``T - t0_index - 1`` grids a forecast (frames ``t0 + 1..T``).
    """
    ogm, visible, objects, t0_index = segment_arrays(segment)
    T = ogm.shape[0]
    probs = np.asarray(probs)
    if probs.ndim != 3 or probs.shape[1:] != ogm.shape[1:]:
        raise MetricsInputError(f"probs {probs.shape} must be (F, H, W) with the segment's grid {ogm.shape[1:]}")
    if not np.all(np.isfinite(probs)) or probs.min() < 0.0 or probs.max() > 1.0:
        raise MetricsInputError("probs must be finite probabilities in [0, 1]")
    if start_frame is None:
        lengths = {T - 1: 2, T - t0_index - 1: t0_index + 2}
        if len(probs) not in lengths:
            raise MetricsInputError(
                f"{len(probs)} predicted grids: expected {T - 1} (frames 2..{T}) or "
                f"{T - t0_index - 1} (frames {t0_index + 2}..{T}) for a {T}-frame segment")
        start_frame = lengths[len(probs)]
    if not 2 <= start_frame or start_frame + len(probs) - 1 != T:
        raise MetricsInputError(f"{len(probs)} grids from frame {start_frame} do not end at frame {T}")

    frames = np.arange(start_frame, T + 1)
    bins = config.reliability_bins
    counts = np.zeros((len(frames), len(REGIONS), len(FIELDS)))
    reliability = np.zeros((len(frames), len(REGIONS), bins, 3))
    for f, k in enumerate(frames):
        i = k - 1
        r = min(i - 1, t0_index)
        v = visible[i]
        truth = ogm[i] & v
        p = probs[f].astype(np.float64)
        pred = p >= config.threshold
        ssim = ssim_map((pred & v).astype(np.float64), truth.astype(np.float64), config)
        nll = log_loss(p, truth, config.prob_eps)
        sq = (p - truth) ** 2
        masks = (v,
                 v & objects[i] if objects is not None else np.zeros_like(v),
                 dynamic_mask(ogm[i], v, ogm[r], visible[r]))
        for j, m in enumerate(masks):
            counts[f, j, :4] = confusion_counts(pred, truth, m)
            counts[f, j, _F["cells"]] = np.count_nonzero(m)
            counts[f, j, _F["ssim_sum"]] = ssim[m].sum()
            counts[f, j, _F["nll_sum"]] = nll[m].sum()
            counts[f, j, _F["brier_sum"]] = sq[m].sum()
            reliability[f, j] = reliability_counts(p[m], truth[m], bins)
    return SegmentCounts(frames=frames, t0_frame=t0_index + 1, num_frames=T,
                         has_objects=objects is not None, counts=counts, reliability=reliability)


# --- measures from pooled counts ----------------------------------------------------------------

def _ratio(num: np.ndarray, den: np.ndarray, scale: float = 1.0) -> np.ndarray:
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, scale * num / np.where(den > 0, den, 1.0), np.nan)


def measures(counts: np.ndarray, reliability: np.ndarray) -> dict[str, np.ndarray]:
    """Every measure of :data:`MEASURES` from pooled ``counts (..., FIELDS)`` and
    ``reliability (..., bins, 3)``; NaN where a measure has no cells."""
    c = {name: counts[..., i] for i, name in enumerate(FIELDS)}
    n = reliability[..., 0]
    total = n.sum(axis=-1)
    gap = np.abs(_ratio(reliability[..., 1], n) - _ratio(reliability[..., 2], n))
    ece = _ratio(np.where(n > 0, n * gap, 0.0).sum(axis=-1), total)
    return {"tp": _ratio(c["tp"], c["tp"] + c["fn"], 100.0),
            "tn": _ratio(c["tn"], c["tn"] + c["fp"], 100.0),
            "s100": _ratio(c["ssim_sum"], c["cells"], 100.0),
            "nll": _ratio(c["nll_sum"], c["cells"]),
            "brier": _ratio(c["brier_sum"], c["cells"]),
            "ece": ece}


@dataclass(frozen=True)
class Estimate:
    """A pooled point estimate and its percentile bootstrap interval (None when undefined)."""

    value: float | None
    low: float | None
    high: float | None

    def to_dict(self) -> dict[str, float | None]:
        return asdict(self)


def _finite_or_none(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def bootstrap(per_segment: np.ndarray, statistic: Callable[[np.ndarray], np.ndarray],
              config: MetricsConfig = MetricsConfig()) -> list[Estimate]:
    """Point estimates and percentile intervals of ``statistic`` over segments.

    ``per_segment``: ``(S, D)`` additive statistics of each segment. ``statistic`` maps pooled
    sums ``(N, D)`` to ``(N, M)`` measures. Returns ``M`` estimates; the point estimate uses all
    segments once, each resample draws ``S`` segments with replacement.
    """
    per_segment = np.asarray(per_segment, dtype=np.float64)
    if per_segment.ndim != 2 or len(per_segment) == 0:
        raise MetricsInputError(f"bootstrap needs (S >= 1, D) per-segment statistics, got {per_segment.shape}")
    S = len(per_segment)
    rng = np.random.default_rng(config.seed)
    weights = rng.multinomial(S, np.full(S, 1.0 / S), size=config.bootstrap_resamples)
    point = statistic(per_segment.sum(axis=0, keepdims=True))[0]
    resampled = statistic(weights.astype(np.float64) @ per_segment)
    alpha = 100.0 * (1.0 - config.confidence) / 2.0
    out = []
    for m in range(resampled.shape[1]):
        col = resampled[:, m]
        col = col[np.isfinite(col)]
        if len(col) == 0 or not np.isfinite(point[m]):
            out.append(Estimate(_finite_or_none(point[m]), None, None))
            continue
        low, high = np.percentile(col, [alpha, 100.0 - alpha])
        out.append(Estimate(float(point[m]), float(low), float(high)))
    return out


def bootstrap_mean(values: Sequence[float], config: MetricsConfig = MetricsConfig()) -> Estimate:
    """Mean of per-segment values (e.g. milliseconds per frame) with its bootstrap interval."""
    v = np.asarray(values, dtype=np.float64).reshape(-1, 1)
    per_segment = np.concatenate([v, np.ones_like(v)], axis=1)
    return bootstrap(per_segment, lambda s: s[:, :1] / s[:, 1:], config)[0]


def _pooling(segments: Sequence[SegmentCounts]) -> tuple[tuple[str, ...], np.ndarray, int]:
    """The horizons of ``segments``, one row of additive statistics per segment (for each
    horizon, every region's counts then its reliability bins) and the width of one horizon's
    block of that row."""
    if not segments:
        raise MetricsInputError("the measures need at least one segment")
    first = segments[0]
    for s in segments[1:]:
        if not np.array_equal(s.frames, first.frames) or s.t0_frame != first.t0_frame:
            raise MetricsInputError("all segments must cover the same target frames with the same t0")
    horizons = first.horizons()
    blocks = []
    for h in horizons:
        blocks.append(np.stack([s.counts[s.horizon_frames(h)].sum(axis=0).ravel() for s in segments]))
        blocks.append(np.stack([s.reliability[s.horizon_frames(h)].sum(axis=0).ravel() for s in segments]))
    B = first.reliability.shape[-2]
    return horizons, np.concatenate(blocks, axis=1), len(REGIONS) * len(FIELDS) + len(REGIONS) * B * 3


def _pooled_measures(pooled: np.ndarray, horizons: tuple[str, ...], width: int, bins: int
                     ) -> np.ndarray:
    """``(N, M)`` from ``(N, D)`` pooled rows of :func:`_pooling`: every horizon's
    :data:`MEASURES` per region, then every horizon's :data:`DERIVED`."""
    R, K = len(REGIONS), len(FIELDS)
    cols, derived = [], []
    for hi in range(len(horizons)):
        base = hi * width
        c = pooled[:, base:base + R * K].reshape(-1, R, K)
        rel = pooled[:, base + R * K:base + width].reshape(-1, R, bins, 3)
        m = measures(c, rel)
        cols.append(np.stack([m[name] for name in MEASURES], axis=-1).reshape(len(pooled), -1))
        derived.append(_derived(m))
    return np.concatenate(cols + derived, axis=1)


def summarize(segments: Sequence[SegmentCounts], config: MetricsConfig = MetricsConfig()) -> dict[str, Any]:
    """Pooled measures with bootstrap intervals for every region and horizon, reliability bins and
    per-frame pooled values (JSON-ready)."""
    horizons, per_segment, width = _pooling(segments)
    first = segments[0]
    R, K = len(REGIONS), len(FIELDS)
    B = first.reliability.shape[-2]

    def statistic(pooled: np.ndarray) -> np.ndarray:
        return _pooled_measures(pooled, horizons, width, B)

    estimates = bootstrap(per_segment, statistic, config)
    n_base = len(horizons) * R * len(MEASURES)
    pooled = per_segment.sum(axis=0)
    regions: dict[str, Any] = {}
    for ri, region in enumerate(REGIONS):
        regions[region] = {}
        for hi, h in enumerate(horizons):
            base = hi * width
            c = pooled[base:base + R * K].reshape(R, K)[ri]
            rel = pooled[base + R * K:base + width].reshape(R, B, 3)[ri]
            entry: dict[str, Any] = {
                name: estimates[(hi * R + ri) * len(MEASURES) + mi].to_dict()
                for mi, name in enumerate(MEASURES)}
            entry["cells"] = int(c[_F["cells"]])
            entry["occupied_cells"] = int(c[_F["tp"]] + c[_F["fn"]])
            entry["segments_with_cells"] = int(np.count_nonzero(
                per_segment[:, base + ri * K + _F["cells"]] > 0))
            entry["reliability"] = [
                {"low": b / B, "high": (b + 1) / B, "count": int(rel[b, 0]),
                 "mean_prob": _finite_or_none(rel[b, 1] / rel[b, 0]) if rel[b, 0] else None,
                 "frequency": _finite_or_none(rel[b, 2] / rel[b, 0]) if rel[b, 0] else None}
                for b in range(B)]
            regions[region][h] = entry
    frame_counts = np.sum([s.counts for s in segments], axis=0)
    frame_rel = np.sum([s.reliability for s in segments], axis=0)
    per_frame_m = measures(frame_counts, frame_rel)
    per_frame = {region: {name: [_finite_or_none(x) for x in per_frame_m[name][:, ri]]
                          for name in MEASURES}
                 for ri, region in enumerate(REGIONS)}
    return {"n_segments": len(segments),
            "segments_with_objects": int(sum(s.has_objects for s in segments)),
            "frames": [int(k) for k in first.frames],
            "t0_frame": first.t0_frame,
            "pooling": "pooled counts over frames and segments; percentile bootstrap over segments",
            "config": config.to_dict(),
            "regions": regions,
            "derived": {h: {name: estimates[n_base + hi * len(DERIVED) + di].to_dict()
                            for di, name in enumerate(DERIVED)}
                        for hi, h in enumerate(horizons)},
            "per_frame": per_frame}


def _derived(m: dict[str, np.ndarray]) -> np.ndarray:
    """(N, len(DERIVED)) from ``measures``' (N, R) arrays of one horizon."""
    a, d = REGIONS.index("all"), REGIONS.index("dynamic")
    return np.stack([m["tp"][:, a] + m["tn"][:, a] + m["s100"][:, a],
                     0.5 * (m["tp"][:, d] + m["tn"][:, d])], axis=1)



def paired_derived(segments: Sequence[SegmentCounts], reference: Sequence[SegmentCounts],
                   config: MetricsConfig = MetricsConfig()) -> dict[str, dict[str, dict]]:
    """Per horizon, each of :data:`DERIVED` of ``segments`` minus that of ``reference`` (two
    predictors scored on the same segments, in the same order), with a paired percentile
    bootstrap: each resample draws the same segments for both, so what the segments share
    (scene, traffic) cancels and the interval is that of the difference itself."""
    horizons, mine, width = _pooling(segments)
    ref_horizons, theirs, _ = _pooling(reference)
    if ref_horizons != horizons or len(mine) != len(theirs):
        raise MetricsInputError(f"paired measures need the same segments: {len(mine)} against "
                                f"{len(theirs)}, horizons {horizons} against {ref_horizons}")
    if not all(np.array_equal(a.frames, b.frames) for a, b in zip(segments, reference)):
        raise MetricsInputError("paired measures need the same target frames in both")
    B = segments[0].reliability.shape[-2]
    D = mine.shape[1]
    skip = len(horizons) * len(REGIONS) * len(MEASURES)

    def difference(pooled: np.ndarray) -> np.ndarray:
        return (_pooled_measures(pooled[:, :D], horizons, width, B)[:, skip:]
                - _pooled_measures(pooled[:, D:], horizons, width, B)[:, skip:])

    estimates = bootstrap(np.concatenate([mine, theirs], axis=1), difference, config)
    return {h: {name: estimates[hi * len(DERIVED) + di].to_dict()
                for di, name in enumerate(DERIVED)}
            for hi, h in enumerate(horizons)}

# --- the compensation measure ---------------------------------------------------------------

COMPENSATION_FIELDS = ("changed_abs_sum", "changed_cells", "unchanged_abs_sum", "unchanged_cells")
COMPENSATION_MEASURES = ("ratio", "changed_mean", "unchanged_mean")


def compensation_counts(compensation: np.ndarray, ogm: np.ndarray, visible: np.ndarray,
                        steps: Sequence[int]) -> np.ndarray:
    """Sums of ``|compensation|`` and cell counts (:data:`COMPENSATION_FIELDS`) over the steps
    ``steps`` (1-based step numbers ``k``: input frame ``k``, target frame ``k + 1``) of one
    segment. ``compensation[i]`` is the ``(H, W)`` output of step ``steps[i]``; ``ogm`` and
    ``visible`` are the segment's ``(T, H, W)`` frames. Only init-phase steps belong here: their
    input is an observed grid, so "changed" is a fact of the data, not of the model's forecast."""
    compensation = np.asarray(compensation)
    ogm, visible = np.asarray(ogm).astype(bool), np.asarray(visible).astype(bool)
    steps = [int(k) for k in steps]
    if compensation.ndim != 3 or len(compensation) != len(steps):
        raise MetricsInputError(f"compensation {compensation.shape} must be (S, H, W) with one grid "
                                f"per step of {steps}")
    if ogm.ndim != 3 or visible.shape != ogm.shape or compensation.shape[1:] != ogm.shape[1:]:
        raise MetricsInputError(f"compensation {compensation.shape[1:]}, ogm {ogm.shape} and visible "
                                f"{visible.shape} must share one (H, W) grid")
    if any(not 1 <= k < ogm.shape[0] for k in steps):
        raise MetricsInputError(f"steps {steps} need input and target frames inside a "
                                f"{ogm.shape[0]}-frame segment")
    if not np.all(np.isfinite(compensation)):
        raise MetricsInputError("compensation must be finite")
    out = np.zeros(len(COMPENSATION_FIELDS))
    for c, k in zip(compensation, steps):
        both = visible[k - 1] & visible[k]
        changed = both & (ogm[k - 1] != ogm[k])
        unchanged = both & ~changed
        a = np.abs(c.astype(np.float64))
        out += (a[changed].sum(), np.count_nonzero(changed), a[unchanged].sum(),
                np.count_nonzero(unchanged))
    return out


def compensation_measures(counts: np.ndarray) -> np.ndarray:
    """``(N, 3)`` :data:`COMPENSATION_MEASURES` from pooled ``(N, 4)`` counts; NaN where undefined
    (no changed or unchanged cells, or an all-zero field on unchanged cells)."""
    c = np.atleast_2d(counts)
    changed = _ratio(c[:, 0], c[:, 1])
    unchanged = _ratio(c[:, 2], c[:, 3])
    return np.stack([_ratio(changed, unchanged), changed, unchanged], axis=1)


def summarize_compensation(per_segment: Sequence[np.ndarray] | np.ndarray,
                           config: MetricsConfig = MetricsConfig()) -> dict[str, Any]:
    """The compensation measure pooled over segments, each value with its bootstrap interval
    (JSON-ready): ``ratio``, ``changed_mean``, ``unchanged_mean``, cell counts."""
    counts = np.asarray(per_segment, dtype=np.float64).reshape(-1, len(COMPENSATION_FIELDS))
    estimates = bootstrap(counts, compensation_measures, config)
    pooled = counts.sum(axis=0)
    out: dict[str, Any] = {name: e.to_dict() for name, e in zip(COMPENSATION_MEASURES, estimates)}
    out["changed_cells"] = int(pooled[1])
    out["unchanged_cells"] = int(pooled[3])
    out["n_segments"] = int(len(counts))
    return out
