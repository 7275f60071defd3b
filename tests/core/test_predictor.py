"""StreamingPredictor in exact mode: warm-up, forecasts, typed errors and failures that leave the
stream unchanged, resets, the removed incremental mode, and per-stream thread safety."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from tiny_export import SPEC, tiny_export

from failing_backend import failing_model

from ogm_infer import (MODES, ConfigError, ConfigMismatch, ExportedModel, InvalidGrid, InvalidPose,
                       InvalidScan, NonMonotonicTimestamp, Pose2D, PoseJump, StreamConfig,
                       StreamError, StreamingPredictor)
from ogm_datasets.kitti import KittiDrive
from ogm_infer.scan_to_grid import GridFrame, PreprocessConfig
from ogm_datasets.segments import DriveGrids
from ogm_infer.warp import frames_to_common_frame
from ogm_infer.step_loop import rollout_exact


@pytest.fixture(scope="module")
def export_dir(tmp_path_factory):
    return tiny_export(tmp_path_factory, "diff2", "diff")


@pytest.fixture(scope="module")
def drive(kitti_root):
    return KittiDrive.open(kitti_root, "2011_09_26", "0013")


@pytest.fixture(scope="module")
def sample(drive):
    """The first 16 frames of the real sample: grids, poses, timestamps and raw scans."""
    g = DriveGrids(drive, SPEC, PreprocessConfig())
    frames = g.grids(range(16))
    return frames, g.poses[:16], drive.timestamps[:16], [drive.scan(i) for i in range(3)]


def _snapshot(p: StreamingPredictor):
    return p.stream_state, p.frames_seen, p.last_timestamp, len(p.stream_state.history)


def _assert_unchanged(p: StreamingPredictor, before) -> None:
    """The stream holds the very state value it held (and so the same history and counts)."""
    assert p.stream_state is before[0] and _snapshot(p)[1:] == before[1:]


def test_warm_up_then_forecast_in_the_current_frame(export_dir, sample):
    frames, poses, ts, _ = sample
    p = StreamingPredictor.from_export_dir(export_dir, backend="onnxruntime")
    for i in range(9):
        r = p.push_grid(frames[i], poses[i], ts[i])
        assert r.warming_up and r.forecast is None and r.frames_seen == i + 1
    r = p.push_grid(frames[9], poses[9], ts[9])
    f = r.forecast
    assert not r.warming_up and r.frames_seen == 10
    assert f.probs.shape == (10, 64, 64) and f.probs.dtype == np.float32
    assert f.compensation.shape == (10, 64, 64)
    assert f.t0_pose == poses[9] and f.t0_timestamp == ts[9] and f.spec == SPEC
    period = np.median(np.diff(ts[:10]))
    np.testing.assert_allclose(f.timestamps, ts[9] + period * np.arange(1, 11))
    # No evidence exactly where none of the 10 observed grids (in frame t0) saw anything.
    _, vis = frames_to_common_frame(frames[:10], poses[:10], poses[9], SPEC)
    assert np.array_equal(f.no_evidence, ~vis.any(axis=0))
    assert 0.2 < f.no_evidence.mean() < 0.9   # the camera's field of view hides a lot
    ros = f.ros_occupancy()
    assert ros.shape == (10, 64, 64)
    assert (ros == -1).sum() == 10 * f.no_evidence.sum()


def test_exact_mode_is_the_init_phase_rerun_over_the_last_frames(export_dir, sample):
    frames, poses, ts, _ = sample
    p = StreamingPredictor.from_export_dir(export_dir, backend="onnxruntime")
    for i in range(13):
        r = p.push_grid(frames[i], poses[i], ts[i])
    occ, vis = frames_to_common_frame(frames[3:13], poses[3:13], poses[12], SPEC)
    pred, _, _ = rollout_exact(p.model, (occ & vis).astype(np.float32)[None])
    np.testing.assert_array_equal(r.forecast.probs, pred.probs[0])


def test_observe_only_pushes_keep_the_history_and_skip_the_forecast(export_dir, sample):
    """A scan pushed with forecast=False enters the history exactly as a full push does: the
    next forecast is the same either way."""
    frames, poses, ts, _ = sample
    full = StreamingPredictor.from_export_dir(export_dir, backend="onnxruntime")
    lean = full.new_stream()
    for i in range(14):
        want = i in (9, 13)
        a = full.push_grid(frames[i], poses[i], ts[i])
        b = lean.push_grid(frames[i], poses[i], ts[i], forecast=want)
        assert b.frames_seen == a.frames_seen and b.forecast_requested == want
        if want:
            np.testing.assert_array_equal(b.forecast.probs, a.forecast.probs)
        else:
            assert b.forecast is None and not b.warming_up


def test_bad_input_raises_typed_errors_and_leaves_the_stream_unchanged(export_dir, sample):
    frames, poses, ts, scans = sample
    p = StreamingPredictor.from_export_dir(export_dir, backend="onnxruntime")
    p.push(scans[0], poses[0], ts[0])
    p.push(scans[1], poses[1], ts[1])
    before = _snapshot(p)
    nan_scan = scans[2].copy()
    nan_scan[5, 1] = np.nan
    bad = [
        (InvalidScan, "finite", lambda: p.push(nan_scan, poses[2], ts[2])),
        (InvalidScan, "float32", lambda: p.push(scans[2].astype(np.float64), poses[2], ts[2])),
        (InvalidScan, r"\(N, 4\)", lambda: p.push(scans[2][:, :3].copy(), poses[2], ts[2])),
        (InvalidScan, "at least one", lambda: p.push(np.zeros((0, 4), np.float32), poses[2], ts[2])),
        (InvalidPose, "finite", lambda: p.push(scans[2], (0.0, math.inf, 0.0), ts[2])),
        (NonMonotonicTimestamp, "not after", lambda: p.push(scans[2], poses[2], ts[1])),
        (PoseJump, "moved", lambda: p.push(scans[2], Pose2D(poses[1].x + 40, poses[1].y, poses[1].yaw), ts[2])),
        (PoseJump, "turned", lambda: p.push(scans[2], Pose2D(poses[1].x, poses[1].y, poses[1].yaw + 1.5), ts[2])),
        (InvalidGrid, "GridFrame", lambda: p.push_grid(np.zeros((64, 64), bool), poses[2], ts[2])),
        (InvalidGrid, "grid spec", lambda: p.push_grid(GridFrame(np.zeros((32, 32), bool), np.zeros((32, 32), bool)), poses[2], ts[2])),
    ]
    for err, msg, call in bad:
        with pytest.raises(err, match=msg):
            call()
        _assert_unchanged(p, before)
    assert issubclass(InvalidScan, ValueError) and issubclass(PoseJump, StreamError)
    assert p.push(scans[2], poses[2], ts[2]).frames_seen == 3


def test_a_time_gap_restarts_the_stream_and_says_so(export_dir, sample):
    frames, poses, ts, _ = sample
    p = StreamingPredictor.from_export_dir(export_dir, config=StreamConfig(max_gap_s=0.3),
                                           backend="onnxruntime")
    for i in range(10):
        assert p.push_grid(frames[i], poses[i], ts[i]).reset is False
    # After a gap the pose may be anywhere: no jump check against the stale pose.
    r = p.push_grid(frames[10], Pose2D(500.0, 0.0, 0.0), ts[9] + 0.9)
    assert r.reset and "gap" in r.reason and r.frames_seen == 1 and r.warming_up
    r = p.push_grid(frames[11], Pose2D(501.0, 0.0, 0.0), ts[9] + 1.0)
    assert not r.reset and r.frames_seen == 2


def test_a_push_that_fails_while_it_runs_leaves_the_stream_as_it_was(export_dir, sample):
    """A backend failure at any network call of a push (after validation) raises that failure,
    not a StreamError, and leaves the stream's state the very value it was: the next push
    forecasts bit for bit what a stream that never failed forecasts."""
    frames, poses, ts, _ = sample
    model, backend = failing_model(export_dir)
    p, control = StreamingPredictor(model), StreamingPredictor(ExportedModel.load(export_dir, backend="onnxruntime"))
    for i in range(9):
        p.push_grid(frames[i], poses[i], ts[i])
        control.push_grid(frames[i], poses[i], ts[i])
    for i in range(9, 13):
        before = _snapshot(p)
        failures, r = backend.fail_each_call(lambda: p.push_grid(frames[i], poses[i], ts[i]),
                                             lambda: _assert_unchanged(p, before))
        assert failures == 2 * (10 + 10 - 1)   # every call of a push's 19 steps of two graphs
        c = control.push_grid(frames[i], poses[i], ts[i])
        np.testing.assert_array_equal(r.forecast.raw_probs, c.forecast.raw_probs)
        np.testing.assert_array_equal(r.forecast.compensation, c.forecast.compensation)
        assert r.frames_seen == c.frames_seen == i + 1


def test_incremental_mode_was_removed_and_configs_naming_it_say_so(export_dir):
    removed = r"incremental mode was removed; the modes are exact, streaming"
    assert MODES == ("exact", "streaming")
    with pytest.raises(ConfigError, match=removed):
        StreamConfig(mode="incremental")
    with pytest.raises(ConfigError, match=removed):
        StreamConfig.from_dict({"mode": "incremental"})
    with pytest.raises(ConfigError, match=r"\['reanchor_every'\] served incremental mode only: "
                                          + removed):
        StreamConfig.from_dict({"mode": "exact", "reanchor_every": 5})
    with pytest.raises(ConfigError, match=removed):
        StreamingPredictor.from_export_dir(export_dir, mode="incremental", backend="onnxruntime")
    # A segment-trained model runs exact only; the options the old config kept still read.
    segment = StreamingPredictor.from_export_dir(export_dir, backend="onnxruntime")
    assert segment.model.metadata.formulation.modes == ("exact",)
    assert StreamConfig.from_dict({"mode": "exact", "max_gap_s": 0.3}).max_gap_s == 0.3


def test_streams_are_thread_safe(export_dir, sample):
    frames, poses, ts, _ = sample
    base = StreamingPredictor.from_export_dir(export_dir, backend="onnxruntime")
    streams = [base.new_stream() for _ in range(3)]
    errors: list[BaseException] = []

    def drive_stream(s):
        try:
            for i in range(12):
                s.push_grid(frames[i], poses[i], ts[i])
        except BaseException as e:  # collected and re-raised in the main thread
            errors.append(e)

    threads = [threading.Thread(target=drive_stream, args=(s,)) for s in streams]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    ref = base.new_stream()
    for i in range(13):
        r = ref.push_grid(frames[i], poses[i], ts[i])
    for s in streams:
        assert s.frames_seen == 12
        np.testing.assert_allclose(s.push_grid(frames[12], poses[12], ts[12]).forecast.probs,
                                   r.forecast.probs, atol=1e-6)


def test_a_contradicting_preprocessing_is_refused(export_dir):
    with pytest.raises(ConfigMismatch, match="blind_radius"):
        StreamingPredictor.from_export_dir(export_dir, preprocess=PreprocessConfig(blind_radius=2.0), backend="onnxruntime")
