"""The service's wire shapes, one definition each: msgspec Structs. Request bodies are decoded
against them (:mod:`ogm_service.codec`, :mod:`ogm_service.kserve`), answers are built from them,
and ``/openapi.json`` is generated from them (:mod:`ogm_service.openapi`).

Decoding is strict in one pass: types are strict (a string or a bool is no number), unknown
fields are refused, and nesting cannot go deeper than the types do, so no body can reach the
recursion limit or Python's int-to-str digit limit. Numbers that do not fit a float64 are "out
of range". Errors name the field (``$.pose.x``).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import msgspec

from .runtime import MODES, OUTPUT_FRAMES

# A push may ask to wait up to this long for inference (max_wait_s).
MAX_WAIT_LIMIT_S = 60.0

Seconds = Annotated[float, msgspec.Meta(description="Seconds; see the stream rules in the README")]
# No control character (C0, DEL, C1) in any string a client sends: such strings end up in logs,
# ROS headers and answers. (msgspec searches with Python's re, whose "$" also matches before a
# final newline: the lookahead refuses that newline, and is a no-op for JSON Schema readers.)
NO_CONTROL = r"^[^\x00-\x1f\x7f-\x9f]*$(?!\n)"


def text(max_length: int, **meta: Any) -> Any:
    """A client's string: at most ``max_length`` characters, none of them a control one."""
    return Annotated[str, msgspec.Meta(max_length=max_length, pattern=NO_CONTROL, **meta)]


Name = text(128)
Datatype = Literal["FP32", "FP64", "BOOL"]
CALIBRATED = ("true: probs are calibrated on validation drives (the model carries a calibration); "
              "false: they are the model's class-balanced output, which over-states occupancy")


def described(t: Any, text: str) -> Any:
    return Annotated[t, msgspec.Meta(description=text)]


class Pose(msgspec.Struct, forbid_unknown_fields=True):
    """The sensor's (Velodyne's) pose in a fixed world frame: ``p_world = R(yaw) p_sensor +
    (x, y)`` (ogm_infer.geometry)."""

    x: described(float, "metres")
    y: described(float, "metres")
    yaw: described(float, "radians, counter-clockwise about +z")


# --- requests ----------------------------------------------------------------------------------
class _ScanFields(msgspec.Struct, forbid_unknown_fields=True, kw_only=True):
    timestamp: Seconds
    pose: Pose
    reset: bool = False
    max_wait_s: Annotated[float, msgspec.Meta(gt=0, le=MAX_WAIT_LIMIT_S)] | None = None


class BinaryScanHeader(_ScanFields, kw_only=True):
    """JSON header of a binary push (``application/octet-stream``): ``num_points`` x 4
    little-endian float32 follow it. ``reset``: drop the stream's history first (its clock may
    start anew); ``max_wait_s``: forecast this scan only if it waited at most that long."""

    num_points: Annotated[int, msgspec.Meta(ge=0)]


class JsonScan(_ScanFields, kw_only=True):
    """All-JSON push, for small clients: the binary header's fields with ``points`` instead of
    ``num_points``."""

    points: list[tuple[float, float, float, float]]


class SensorRequest(msgspec.Struct, forbid_unknown_fields=True, omit_defaults=True):
    """The stream's lidar and mount, where they differ from the model's own: a ``preset``
    (hdl64e, hdl32e, vlp16, vlp32c, os1-64, os1-128) or an Ouster unit's ``ouster_metadata``,
    the mounting height above the road, the camera's field of view (or ``camera_crop: false``
    for none) and the extrinsic. A setup outside the model's sensor limits is refused (409),
    naming the limit and the value."""

    preset: text(32) | None = None
    ouster_metadata: dict[str, Any] | None = None
    sensor_height: float | None = None
    fov_center_deg: float | None = None
    fov_width_deg: float | None = None
    camera_crop: bool | None = None
    # The runtime's Extrinsic is the one definition of these keys; it refuses unknown ones.
    extrinsic: Annotated[dict[str, float], msgspec.Meta(max_length=6, description=(
        "The lidar's pose in the vehicle frame: x, y, z (m), roll_deg, pitch_deg, yaw_deg "
        "(Rz(yaw) Ry(pitch) Rx(roll)); unknown keys are refused"))] | None = None

    def fields(self) -> dict[str, Any]:
        """The fields given, as :meth:`ogm_infer.SensorSetup.from_request` takes them."""
        return {k: msgspec.to_builtins(v) for k, v in msgspec.structs.asdict(self).items()
                if v is not None}


