"""Pydantic models of the JSON answers, for the OpenAPI schema (``/openapi.json``). Request
bodies are typed and parsed with limits by :mod:`ogm_service.codec`."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, Field


class ErrorBody(BaseModel):
    error: str = Field(description="What was wrong, in words")
    retry_after_s: float | None = Field(
        None, description="429/503: the server's estimate of when to try again (Retry-After is "
        "the same, rounded up to whole seconds)")


class Pose(BaseModel):
    """The sensor's (Velodyne's) pose in a fixed world frame: ``p_world = R(yaw) p_sensor + (x, y)``
    (ogm_infer.geometry)."""

    x: float = Field(description="metres")
    y: float = Field(description="metres")
    yaw: float = Field(description="radians, counter-clockwise about +z")


class StreamInfo(BaseModel):
    stream_id: str
    model: str
    mode: str
    frame_id: str
    frames_seen: int = Field(description="Scans observed so far (superseded ones included)")
    scans_superseded: int = Field(description="Scans observed without their own forecast "
                                  "because a newer scan was waiting (latest scan wins)")
    scans_stale: int = Field(description="Scans observed without a forecast because they waited "
                             "past their deadline (max_wait_s)")
    last_timestamp: float | None = Field(description="A push must have a later timestamp (see "
                                         "the README for the restart rules)")
    pending: int = Field(description="Scans queued or running")
    created_at: float = Field(description="Unix time")
    idle_s: float
    expires_in_s: float = Field(description="Seconds until the idle TTL closes the stream")


class Frame(BaseModel):
    frame_id: str = Field(description="The sensor frame at t0: every grid is expressed in it "
                          "(kind ego)")
    t0_pose: Pose = Field(description="Pose of that frame in the world frame")
    t0_timestamp: float = Field(description="Time of the newest observed scan")
    kind: Literal["ego", "rolling"] = Field(
        description="ego: grids in the sensor frame at t0; rolling (streaming streams opened "
        "with output_frame rolling): grids in the stream's rolling frame, fixed axes, whose "
        "pose is grid_pose")
    grid_pose: Pose = Field(description="Pose in the world frame of the frame the grids are laid "
                            "out in (the GridSpec as in a sensor frame); t0_pose for kind ego")


class GridGeometry(BaseModel):
    """ogm_infer.geometry.GridSpec: row 0 = far edge (x_max), column 0 = left edge (y_max)."""

    rows: int
    cols: int
    resolution: float
    x_min: float
    y_min: float


class QuantisedProbs(BaseModel):
    encoding: Literal["uint8"]
    scale: float = Field(description="p = value * scale (1/255)")
    shape: list[int] = Field(description="[tau_p, H, W]")
    order: Literal["C"]
    data: str = Field(description="base64 of tau_p*H*W bytes, row-major")


class PackedMask(BaseModel):
    encoding: Literal["packbits"]
    bitorder: Literal["big"]
    shape: list[int] = Field(description="[H, W]")
    order: Literal["C"]
    data: str = Field(description="base64 of numpy.packbits(mask, bitorder='big'), row-major; "
                      "true = no evidence (never observed by any scan of the history)")


CALIBRATED = ("true: probs are calibrated on validation drives (the model carries a calibration); "
              "false: they are the model's class-balanced output, which over-states occupancy")


class ForecastBody(BaseModel):
    frame: Frame
    grid: GridGeometry
    timestamps: list[float] = Field(description="[tau_p] time of each predicted step")
    calibrated: bool = Field(description=CALIBRATED)
    probs: QuantisedProbs = Field(description="Occupancy probability per predicted step")
    no_evidence: PackedMask


class Timing(BaseModel):
    queue_s: float
    inference_s: float = Field(description="Runtime time of this scan's batch")


class PushResponse(BaseModel):
    """``status``: forecast; warming_up (observed, history too short, forecast null);
    superseded (observed, a newer scan of this stream was forecast instead, forecast null);
    stale (observed, not forecast: it waited for inference longer than its max_wait_s; do not
    resend it)."""

    stream_id: str
    status: Literal["forecast", "warming_up", "superseded", "stale"]
    scan_timestamp: float
    frames_seen: int
    reset: bool = Field(description="The stream's history was dropped before this scan (a gap "
                        "over max_gap_s, a clock restart, or the client's reset)")
    reset_reason: str | None
    mode: str = Field(description="The stream's mode (exact | incremental | streaming)")
    steps: int = Field(description="Network steps this scan ran on the inference thread")
    background_steps: int = Field(description="Steps a re-anchor ran on the worker thread, "
                                  "reported by the scan that switched to its frame (streaming)")
    timing: Timing
    forecast: ForecastBody | None


class RosTime(BaseModel):
    sec: int
    nanosec: int


class RosHeader(BaseModel):
    stamp: RosTime = Field(description="t0: the grid's frame is the sensor frame at t0")
    frame_id: str


class RosPoint(BaseModel):
    x: float
    y: float
    z: float


class RosQuaternion(BaseModel):
    x: float
    y: float
    z: float
    w: float


class RosPose(BaseModel):
    position: RosPoint
    orientation: RosQuaternion


class RosMapMetaData(BaseModel):
    map_load_time: RosTime
    resolution: float
    width: int = Field(description="Cells along the sensor's +x (= grid rows H)")
    height: int = Field(description="Cells along the sensor's +y (= grid cols W)")
    origin: RosPose = Field(description="Corner (x_min, y_min) of the grid in the sensor frame")


class RosOccupancyGrid(BaseModel):
    """nav_msgs/OccupancyGrid: data[r * width + c], int8 0..100, -1 = no evidence."""

    header: RosHeader
    info: RosMapMetaData
    data: list[int]


class RosForecast(BaseModel):
    frame: Frame
    grid: GridGeometry
    timestamps: list[float]
    calibrated: bool = Field(description=CALIBRATED)
    grids: list[RosOccupancyGrid] = Field(description="[tau_p] one grid per predicted step")


class RosPushResponse(PushResponse):
    forecast: RosForecast | None  # type: ignore[assignment]


class TensorMeta(BaseModel):
    name: str
    datatype: Literal["FP32", "FP64", "BOOL"]
    shape: list[int]


class ModelMetadataBody(BaseModel):
    """KServe v2 model metadata, plus the model's geometry and timing."""

    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMeta]
    outputs: list[TensorMeta]
    parameters: dict
