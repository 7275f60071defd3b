"""Poses: the bound every pose keeps (ogm_infer.pose_bounds), and that forecasts do not depend on
where the world frame's origin is, so UTM-sized coordinates are as good as a local frame."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import KITTI_DATE, KITTI_DRIVE
from tiny_export import tiny_export

from ogm_datasets.kitti import KittiDrive
from ogm_infer.errors import InputError, StreamError
from ogm_infer.geometry import Pose2D
from ogm_infer.pose_bounds import (MAX_ABS_POSITION_M, MAX_ABS_YAW_RAD, PoseOutOfBounds,
                                   check_pose_bounds)
from ogm_infer import StreamingPredictor

# A UTM easting and northing (zone 32U, around Karlsruhe, where the KITTI drives are).
UTM_OFFSET = (5e5, 5.7e6)


@pytest.mark.parametrize("pose,field", [
    ((1e15, 0.0, 0.0), "x"), ((0.0, -1e308, 0.0), "y"), ((0.0, 0.0, 1e300), "yaw"),
    ((math.nan, 0.0, 0.0), "x"), ((0.0, math.inf, 0.0), "y"), ((0.0, 0.0, -math.inf), "yaw"),
    ((MAX_ABS_POSITION_M * (1 + 1e-12), 0.0, 0.0), "x"),
    ((0.0, 0.0, -MAX_ABS_YAW_RAD * (1 + 1e-12)), "yaw"),
])
def test_a_pose_outside_the_bound_is_refused_naming_its_field(pose, field):
    with pytest.raises(PoseOutOfBounds) as e:
        check_pose_bounds(*pose, names=("pose.x", "pose.y", "pose.yaw"))
    assert e.value.field == f"pose.{field}" and f"'pose.{field}'" in str(e.value)
    assert isinstance(e.value, InputError) and isinstance(e.value, StreamError)


def test_utm_coordinates_and_unwrapped_headings_are_within_the_bound():
    for pose in ((*UTM_OFFSET, 0.0), (-MAX_ABS_POSITION_M, MAX_ABS_POSITION_M, MAX_ABS_YAW_RAD),
                 (0.0, 0.0, 2 * math.pi * 1000)):
        check_pose_bounds(*pose)


@pytest.mark.parametrize("formulation", ["segment", "rolling"])
def test_forecasts_do_not_change_under_a_utm_sized_world_offset(tmp_path_factory, kitti_root,
                                                                 formulation):
    export = str(tiny_export(tmp_path_factory, "diff2", "diff", formulation=formulation))
    # onnxruntime fp32, as the tests that compare numbers pin it (CI's CPU varies).
    local, utm = (StreamingPredictor.from_export_dir(export, backend="onnxruntime")
                  for _ in range(2))
    drive = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    poses = drive.poses()
    compared = 0
    for j in range(24):
        pts, ts, p = drive.scan(j)[::4].copy(), float(drive.timestamps[j]), poses[j]
        a = local.push(pts, p, ts)
        b = utm.push(pts, Pose2D(p.x + UTM_OFFSET[0], p.y + UTM_OFFSET[1], p.yaw), ts)
        assert (a.forecast is None) == (b.forecast is None)
        if a.forecast is None:
            continue
        compared += 1
        # Relative poses are float64: the offset costs at most a float32 rounding of a
        # probability, never a cell of the grid.
        assert np.abs(a.forecast.probs - b.forecast.probs).max() <= 1e-6
        assert np.array_equal(a.forecast.no_evidence, b.forecast.no_evidence)
    assert compared >= 10


@pytest.mark.parametrize("wild", [(1e15, 0.0, 0.0), (0.0, 1e308, 0.0), (0.0, 0.0, 1e300)])
def test_the_runtime_refuses_a_wild_pose_first_or_later_and_keeps_its_stream(tmp_path_factory,
                                                                              kitti_root, wild):
    # A planner embedding the runtime gets the service's rule: a wild first pose is refused
    # (not accepted as warming up, to make every real scan after it a jump), and a wild later
    # pose leaves the stream as it was.
    export = str(tiny_export(tmp_path_factory, "diff2", "diff"))
    stream, control = (StreamingPredictor.from_export_dir(export, backend="onnxruntime")
                       for _ in range(2))
    drive = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    poses = drive.poses()
    pts0, ts0 = drive.scan(0)[::4].copy(), float(drive.timestamps[0])
    with pytest.raises(PoseOutOfBounds):
        stream.push(pts0, wild, ts0)
    assert stream.frames_seen == 0
    last = None
    for j in range(12):
        pts, ts = drive.scan(j)[::4].copy(), float(drive.timestamps[j])
        if j == 6:
            before = stream.stream_state
            with pytest.raises(PoseOutOfBounds):
                stream.push(pts, wild, ts)
            assert stream.stream_state is before
        a, last = stream.push(pts, poses[j], ts), control.push(pts, poses[j], ts)
        assert (a.forecast is None) == (last.forecast is None)
    assert a.forecast is not None
    np.testing.assert_array_equal(a.forecast.probs, last.forecast.probs)