class CreateStream(msgspec.Struct, forbid_unknown_fields=True):
    """Body of ``POST /v1/streams`` and ``PUT /v1/streams/{id}`` (all optional). ``mode``: one
    the model was trained for (else 409); none: the service's --mode, else the model's own.
    ``output_frame`` (streaming): forecasts in the ego frame at t0, or in the stream's rolling
    frame."""

    model: text(128) | None = None
    mode: text(32, extra_json_schema={"enum": list(MODES)}) | None = None
    frame_id: text(128) | None = None
    output_frame: Literal[OUTPUT_FRAMES] = "ego"  # type: ignore[valid-type]
    sensor: SensorRequest | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in MODES:
            raise ValueError(f"mode {self.mode[:32]!r} is not one this service offers; the "
                             f"modes are {', '.join(MODES)}")


class TensorParameters(msgspec.Struct, forbid_unknown_fields=True):
    binary_data_size: Annotated[int, msgspec.Meta(ge=0)] | None = None


class InferInput(msgspec.Struct, forbid_unknown_fields=True):
    name: Name
    datatype: text(16)
    shape: Annotated[list[Annotated[int, msgspec.Meta(ge=0)]], msgspec.Meta(max_length=8)]
    parameters: TensorParameters | None = None
    data: list[float | list[float]] | None = None


class OutputParameters(msgspec.Struct, forbid_unknown_fields=True):
    binary_data: bool | None = None


class RequestedOutput(msgspec.Struct, forbid_unknown_fields=True):
    name: Name
    parameters: OutputParameters | None = None


# The longest sensor parameter: the stream-creation body's own limit (64 KiB), which bounds
# the same record on /v1.
MAX_SENSOR_JSON = 64 * 1024


class RequestParameters(msgspec.Struct, forbid_unknown_fields=True):
    sequence_id: Annotated[int, msgspec.Meta(ge=0)] | text(64) | None = None
    sequence_start: bool = False
    sequence_end: bool = False
    binary_data_output: bool = False
    priority: Annotated[int, msgspec.Meta(ge=0)] | None = None
    timeout: Annotated[int, msgspec.Meta(gt=0)] | None = None
    # KServe parameters are scalars, so the setup travels as JSON text and is decoded as a
    # SensorRequest (kserve.parse_infer). No control-character pattern here: JSON's whitespace
    # may hold newlines, its strings cannot hold raw control characters, and SensorRequest's own
    # string fields refuse escaped ones.
    sensor: Annotated[str, msgspec.Meta(max_length=MAX_SENSOR_JSON, description=(
        "With sequence_start=true on a new sequence: the stream's lidar and mount as a JSON "
        "string of the SensorRequest record (the sensor field of POST /v1/streams), e.g. "
        "'{\"preset\": \"vlp16\", \"sensor_height\": 1.9}'; 409 outside the model's sensor "
        "limits, 422 malformed or without sequence_start"))] | None = None


class InferRequestBody(msgspec.Struct, forbid_unknown_fields=True):
    """KServe v2 inference request (``POST /v2/models/{name}/infer``)."""

    inputs: Annotated[list[InferInput], msgspec.Meta(max_length=8)]
    id: text(256) | None = None
    outputs: Annotated[list[RequestedOutput], msgspec.Meta(max_length=8)] | None = None
    parameters: RequestParameters | None = None


# --- answers -----------------------------------------------------------------------------------
class ErrorBody(msgspec.Struct, omit_defaults=True):
    """Every error answer (4xx and 5xx)."""

    error: described(str, "What was wrong, in words")
    retry_after_s: described(float | None, "429/503: the server's estimate of when to try "
                             "again (Retry-After is the same, rounded up to whole seconds)") = None


