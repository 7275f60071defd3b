"""Persistence and constant-velocity baselines score what they must on sequences with known truth."""

from __future__ import annotations

import numpy as np
import pytest

from ogm_infer.advection import advect
from ogm_evaluation.baselines import constant_velocity, persistence
from ogm_evaluation.metrics import MetricsConfig, evaluate_predictions, summarize

T, TAU_I, TAU_P, H, W = 20, 10, 10, 48, 48
CFG = MetricsConfig(bootstrap_resamples=20)


def _inputs(seg: dict) -> np.ndarray:
    return (seg["ogm"].astype(bool) & seg["visible"]).astype(np.float32)


def _static_segment(seed: int) -> dict:
    rng = np.random.default_rng(seed)
    occ = rng.random((H, W)) < 0.08
    visible = np.ones((H, W), bool)
    visible[:, : W // 4] = False               # a constant occlusion pattern
    return {"ogm": np.repeat(occ[None], T, 0).astype(np.uint8),
            "visible": np.repeat(visible[None], T, 0), "t0_index": np.int64(TAU_I - 1)}


def _moving_box_segment(speed: int = 1) -> dict:
    ogm = np.zeros((T, H, W), np.uint8)
    for k in range(T):
        ogm[k, 20:26, 4 + speed * k:10 + speed * k] = 1
    ogm[:, 40:44, 30:34] = 1                   # and a static block
    return {"ogm": ogm, "visible": np.ones((T, H, W), bool), "t0_index": np.int64(TAU_I - 1)}


def test_persistence_holds_the_last_observed_grid():
    seg = _moving_box_segment()
    x = _inputs(seg)
    p = persistence(x[:TAU_I], TAU_P)
    assert p.shape == (T - 1, H, W) and p.dtype == np.float32
    np.testing.assert_array_equal(p[:TAU_I], x[:TAU_I])             # frame k+1 <- x_k
    np.testing.assert_array_equal(p[TAU_I:], np.repeat(x[TAU_I - 1:TAU_I], TAU_P - 1, 0))


def test_persistence_is_perfect_on_a_static_sequence():
    counts = [evaluate_predictions(persistence(_inputs(s)[:TAU_I], TAU_P), s)
              for s in (_static_segment(0), _static_segment(1))]
    summary = summarize(counts, CFG)
    for horizon in ("whole", "prediction"):
        r = summary["regions"]["all"][horizon]
        assert r["occupied_cells"] > 0
        assert r["tp"]["value"] == 100.0 and r["tn"]["value"] == 100.0
        assert r["s100"]["value"] == pytest.approx(100.0, abs=1e-9)
        assert r["brier"]["value"] == 0.0
        assert r["tp"]["low"] == r["tp"]["high"] == 100.0
        # nothing changes: no dynamic cells, so the dynamic measure is undefined, not perfect
        assert summary["regions"]["dynamic"][horizon]["cells"] == 0
        assert summary["regions"]["dynamic"][horizon]["tp"]["value"] is None


def test_persistence_is_wrong_on_every_dynamic_cell():
    seg = _moving_box_segment()
    summary = summarize([evaluate_predictions(persistence(_inputs(seg)[:TAU_I], TAU_P), seg)], CFG)
    dyn = summary["regions"]["dynamic"]["prediction"]
    # frame 10 + n vs frame 10: the box's leading n columns appear, trailing n vanish
    assert dyn["cells"] == sum(2 * 6 * min(n, 6) for n in range(1, TAU_P + 1))
    assert dyn["tp"]["value"] == 0.0 and dyn["tn"]["value"] == 0.0


def test_advect_moves_cells_with_their_velocity():
    grid = np.zeros((16, 16), np.float32)
    grid[4:6, 3:5] = 1.0
    flow = np.zeros((2, 16, 16), np.float32)
    flow[0, 4:6, 3:5] = 2.0                    # 2 cells per frame to the right
    flow[1, 4:6, 3:5] = -1.0                   # 1 cell per frame up (towards row 0)
    out = advect(grid, flow, 3)
    expected = np.zeros_like(grid)
    expected[1:3, 9:11] = 1.0
    np.testing.assert_allclose(out, expected, atol=1e-6)
    right = np.zeros_like(flow)
    right[0] = 0.5                             # half a cell to the right splits each cell in two
    half = advect(grid, right, 1)
    assert half.sum() == pytest.approx(grid.sum())
    np.testing.assert_allclose(half[4, 2:7], [0.0, 0.5, 1.0, 0.5, 0.0], atol=1e-6)
    gone = advect(grid, flow, 10)              # leaves the grid: nothing wraps around
    assert gone.sum() == 0.0


def test_constant_velocity_tracks_a_moving_box_where_persistence_fails():
    seg = _moving_box_segment(speed=1)
    x = _inputs(seg)
    cv = constant_velocity(x[:TAU_I], TAU_P)
    assert cv.shape == (T - 1, H, W)
    target = seg["ogm"].astype(bool)
    for n in (1, 5, TAU_P):                    # predicted frame 10 + n
        pred = cv[TAU_I + n - 2] >= 0.5
        inter = np.count_nonzero(pred & target[TAU_I + n - 1])
        union = np.count_nonzero(pred | target[TAU_I + n - 1])
        assert inter / union > 0.8, f"frame {TAU_I + n}: IoU {inter / union:.2f}"
    s_cv = summarize([evaluate_predictions(cv, seg)], CFG)["regions"]["dynamic"]["prediction"]
    assert s_cv["tp"]["value"] > 75.0 and s_cv["tn"]["value"] > 75.0


def test_constant_velocity_stays_close_to_persistence_on_a_static_sequence():
    # Farneback finds a few hundredths of a cell of flow between identical sparse grids, which
    # ten frames of extrapolation turn into a few wrong cells: close to perfect, not exact.
    segs = [_static_segment(s) for s in range(3)]
    summary = summarize([evaluate_predictions(constant_velocity(_inputs(s)[:TAU_I], TAU_P), s)
                         for s in segs], CFG)["regions"]["all"]["prediction"]
    assert summary["tp"]["value"] > 97.0 and summary["tn"]["value"] > 99.5
    assert summary["s100"]["value"] > 98.0
    x = _inputs(segs[0])[:TAU_I]
    np.testing.assert_array_equal(constant_velocity(x, TAU_P)[TAU_I - 1] >= 0.5, x[-1] >= 0.5)


@pytest.mark.parametrize("fn", [persistence, constant_velocity])
def test_bad_input_raises(fn):
    with pytest.raises(ValueError, match="observed grids"):
        fn(np.zeros((10, 8)), TAU_P)
    with pytest.raises(ValueError, match="tau_p"):
        fn(np.zeros((10, 8, 8)), 0)
