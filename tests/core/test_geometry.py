import math

import numpy as np
import pytest

from ogm_infer.geometry import GridSpec, Pose2D, relative_transform, to_ros_occupancy
from ogm_infer.warp import BILINEAR, warp_to_frame


def test_default_spec_is_the_papers():
    s = GridSpec()
    assert s.shape == (256, 256)
    assert s.x_max == pytest.approx(51.2)
    assert (s.y_min, s.y_max) == (pytest.approx(-25.6), pytest.approx(25.6))


def test_axes_forward_is_up_left_is_left():
    s = GridSpec()
    row, col = s.metric_to_cell(np.array([0.1, 51.1, 25.0]), np.array([25.5, -25.5, 0.1]))
    assert (row[0], col[0]) == (255, 0)      # near, far left
    assert (row[1], col[1]) == (0, 255)      # far, far right
    assert (row[2], col[2]) == (131, 127)    # 25 m ahead, just left of the centre line


def test_metric_cell_round_trip():
    s = GridSpec(rows=64, cols=48, resolution=0.4, x_min=-2.0, y_min=-9.6)
    rows, cols = np.meshgrid(np.arange(64), np.arange(48), indexing="ij")
    x, y = s.cell_to_metric(rows, cols)
    r2, c2 = s.metric_to_cell(x, y)
    assert np.array_equal(r2, rows) and np.array_equal(c2, cols)
    pix = s.pixel_from_metric() @ np.stack([x.ravel(), y.ravel(), np.ones(x.size)])
    assert np.allclose(pix[0], cols.ravel()) and np.allclose(pix[1], rows.ravel())


def test_pose_algebra():
    a = Pose2D(3.0, -1.0, 0.7)
    b = Pose2D(-2.0, 4.0, -2.5)
    assert np.allclose(a.compose(a.inverse()).as_array(), 0.0, atol=1e-12)
    T = relative_transform(a, b)
    assert np.allclose(a.matrix() @ T, b.matrix())
    with pytest.raises(ValueError):
        Pose2D(float("nan"), 0.0, 0.0)


def _dot(spec, x, y):
    g = np.zeros(spec.shape, np.float32)
    r, c = spec.metric_to_cell(x, y)
    g[r, c] = 1.0
    return g


def _where(g):
    return tuple(np.argwhere(g > 0.5)[0])


@pytest.mark.parametrize("yaw", [math.pi / 2, -math.pi / 2, 0.3])
def test_warp_rotates_about_the_sensor(yaw):
    """A static point seen from a sensor that turned by ``yaw`` in place appears rotated by
    ``-yaw`` about the sensor, i.e. about the middle of the bottom edge."""
    s = GridSpec()
    px, py = 20.1, 5.1
    g = _dot(s, px, py)
    w = warp_to_frame(g, s, Pose2D(0, 0, 0), Pose2D(0, 0, yaw))
    c, sn = math.cos(-yaw), math.sin(-yaw)
    qx, qy = c * px - sn * py, sn * px + c * py
    if qx <= 0:
        assert w.max() == 0  # rotated behind the sensor: out of the grid
        return
    assert _where(w) == tuple(int(v) for v in s.metric_to_cell(qx, qy))


def test_warp_translation_and_unknown_border():
    s = GridSpec()
    g = _dot(s, 20.1, -3.1)
    w = warp_to_frame(g, s, Pose2D(10.0, 5.0, math.pi / 2), Pose2D(10.0, 7.0, math.pi / 2))
    # moved 2 m forward (world +y is the sensor's +x here): the point is 2 m nearer
    assert _where(w) == tuple(int(v) for v in s.metric_to_cell(18.1, -3.1))
    vis = warp_to_frame(np.ones(s.shape, bool), s, Pose2D(0, 0, 0), Pose2D(5.0, 0, 0))
    assert vis.dtype == bool and not vis[:25].any() and vis[30:].all()
    p = warp_to_frame(np.full(s.shape, 0.5, np.float32), s, Pose2D(0, 0, 0), Pose2D(0, 0, 0), BILINEAR)
    assert np.allclose(p, 0.5)


def test_ros_layout():
    s = GridSpec(rows=4, cols=3, resolution=0.5)
    g = np.arange(12, dtype=np.float32).reshape(4, 3) / 11.0
    ros = s.to_ros_layout(g)
    assert ros.shape == (3, 4)
    meta = s.ros_map_metadata()
    # ROS cell (r, c) centre in the sensor frame, then our cell at that point
    for r in range(3):
        for c in range(4):
            x = meta["origin"]["position"]["x"] + (c + 0.5) * s.resolution
            y = meta["origin"]["position"]["y"] + (r + 0.5) * s.resolution
            row, col = s.metric_to_cell(x, y)
            assert ros[r, c] == g[row, col]
    occ = to_ros_occupancy(g, g > 0.9, s)
    assert occ.dtype == np.int8 and occ.min() == -1 and occ.max() == 82


def test_ros_origin_in_a_fixed_frame_is_carried_by_the_pose():
    # A ROS reader places cell (r, c) at origin + R(origin yaw) (c + 0.5, r + 0.5) res; that
    # world point must be where the pose puts our cell's centre.
    s = GridSpec(rows=4, cols=3, resolution=0.5, x_min=1.0, y_min=-0.75)
    pose = Pose2D(10.0, -4.0, 2.5)
    meta = s.ros_map_metadata(pose, z=-1.5)
    o, q = meta["origin"]["position"], meta["origin"]["orientation"]
    assert o["z"] == -1.5 and q["x"] == q["y"] == 0.0
    yaw = 2.0 * np.arctan2(q["z"], q["w"])
    R = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    for r in range(3):
        for c in range(4):
            world = np.array([o["x"], o["y"]]) + R @ ((np.array([c, r]) + 0.5) * s.resolution)
            row, col = s.metric_to_cell(*(np.linalg.inv(pose.matrix()) @ [*world, 1.0])[:2])
            ros_cell = s.to_ros_layout(np.arange(12).reshape(4, 3))[r, c]
            assert ros_cell == row * 3 + col
    assert s.ros_map_metadata() == s.ros_map_metadata(None)
