"""Every measure of ogm_evaluation.metrics against values computed by hand on small arrays."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ogm_evaluation.metrics import (FIELDS, REGIONS, MetricsConfig, MetricsInputError, bootstrap,
                               bootstrap_mean, confusion_counts, dynamic_mask, evaluate_predictions,
                               log_loss, measures, paired_derived, reliability_counts, ssim_map,
                               summarize)

C1 = 0.01 ** 2
C2 = 0.03 ** 2


def _direct_ssim(x: np.ndarray, y: np.ndarray, window: int = 11, sigma: float = 1.5) -> np.ndarray:
    """SSIM by explicit weighted sums over each cell's 11 x 11 neighbourhood (symmetric padding)."""
    r = window // 2
    g = np.exp(-((np.arange(window) - r) ** 2) / (2 * sigma ** 2))
    w = np.outer(g, g) / np.outer(g, g).sum()
    xp = np.pad(x.astype(np.float64), r, mode="symmetric")
    yp = np.pad(y.astype(np.float64), r, mode="symmetric")
    out = np.empty(x.shape)
    for i in range(x.shape[0]):
        for j in range(x.shape[1]):
            a = xp[i:i + window, j:j + window]
            b = yp[i:i + window, j:j + window]
            mx, my = (w * a).sum(), (w * b).sum()
            vx = (w * (a - mx) ** 2).sum()
            vy = (w * (b - my) ** 2).sum()
            cxy = (w * (a - mx) * (b - my)).sum()
            out[i, j] = ((2 * mx * my + C1) * (2 * cxy + C2)) / ((mx ** 2 + my ** 2 + C1) * (vx + vy + C2))
    return out


def _segment(ogm: np.ndarray, visible: np.ndarray | None = None, objects: np.ndarray | None = None,
             t0_index: int = 9) -> dict:
    seg = {"ogm": ogm.astype(np.uint8),
           "visible": np.ones(ogm.shape, bool) if visible is None else visible,
           "t0_index": np.int64(t0_index)}
    if objects is not None:
        seg["objects"] = objects
    return seg


def test_confusion_counts_by_hand():
    pred = np.array([[1, 1, 0, 0], [1, 0, 0, 1]], bool)
    truth = np.array([[1, 0, 1, 0], [1, 0, 1, 1]], bool)
    mask = np.array([[1, 1, 1, 1], [1, 1, 0, 1]], bool)
    # visible cells: (1,1) tp, (1,0) fp, (0,1) fn, (0,0) tn, (1,1) tp, (0,0) tn, [masked], (1,1) tp
    assert confusion_counts(pred, truth, mask) == (3, 1, 2, 1)


def test_ssim_of_identical_images_is_one():
    rng = np.random.default_rng(1)
    x = rng.random((16, 20))
    np.testing.assert_allclose(ssim_map(x, x), 1.0, atol=1e-12)


def test_ssim_of_constant_images_by_hand():
    # mu_x = 0, mu_y = 1, no variance: SSIM = C1 * C2 / ((1 + C1) * C2) = C1 / (1 + C1)
    s = ssim_map(np.zeros((12, 12)), np.ones((12, 12)))
    np.testing.assert_allclose(s, C1 / (1 + C1), rtol=1e-9)


def test_ssim_matches_direct_computation_including_borders():
    rng = np.random.default_rng(2)
    x = (rng.random((14, 17)) > 0.7).astype(np.float64)
    y = np.clip(x + 0.3 * rng.standard_normal(x.shape), 0, 1)
    np.testing.assert_allclose(ssim_map(x, y), _direct_ssim(x, y), atol=1e-9)


def test_dynamic_mask_by_hand():
    target_occ = np.array([[1, 0, 1], [0, 1, 0]], bool)
    target_vis = np.array([[1, 1, 1], [1, 1, 0]], bool)
    ref_occ = np.array([[0, 0, 1], [1, 0, 1]], bool)
    ref_vis = np.array([[1, 1, 0], [1, 1, 1]], bool)
    expected = np.array([[1, 0, 0], [1, 1, 0]], bool)
    np.testing.assert_array_equal(dynamic_mask(target_occ, target_vis, ref_occ, ref_vis), expected)


