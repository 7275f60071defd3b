"""scan_to_grid: ground removal, ray casting, field of view and input checks, on synthetic scans
with known geometry and on the real KITTI sample."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ogm_infer.geometry import GridSpec, Pose2D
from ogm_datasets.kitti import KittiDrive
from ogm_infer.errors import ConfigError
from ogm_infer.scan_to_grid import (GridBuilder, GridFrame, GridPlacement, InvalidScan,
                                    PreprocessConfig, azimuth_bins, scan_to_grid)

from conftest import KITTI_DATE, KITTI_DRIVE

SMALL = GridSpec.centered(rows=120, cols=120, resolution=0.2)   # 24 m ahead, +-12 m
ALL_AROUND = PreprocessConfig(fov_center_deg=0.0, fov_width_deg=360.0)
H = 1.73


def _scan(*parts: np.ndarray) -> np.ndarray:
    xyz = np.concatenate(parts).astype(np.float32)
    return np.concatenate([xyz, np.zeros((len(xyz), 1), np.float32)], axis=1)


def _ground(ground_z=lambda x, y: np.full_like(x, -H), r_max=30.0, shadow=None) -> np.ndarray:
    """Rings of ground returns every 0.4 m in range and 0.2 deg in azimuth, front half-plane.
    ``shadow(x, y)`` marks returns an obstacle hides from the sensor; they are left out."""
    r, az = np.meshgrid(np.arange(3.6, r_max, 0.4), np.radians(np.arange(-89.9, 90.0, 0.2)))
    x, y = (r * np.cos(az)).ravel(), (r * np.sin(az)).ravel()
    keep = ~shadow(x, y) if shadow is not None else np.ones(x.shape, bool)
    return np.stack([x[keep], y[keep], ground_z(x[keep], y[keep])], axis=1)


def _box(x0, x1, y0, y1, z0, z1, step=0.05) -> np.ndarray:
    """Returns on the faces of an upright box (dense, as a lidar sees a wall or a car's flank)."""
    g = np.mgrid[x0:x1 + 1e-9:step, y0:y1 + 1e-9:step, z0:z1 + 1e-9:step].reshape(3, -1).T
    on_face = ((np.isclose(g[:, 0], x0) | np.isclose(g[:, 0], x1))
               | (np.isclose(g[:, 1], y0) | np.isclose(g[:, 1], y1)))
    return g[on_face]


def _cell(spec: GridSpec, x: float, y: float) -> tuple[int, int]:
    r, c = spec.metric_to_cell(np.array([x]), np.array([y]))
    return int(r[0]), int(c[0])


# --- configuration and types ---------------------------------------------------------------------

def test_config_round_trips_through_json_and_rejects_unknown_keys():
    cfg = PreprocessConfig(ground_block_size=0.8, fov_center_deg=-0.4889, azimuth_bins=720)
    assert PreprocessConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg
    assert PreprocessConfig.from_dict({}) == PreprocessConfig()
    with pytest.raises(ConfigError, match=r"PreprocessConfig: unknown keys \['ground_threshold'\]"):
        PreprocessConfig.from_dict({**cfg.to_dict(), "ground_threshold": 0.2})
    with pytest.raises(ConfigError, match="azimuth_bins: expected an integer"):
        PreprocessConfig.from_dict({"azimuth_bins": 720.5})
    with pytest.raises(ConfigError, match="sensor_height: expected a number"):
        PreprocessConfig.from_dict({"sensor_height": True})   # bool is not a number


@pytest.mark.parametrize("bad", [dict(ground_method="ransac"), dict(height_min=2.0, height_max=1.0),
                                 dict(fov_width_deg=0.0), dict(ground_median_size=4),
                                 dict(blind_radius=90.0), dict(sensor_height=float("nan"))])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ValueError, match="invalid PreprocessConfig"):
        PreprocessConfig(**bad)


def test_grid_frame_input_encoding_and_checks():
    occ = np.zeros((4, 5), bool)
    vis = np.zeros((4, 5), bool)
    occ[1, 1] = occ[2, 2] = True
    vis[1, 1] = True
    x = GridFrame(occ, vis).input_grid()
    assert x.dtype == np.float32 and x.sum() == 1 and x[1, 1] == 1.0
    with pytest.raises(ValueError, match="differ in shape"):
        GridFrame(occ, vis[:3])
    with pytest.raises(ValueError, match="bool"):
        GridFrame(occ.astype(np.uint8), vis)


