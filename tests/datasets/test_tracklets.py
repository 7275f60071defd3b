import math
from pathlib import Path

import numpy as np
import pytest

from kitti_copy import copy_drive
from ogm_infer.geometry import GridSpec
from ogm_datasets.kitti import KittiDrive, KittiFormatError
from ogm_datasets.tracklets import Box, TrackletFormatError, boxes_at_frame, boxes_to_mask, parse_tracklets

XML = Path(__file__).parents[1] / "fixtures" / "tracklet_labels.xml"


def test_parses_the_devkit_format():
    car, ped = parse_tracklets(XML)
    assert (car.object_type, car.height, car.width, car.length) == ("Car", 1.5, 1.7, 4.2)
    assert car.first_frame == 0 and car.last_frame == 2 and car.poses.shape == (3, 6)
    assert car.poses[2] == pytest.approx([14.45, 0.5, -1.7, 0.0, 0.0, math.pi / 6])
    assert list(car.truncation) == [0, 0, 2] and list(car.occlusion) == [0, 1, 0]
    assert (ped.object_type, ped.first_frame, ped.last_frame) == ("Pedestrian", 2, 3)


def test_boxes_per_frame():
    tracklets = parse_tracklets(XML)
    assert [b.object_type for b in boxes_at_frame(tracklets, 0)] == ["Car"]
    assert [b.track_id for b in boxes_at_frame(tracklets, 2)] == [0, 1]
    assert [b.object_type for b in boxes_at_frame(tracklets, 3)] == ["Pedestrian"]
    assert boxes_at_frame(tracklets, 4) == []
    b = boxes_at_frame(tracklets, 1)[0]
    assert (b.x, b.y, b.yaw, b.length, b.width) == pytest.approx((13.25, 0.0, math.pi / 2, 4.2, 1.7))


def _margins(box: Box, spec: GridSpec) -> np.ndarray:
    """Signed distance of every cell centre inside the rotated footprint's edges (> 0 inside)."""
    x, y = spec.cell_centers()
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    lx = c * (x - box.x) + s * (y - box.y)
    ly = -s * (x - box.x) + c * (y - box.y)
    return np.minimum(box.length / 2 - np.abs(lx), box.width / 2 - np.abs(ly))


def test_footprint_mask_matches_the_geometry():
    spec = GridSpec()
    car0 = boxes_at_frame(parse_tracklets(XML), 0)[0]
    mask = boxes_to_mask([car0], spec)
    assert mask.dtype == bool and mask.shape == spec.shape
    rows, cols = np.nonzero(mask)
    # x in (9.95, 14.15) touches the cells of centres 9.9 .. 14.1 (22 rows),
    # y in (-0.85, 0.85) those of centres -0.9 .. 0.9 (10 columns)
    assert mask.sum() == 22 * 10
    assert (rows.min(), rows.max()) == tuple(spec.metric_to_cell(np.array([14.1, 9.9]), np.zeros(2))[0])
    assert (cols.min(), cols.max()) == (123, 132)
    half_diagonal = spec.resolution * math.sqrt(0.5)
    for frame in range(4):
        for box in boxes_at_frame(parse_tracklets(XML), frame):
            margin = _margins(box, spec)
            m = boxes_to_mask([box], spec)
            # every centre inside (beyond OpenCV's sub-pixel rounding), and no cell beyond the boundary ones
            assert np.all(m[margin > 0.05 * spec.resolution]), (frame, box.object_type)
            assert not np.any(m[margin < -half_diagonal]), (frame, box.object_type)


def test_rotated_box_turns_its_footprint():
    spec = GridSpec()
    turned = boxes_at_frame(parse_tracklets(XML), 1)[0]          # yaw 90 deg: long side across
    rows, cols = np.nonzero(boxes_to_mask([turned], spec))
    assert np.ptp(cols) > 2 * np.ptp(rows)
    ped = boxes_at_frame(parse_tracklets(XML), 2)[1]              # 5 m to the right
    rows, cols = np.nonzero(boxes_to_mask([ped], spec))
    assert cols.min() > spec.cols // 2 and rows.mean() == pytest.approx((51.2 - 8.0) / 0.2, abs=1)
    both = boxes_to_mask(boxes_at_frame(parse_tracklets(XML), 2), spec)
    assert both.sum() == sum(boxes_to_mask([b], spec).sum() for b in boxes_at_frame(parse_tracklets(XML), 2))
    assert not boxes_to_mask([], spec).any()


def test_box_outside_the_grid_is_clipped():
    spec = GridSpec.centered(64, 64, 0.4)
    behind = Box(track_id=0, object_type="Car", x=-5.0, y=0.0, z=0.0, yaw=0.0, length=4.0,
                 width=2.0, height=1.5)
    edge = Box(track_id=1, object_type="Car", x=1.0, y=0.0, z=0.0, yaw=0.0, length=4.0,
               width=2.0, height=1.5)
    assert not boxes_to_mask([behind], spec).any()
    assert boxes_to_mask([edge], spec).sum() == 8 * 6     # x in [0, 3) -> 8 rows of 0.4 m, y (-1, 1) 6 columns


@pytest.mark.parametrize("edit, message", [
    (lambda s: s.replace("<count>2</count>", "<count>3</count>", 1), "says 3 but holds 2"),
    (lambda s: s.replace("<l>4.200000</l>", "", 1), "tracklet 0 has no <l>"),
    (lambda s: s.replace("<tx>13.250000</tx>", "<tx>abc</tx>"), r"tracklet 0 pose 1 <tx> is not a number"),
    (lambda s: s.replace("</tracklets>", ""), "not well-formed XML"),
    (lambda s: s.replace("<count>3</count>", "<count>x</count>"), "tracklet 0 <poses> <count> is not a count"),
    (lambda s: s.replace("<h>1.750000</h>", "<h>0</h>"), "tracklet 1 has a non-positive size"),
])
def test_malformed_files(tmp_path, edit, message):
    bad = tmp_path / "tracklet_labels.xml"
    bad.write_text(edit(XML.read_text()))
    with pytest.raises(TrackletFormatError, match=message) as info:
        parse_tracklets(bad)
    assert str(bad) in str(info.value)


def test_drive_with_labels(kitti_root, tmp_path):
    drive_dir = copy_drive(kitti_root, tmp_path, frames=5)
    (drive_dir / "tracklet_labels.xml").write_text(XML.read_text())
    drive = KittiDrive(drive_dir)
    assert len(drive.tracklets) == 2
    assert [b.object_type for b in drive.object_boxes(2)] == ["Car", "Pedestrian"]
    assert drive.object_boxes(4) == []
    (drive_dir / "tracklet_labels.xml").write_text(XML.read_text().replace("<count>2</count>", "<count>1</count>", 1))
    with pytest.raises(KittiFormatError, match="tracklet_labels.xml"):
        KittiDrive(drive_dir)
    short = copy_drive(kitti_root, tmp_path / "short", frames=3)
    (short / "tracklet_labels.xml").write_text(XML.read_text())
    with pytest.raises(KittiFormatError, match="tracklet 1 runs to frame 3 but the drive has 3 frames"):
        KittiDrive(short)