class StreamInfo(msgspec.Struct):
    stream_id: str
    model: str
    mode: str
    frame_id: str
    frames_seen: described(int, "Scans observed so far (superseded ones included)")
    scans_superseded: described(int, "Scans observed without their own forecast because a "
                                "newer scan was waiting (latest scan wins)")
    scans_stale: described(int, "Scans observed without a forecast because they waited past "
                           "their deadline (max_wait_s)")
    last_timestamp: described(float | None, "A push must have a later timestamp (see the README "
                              "for the restart rules)")
    pending: described(int, "Scans queued or running")
    created_at: described(float, "Unix time")
    idle_s: float
    expires_in_s: described(float, "Seconds until the idle TTL closes the stream")


class Frame(msgspec.Struct):
    frame_id: described(str, "The sensor frame at t0: every grid is expressed in it (kind ego)")
    t0_pose: described(Pose, "Pose of that frame in the world frame")
    t0_timestamp: described(float, "Time of the newest observed scan")
    kind: described(Literal[OUTPUT_FRAMES],  # type: ignore[valid-type]
                    "ego: grids in the sensor frame at t0; rolling (streaming streams opened "
                    "with output_frame rolling): grids in the stream's rolling frame, fixed "
                    "axes, whose pose is grid_pose")
    grid_pose: described(Pose, "Pose in the world frame of the frame the grids are laid out in "
                         "(the GridSpec as in a sensor frame); t0_pose for kind ego")


class GridGeometry(msgspec.Struct):
    """ogm_infer.geometry.GridSpec: row 0 = far edge (x_max), column 0 = left edge (y_max)."""

    rows: int
    cols: int
    resolution: float
    x_min: float
    y_min: float


class QuantisedProbs(msgspec.Struct):
    encoding: Literal["uint8"]
    scale: described(float, "p = value * scale (1/255)")
    shape: described(list[int], "[tau_p, H, W]")
    order: Literal["C"]
    data: described(str, "base64 of tau_p*H*W bytes, row-major")


class PackedMask(msgspec.Struct):
    encoding: Literal["packbits"]
    bitorder: Literal["big"]
    shape: described(list[int], "[H, W]")
    order: Literal["C"]
    data: described(str, "base64 of numpy.packbits(mask, bitorder='big'), row-major; true = no "
                    "evidence (never observed by any scan of the history)")


class ForecastHeader(msgspec.Struct):
    """What every form of a forecast carries besides its grids (the binary form: all of it)."""

    frame: Frame
    grid: GridGeometry
    timestamps: described(list[float], "[tau_p] time of each predicted step")
    calibrated: described(bool, CALIBRATED)


class ForecastBody(ForecastHeader):
    probs: described(QuantisedProbs, "Occupancy probability per predicted step")
    no_evidence: PackedMask


class RosTime(msgspec.Struct):
    sec: int
    nanosec: int


class RosHeader(msgspec.Struct):
    stamp: described(RosTime, "t0: the grid's frame is the sensor frame at t0")
    frame_id: str


class RosPoint(msgspec.Struct):
    x: float
    y: float
    z: float


class RosQuaternion(msgspec.Struct):
    x: float
    y: float
    z: float
    w: float


class RosPose(msgspec.Struct):
    position: RosPoint
    orientation: RosQuaternion


class RosMapMetaData(msgspec.Struct):
    map_load_time: RosTime
    resolution: float
    width: described(int, "Cells along the sensor's +x (= grid rows H)")
    height: described(int, "Cells along the sensor's +y (= grid cols W)")
    origin: described(RosPose, "Corner (x_min, y_min) of the grid in the sensor frame")


class RosOccupancyGrid(msgspec.Struct):
    """nav_msgs/OccupancyGrid: data[r * width + c], int8 0..100, -1 = no evidence."""

    header: RosHeader
    info: RosMapMetaData
    data: list[int]


class RosForecast(ForecastHeader):
    grids: described(list[RosOccupancyGrid], "[tau_p] one grid per predicted step")


