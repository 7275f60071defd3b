"""Egomotion on the real KITTI sample: grids built from real scans, warped with the drive's poses.

The car moves about 6 m in 5 frames, so the grid of frame k-5 laid unwarped over frame k misses
most static structure; warped into frame k with the two poses it must overlay it far better.
The sample barely turns, so this checks translation and the pose chain (OXTS -> Velodyne ->
SE(2)), not the yaw sign or the rotation centre (tests/core/test_geometry.py covers those).
"""

from __future__ import annotations

import numpy as np
import pytest

from ogm_infer.geometry import GridSpec
from ogm_datasets.kitti import KittiDrive
from ogm_infer.scan_to_grid import GridBuilder, GridFrame, PreprocessConfig
from ogm_infer.warp import NEAREST, warp_to_frame

from conftest import KITTI_DATE, KITTI_DRIVE

LAG = 5


@pytest.fixture(scope="module")
def drive_grids(kitti_root):
    drive = KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)
    center, width = drive.camera_fov()
    spec = GridSpec()
    builder = GridBuilder(spec, PreprocessConfig(fov_center_deg=center, fov_width_deg=width))
    return spec, [builder(drive.scan(i)) for i in range(drive.num_frames)], drive.poses()


def _overlap(a_occ, a_vis, b: GridFrame) -> tuple[int, int]:
    """Intersection and union of occupied cells, counted only where both grids saw the cell."""
    seen = a_vis & b.visible
    return int((a_occ & b.occupied & seen).sum()), int(((a_occ | b.occupied) & seen).sum())


def test_warping_frame_k_minus_5_into_frame_k_overlays_static_structure(drive_grids):
    spec, frames, poses = drive_grids
    totals = {"warped": np.zeros(2), "unwarped": np.zeros(2), "reversed": np.zeros(2)}
    per_frame = []
    for k in range(LAG, len(frames)):
        src, dst = frames[k - LAG], frames[k]
        ious = {}
        for name, (p_from, p_to) in {"warped": (poses[k - LAG], poses[k]),
                                     "reversed": (poses[k], poses[k - LAG])}.items():
            occ = warp_to_frame(src.occupied, spec, p_from, p_to, NEAREST)
            vis = warp_to_frame(src.visible, spec, p_from, p_to, NEAREST)
            ious[name] = _overlap(occ, vis, dst)
        ious["unwarped"] = _overlap(src.occupied, src.visible, dst)
        for name, iu in ious.items():
            totals[name] += iu
        per_frame.append({name: i / max(u, 1) for name, (i, u) in ious.items()})
    iou = {name: t[0] / t[1] for name, t in totals.items()}
    warped = np.array([f["warped"] for f in per_frame])
    unwarped = np.array([f["unwarped"] for f in per_frame])
    print(f"\noccupied-cell IoU, frame k-{LAG} onto frame k, {len(per_frame)} pairs: "
          f"warped {iou['warped']:.3f}, unwarped {iou['unwarped']:.3f}, "
          f"poses swapped {iou['reversed']:.3f}; per pair warped min {warped.min():.3f}, "
          f"unwarped max {unwarped.max():.3f}")
    assert iou["warped"] > 0.5
    assert iou["warped"] > 2.0 * iou["unwarped"]
    assert iou["warped"] > 2.0 * iou["reversed"]      # the motion's direction matters
    assert (warped > unwarped).all()
