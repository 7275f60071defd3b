"""The one definition of grid geometry, frames and poses. Every other module uses this file.

Frames
------
* **Sensor frame** (the lidar's, KITTI's Velodyne frame): x forward, y left, z up, metres,
  origin at the lidar's optical centre. A grid always belongs to the sensor frame of one scan.
* **World frame**: a fixed, right-handed, z-up frame. For KITTI it is the devkit's Mercator
  frame (x east, y north, z up), shifted so that the first frame's IMU sits at the origin; it is
  *not* rotated, so a yaw is a heading counter-clockwise from east. Users with other cars may use
  any fixed z-up frame (odometry, map), as long as every pose of a stream uses the same one.
* **Pose**: ``Pose2D(x, y, yaw)`` is the pose of the *sensor* frame in the world frame:
  ``p_world = R(yaw) @ p_sensor + (x, y)``, yaw in radians, counter-clockwise about +z. It is the
  SE(2) part of the SE(3) pose ``T_world_sensor`` (see :meth:`Pose2D.from_matrix4`). The runtime,
  the dataset builder and the HTTP API all take poses in this convention.
* ``T_a_b`` (a 3x3 or 4x4 homogeneous matrix) maps coordinates in frame ``b`` to frame ``a``.

Grid layout (image orientation: forward is up, left is left)
-------------------------------------------------------------
A grid is a ``(H, W)`` array, ``grid[row, col]``, row-major, float32 or uint8/bool.

* Row 0 is the far edge (``x = x_max``), row ``H - 1`` the near edge (``x = x_min``, the
  sensor's own position for the default spec). Rows count *backwards* along x.
* Column 0 is the left edge (``y = y_max``), column ``W - 1`` the right edge (``y = y_min``).
  Columns count *backwards* along y.
* Cell ``(row, col)`` covers ``x in (x_max - (row + 1) r, x_max - row r]`` and
  ``y in (y_max - (col + 1) r, y_max - col r]``; its centre is
  ``x = x_max - (row + 0.5) r``, ``y = y_max - (col + 0.5) r`` with ``r`` the resolution.
* A metric point ``(x, y)`` falls in cell ``row = floor((x_max - x) / r)``,
  ``col = floor((y_max - y) / r)``; it is inside the grid when ``0 <= row < H`` and
  ``0 <= col < W``.
* For OpenCV, pixel ``(u, v) = (col, row)`` has its centre at integer coordinates, so the
  continuous pixel of a metric point is ``u = (y_max - y) / r - 0.5``, ``v = (x_max - x) / r - 0.5``
  (:meth:`GridSpec.pixel_from_metric`).

The default :class:`GridSpec` is the paper's: 256 x 256 cells of 0.2 m, 0 to 51.2 m ahead of the
sensor and -25.6 to +25.6 m to its left and right. The sensor therefore sits at the middle of the
grid's *bottom* edge, which is the rotation centre when grids are warped between frames.

ROS ``nav_msgs/OccupancyGrid``
-----------------------------
ROS stores ``data[r * width + c]`` row-major starting at cell (0, 0), with ``c`` along the map's
x axis and ``r`` along its y axis, and ``info.origin`` the pose of cell (0, 0)'s outer corner.
:meth:`GridSpec.ros_map_metadata` places the map frame at the grid's corner
``(x_min, y_min)`` in the sensor frame with identity rotation, so ROS ``c`` runs along sensor +x
and ROS ``r`` along sensor +y: ``width = H`` (cells along x), ``height = W`` (cells along y) and
``ros[r, c] = grid[H - 1 - c, W - 1 - r]``, i.e. ``ros = grid[::-1, ::-1].T``
(:meth:`GridSpec.to_ros_layout`). Values are int8 0..100, -1 for unknown
(:func:`to_ros_occupancy`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config_dict import DictConfig
from .errors import ConfigError


@dataclass(frozen=True)
class GridSpec(DictConfig):
    """Geometry of a bird's-eye occupancy grid in the sensor frame (see the module docstring)."""

    rows: int = 256
    cols: int = 256
    resolution: float = 0.2
    x_min: float = 0.0
    y_min: float = -25.6

    def __post_init__(self) -> None:
        if self.rows <= 0 or self.cols <= 0:
            raise ConfigError(f"GridSpec needs positive rows and cols, got {self.rows}x{self.cols}")
        if not self.resolution > 0:
            raise ConfigError(f"GridSpec resolution must be positive, got {self.resolution}")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    @property
    def x_max(self) -> float:
        return self.x_min + self.rows * self.resolution

    @property
    def y_max(self) -> float:
        return self.y_min + self.cols * self.resolution

    @classmethod
    def centered(cls, rows: int, cols: int, resolution: float) -> "GridSpec":
        """A grid of ``rows x cols`` cells starting at the sensor and centred left-right on it
        (the reduced-scale grids of training and tests)."""
        return cls(rows=rows, cols=cols, resolution=resolution, x_min=0.0,
                   y_min=-cols * resolution / 2.0)

    # --- metric <-> cell ----------------------------------------------------------------------
    def metric_to_cell(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Integer (row, col) of the cells containing metric points; may lie outside the grid."""
        row = np.floor((self.x_max - np.asarray(x, dtype=np.float64)) / self.resolution)
        col = np.floor((self.y_max - np.asarray(y, dtype=np.float64)) / self.resolution)
        return row.astype(np.int64), col.astype(np.int64)

    def cell_to_metric(self, row: np.ndarray, col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Metric (x, y) of cell centres."""
        x = self.x_max - (np.asarray(row, dtype=np.float64) + 0.5) * self.resolution
        y = self.y_max - (np.asarray(col, dtype=np.float64) + 0.5) * self.resolution
        return x, y

    def contains(self, row: np.ndarray, col: np.ndarray) -> np.ndarray:
        row = np.asarray(row)
        col = np.asarray(col)
        return (row >= 0) & (row < self.rows) & (col >= 0) & (col < self.cols)

    def cell_centers(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) of every cell centre, each ``(H, W)`` float64."""
        rows, cols = np.meshgrid(np.arange(self.rows), np.arange(self.cols), indexing="ij")
        return self.cell_to_metric(rows, cols)

    def pixel_from_metric(self) -> np.ndarray:
        """3x3 affine taking metric ``(x, y, 1)`` to OpenCV pixel ``(u, v, 1)`` = (col, row)."""
        r = self.resolution
        return np.array(
            [[0.0, -1.0 / r, self.y_max / r - 0.5],
             [-1.0 / r, 0.0, self.x_max / r - 0.5],
             [0.0, 0.0, 1.0]]
        )

    def metric_from_pixel(self) -> np.ndarray:
        """Inverse of :meth:`pixel_from_metric`."""
        return np.linalg.inv(self.pixel_from_metric())

    # --- ROS ----------------------------------------------------------------------------------
    def ros_map_metadata(self, pose: "Pose2D | None" = None, z: float = 0.0) -> dict[str, Any]:
        """``nav_msgs/MapMetaData`` for :meth:`to_ros_layout` arrays. The origin is in the sensor
        frame; given the sensor's ``pose`` in a fixed frame (the module docstring's world frame:
        odometry, map), it is in that frame instead, at height ``z``: the grid's corner
        ``(x_min, y_min)`` carried by the pose, rotated by its yaw about +z."""
        corner = Pose2D(self.x_min, self.y_min, 0.0)
        origin = corner if pose is None else pose.compose(corner)
        return {
            "resolution": self.resolution,
            "width": self.rows,
            "height": self.cols,
            "origin": {
                "position": {"x": origin.x, "y": origin.y, "z": float(z)},
                "orientation": {"x": 0.0, "y": 0.0, "z": math.sin(origin.yaw / 2.0),
                                "w": math.cos(origin.yaw / 2.0)},
            },
        }

    def to_ros_layout(self, grid: np.ndarray) -> np.ndarray:
        """Reorder a ``(..., H, W)`` grid into ROS ``(..., height=W, width=H)`` row-major order."""
        if grid.shape[-2:] != self.shape:
            raise ValueError(f"grid shape {grid.shape[-2:]} does not match GridSpec {self.shape}")
        return np.swapaxes(grid[..., ::-1, ::-1], -1, -2)


def to_ros_occupancy(prob: np.ndarray, no_evidence: np.ndarray | None, spec: GridSpec) -> np.ndarray:
    """Probabilities in [0, 1] (``(..., H, W)``) to ROS int8 0..100 with -1 where no evidence."""
    occ = np.rint(np.clip(prob, 0.0, 1.0) * 100.0).astype(np.int8)
    if no_evidence is not None:
        occ = np.where(no_evidence, np.int8(-1), occ)
    return spec.to_ros_layout(occ)


@dataclass(frozen=True)
class Pose2D:
    """SE(2) pose of the sensor frame in the world frame (see the module docstring)."""

    x: float
    y: float
    yaw: float

    def __post_init__(self) -> None:
        if not all(math.isfinite(v) for v in (self.x, self.y, self.yaw)):
            raise ValueError(f"Pose2D must be finite, got {self}")

    def matrix(self) -> np.ndarray:
        """3x3 homogeneous ``T_world_sensor``."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return np.array([[c, -s, self.x], [s, c, self.y], [0.0, 0.0, 1.0]])

    @classmethod
    def from_matrix(cls, T: np.ndarray) -> "Pose2D":
        T = np.asarray(T, dtype=np.float64)
        return cls(float(T[0, 2]), float(T[1, 2]), math.atan2(T[1, 0], T[0, 0]))

    @classmethod
    def from_matrix4(cls, T: np.ndarray) -> "Pose2D":
        """SE(2) part of a 4x4 ``T_world_sensor``: translation x, y and the heading of the
        sensor's x axis projected on the world's xy plane."""
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise ValueError(f"expected a 4x4 matrix, got shape {T.shape}")
        return cls(float(T[0, 3]), float(T[1, 3]), math.atan2(T[1, 0], T[0, 0]))

    @classmethod
    def from_array(cls, a: np.ndarray) -> "Pose2D":
        a = np.asarray(a, dtype=np.float64).reshape(-1)
        if a.shape != (3,):
            raise ValueError(f"a pose is (x, y, yaw), got {a.shape[0]} values")
        return cls(float(a[0]), float(a[1]), float(a[2]))

    def as_array(self) -> np.ndarray:
        return np.array([self.x, self.y, self.yaw], dtype=np.float64)

    def inverse(self) -> "Pose2D":
        return Pose2D.from_matrix(np.linalg.inv(self.matrix()))

    def compose(self, other: "Pose2D") -> "Pose2D":
        """``self * other``."""
        return Pose2D.from_matrix(self.matrix() @ other.matrix())


def relative_transform(pose_a: Pose2D, pose_b: Pose2D) -> np.ndarray:
    """3x3 ``T_a_b = inv(T_world_a) @ T_world_b``: maps points in frame b into frame a."""
    return np.linalg.inv(pose_a.matrix()) @ pose_b.matrix()


def wrap_angle(a: float | np.ndarray) -> float | np.ndarray:
    """Angle(s) wrapped into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi
