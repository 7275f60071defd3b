"""``ogm-prepare thin`` on the real KITTI sample: the ring of each point recovered from the point
order, exactly every 2nd or 4th ring kept, about half or a quarter of the points, and a copy
that reads as a KITTI drive and records what it kept."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ogm_datasets.kitti import KittiDrive, read_velodyne_bin
from ogm_datasets.prepare import main as prepare_main
from ogm_datasets.prepare_args import drives_source
from ogm_datasets.drive_setup import drive_sensor_setup
from ogm_datasets.thin import ThinError, laser_rings, thin_drive, thin_scan
from ogm_infer.lidar_presets import HDL_64E
from ogm_infer.scan_to_grid import PreprocessConfig

from conftest import KITTI_DATE, KITTI_DRIVE


@pytest.fixture(scope="module")
def drive_dir(kitti_root):
    return kitti_root / KITTI_DATE / f"{KITTI_DATE}_drive_{KITTI_DRIVE}_sync"


def test_each_laser_sweep_ends_in_one_azimuth_wrap(drive_dir):
    points = KittiDrive(drive_dir).scan(0)
    rings = laser_rings(points)
    assert rings[0] == 0 and np.all(np.diff(rings) >= 0)
    assert rings[-1] == 64                       # 64 wraps in the scan
    # One ring is one laser: its returns lie within a degree of one elevation.
    el = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    spread = [np.percentile(el[rings == k], 90) - np.percentile(el[rings == k], 10)
              for k in range(rings[-1] + 1)]
    assert np.median(spread) < 0.5
    medians = [np.median(el[rings == k]) for k in range(rings[-1] + 1)]
    assert np.all(np.diff(medians) < 0)          # stored top laser first


@pytest.mark.parametrize("rings,every,fraction", [(32, 2, 0.50), (16, 4, 0.25)])
def test_thin_keeps_exactly_every_nth_ring_of_the_sample(drive_dir, tmp_path, rings, every,
                                                         fraction):
    out, kept = thin_drive(drive_dir, tmp_path, rings)
    assert kept == pytest.approx(fraction, abs=0.01)
    src, dst = KittiDrive(drive_dir), KittiDrive(out)
    assert dst.num_frames == src.num_frames
    assert np.array_equal(dst.poses_matrix(), src.poses_matrix())
    for i in (0, src.num_frames // 2, src.num_frames - 1):
        full, thinned = src.scan(i), dst.scan(i)
        rings_full = laser_rings(full)
        keep = rings_full % every == 0
        # Exactly the points of every n-th ring, in their order...
        assert np.array_equal(thinned, full[keep])
        # ... and the copy's own rings are the kept ones, each still ending in its wrap.
        assert np.array_equal(laser_rings(thinned), rings_full[keep] // every)
    record = json.loads((out / "thin.json").read_text())
    assert (record["rings"], record["every"], record["lasers"]) == (rings, every, 64)
    assert drives_source(tmp_path, [out])["thinned"] == {"rings": rings, "every": every,
                                                         "lasers": 64}
    kitti = PreprocessConfig().sensor_setup()
    assert drive_sensor_setup(drive_dir, kitti) == kitti
    lidar = drive_sensor_setup(out, kitti).lidar
    assert lidar.beams.count == 64 // every and lidar.name == f"hdl64e-rings{64 // every}"
    assert np.array_equal(lidar.beams.elevations(), HDL_64E.beams.elevations()[::every])
    with pytest.raises(ThinError, match="exists"):
        thin_drive(drive_dir, tmp_path, rings)
    with pytest.raises(ThinError, match="already thinned"):
        thin_drive(out, tmp_path / "again", 16)


def test_the_command_thins_a_drive_and_refuses_a_ring_count_that_does_not_divide(
        kitti_root, tmp_path, capsys):
    assert prepare_main(["thin", "--root", str(kitti_root), "--drive", KITTI_DRIVE,
                         "--rings", "16", "--out", str(tmp_path)]) == 0
    assert "16 of 64 rings, 24.9 % of the points" in capsys.readouterr().out
    scan = read_velodyne_bin(tmp_path / KITTI_DATE / f"{KITTI_DATE}_drive_{KITTI_DRIVE}_sync"
                             / "velodyne_points" / "data" / "0000000000.bin")
    assert laser_rings(scan)[-1] == 16
    assert prepare_main(["thin", "--root", str(kitti_root), "--rings", "24",
                         "--out", str(tmp_path / "x")]) == 2
    assert "keep a whole fraction of the 64 lasers" in capsys.readouterr().err


def test_thin_scan_on_a_made_up_order():
    az = np.concatenate([np.linspace(-3.0, 3.0, 10)] * 4)        # four sweeps, three wraps
    points = np.column_stack([np.cos(az), np.sin(az), np.repeat([0.1, 0.0, -0.1, -0.2], 10),
                              np.zeros(40)]).astype(np.float32)
    assert np.array_equal(laser_rings(points), np.repeat([0, 1, 2, 3], 10))
    assert np.array_equal(thin_scan(points, 2)[:, 2], np.repeat(np.float32([0.1, -0.1]), 10))