class Timing(msgspec.Struct):
    queue_s: float
    inference_s: described(float, "Runtime time of this scan's batch")


class _PushFields(msgspec.Struct):
    stream_id: str
    status: Literal["forecast", "warming_up", "superseded", "stale"]
    scan_timestamp: float
    frames_seen: int
    reset: described(bool, "The stream's history was dropped before this scan (a gap over "
                     "max_gap_s, a clock restart, or the client's reset)")
    reset_reason: str | None
    mode: described(str, f"The stream's mode ({' | '.join(MODES)})")
    steps: described(int, "Network steps this scan ran on the inference thread")
    background_steps: described(int, "Steps a re-anchor ran on the worker thread, reported by "
                                "the scan that switched to its frame (streaming)")
    timing: Timing


class PushResponse(_PushFields):
    """``status``: forecast; warming_up (observed, history too short, forecast null);
    superseded (observed, a newer scan of this stream was forecast instead, forecast null);
    stale (observed, not forecast: it waited for inference longer than its max_wait_s; do not
    resend it)."""

    forecast: ForecastBody | None


class RosPushResponse(_PushFields):
    """:class:`PushResponse` with the forecast as ROS occupancy grids."""

    forecast: RosForecast | None


class BinaryData(msgspec.Struct):
    binary_data_size: int


class BinaryOutput(msgspec.Struct):
    name: str
    datatype: Datatype
    shape: list[int]
    parameters: BinaryData


class BinaryPushHeader(_PushFields):
    """JSON header of a binary answer: :class:`PushResponse` with the forecast's header only, and
    the tensors that follow it in order (probs FP32 [tau_p,H,W], no_evidence BOOL [H,W],
    timestamps FP64 [tau_p], compensation FP32 [tau_p,H,W] for Diff models), raw
    little-endian."""

    forecast: ForecastHeader | None
    outputs: list[BinaryOutput]


class TensorMeta(msgspec.Struct):
    name: str
    datatype: Datatype
    shape: list[int]


class ModelMetadataBody(msgspec.Struct):
    """KServe v2 model metadata, plus the model's geometry and timing."""

    name: str
    versions: list[str]
    platform: str
    inputs: list[TensorMeta]
    outputs: list[TensorMeta]
    parameters: dict[str, Any]


class ServerMetadata(msgspec.Struct):
    """KServe v2 server metadata."""

    name: str
    version: str
    extensions: list[str]
    models: list[str]


class Liveness(msgspec.Struct):
    live: bool


class Readiness(msgspec.Struct, omit_defaults=True):
    ready: bool
    # Once loaded, per model: what its backend request resolved to and why
    # (ogm_infer.backends.BackendChoice: backend, precision, the CPU features read, the reason).
    backends: dict[str, dict[str, Any]] | None = None


class ModelReadiness(msgspec.Struct, omit_defaults=True):
    name: str
    ready: bool
    backend_choice: dict[str, Any] | None = None


class InferAnswerParameters(msgspec.Struct, omit_defaults=True):
    """What the forecast means besides its tensors; the t0 fields only with a forecast."""

    sequence_id: str
    status: Literal["forecast", "warming_up", "superseded", "stale"]
    frames_seen: int
    reset: bool
    scan_timestamp: float
    queue_s: float
    inference_s: float
    frame_id: str
    reset_reason: str | None = None
    t0_x: float | None = None
    t0_y: float | None = None
    t0_yaw: float | None = None
    t0_timestamp: float | None = None
    calibrated: bool | None = None


class InferOutput(msgspec.Struct, omit_defaults=True):
    """An output tensor: ``data`` (flat, row-major) or ``parameters.binary_data_size`` bytes
    after the JSON answer."""

    name: str
    datatype: Datatype
    shape: list[int]
    parameters: BinaryData | None = None
    data: list[float | bool] | None = None


class InferResponseBody(msgspec.Struct, omit_defaults=True, kw_only=True):
    """KServe v2 inference answer; no outputs for a scan without a forecast."""

    model_name: str
    model_version: str
    id: str | None = None
    parameters: InferAnswerParameters
    outputs: list[InferOutput]
