"""The bound every pose must keep, first scan of a stream included: finite, ``|x|, |y| <=``
:data:`MAX_ABS_POSITION_M` and ``|yaw| <=`` :data:`MAX_ABS_YAW_RAD`.

The jump rule (``StreamConfig.max_speed_mps``, ``max_yaw_rate`` and their slacks) compares a
pose with the stream's last one, so it cannot catch a wild *first* pose: a first pose of 1e15 m
would be accepted, and every real scan after it refused as a jump. This bound can. It is loose
on purpose: 1e7 m holds every UTM easting and northing (and any local frame), and yaw is allowed
far past +-pi because unwrapped odometry headings grow with every turn; 1e6 rad is about 160,000
turns, while a float64 yaw that large still has sub-nanoradian resolution.
"""

from __future__ import annotations

import math

from .errors import InputError, StreamError

MAX_ABS_POSITION_M = 1e7
MAX_ABS_YAW_RAD = 1e6


class PoseOutOfBounds(StreamError, InputError):
    """A pose that is not finite or lies outside the bound; ``field`` names the component as the
    caller spelled it. As every :class:`~ogm_infer.errors.StreamError`, the stream it was pushed
    to is unchanged."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


def check_pose_bounds(x: float, y: float, yaw: float,
                      names: tuple[str, str, str] = ("x", "y", "yaw")) -> None:
    """Raise :class:`PoseOutOfBounds` naming the first component (by ``names``) that is not
    finite or is outside the bound."""
    for name, value, limit, unit in ((names[0], x, MAX_ABS_POSITION_M, "m"),
                                     (names[1], y, MAX_ABS_POSITION_M, "m"),
                                     (names[2], yaw, MAX_ABS_YAW_RAD, "rad")):
        if not math.isfinite(value):
            raise PoseOutOfBounds(f"pose field '{name}' must be finite, got {value}", name)
        if abs(value) > limit:
            raise PoseOutOfBounds(f"pose field '{name}' is {value!r}, outside +-{limit:g} {unit}",
                                  name)
