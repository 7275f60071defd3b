"""Streaming mode and the rolling frame: rasterising into a shifted frame is shifting the grid,
a step on shifted input and state is the shifted step away from a declared border strip, the
formulation picks the mode, and the re-anchor, dropped-scan, gap, pose-jump, failure and reset
paths."""

from __future__ import annotations

import math

import numpy as np
import pytest
from failing_backend import failing_model
from tiny_export import SPEC, TINY_ROLLING, tiny_export
from turning_drive import TurningDrive

from ogm_infer import (ConfigError, ConfigMismatch, ExportedModel, Pose2D, PoseJump, StreamConfig,
                       StreamingPredictor)
from ogm_infer.rolling import cell_shift, make_anchor, plan_stream, shift_cells, shift_state
from ogm_infer.scan_to_grid import GridBuilder, GridPlacement, PreprocessConfig
from ogm_infer.step_loop import step
from ogm_infer.warp import BILINEAR, warp_to_frame

ROLLING = TINY_ROLLING.rolling
TAU_I, TAU_P = 10, 10
# One step's reach in grid cells of the tiny Diff.2 (what a zero-padded border can change):
# encoder 3x3 convolutions at full and half resolution (1 + 2), four 3x3 ConvLSTM layers at
# quarter resolution (4 x 4), the two transposed convolutions (4 + 2), the classifier's 3x3
# ConvLSTM (1).
BORDER = 1 + 2 + 16 + 4 + 2 + 1


@pytest.fixture(scope="module")
def rolling_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff", formulation="rolling")


@pytest.fixture(scope="module")
def segment_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff")


@pytest.fixture(scope="module")
def drive():
    return TurningDrive(44)


def _push_all(stream, drive, frames, skip=(), **kw):
    out = []
    for j in frames:
        if j in skip:
            continue
        out.append((j, stream.push(drive.scan(j), drive.poses()[j], drive.timestamps[j], **kw)))
    return out


def test_shift_cells_moves_content_and_zero_fills_what_comes_in():
    a = np.random.default_rng(0).standard_normal((2, 3, 7, 9)).astype(np.float32)
    for rows in range(-8, 9):
        for cols in range(-10, 11):
            want = np.zeros_like(a)
            for r in range(7):
                for c in range(9):
                    if 0 <= r - rows < 7 and 0 <= c - cols < 9:
                        want[..., r, c] = a[..., r - rows, c - cols]
            np.testing.assert_array_equal(shift_cells(a, rows, cols), want)


def test_rasterising_into_a_shifted_frame_equals_shifting_the_grid(drive):
    builder = GridBuilder(SPEC, PreprocessConfig())
    poses = drive.poses()
    for j, yaw_off in ((5, 0.0), (30, 4.0), (40, -3.0)):
        points, sensor = drive.scan(j), poses[j]
        anchor = make_anchor(Pose2D(sensor.x - 2.0, sensor.y + 1.0, sensor.yaw + math.radians(yaw_off)),
                             SPEC, ROLLING)
        own = anchor.cell_of(sensor)
        here = builder.build(points, anchor.placement(sensor, own, ROLLING.stride_cells))
        assert here.visible.mean() > 0.05 and here.occupied.any()
        for step_cells in ((1, 0), (0, 1), (2, -1), (-1, 3)):
            cell = (own[0] + step_cells[0], own[1] + step_cells[1])
            there = builder.build(points, anchor.placement(sensor, cell, ROLLING.stride_cells))
            rows, cols = cell_shift(own, cell, ROLLING.stride_cells)
            inside = shift_cells(np.ones(SPEC.shape, bool), rows, cols)
            for name in ("occupied", "visible"):
                moved = shift_cells(getattr(here, name), rows, cols)
                assert np.array_equal(moved[inside], getattr(there, name)[inside]), (j, cell, name)
            # Cells shifted in from outside are exactly the ones the new frame adds.
            assert not np.array_equal(here.visible, there.visible)
    # The identity placement is the sensor's own grid.
    g = builder.build(drive.scan(3), GridPlacement())
    assert np.array_equal(g.visible, builder(drive.scan(3)).visible)