def test_nll_and_brier_by_hand():
    p = np.array([0.8, 0.3, 0.0, 1.0])
    t = np.array([True, False, True, True])
    nll = log_loss(p, t, 1e-6)
    np.testing.assert_allclose(nll, [-math.log(0.8), -math.log(0.7), -math.log(1e-6), -math.log(1 - 1e-6)])
    seg = _segment(np.array([[[0]], [[1]], [[0]], [[1]]]).reshape(4, 1, 1).repeat(12, 1).repeat(12, 2),
                   t0_index=1)
    probs = np.stack([np.full((12, 12), 0.8), np.full((12, 12), 0.3), np.full((12, 12), 0.6)])
    counts = evaluate_predictions(probs, seg)
    # frames 2 (truth 1, p 0.8), 3 (truth 0, p 0.3), 4 (truth 1, p 0.6), 144 cells each
    m = measures(counts.counts.sum(axis=0), counts.reliability.sum(axis=0))
    a = REGIONS.index("all")
    assert m["nll"][a] == pytest.approx((-math.log(0.8) - math.log(0.7) - math.log(0.6)) / 3)
    assert m["brier"][a] == pytest.approx((0.04 + 0.09 + 0.16) / 3)
    assert m["tp"][a] == pytest.approx(100.0)
    assert m["tn"][a] == pytest.approx(100.0)


def test_reliability_bins_and_ece_by_hand():
    p = np.array([0.05, 0.15, 0.15, 0.95, 1.0])
    t = np.array([0, 1, 0, 1, 1], bool)
    rel = reliability_counts(p, t, 10)
    np.testing.assert_allclose(rel[0], [1, 0.05, 0])
    np.testing.assert_allclose(rel[1], [2, 0.30, 1])
    np.testing.assert_allclose(rel[9], [2, 1.95, 2])  # p = 1 lands in the last, closed bin
    assert rel[2:9].sum() == 0
    ece = measures(np.zeros(len(FIELDS)), rel)["ece"]
    assert ece == pytest.approx((1 * 0.05 + 2 * abs(0.15 - 0.5) + 2 * abs(0.975 - 1.0)) / 5)