@pytest.mark.parametrize("points, message", [
    ([[1.0, 2.0, 3.0, 0.0]], "numpy array"),
    (np.zeros((10, 3), np.float32), r"shape \(N, 4\)"),
    (np.zeros(40, np.float32), r"shape \(N, 4\)"),
    (np.zeros((10, 4), np.float64), "float32"),
])
def test_bad_scans_raise_invalid_scan(points, message):
    with pytest.raises(InvalidScan, match=message):
        scan_to_grid(points, SMALL, PreprocessConfig())


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
def test_non_finite_points_raise_invalid_scan(value):
    points = _scan(_ground())
    points[7, 2] = value
    points[9, 3] = value
    with pytest.raises(InvalidScan, match="2 of .* points hold NaN or inf"):
        GridBuilder(SMALL)(points)
    assert issubclass(InvalidScan, ValueError)


def test_empty_scan_sees_nothing():
    f = GridBuilder(SMALL)(np.zeros((0, 4), np.float32))
    assert f.occupied.shape == SMALL.shape and not f.occupied.any() and not f.visible.any()


# --- ray casting and field of view ---------------------------------------------------------------

def test_wall_blocks_rays_and_open_ground_is_free():
    wall = _box(10.0, 10.4, -2.0, 2.0, -H, 0.5)
    # What a lidar sees: no ground behind the wall (azimuth inside its span, range beyond it).
    hidden = lambda x, y: (x > 10.0) & (np.abs(y / x) < 2.0 / 10.0)  # noqa: E731
    f = GridBuilder(SMALL, ALL_AROUND)(_scan(_ground(shadow=hidden), wall))
    xc, yc = SMALL.cell_centers()
    behind = (xc > 11.0) & (np.abs(yc) < 1.5 * xc / 10.0) & (np.abs(yc) < 2.0)
    before = (xc > 4.0) & (xc < 9.5) & (np.abs(yc) < 1.5)
    beside = (xc > 4.0) & (xc < 20.0) & (np.abs(yc) > 5.0) & (np.hypot(xc, yc) < 23.0)
    assert not f.visible[behind].any() and not f.occupied[behind].any()
    assert f.visible[before].all() and not f.occupied[before].any()
    assert f.visible[beside].all() and not f.occupied[beside].any()
    r, c = _cell(SMALL, 9.95, 0.0)          # the front face at x = 10.0
    assert f.occupied[r, c] and f.visible[r, c]
    # Along a ray without obstacles cells are free up to the farthest ground return only.
    short = GridBuilder(SMALL, ALL_AROUND)(_scan(_ground(r_max=15.0)))
    r_far, c_far = _cell(SMALL, 0.0 + 18.0, 6.0)
    r_near, c_near = _cell(SMALL, 12.0, 4.0)
    assert not short.visible[r_far, c_far] and short.visible[r_near, c_near]


def test_returns_beyond_the_grid_free_the_rays_that_reach_them():
    # Ground seen to 10 m only, and a facade 40 m ahead, past the grid and its ground margin.
    facade = _box(40.0, 40.4, -3.0, 3.0, -H, 3.0, step=0.1)
    near_ground = _ground(r_max=10.0)
    r, c = _cell(SMALL, 20.0, 0.5)
    assert not GridBuilder(SMALL, ALL_AROUND)(_scan(near_ground)).visible[r, c]
    assert GridBuilder(SMALL, ALL_AROUND)(_scan(near_ground, facade)).visible[r, c]


def test_a_thin_pole_blocks_the_rays_beside_it():
    # A 10 cm pole 10 m ahead spans three 0.25 deg azimuth bins; the bin dilation widens its
    # shadow by one bin on each side.
    pole = _box(10.0, 10.1, 0.0, 0.1, -H, 1.0, step=0.02)
    hidden = lambda x, y: (x > 10.0) & (y >= 0.0) & (y / x <= 0.01)  # noqa: E731
    scan = _scan(_ground(shadow=hidden), pole)
    f0 = GridBuilder(SMALL, PreprocessConfig(fov_width_deg=360.0, ray_dilation_bins=0))(scan)
    f1 = GridBuilder(SMALL, PreprocessConfig(fov_width_deg=360.0, ray_dilation_bins=1))(scan)
    r, c = _cell(SMALL, 21.9, 0.1)                # behind the pole
    assert not f0.visible[r, c] and not f1.visible[r, c]
    r, c = _cell(SMALL, 7.0, 0.1)                 # in front of it
    assert f0.visible[r, c] and f1.visible[r, c]
    assert (~f1.visible).sum() > (~f0.visible).sum()
    assert not (f1.visible & ~f0.visible).any()


