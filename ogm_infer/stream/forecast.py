"""A forecast: ``tau_p`` predicted grids with their times, frame and evidence mask, and the one
function that makes it from a prediction phase's output."""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..export_format import ModelMetadata
from ..geometry import GridSpec, Pose2D, to_ros_occupancy
from .validation import AcceptedScan


@dataclass
class Forecast:
    """``tau_p`` predicted grids in the ego frame at time ``t0`` (the latest scan).

    ``probs[k]`` is the occupancy probability at ``timestamps[k] = t0_timestamp + (k + 1) dt``
    with ``dt`` the measured scan period: calibrated on validation drives when the model carries
    a calibration (``calibrated``), else the model's output. ``raw_probs`` is the model's
    output, trained class-balanced as in the paper: thresholded at 0.5 it is the paper's decision
    (its %TP/%TN), but it over-states occupancy as a probability. In streaming mode it is shifted
    by the export's streaming offset, where it has one (``RollingConfig.streaming_offset``), so
    that its decision at 0.5 is exact mode's operating point; the network's feedback is not. ``no_evidence`` marks cells
    never visible in any of the observed grids (outside the field of view, occluded throughout,
    beyond range): their probabilities are the model's prior, not a measurement (ROS -1).

    The grids are in the ego frame at ``t0`` (``frame == "ego"``, ``frame_pose == t0_pose``), or,
    for a streaming stream asked for it, in its rolling frame (``frame == "rolling"``): a frame
    with fixed axes whose pose in the world is ``frame_pose`` (the GridSpec laid out in it as in
    a sensor frame), the way a ROS local costmap lives in the odometry frame.

    ``compensation`` (Diff models, ``(tau_p, H, W)``) is read from ``compensation_source``: the
    array, or a zero-argument callable that makes it, called on the first read and its result
    kept (streaming mode defers the warp of the compensation into the ego frame this way).
    """

    probs: np.ndarray                 # (tau_p, H, W) float32
    raw_probs: np.ndarray             # (tau_p, H, W) float32, the model's output
    calibrated: bool
    no_evidence: np.ndarray           # (H, W) bool
    t0_pose: Pose2D
    t0_timestamp: float
    timestamps: np.ndarray            # (tau_p,) float64
    spec: GridSpec
    compensation_source: np.ndarray | Callable[[], np.ndarray] | None = field(repr=False)
    frame: str = "ego"
    frame_pose: Pose2D | None = None  # the grids' frame in the world; None: t0_pose

    def __post_init__(self) -> None:
        if self.frame_pose is None:
            self.frame_pose = self.t0_pose

    @functools.cached_property
    def compensation(self) -> np.ndarray | None:
        source = self.compensation_source
        return source() if callable(source) else source

    def ros_occupancy(self) -> np.ndarray:
        """``(tau_p, W, H)`` int8 in ``nav_msgs/OccupancyGrid`` layout, -1 without evidence."""
        return to_ros_occupancy(self.probs, self.no_evidence, self.spec)


def build_forecast(metadata: ModelMetadata, spec: GridSpec, recent: Sequence[AcceptedScan],
                   raw: np.ndarray, compensation: np.ndarray | Callable[[], np.ndarray] | None,
                   no_evidence: np.ndarray, frame: str = "ego",
                   frame_pose: Pose2D | None = None) -> Forecast:
    """The forecast of the model's output ``raw`` ``(tau_p, H, W)`` after the scans ``recent``
    (the last ``tau_i`` or fewer, the latest last: ``t0``): times from their median period (the
    model's ``dt`` for a single scan), probabilities through the model's calibration."""
    t0 = recent[-1]
    dt = (float(np.median(np.diff([s.timestamp for s in recent]))) if len(recent) > 1
          else metadata.dt)
    probs = raw if metadata.calibration is None else metadata.calibration.apply(raw)
    return Forecast(probs=probs, raw_probs=raw, calibrated=metadata.calibration is not None,
                    no_evidence=no_evidence, t0_pose=t0.pose, t0_timestamp=t0.timestamp,
                    timestamps=t0.timestamp + dt * np.arange(1, metadata.tau_p + 1), spec=spec,
                    compensation_source=compensation, frame=frame, frame_pose=frame_pose)