def test_evaluate_predictions_counts_regions_and_frames_by_hand():
    T, H, W = 4, 12, 12
    ogm = np.zeros((T, H, W), np.uint8)
    ogm[:, 2, 2] = 1                      # static occupied cell
    ogm[1, 5, 5] = 1                      # object in frame 2 ...
    ogm[2:, 5, 6] = 1                     # ... moves right in frames 3, 4
    visible = np.ones((T, H, W), bool)
    visible[:, 0, :] = False              # top row never seen
    objects = np.zeros((T, H, W), bool)
    objects[:, 4:7, 4:8] = True           # 3 x 4 box around the object
    seg = _segment(ogm, visible, objects, t0_index=1)   # t0 = frame 2, prediction frames 3, 4
    probs = np.zeros((T - 1, H, W))
    probs[:, 2, 2] = 0.9                  # static cell always right
    probs[:, 5, 5] = 0.7                  # persistence of the object's frame-2 cell
    probs[:, 0, 0] = 0.9                  # false positive on an invisible cell: ignored
    c = evaluate_predictions(probs, seg)
    np.testing.assert_array_equal(c.frames, [2, 3, 4])
    assert c.t0_frame == 2 and c.has_objects
    tp, fn, tn, fp, cells = (FIELDS.index(n) for n in ("tp", "fn", "tn", "fp", "cells"))
    a, o, d = (REGIONS.index(r) for r in ("all", "objects", "dynamic"))
    n_vis = (H - 1) * W
    # frame 2: both occupied cells predicted; frames 3, 4: (5,5) is FP, (5,6) is FN
    np.testing.assert_array_equal(c.counts[:, a, tp], [2, 1, 1])
    np.testing.assert_array_equal(c.counts[:, a, fn], [0, 1, 1])
    np.testing.assert_array_equal(c.counts[:, a, fp], [0, 1, 1])
    np.testing.assert_array_equal(c.counts[:, a, tn], [n_vis - 2, n_vis - 3, n_vis - 3])
    np.testing.assert_array_equal(c.counts[:, a, cells], n_vis)
    np.testing.assert_array_equal(c.counts[:, o, cells], 12)
    np.testing.assert_array_equal(c.counts[:, o, tp], [1, 0, 0])
    np.testing.assert_array_equal(c.counts[:, o, tn], [11, 10, 10])
    # dynamic cells, reference = min(k - 1, t0): frame 2 vs 1: (5,5) appears; frame 3 vs 2:
    # (5,5) vanishes, (5,6) appears; frame 4 vs t0 = 2: the same two cells
    np.testing.assert_array_equal(c.counts[:, d, cells], [1, 2, 2])
    np.testing.assert_array_equal(c.counts[:, d, tp], [1, 0, 0])
    np.testing.assert_array_equal(c.counts[:, d, fp], [0, 1, 1])
    np.testing.assert_array_equal(c.counts[:, d, fn], [0, 1, 1])
    # SSIM sums are the SSIM map of (thresholded prediction & visible, truth) summed over each region
    s_map = ssim_map(((probs[1] >= 0.5) & visible[2]).astype(float), (ogm[2] & visible[2]).astype(float))
    assert c.counts[1, a, FIELDS.index("ssim_sum")] == pytest.approx(s_map[visible[2]].sum())
    assert c.counts[1, o, FIELDS.index("ssim_sum")] == pytest.approx(s_map[4:7, 4:8].sum())

    summary = summarize([c], MetricsConfig(bootstrap_resamples=50))
    whole, pred = summary["regions"]["all"]["whole"], summary["regions"]["all"]["prediction"]
    assert whole["tp"]["value"] == pytest.approx(100 * 4 / 6)
    assert pred["tp"]["value"] == pytest.approx(100 * 2 / 4)
    assert pred["tn"]["value"] == pytest.approx(100 * 2 * (n_vis - 3) / (2 * (n_vis - 2)))
    assert summary["regions"]["dynamic"]["prediction"]["tp"]["value"] == 0.0


def test_forecast_length_predictions_cover_the_prediction_horizon_only():
    ogm = np.zeros((20, 12, 12), np.uint8)
    seg = _segment(ogm)
    c = evaluate_predictions(np.zeros((10, 12, 12)), seg)
    np.testing.assert_array_equal(c.frames, np.arange(11, 21))
    assert c.horizons() == ("prediction",)
    summary = summarize([c], MetricsConfig(bootstrap_resamples=10))
    assert set(summary["regions"]["all"]) == {"prediction"}
    # no objects masks: the region is empty and every measure undefined, not zero
    assert summary["regions"]["objects"]["prediction"]["cells"] == 0
    assert summary["regions"]["objects"]["prediction"]["tp"]["value"] is None


@pytest.mark.parametrize("probs, match", [
    (np.zeros((7, 12, 12)), "predicted grids"),
    (np.zeros((19, 12, 10)), "grid"),
    (np.full((19, 12, 12), 1.5), r"\[0, 1\]"),
    (np.full((19, 12, 12), np.nan), "finite"),
])
def test_bad_predictions_raise(probs, match):
    with pytest.raises(MetricsInputError, match=match):
        evaluate_predictions(probs, _segment(np.zeros((20, 12, 12))))


def test_bad_segment_raises():
    with pytest.raises(MetricsInputError, match="'ogm' and 'visible'"):
        evaluate_predictions(np.zeros((19, 4, 4)), {"ogm": np.zeros((20, 4, 4))})
    seg = _segment(np.zeros((20, 4, 4)), objects=np.zeros((20, 4, 5), bool))
    with pytest.raises(MetricsInputError, match="objects"):
        evaluate_predictions(np.zeros((19, 4, 4)), seg)