def test_cells_outside_the_camera_fov_are_unknown_and_not_occupied():
    cfg = PreprocessConfig()                      # KITTI camera 2: about +-40.7 deg
    inside = _box(12.0, 12.4, 1.0, 1.4, -H, 0.5)                      # ~5 deg left
    outside = _box(6.0, 6.4, 8.0, 8.4, -H, 0.5)                       # ~53 deg left
    f = GridBuilder(SMALL, cfg)(_scan(_ground(), inside, outside))
    r, c = _cell(SMALL, 12.0, 1.2)                                    # front faces
    assert f.occupied[r, c] and f.visible[r, c]
    r, c = _cell(SMALL, 6.0, 8.2)
    assert not f.occupied[r, c] and not f.visible[r, c]
    xc, yc = SMALL.cell_centers()
    off_axis = np.abs(np.degrees(np.arctan2(yc, xc)) - cfg.fov_center_deg)
    assert not f.visible[off_axis > cfg.fov_width_deg / 2].any()
    assert f.visible[(off_axis < 30.0) & (np.hypot(xc, yc) > 5.0) & (np.hypot(xc, yc) < 11.0)].all()


def test_blind_ring_is_unknown():
    f = GridBuilder(SMALL, ALL_AROUND)(_scan(_ground(), _box(2.0, 2.2, -0.5, 0.5, -H, 0.0)))
    xc, yc = SMALL.cell_centers()
    rng = np.hypot(xc, yc)
    assert not f.visible[rng < ALL_AROUND.blind_radius].any()
    assert not f.occupied.any()                   # the box inside the blind ring is dropped
    assert f.visible[(rng > 4.0) & (rng < 8.0) & (xc > 1.0)].all()


# --- ground removal ------------------------------------------------------------------------------

def test_local_ground_follows_a_slope_that_a_flat_threshold_turns_into_rings():
    # The road climbs 8 % to the left and 3 % ahead; a car-sized box stands on it.
    slope = lambda x, y: -H + 0.08 * np.maximum(y, 0.0) + 0.03 * x  # noqa: E731
    car = _box(14.0, 18.0, 3.0, 4.8, 0.0, 1.5)
    car[:, 2] += slope(car[:, 0], car[:, 1])
    hidden = lambda x, y: (x > 14.0) & (y / x > 3.0 / 18.0) & (y / x < 4.8 / 14.0)  # noqa: E731
    scan = _scan(_ground(slope, shadow=hidden), car)
    local = GridBuilder(SMALL, ALL_AROUND)(scan)
    flat = GridBuilder(SMALL, PreprocessConfig(ground_method="flat", fov_width_deg=360.0))(scan)
    xc, yc = SMALL.cell_centers()
    on_car = (xc > 13.7) & (xc < 18.3) & (yc > 2.7) & (yc < 5.1)
    assert local.occupied[on_car].sum() >= 30
    assert not local.occupied[~on_car].any()      # not a single ring of ground
    assert flat.occupied[~on_car].sum() > 300     # the climbing ground becomes "obstacles"


def test_ground_returns_below_the_road_do_not_punch_holes():
    # A few stray returns 0.8 m under the road (reflections) must not make the road around them
    # an obstacle: the median over blocks discards them.
    stray = np.array([[12.0, -3.0, -H - 0.8], [20.0, 4.0, -H - 0.8], [8.0, 6.0, -H - 0.8]])
    f = GridBuilder(SMALL, ALL_AROUND)(_scan(_ground(), stray))
    assert not f.occupied.any()


def test_an_obstacle_seen_only_from_above_is_not_taken_for_ground():
    # A 5 m x 4 m flat-topped box 1.2 m tall (a trailer): the lidar sees its flanks and its top,
    # never the road under it, so the inner blocks' lowest return is the top. The step limit
    # keeps their ground near the road around it; without it the top would be "ground".
    sides = _box(10.0, 15.0, -2.0, 2.0, -H, -H + 1.2)
    top = np.mgrid[10.0:15.0:0.05, -2.0:2.0:0.05].reshape(2, -1).T
    top = np.concatenate([top, np.full((len(top), 1), -H + 1.2)], axis=1)
    hidden = lambda x, y: (x > 10.0) & (np.abs(y / x) < 2.0 / 10.0)  # noqa: E731
    scan = _scan(_ground(shadow=hidden), sides, top)
    xc, yc = SMALL.cell_centers()
    on_top = (xc > 10.2) & (xc < 14.8) & (np.abs(yc) < 1.8)
    assert GridBuilder(SMALL, ALL_AROUND)(scan).occupied[on_top].all()
    no_limit = PreprocessConfig(fov_width_deg=360.0, ground_step_passes=0)
    assert GridBuilder(SMALL, no_limit)(scan).occupied[on_top].mean() < 0.8


