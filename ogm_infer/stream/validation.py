"""What a push is checked for before anything runs, and the accepted scan it becomes.

Every check raises a typed :class:`~ogm_infer.errors.StreamError` and changes nothing: the
stream commits a push only after its mode has run it (validate, compute, then commit).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..errors import InvalidGrid, InvalidPose, InvalidScan, InvalidTimestamp, PoseJump
from ..pose_bounds import check_pose_bounds
from ..geometry import GridSpec, Pose2D, wrap_angle
from ..scan_to_grid import GridBuilder, GridFrame, ScanPoints
from .config import StreamConfig


@dataclass(frozen=True)
class AcceptedScan:
    """One accepted scan: its grid in its own sensor frame (exact mode, or a pushed
    :class:`GridFrame`) and/or its points (streaming mode rasterises them itself, in its frame
    and in each re-anchor's)."""

    grid: GridFrame | None
    pose: Pose2D
    timestamp: float
    points: ScanPoints | None = None


def check_pose(pose: Any) -> Pose2D:
    """The pose as a ``Pose2D`` inside the bound every pose keeps, a stream's first included
    (:mod:`ogm_infer.pose_bounds`: the jump rule alone cannot catch a wild first pose)."""
    if not isinstance(pose, Pose2D):
        try:
            pose = Pose2D.from_array(np.asarray(pose, dtype=np.float64))
        except (ValueError, TypeError) as e:
            raise InvalidPose(f"pose must be a finite Pose2D or (x, y, yaw): {e}") from None
    check_pose_bounds(pose.x, pose.y, pose.yaw)
    return pose


def check_timestamp(ts: Any) -> float:
    try:
        t = float(ts)
    except (TypeError, ValueError):
        raise InvalidTimestamp(f"timestamp must be a number of seconds, got {ts!r}") from None
    if not math.isfinite(t):
        raise InvalidTimestamp(f"timestamp must be finite, got {t}")
    return t


def check_jump(config: StreamConfig, last: AcceptedScan, pose: Pose2D, gap: float) -> None:
    """Refuse a pose farther from the last scan's than the configured speeds allow in ``gap``."""
    dist = math.hypot(pose.x - last.pose.x, pose.y - last.pose.y)
    dyaw = abs(float(wrap_angle(pose.yaw - last.pose.yaw)))
    if dist > config.max_speed_mps * gap + config.jump_slack_m:
        raise PoseJump(f"pose moved {dist:.2f} m in {gap:.3f} s (limit "
                       f"{config.max_speed_mps} m/s + {config.jump_slack_m} m)")
    if dyaw > config.max_yaw_rate * gap + config.jump_slack_rad:
        raise PoseJump(f"pose turned {math.degrees(dyaw):.1f} deg in {gap:.3f} s (limit "
                       f"{config.max_yaw_rate} rad/s + {config.jump_slack_rad} rad)")


def accept_scan(data: np.ndarray | GridFrame, pose: Pose2D, timestamp: float, spec: GridSpec,
                builder: GridBuilder, needs_grids: bool) -> AcceptedScan:
    """A pushed grid (copied) or scan, checked; a scan's grid is built here when the mode
    needs grids, else its points are kept, read once for every grid built of them
    (:class:`ScanPoints`, a copy: the caller may reuse its buffer)."""
    if isinstance(data, GridFrame):
        if data.occupied.shape != spec.shape:
            raise InvalidGrid(f"grid shape {data.occupied.shape} does not match the model's "
                              f"grid spec {spec.shape}")
        return AcceptedScan(GridFrame(data.occupied.copy(), data.visible.copy()), pose, timestamp)
    points = builder.points(data)
    if len(points) == 0:
        raise InvalidScan("a scan must hold at least one point, got an empty array")
    if needs_grids:
        return AcceptedScan(builder(points), pose, timestamp)
    return AcceptedScan(None, pose, timestamp, points)