def _ratio_stat(s: np.ndarray) -> np.ndarray:
    return (s[:, :1] / s[:, 1:]) * 100.0


def test_bootstrap_contains_point_estimate_and_shrinks_with_more_segments():
    rng = np.random.default_rng(3)

    def segments(n):
        den = rng.integers(50, 150, size=n).astype(float)
        num = rng.binomial(den.astype(int), rng.uniform(0.6, 0.9, size=n)).astype(float)
        return np.stack([num, den], axis=1)

    cfg = MetricsConfig(bootstrap_resamples=1000, seed=0)
    few, many = segments(8), segments(200)
    e_few = bootstrap(few, _ratio_stat, cfg)[0]
    e_many = bootstrap(many, _ratio_stat, cfg)[0]
    for e, data in ((e_few, few), (e_many, many)):
        assert e.value == pytest.approx(100 * data[:, 0].sum() / data[:, 1].sum())
        assert e.low < e.value < e.high
    assert (e_many.high - e_many.low) < 0.5 * (e_few.high - e_few.low)
    # fixed seed: the same interval every time
    assert bootstrap(few, _ratio_stat, cfg)[0] == e_few


def test_bootstrap_of_identical_segments_has_zero_width():
    e = bootstrap_mean([4.0, 4.0, 4.0], MetricsConfig(bootstrap_resamples=20))
    assert (e.value, e.low, e.high) == pytest.approx((4.0, 4.0, 4.0))


def test_summary_pools_counts_rather_than_averaging_rates():
    ogm = np.zeros((4, 12, 12), np.uint8)
    ogm[1:, 1, 1] = 1                       # segment A: one occupied cell per target frame
    ogm_b = np.zeros((4, 12, 12), np.uint8)
    ogm_b[1:, 3:6, 3:6] = 1                 # segment B: nine occupied cells per target frame
    a = evaluate_predictions(np.zeros((3, 12, 12)), _segment(ogm, t0_index=1))     # misses all
    probs_b = np.zeros((3, 12, 12))
    probs_b[:, 3:6, 3:6] = 1.0
    b = evaluate_predictions(probs_b, _segment(ogm_b, t0_index=1))                # hits all
    s = summarize([a, b], MetricsConfig(bootstrap_resamples=200))
    tp = s["regions"]["all"]["whole"]["tp"]
    assert tp["value"] == pytest.approx(100 * 27 / 30)   # pooled, not (0 + 100) / 2
    assert tp["low"] <= tp["value"] <= tp["high"]
    assert s["per_frame"]["all"]["tp"] == pytest.approx([90.0, 90.0, 90.0])
    assert s["regions"]["all"]["whole"]["segments_with_cells"] == 2
    # The derived measures are the pooled values combined, with intervals of their own.
    for h in ("whole", "prediction"):
        r, d = s["regions"]["all"][h], s["regions"]["dynamic"][h]
        total = s["derived"][h]["sum_all"]
        assert total["value"] == pytest.approx(r["tp"]["value"] + r["tn"]["value"] + r["s100"]["value"])
        assert total["low"] <= total["value"] <= total["high"]
        bal = s["derived"][h]["dynamic_balanced"]
        if d["tp"]["value"] is not None and d["tn"]["value"] is not None:
            assert bal["value"] == pytest.approx((d["tp"]["value"] + d["tn"]["value"]) / 2)



def _scene(cells: int) -> dict:
    """A segment whose occupied block, of ``cells`` x ``cells``, moves one cell a frame."""
    ogm = np.zeros((6, 16, 16), np.uint8)
    for t in range(6):
        ogm[t, 2:2 + cells, 1 + t:1 + t + cells] = 1
    return _segment(ogm, t0_index=2)


def test_paired_derived_is_the_difference_with_a_paired_interval():
    """Two predictors on the same segments: the point is the difference of their pooled
    measures, and the interval is of the difference itself, each resample drawing the same
    segments for both (so the two orders give mirrored intervals)."""
    segs = [_scene(c) for c in (1, 2, 3, 4, 5, 6)]
    cfg = MetricsConfig(bootstrap_resamples=300)
    truth = [evaluate_predictions(s["ogm"][1:].astype(np.float64), s) for s in segs]   # perfect
    stale = [evaluate_predictions(np.repeat(s["ogm"][2:3], 5, axis=0).astype(np.float64), s)
             for s in segs]                                                            # persistence
    paired = paired_derived(truth, stale, cfg)
    a, b = summarize(truth, cfg)["derived"], summarize(stale, cfg)["derived"]
    for h in ("whole", "prediction"):
        for name in ("sum_all", "dynamic_balanced"):
            d = paired[h][name]
            assert d["value"] == pytest.approx(a[h][name]["value"] - b[h][name]["value"])
            assert d["low"] <= d["value"] <= d["high"]
            assert d["low"] > 0    # the perfect prediction is ahead on every resample
    back = paired_derived(stale, truth, cfg)["prediction"]["sum_all"]
    ahead = paired["prediction"]["sum_all"]
    assert (back["value"], back["low"], back["high"]) == pytest.approx(
        (-ahead["value"], -ahead["high"], -ahead["low"]))
    # One frame better than persistence on every segment: each one's own interval overlaps the
    # other's (the segments differ far more than the two predictors do), the paired one does
    # not reach 0.
    better = []
    for s in segs:
        probs = np.repeat(s["ogm"][2:3], 5, axis=0).astype(np.float64)
        probs[1] = s["ogm"][2]
        probs[2] = s["ogm"][3]
        better.append(evaluate_predictions(probs, s))
    own_a = summarize(better, cfg)["derived"]["prediction"]["sum_all"]
    own_b = b["prediction"]["sum_all"]
    assert own_a["low"] < own_b["high"] and own_a["value"] > own_b["value"]
    assert paired_derived(better, stale, cfg)["prediction"]["sum_all"]["low"] > 0
    same = paired_derived(stale, stale, cfg)["prediction"]["sum_all"]
    assert (same["value"], same["low"], same["high"]) == (0.0, 0.0, 0.0)
    with pytest.raises(MetricsInputError, match="same segments"):
        paired_derived(truth, stale[:-1], cfg)


def test_config_round_trip_and_validation():
    cfg = MetricsConfig(bootstrap_resamples=17, seed=5)
    assert MetricsConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="ssim_window"):
        MetricsConfig(ssim_window=10)
    with pytest.raises(ValueError, match="confidence"):
        MetricsConfig(confidence=1.0)


def test_s100_scores_the_thresholded_grid_and_nll_the_probabilities():
    """S100 (like %TP and %TN) is a measure of the predicted grid: probabilities on the same side
    of 0.5 score the same S100, while NLL and Brier tell them apart."""
    T, H, W = 3, 24, 24
    ogm = np.zeros((T, H, W), np.uint8)
    ogm[:, 8:12, 8:12] = 1
    seg = {"ogm": ogm, "visible": np.ones((T, H, W), bool), "t0_index": 0}
    sharp = np.where(ogm[1:] > 0, 0.99, 0.01)
    soft = np.where(ogm[1:] > 0, 0.6, 0.4)
    a = summarize([evaluate_predictions(sharp, seg)], MetricsConfig(bootstrap_resamples=10))
    b = summarize([evaluate_predictions(soft, seg)], MetricsConfig(bootstrap_resamples=10))
    ra, rb = a["regions"]["all"]["whole"], b["regions"]["all"]["whole"]
    assert ra["s100"]["value"] == pytest.approx(100.0) == pytest.approx(rb["s100"]["value"])
    assert ra["nll"]["value"] < rb["nll"]["value"] and ra["brier"]["value"] < rb["brier"]["value"]


# --- the compensation measure ----------------------------------------------------------------