@pytest.mark.parametrize("rows,cols", [(4, 0), (0, -4)])
def test_a_step_on_shifted_input_and_state_is_the_shifted_step_away_from_the_border(
        segment_dir, drive, rows, cols):
    model = ExportedModel.load(segment_dir, backend="onnxruntime")
    builder = GridBuilder(SPEC, PreprocessConfig())
    state, prev = model.zero_state(1), None
    for j in range(4):
        x = builder(drive.scan(j)).input_grid()[None]
        out = step(model, x, prev, state)
        state, prev = out.state, x
    x = builder(drive.scan(4)).input_grid()[None]
    here = step(model, x, prev, state)
    there = step(model, shift_cells(x, rows, cols), shift_cells(prev, rows, cols),
                 shift_state(state, SPEC.shape, rows, cols))
    unshifted = step(model, shift_cells(x, rows, cols), shift_cells(prev, rows, cols), state)
    H, W = SPEC.shape
    inner = np.zeros(SPEC.shape, bool)
    inner[BORDER + max(rows, 0):H - BORDER + min(rows, 0),
          BORDER + max(cols, 0):W - BORDER + min(cols, 0)] = True
    assert inner.sum() >= 64
    moved = shift_cells(here.prob, rows, cols)
    np.testing.assert_allclose(moved[0][inner], there.prob[0][inner], atol=1e-5)
    for k, v in here.state.items():
        r, c = np.array(v.shape[-2:]) * (rows, cols) // SPEC.shape
        sub = inner[::H // v.shape[-2], ::W // v.shape[-1]]
        np.testing.assert_allclose(shift_cells(v, r, c)[0][:, sub], there.state[k][0][:, sub],
                                   atol=1e-5, err_msg=k)
    # The strip is where the borders act, and the state must be shifted with the input.
    assert np.abs(moved - there.prob)[0][~inner].max() > 1e-3
    assert np.abs(moved - unshifted.prob)[0][inner].max() > 1e-3


def test_the_formulation_picks_the_mode_and_refuses_others(segment_dir, rolling_dir):
    assert StreamingPredictor.from_export_dir(segment_dir,
                                              backend="onnxruntime").mode_name == "exact"
    assert StreamingPredictor.from_export_dir(rolling_dir,
                                              backend="onnxruntime").mode_name == "streaming"
    assert StreamingPredictor.from_export_dir(rolling_dir, mode="exact",
                                              backend="onnxruntime").mode_name == "exact"
    with pytest.raises(ConfigMismatch, match=r"'streaming' needs a model trained in the 'rolling'"
                                             r".*'segment' formulation"):
        StreamingPredictor.from_export_dir(segment_dir, mode="streaming", backend="onnxruntime")
    with pytest.raises(ConfigError, match="incremental mode was removed"):
        StreamingPredictor.from_export_dir(rolling_dir, mode="incremental", backend="onnxruntime")


def test_a_heading_drift_reanchors_on_the_worker_and_no_scan_pays_the_init_phase(rolling_dir, drive):
    """Async and in slices give the same forecasts; re-anchors start when the drift passes the
    threshold and answer ``reanchor_lag`` scans later."""
    a = StreamingPredictor.from_export_dir(rolling_dir, config=StreamConfig(output_frame="rolling"),
                                           backend="onnxruntime")
    b = a.new_stream(StreamConfig(output_frame="rolling", reanchor_async=False))
    ra, rb = _push_all(a, drive, range(44)), _push_all(b, drive, range(44))
    # The runtime steps the schedule plan_stream steps; the plan keeps its whole history.
    schedule = plan_stream(drive.poses(), SPEC, ROLLING, TAU_I, TAU_P)
    assert len(schedule.anchors) >= 4
    for m in range(1, len(schedule.anchors)):   # each re-anchor started past the threshold ...
        trigger = schedule.started[m]
        assert schedule.anchors[m - 1].drift(drive.poses()[trigger]) > ROLLING.reanchor_deg
        assert schedule.anchors[m - 1].drift(drive.poses()[trigger - 1]) <= ROLLING.reanchor_deg \
            or trigger - schedule.started[m - 1] <= ROLLING.reanchor_lag
    switches = [j for j, r in ra if r.background_steps]
    assert [j - ROLLING.reanchor_lag for j in switches] == list(schedule.started[1:len(switches) + 1])
    # The worker ran the init-phase over tau_i scans and the catch-up; the caller never did.
    assert all(r.background_steps == TAU_I + ROLLING.reanchor_lag - 1 for j, r in ra if j in switches)
    assert max(r.steps for _, r in ra) == TAU_P
    slices = -(-(TAU_I + ROLLING.reanchor_lag - 1) // (ROLLING.reanchor_lag + 1))
    assert TAU_P < max(r.steps for _, r in rb) <= TAU_P + slices < TAU_I + TAU_P - 1
    for (_, x), (_, y) in zip(ra, rb):
        assert (x.forecast is None) == (y.forecast is None)
        if x.forecast is not None:
            np.testing.assert_array_equal(x.forecast.raw_probs, y.forecast.raw_probs)
            assert x.forecast.frame_pose == y.forecast.frame_pose


def test_a_reanchor_run_in_the_idle_time_between_scans_forecasts_what_the_worker_does(rolling_dir,
                                                                                     drive):
    """With ``reanchor_idle`` the re-anchor's steps wait for ``run_idle`` between scans: no push
    runs more than its own ``tau_p`` steps, and the forecasts are bit for bit the worker's. A
    caller that never idles pays the re-anchor at the switch, and forecasts the same."""
    worker = StreamingPredictor.from_export_dir(rolling_dir, backend="onnxruntime",
                                                config=StreamConfig(output_frame="rolling"))
    idle_config = StreamConfig(output_frame="rolling", reanchor_idle=True)
    idle, never = worker.new_stream(idle_config), worker.new_stream(idle_config)
    ra, ri, rn, idled, reanchoring = _push_all(worker, drive, range(44)), [], [], [], []
    for j in range(44):
        scan = (drive.scan(j), drive.poses()[j], drive.timestamps[j])
        ri.append(idle.push(*scan))
        reanchoring.append(idle.reanchoring)
        waiting = idle.idle_work
        idled.append((waiting, idle.run_idle()))
        assert idle.idle_work == 0
        rn.append(never.push(*scan))
    # A deadline already past runs nothing but what the next push (a switch here) would run.
    due = never.mode.idle_work_due(never.stream_state.carry)
    left = never.idle_work
    never.run_idle(until=0.0)
    assert left and never.idle_work == (0 if due else left)
    # Each re-anchor's tau_i scans waited after its trigger, then one per scan up to its switch.
    assert sum(w for w, _ in idled) >= 3 * TAU_I and sum(reanchoring) >= 3 * ROLLING.reanchor_lag
    assert all(steps >= waiting for waiting, steps in idled)
    assert max(r.steps for r in ri) == TAU_P and all(r.background_steps == 0 for r in ri)
    assert max(r.steps for r in rn) == TAU_P + TAU_I + ROLLING.reanchor_lag - 1
    for (_, x), y, z in zip(ra, ri, rn):
        assert (x.forecast is None) == (y.forecast is None) == (z.forecast is None)
        if x.forecast is not None:
            np.testing.assert_array_equal(x.forecast.raw_probs, y.forecast.raw_probs)
            np.testing.assert_array_equal(x.forecast.raw_probs, z.forecast.raw_probs)
            assert x.forecast.frame_pose == y.forecast.frame_pose == z.forecast.frame_pose


def test_idle_time_before_a_switch_runs_all_that_the_switch_would_run(rolling_dir, drive):
    """A deadline already past stops the idle work, except before the push that switches: that
    push would run what is still waiting itself, so it all runs now."""
    stream = StreamingPredictor.from_export_dir(rolling_dir, backend="onnxruntime",
                                                config=StreamConfig(reanchor_idle=True))
    never = stream.new_stream()     # never idles: pays the re-anchor at the switch
    ran, switches = [], 0
    for j in range(44):
        scan = (drive.scan(j), drive.poses()[j], drive.timestamps[j])
        r, n = stream.push(*scan), never.push(*scan)
        np.testing.assert_array_equal(r.forecast.raw_probs if r.forecast else 0,
                                      n.forecast.raw_probs if n.forecast else 0)
        waiting, due = stream.idle_work, stream.mode.idle_work_due(stream.stream_state.carry)
        assert due in (0, waiting)
        steps = stream.run_idle(until=0.0)
        ran.append((waiting, due, steps, stream.idle_work))
        switches += r.steps > TAU_P
    # Before a scan that does not switch nothing ran; before a switch everything did, so no
    # push ran more than its own steps.
    assert any(w and not d for w, d, _, _ in ran) and sum(1 for _, d, _, _ in ran if d) >= 3
    assert all(s == 0 and left == w for w, d, s, left in ran if not d)
    assert all(s >= w and left == 0 for w, d, s, left in ran if d)
    assert switches == 0


@pytest.mark.parametrize("periods", [2, 3, 4])
def test_a_dropped_scan_is_predicted_then_the_late_one_observed(rolling_dir, drive, periods):
    p = StreamingPredictor.from_export_dir(rolling_dir, backend="onnxruntime")
    on_time = p.new_stream()
    _push_all(p, drive, range(12))
    _push_all(on_time, drive, range(12))
    j = 11 + periods
    late = p.push(drive.scan(j), drive.poses()[j], drive.timestamps[j])
    assert not late.reset and late.steps == TAU_P + periods - 1
    # Pushed as if it were on time, the same scan gives another forecast: the fill steps matter.
    ts = drive.timestamps[12]
    r = on_time.push(drive.scan(j), drive.poses()[j], ts)
    assert r.steps == TAU_P and not np.allclose(r.forecast.raw_probs, late.forecast.raw_probs)


def test_a_gap_past_max_gap_s_restarts_the_stream_in_a_new_frame(rolling_dir, drive):
    p = StreamingPredictor.from_export_dir(rolling_dir, config=StreamConfig(max_gap_s=0.45),
                                           backend="onnxruntime")
    _push_all(p, drive, range(12))
    fresh = p.new_stream()
    j = 12 + 5   # 0.5 s after the last scan
    r = p.push(drive.scan(j), drive.poses()[j], drive.timestamps[j])
    assert r.reset and "max_gap_s" in r.reason and r.frames_seen == 1 and r.steps == 1
    got = _push_all(p, drive, range(j + 1, j + 10))
    want = _push_all(fresh, drive, range(j, j + 10))[1:]
    np.testing.assert_array_equal(got[-1][1].forecast.raw_probs, want[-1][1].forecast.raw_probs)


def test_a_pose_jump_is_refused_and_the_stream_goes_on_unchanged(rolling_dir, drive):
    p = StreamingPredictor.from_export_dir(rolling_dir, backend="onnxruntime")
    ref = p.new_stream()
    _push_all(p, drive, range(12))
    _push_all(ref, drive, range(12))
    pose = drive.poses()[12]
    with pytest.raises(PoseJump):
        p.push(drive.scan(12), Pose2D(pose.x + 30.0, pose.y, pose.yaw), drive.timestamps[12])
    with pytest.raises(PoseJump):
        p.push(drive.scan(12), Pose2D(pose.x, pose.y, pose.yaw + 1.0), drive.timestamps[12])
    got, want = _push_all(p, drive, range(12, 16)), _push_all(ref, drive, range(12, 16))
    for (_, x), (_, y) in zip(got, want):
        np.testing.assert_array_equal(x.forecast.raw_probs, y.forecast.raw_probs)


def test_reset_starts_over_and_observe_only_pushes_skip_the_prediction(rolling_dir, drive):
    p = StreamingPredictor.from_export_dir(rolling_dir, backend="onnxruntime")
    _push_all(p, drive, range(28))    # into the turn: a re-anchor is running
    p.reset()
    fresh = p.new_stream()
    got, want = _push_all(p, drive, range(28, 40)), _push_all(fresh, drive, range(28, 40))
    np.testing.assert_array_equal(got[-1][1].forecast.raw_probs, want[-1][1].forecast.raw_probs)
    lean = p.new_stream()
    quiet = _push_all(lean, drive, range(28, 39), forecast=False)
    assert all(r.forecast is None and r.steps == 1 for _, r in quiet)
    r = lean.push(drive.scan(39), drive.poses()[39], drive.timestamps[39])
    np.testing.assert_array_equal(r.forecast.raw_probs, got[-1][1].forecast.raw_probs)


def test_the_ego_frame_forecast_is_the_rolling_one_warped_once(rolling_dir, drive):
    ego = StreamingPredictor.from_export_dir(rolling_dir, backend="onnxruntime")
    rolling = ego.new_stream(StreamConfig(output_frame="rolling"))
    [*_, (_, e)] = _push_all(ego, drive, range(14))
    [*_, (_, r)] = _push_all(rolling, drive, range(14))
    fe, fr = e.forecast, r.forecast
    assert fe.frame == "ego" and fe.frame_pose == fe.t0_pose == drive.poses()[13]
    assert fr.frame == "rolling" and fr.frame_pose != fr.t0_pose
    # The sensor is within half a lattice step of its frame's origin.
    step_m = ROLLING.stride_cells * SPEC.resolution
    assert 0 < math.hypot(fr.frame_pose.x - fr.t0_pose.x, fr.frame_pose.y - fr.t0_pose.y) <= step_m / 2
    np.testing.assert_allclose(
        fe.raw_probs, warp_to_frame(fr.raw_probs, SPEC, fr.frame_pose, fe.t0_pose, BILINEAR), atol=1e-6)
    # The compensation's warp is deferred to its first read: read after the stream has moved
    # on, it is still this forecast's, and it is computed once.
    _push_all(ego, drive, range(14, 20))
    comp = fe.compensation
    assert comp is fe.compensation and comp.shape == fr.compensation.shape
    np.testing.assert_allclose(
        comp, warp_to_frame(fr.compensation, SPEC, fr.frame_pose, fe.t0_pose, BILINEAR), atol=1e-6)
    assert np.abs(comp).max() > 0


@pytest.mark.parametrize("reanchor_async", [False, True])
def test_a_push_that_fails_while_it_runs_leaves_the_rolling_carry_as_it_was(rolling_dir, drive,
                                                                           reanchor_async):
    """A backend failure at any network call of the caller's thread, on scans that trigger,
    run (in slices) and switch to re-anchors and on a late scan after a dropped one, leaves the
    stream's whole state (schedule, track, re-anchor) the very value it was; the stream then
    forecasts bit for bit what one that never failed forecasts."""
    config = StreamConfig(output_frame="rolling", reanchor_async=reanchor_async)
    model, backend = failing_model(rolling_dir)
    p = StreamingPredictor(model, config)
    control = StreamingPredictor(ExportedModel.load(rolling_dir, backend="onnxruntime"), config)
    _push_all(p, drive, range(20))
    _push_all(control, drive, range(20))
    steps, switched = {}, []
    for j in range(20, 44):
        if j == 33:   # a dropped scan: the next push runs a fill step first
            continue
        scan, pose, t = drive.scan(j), drive.poses()[j], drive.timestamps[j]
        before = p.stream_state

        def unchanged() -> None:
            assert p.stream_state is before

        failed, r = backend.fail_each_call(lambda: p.push(scan, pose, t), unchanged)
        c = control.push(scan, pose, t)
        # Every network call on the caller's thread failed once (two graphs per step).
        assert failed == 2 * c.steps
        steps[j] = c.steps
        switched += [j] if c.background_steps else []
        assert (r.steps, r.background_steps, r.frames_seen) == \
            (c.steps, c.background_steps, c.frames_seen)
        np.testing.assert_array_equal(r.forecast.raw_probs, c.forecast.raw_probs)
        np.testing.assert_array_equal(r.forecast.compensation, c.forecast.compensation)
        assert r.forecast.frame_pose == c.forecast.frame_pose
    # The failures fell in observed steps and prediction phases, in the fill step of the late
    # scan, and, without a worker, in the re-anchors' slices; with one, its re-anchors switched.
    assert min(steps.values()) == TAU_P and steps[34] >= TAU_P + 1
    if reanchor_async:
        assert len(switched) >= 3 and max(steps.values()) == TAU_P + 1
    else:
        assert not switched and max(steps.values()) > TAU_P + 1


def test_the_age_bound_is_optional_and_checked():
    """Records written before ``max_age`` existed read back equal; a bound the re-anchor lag
    could not honour is refused."""
    from ogm_infer.errors import ConfigError
    from ogm_infer.formulation import Formulation, RollingConfig

    old = {"kind": "rolling", "rolling": {"stride_cells": 4, "reanchor_deg": 15.0, "reanchor_lag": 2}}
    assert Formulation.from_dict(old).to_dict() == old
    aged = Formulation.make_rolling(max_age=30)
    assert Formulation.from_dict(aged.to_dict()) == aged and aged.rolling.max_age == 30
    with pytest.raises(ConfigError, match="max_age must exceed reanchor_lag"):
        RollingConfig(reanchor_lag=2, max_age=2)


def test_lattice_ties_fall_in_the_same_cells_and_forecasts_whatever_the_world_offset(rolling_dir,
                                                                                     drive):
    """A drive moving exactly half a lattice step per scan (a synthetic one) puts every other
    pose on a tie between two cells. Moving every pose by a UTM-sized offset changes the
    positions' rounding by about 1e-10 m; it must change neither the cells (ties round up) nor
    the streaming forecasts."""
    half = ROLLING.stride_cells * SPEC.resolution / 2
    n = 16
    poses = [Pose2D(j * half, j * half, 0.0) for j in range(n)]
    far = [Pose2D(p.x + 5e5, p.y + 5.7e6, p.yaw) for p in poses]
    near_anchor, far_anchor = make_anchor(poses[0], SPEC, ROLLING), make_anchor(far[0], SPEC, ROLLING)
    cells = [near_anchor.cell_of(p) for p in poses]
    assert cells == [((j + 1) // 2, (j + 1) // 2) for j in range(n)]
    assert [far_anchor.cell_of(p) for p in far] == cells

    config = StreamConfig(output_frame="rolling")
    streams = {name: StreamingPredictor.from_export_dir(rolling_dir, config=config,
                                                        backend="onnxruntime")
               for name in ("near", "far")}
    forecasts = 0
    for j in range(n):
        scan, t = drive.scan(j), drive.timestamps[j]
        near = streams["near"].push(scan, poses[j], t).forecast
        far_one = streams["far"].push(scan, far[j], t).forecast
        assert (near is None) == (far_one is None), j
        if near is None:
            continue
        forecasts += 1
        np.testing.assert_array_equal(near.raw_probs, far_one.raw_probs, err_msg=f"scan {j}")
        assert far_one.frame_pose.x - near.frame_pose.x == pytest.approx(5e5, abs=1e-6)
        assert far_one.frame_pose.y - near.frame_pose.y == pytest.approx(5.7e6, abs=1e-6)
    assert forecasts == n - TAU_I + 1