# --- the real sample -----------------------------------------------------------------------------

@pytest.fixture(scope="module")
def drive(kitti_root):
    return KittiDrive.open(kitti_root, KITTI_DATE, KITTI_DRIVE)


def _frames(drive, method: str) -> list[GridFrame]:
    center, width = drive.camera_fov()
    builder = GridBuilder(GridSpec(), PreprocessConfig(ground_method=method, fov_center_deg=center,
                                                       fov_width_deg=width))
    return [builder(drive.scan(i)) for i in range(drive.num_frames)]


def test_real_sample_road_ahead_is_free_and_ground_leaves_no_rings(drive):
    spec = GridSpec()
    xc, yc = spec.cell_centers()
    corridor = (xc > 5.0) & (xc < 30.0) & (np.abs(yc) < 1.5)
    local, flat = _frames(drive, "blocks"), _frames(drive, "flat")
    for f in local:
        assert not (f.occupied & ~f.visible).any()
    free = np.mean([(f.visible & ~f.occupied)[corridor].mean() for f in local])
    occ_corridor = np.mean([f.occupied[corridor].mean() for f in local])
    # Occupied share of the observed cells: a sloped street thresholded flat shows its far
    # ground as rings of "obstacles" (the sample's left side climbs ~0.5 m), local ground does not.
    occ_local = sum(int(f.occupied.sum()) for f in local) / sum(int(f.visible.sum()) for f in local)
    occ_flat = sum(int(f.occupied.sum()) for f in flat) / sum(int(f.visible.sum()) for f in flat)
    vis_local = np.mean([f.visible.mean() for f in local])
    vis_flat = np.mean([f.visible.mean() for f in flat])
    print(f"\ncorridor 5-30 m ahead, |y| < 1.5 m: free & visible {free:.3f}, "
          f"occupied {occ_corridor:.4f}")
    print(f"occupied / visible cells: local ground {occ_local:.4f}, "
          f"flat threshold {occ_flat:.4f}; visible share: {vis_local:.3f} vs {vis_flat:.3f}")
    # In the drive's second half a car drives ahead in the lane: its rear is occupied and its
    # shadow unknown, hence "mostly" free rather than all.
    assert free > 0.75
    assert occ_corridor < 0.03
    assert occ_local < 0.06
    assert occ_flat > 5 * occ_local
    assert vis_local > 1.5 * vis_flat     # false obstacles also shadow the road behind them


def test_fast_azimuth_bins_are_arctan2s_bit_for_bit():
    """The float32 fast path (OpenCV's approximate phase, arctan2 only near bin edges) must give
    the bins of the arctan2 formula exactly, on the axes, at +-pi and at every bin edge too."""
    rng = np.random.default_rng(7)
    for bins in (1440, 720, 8):
        edges = np.arange(bins) * 2 * np.pi / bins
        x = np.concatenate([rng.standard_normal(200_000) * 30, [0, 0, 1, -1, -1, 1e-30, -1e-30],
                            np.cos(edges) * 10, np.cos(edges + 1e-6) * 50]).astype(np.float32)
        y = np.concatenate([rng.standard_normal(200_000) * 30, [0, 1, 0, 0, -0.0, 0, -0.0],
                            np.sin(edges) * 10, np.sin(edges + 1e-6) * 50]).astype(np.float32)
        want = ((np.arctan2(y, x) + math.pi) * (bins / (2 * math.pi))).astype(np.intp)
        want[want >= bins] = 0
        got = azimuth_bins(x, y, bins)
        np.testing.assert_array_equal(got, want)
        assert got.min() >= 0 and got.max() < bins


@pytest.mark.parametrize("center,width", [(-0.49, 81.43), (60.0, 50.0), (-30.0, 10.0)])
def test_casting_rays_only_in_the_cameras_wedge_changes_no_cell(drive, center, width):
    """Returns outside the field of view are left out of the ray casting for speed; the grids
    must be those of casting every return, own frame and placed."""
    config = PreprocessConfig(fov_center_deg=center, fov_width_deg=width)
    fast = GridBuilder(GridSpec.centered(128, 128, 0.4), config)
    every = GridBuilder(GridSpec.centered(128, 128, 0.4), config, rays_in_view_only=False)
    placement = GridPlacement(Pose2D(0.7, -0.3, 0.2), 2, -1, 3, 0)
    for j in (0, 31, 63):
        points = drive.scan(j)
        for a, b in ((fast(points), every(points)),
                     (fast.build(points, placement), every.build(points, placement))):
            assert np.array_equal(a.occupied, b.occupied) and np.array_equal(a.visible, b.visible)
            assert a.visible.any()