def _moving_box_segment(T: int = 12, n: int = 32) -> tuple[np.ndarray, np.ndarray]:
    """A 4 x 4 box moving one cell right per frame past a static wall; left columns unseen."""
    ogm = np.zeros((T, n, n), bool)
    for k in range(T):
        ogm[k, 10:14, 4 + k:8 + k] = True
    ogm[:, 25:27, 5:25] = True
    visible = np.ones((T, n, n), bool)
    visible[:, :, :2] = False
    return ogm & visible, visible


def test_compensation_that_marks_movers_scores_high_and_a_uniform_field_scores_one():
    from ogm_evaluation.metrics import compensation_counts, compensation_measures
    ogm, visible = _moving_box_segment()
    steps = list(range(1, 10))
    rng = np.random.default_rng(0)
    # The paper's picture: +1 where the box arrives, -1 where it leaves, small noise elsewhere.
    marks = np.stack([ogm[k].astype(float) - ogm[k - 1] for k in steps])
    marks += 0.01 * rng.standard_normal(marks.shape)
    ratio, changed, unchanged = compensation_measures(compensation_counts(marks, ogm, visible, steps))[0]
    assert ratio > 50 and changed > 0.9 and unchanged < 0.02
    uniform = np.full(marks.shape, -0.1)
    ratio, changed, unchanged = compensation_measures(compensation_counts(uniform, ogm, visible, steps))[0]
    assert ratio == pytest.approx(1.0) and changed == pytest.approx(0.1)
    # A field that marks occupied cells (a copy of the input grid) is not a motion field either.
    copy = np.stack([ogm[k - 1].astype(float) for k in steps])
    ratio = compensation_measures(compensation_counts(copy, ogm, visible, steps))[0, 0]
    assert 1.0 < ratio < 50


def test_compensation_counts_by_hand_only_cells_visible_in_both_frames():
    from ogm_evaluation.metrics import compensation_counts
    ogm = np.zeros((3, 1, 4), bool)
    visible = np.ones((3, 1, 4), bool)
    ogm[1, 0, 0] = True           # step 1: cell 0 changes (0 -> 1)
    ogm[1, 0, 3] = True           # ... and cell 3, but it is unseen in the target
    visible[1, 0, 3] = False
    comp = np.array([[[0.5, -0.1, 0.2, 9.0]]])
    c = compensation_counts(comp, ogm & visible, visible, [1])
    np.testing.assert_allclose(c, [0.5, 1, 0.3, 2])
    with pytest.raises(MetricsInputError, match="steps"):
        compensation_counts(comp, ogm, visible, [3])


def test_compensation_summary_pools_and_bootstraps_over_segments():
    from ogm_evaluation.metrics import summarize_compensation
    per_segment = [np.array([2.0, 4, 1.0, 10]), np.array([6.0, 4, 1.0, 10])]
    s = summarize_compensation(per_segment)
    assert s["changed_mean"]["value"] == pytest.approx(1.0)
    assert s["unchanged_mean"]["value"] == pytest.approx(0.1)
    assert s["ratio"]["value"] == pytest.approx(10.0)
    assert s["ratio"]["low"] < 10.0 < s["ratio"]["high"]
    assert s["changed_cells"] == 8 and s["n_segments"] == 2
    zero = summarize_compensation([np.array([0.0, 4, 0.0, 10])])
    assert zero["ratio"]["value"] is None and zero["changed_mean"]["value"] == 0.0


def test_dynamic_balanced_accuracy_cannot_be_won_by_one_class():
    # A cell that empties and one that fills after t0: a model that calls everything free gets
    # %TN 100 on dynamic cells, %TP 0, and a balanced accuracy of 50, not 100.
    ogm = np.zeros((4, 12, 12), np.uint8)
    ogm[:2, 2, 2] = 1
    ogm[2:, 8, 8] = 1
    s = summarize([evaluate_predictions(np.zeros((3, 12, 12)), _segment(ogm, t0_index=1))],
                  MetricsConfig(bootstrap_resamples=20))
    d = s["regions"]["dynamic"]["prediction"]
    assert (d["tp"]["value"], d["tn"]["value"]) == (0.0, 100.0)
    assert s["derived"]["prediction"]["dynamic_balanced"]["value"] == 50.0
