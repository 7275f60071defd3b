"""StreamingPredictor: warm-up, forecasts, typed errors that leave the stream unchanged, resets,
both state modes, batching across streams and per-stream thread safety."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest
from tiny_export import SPEC, tiny_export

from ogm_infer.geometry import Pose2D
from ogm_datasets.kitti import KittiDrive
from ogm_infer.errors import ConfigMismatch
from ogm_infer.predictor import (BatchError, InvalidGrid, InvalidPose, InvalidScan, NonMonotonicTimestamp,
                                 PoseJump, StreamConfig, StreamError, StreamingPredictor,
                                 PushRequest, push_batch, state_spec, warp_state)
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
    return (p.frames_seen, p.last_timestamp, len(p._frames), p._carry is None)


def test_warm_up_then_forecast_in_the_current_frame(export_dir, sample):
    frames, poses, ts, _ = sample
    p = StreamingPredictor.from_export_dir(export_dir)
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
    p = StreamingPredictor.from_export_dir(export_dir)
    for i in range(13):
        r = p.push_grid(frames[i], poses[i], ts[i])
    occ, vis = frames_to_common_frame(frames[3:13], poses[3:13], poses[12], SPEC)
    pred, _, _ = rollout_exact(p.model, (occ & vis).astype(np.float32)[None])
    np.testing.assert_array_equal(r.forecast.probs, pred.probs[0])


@pytest.mark.parametrize("mode", ["exact", "incremental"])
def test_observe_only_pushes_keep_the_history_and_skip_the_forecast(export_dir, sample, mode):
    """A scan pushed with forecast=False enters the history (and, incrementally, the state)
    exactly as a full push does: the next forecast is the same either way."""
    frames, poses, ts, _ = sample
    full = StreamingPredictor.from_export_dir(export_dir, mode=mode)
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
    p = StreamingPredictor.from_export_dir(export_dir)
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
        assert _snapshot(p) == before
    assert issubclass(InvalidScan, ValueError) and issubclass(PoseJump, StreamError)
    assert p.push(scans[2], poses[2], ts[2]).frames_seen == 3


def test_a_time_gap_restarts_the_stream_and_says_so(export_dir, sample):
    frames, poses, ts, _ = sample
    p = StreamingPredictor.from_export_dir(export_dir, config=StreamConfig(max_gap_s=0.3))
    for i in range(10):
        assert p.push_grid(frames[i], poses[i], ts[i]).reset is False
    # After a gap the pose may be anywhere: no jump check against the stale pose.
    r = p.push_grid(frames[10], Pose2D(500.0, 0.0, 0.0), ts[9] + 0.9)
    assert r.reset and "gap" in r.reason and r.frames_seen == 1 and r.warming_up
    r = p.push_grid(frames[11], Pose2D(501.0, 0.0, 0.0), ts[9] + 1.0)
    assert not r.reset and r.frames_seen == 2


@pytest.mark.parametrize("options", [{}, {"fed_back_features": "advected"},
                                     {"compensation_prior": "constant_velocity"}])
def test_incremental_matches_exact_without_motion_and_reanchors(tmp_path_factory, sample, options):
    export_dir = tiny_export(tmp_path_factory, "diff2", "diff", **options)
    frames, _, ts, _ = sample
    still = Pose2D(3.0, -2.0, 0.4)
    ex = StreamingPredictor.from_export_dir(export_dir)
    inc = ex.new_stream(StreamConfig(mode="incremental"))
    for i in range(10):
        re, ri = ex.push_grid(frames[i], still, ts[i]), inc.push_grid(frames[i], still, ts[i])
    # Same frames, no egomotion to warp the state with: the carried state is the exact one.
    np.testing.assert_allclose(ri.forecast.probs, re.forecast.probs, atol=1e-5)
    anchored = ex.new_stream(StreamConfig(mode="incremental", reanchor_every=1))
    for i in range(12):
        ra = anchored.push_grid(frames[i], still, ts[i])
    re = ex.push_grid(frames[10], still, ts[10])
    re = ex.push_grid(frames[11], still, ts[11])
    np.testing.assert_allclose(ra.forecast.probs, re.forecast.probs, atol=1e-6)


def test_state_warp_moves_state_with_the_egomotion():
    spec = SPEC
    s = state_spec(spec, (16, 16))
    assert s.resolution == pytest.approx(3.2) and s.x_max == pytest.approx(spec.x_max)
    a = np.zeros((1, 2, 16, 16), np.float32)
    a[0, :, 8, 8] = 1.0
    # The car drives 3.2 m (one state cell) forward: things ahead come one cell nearer.
    out = warp_state({"k": a}, spec, Pose2D(0, 0, 0), Pose2D(3.2, 0, 0))["k"]
    assert out[0, 0, 9, 8] == pytest.approx(1.0) and out[0, 0, 8, 8] == pytest.approx(0.0)


def test_push_batch_equals_separate_pushes_and_isolates_bad_requests(export_dir, sample):
    frames, poses, ts, _ = sample
    base = StreamingPredictor.from_export_dir(export_dir)
    a, b, c = base, base.new_stream(), base.new_stream(StreamConfig(mode="incremental"))
    solo_a, solo_c = base.new_stream(), base.new_stream(StreamConfig(mode="incremental"))
    for i in range(11):
        j = i + 3
        res = push_batch([PushRequest(a, frames[i], poses[i], ts[i]),
                          PushRequest(b, frames[j], poses[j], ts[j]),
                          PushRequest(c, frames[i], poses[i], ts[i])])
        ra, rc = solo_a.push_grid(frames[i], poses[i], ts[i]), solo_c.push_grid(frames[i], poses[i], ts[i])
    assert res[0].forecast is not None and res[1].forecast is not None
    np.testing.assert_allclose(res[0].forecast.probs, ra.forecast.probs, atol=1e-5)
    np.testing.assert_allclose(res[2].forecast.probs, rc.forecast.probs, atol=1e-5)
    assert not np.allclose(res[0].forecast.probs, res[1].forecast.probs)
    before = _snapshot(b)
    res = push_batch([PushRequest(a, frames[11], poses[11], ts[11]),
                      PushRequest(b, frames[12], poses[12], ts[0])])
    assert isinstance(res[1], NonMonotonicTimestamp) and res[0].forecast is not None
    assert _snapshot(b) == before
    with pytest.raises(BatchError, match="PushRequest"):
        push_batch([(a, frames[12], poses[12], ts[12])])
    assert _snapshot(b) == before


def test_streams_are_thread_safe(export_dir, sample):
    frames, poses, ts, _ = sample
    base = StreamingPredictor.from_export_dir(export_dir)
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
        StreamingPredictor.from_export_dir(export_dir, preprocess=PreprocessConfig(blind_radius=2.0))
