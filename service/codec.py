"""Wire formats: push bodies in (JSON header + binary points, or all JSON), forecasts out (compact
JSON, ROS ``nav_msgs/OccupancyGrid`` JSON, or binary tensors).

The binary forms follow Triton's binary tensor extension of the KServe v2 protocol: the body is a
JSON header of ``Inference-Header-Content-Length`` bytes followed by raw little-endian tensors in
the order the header lists them.
"""

from __future__ import annotations

import base64
import json
import math
from dataclasses import dataclass
from typing import Any

import msgspec
import numpy as np

from .runtime import GridSpec, Pose2D, PoseOutOfBounds, check_pose_bounds, to_ros_occupancy
from .schemas import (BinaryData, BinaryOutput, BinaryScanHeader, CreateStream, ForecastBody,
                      ForecastHeader, Frame, GridGeometry, InferRequestBody, JsonScan, PackedMask,
                      Pose, QuantisedProbs, RosForecast, RosHeader, RosMapMetaData,
                      RosOccupancyGrid, RosTime, SensorRequest)

HEADER_LENGTH = "Inference-Header-Content-Length"

JSON = "application/json"
BINARY = "application/octet-stream"
ROS_JSON = "application/vnd.ogm.occupancy-grid+json"
RESPONSE_TYPES = (JSON, ROS_JSON, BINARY)

POINT_DTYPE = np.dtype("<f4")
POINT_BYTES = 4 * POINT_DTYPE.itemsize


class BodyError(ValueError):
    """The request body cannot be read; ``status`` is the HTTP status to answer with."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class Scan:
    """One parsed push: points ``(N, 4)`` float32 in the sensor frame, the sensor's pose, time;
    ``reset``: the client restarts the stream with it; ``max_wait_s``: its own freshness
    deadline (None: the server's)."""

    points: np.ndarray
    pose: Pose2D
    timestamp: float
    reset: bool = False
    max_wait_s: float | None = None


# --- requests -----------------------------------------------------------------------------------
REQUEST_TYPES = (BinaryScanHeader, JsonScan, CreateStream, InferRequestBody, SensorRequest)
_DECODERS = {t: msgspec.json.Decoder(t) for t in REQUEST_TYPES}


def decode(kind: type, raw: bytes | memoryview, what: str) -> Any:
    """``raw`` as a ``kind``; malformed JSON is a 400, valid JSON of the wrong shape or with an
    out-of-range number a 422, each naming the place. ``kind`` is one of
    :data:`REQUEST_TYPES`."""
    try:
        return _DECODERS[kind].decode(raw)
    except msgspec.ValidationError as e:
        raise BodyError(f"{what}: {e}", status=422) from None
    except msgspec.DecodeError as e:
        raise BodyError(f"{what} is not valid JSON: {e}") from None


def parse_scan(body: bytes, content_type: str | None, header_length: str | None,
               max_points: int, max_abs_timestamp_s: float) -> Scan:
    """Parse a push body of either form; every problem is a :class:`BodyError` naming it."""
    media = (content_type or "").split(";")[0].strip().lower()
    if media == BINARY:
        if header_length is None:
            raise BodyError(f"{BINARY} push needs the {HEADER_LENGTH} header (length of the "
                            "JSON header in bytes)")
        return _parse_binary(body, header_length, max_points, max_abs_timestamp_s)
    if media == JSON:
        return _parse_json(body, max_points, max_abs_timestamp_s)
    raise BodyError(f"unsupported Content-Type {content_type!r}: send {BINARY} (JSON header + "
                    f"float32 points) or {JSON}", status=415)


def _parse_binary(body: bytes, header_length: str, max_points: int, max_abs_ts: float) -> Scan:
    if not header_length.isdigit() or len(header_length) > 9:
        raise BodyError(f"{HEADER_LENGTH} must be a non-negative integer, got {header_length[:40]!r}")
    n_header = int(header_length)
    if not 0 < n_header <= len(body):
        raise BodyError(f"{HEADER_LENGTH} is {n_header} but the body has {len(body)} bytes")
    head: BinaryScanHeader = decode(BinaryScanHeader, memoryview(body)[:n_header], "JSON header")
    n_points = head.num_points
    _check_count(n_points, max_points)
    payload = memoryview(body)[n_header:]
    if len(payload) != n_points * POINT_BYTES:
        raise BodyError(f"header says num_points={n_points} ({n_points * POINT_BYTES} bytes of "
                        f"float32 x 4) but {len(payload)} bytes follow the header (truncated or "
                        "malformed body)")
    points = np.frombuffer(payload, dtype=POINT_DTYPE).reshape(n_points, 4).astype(np.float32)
    return _finish(points, head, max_abs_ts)


def _parse_json(body: bytes, max_points: int, max_abs_ts: float) -> Scan:
    # Every row opens a bracket, so this bounds the rows before any is decoded: a 16 MiB body of
    # "[0,0,0,0]," rows would otherwise become 1.6 M Python tuples (~250 MB) before the count
    # check. (A bracket inside a string only makes the bound stricter; the schema has none.)
    if body.count(b"[") > max_points + 1:
        raise BodyError(f"JSON push has more than {max_points} rows of points, the limit",
                        status=413)
    doc: JsonScan = decode(JsonScan, body, "JSON body")
    _check_count(len(doc.points), max_points)
    points = np.array(doc.points, dtype=np.float64).reshape(len(doc.points), 4)
    return _finish(points.astype(np.float32), doc, max_abs_ts)


def _check_count(n: int, max_points: int) -> None:
    if n > max_points:
        raise BodyError(f"scan has {n} points, more than the limit of {max_points}", status=413)
    if n == 0:
        raise BodyError("scan has no points; a scan must hold at least one", status=422)


def _finish(points: np.ndarray, head: BinaryScanHeader | JsonScan, max_abs_ts: float) -> Scan:
    return make_scan(points, (head.pose.x, head.pose.y, head.pose.yaw), head.timestamp,
                     max_abs_ts, reset=head.reset, max_wait_s=head.max_wait_s)


def make_scan(points: np.ndarray, pose: tuple[float, float, float], timestamp: float,
              max_abs_ts: float, reset: bool = False, max_wait_s: float | None = None,
              names: tuple[str, ...] = ("pose.x", "pose.y", "pose.yaw", "timestamp")) -> Scan:
    """A :class:`Scan` from decoded values, with the checks every wire form shares; ``names``
    are the fields' names in the caller's wire form, for the messages."""
    try:
        check_pose_bounds(*pose, names=names[:3])  # type: ignore[arg-type]
    except PoseOutOfBounds as e:
        raise BodyError(str(e), status=422) from None
    if not math.isfinite(timestamp):  # msgspec parses 1e999 as inf
        raise BodyError(f"field '{names[3]}' must be finite, got {timestamp}", status=422)
    if abs(timestamp) > max_abs_ts:
        raise BodyError(f"field '{names[3]}' is {timestamp!r}, outside +-{max_abs_ts:g} s",
                        status=422)
    bad = ~np.isfinite(points)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise BodyError(f"{int(bad.any(axis=1).sum())} point(s) with NaN or inf values "
                        f"(first at row {row})", status=422)
    return Scan(points=points, pose=Pose2D(float(pose[0]), float(pose[1]), float(pose[2])),
                timestamp=float(timestamp), reset=reset, max_wait_s=max_wait_s)


def encode_binary_scan(points: np.ndarray, pose: Pose2D, timestamp: float, reset: bool = False,
                       max_wait_s: float | None = None) -> tuple[bytes, dict[str, str]]:
    """A push body in the binary form, and its headers (for clients in Python and the tests)."""
    pts = np.ascontiguousarray(points, dtype=POINT_DTYPE)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"points must be (N, 4), got {pts.shape}")
    doc: dict[str, Any] = {"timestamp": float(timestamp),
                           "pose": {"x": pose.x, "y": pose.y, "yaw": pose.yaw},
                           "num_points": int(pts.shape[0])}
    if reset:
        doc["reset"] = True
    if max_wait_s is not None:
        doc["max_wait_s"] = float(max_wait_s)
    header = json.dumps(doc).encode()
    return header + pts.tobytes(), {"Content-Type": BINARY, HEADER_LENGTH: str(len(header))}


# --- responses ----------------------------------------------------------------------------------
def negotiate(accept: str | None) -> str | None:
    """The response media type for an ``Accept`` header (JSON when absent or ``*/*``); None when
    none of :data:`RESPONSE_TYPES` is acceptable. Quality values are honoured."""
    if not accept:
        return JSON
    best, best_q = None, 0.0
    for order, part in enumerate(accept.split(",")):
        media, *params = (p.strip() for p in part.split(";"))
        q = 1.0
        for p in params:
            if p.startswith("q="):
                try:
                    q = float(p[2:])
                except ValueError:
                    q = 0.0
        media = media.lower()
        if media in ("*/*", "application/*"):
            candidate = JSON
        elif media in RESPONSE_TYPES:
            candidate = media
        else:
            continue
        # Ties go to the first listed, so keep strictly greater.
        if q > best_q:
            best, best_q = candidate, q
    return best


def pose_dict(p: Pose2D) -> dict[str, float]:
    return {"x": p.x, "y": p.y, "yaw": p.yaw}


def wire_pose(p: Pose2D) -> Pose:
    return Pose(float(p.x), float(p.y), float(p.yaw))


def quantise(probs: np.ndarray) -> np.ndarray:
    """Probabilities to uint8 ``round(p * 255)``; decode with ``q / 255``."""
    return np.rint(np.clip(probs, 0.0, 1.0) * 255.0).astype(np.uint8)


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _header_fields(fc: Any, frame_id: str) -> dict[str, Any]:
    return {"frame": Frame(frame_id=frame_id, t0_pose=wire_pose(fc.t0_pose),
                           t0_timestamp=float(fc.t0_timestamp), kind=fc.frame,
                           grid_pose=wire_pose(fc.frame_pose)),
            "grid": GridGeometry(**fc.spec.to_dict()),
            "timestamps": [float(t) for t in fc.timestamps],
            "calibrated": bool(fc.calibrated)}


def forecast_header(fc: Any, frame_id: str) -> ForecastHeader:
    """What every form of a forecast carries besides its grids."""
    return ForecastHeader(**_header_fields(fc, frame_id))


def forecast_json(fc: Any, frame_id: str) -> ForecastBody:
    """Compact JSON: uint8 probabilities and a bit-packed mask, both base64."""
    probs = np.asarray(fc.probs)
    mask = np.asarray(fc.no_evidence, dtype=bool)
    return ForecastBody(
        **_header_fields(fc, frame_id),
        probs=QuantisedProbs(encoding="uint8", scale=1.0 / 255.0, shape=list(probs.shape),
                             order="C", data=_b64(quantise(probs))),
        no_evidence=PackedMask(encoding="packbits", bitorder="big", shape=list(mask.shape),
                               order="C",
                               data=_b64(np.packbits(mask, axis=None, bitorder="big"))))


def ros_stamp(t: float) -> dict[str, int]:
    sec = math.floor(t)
    return {"sec": int(sec), "nanosec": int(round((t - sec) * 1e9)) % 1_000_000_000}


def forecast_ros(fc: Any, frame_id: str) -> RosForecast:
    """One ``nav_msgs/OccupancyGrid`` per predicted step, int8 0..100, -1 without evidence.

    Every grid is expressed in the sensor frame at t0, so each header carries the t0 stamp (a TF
    lookup of ``frame_id`` at that stamp finds the right frame); the step's own time is in
    ``timestamps``."""
    spec: GridSpec = fc.spec
    occ = to_ros_occupancy(np.asarray(fc.probs), np.asarray(fc.no_evidence, dtype=bool), spec)
    stamp = RosTime(**ros_stamp(float(fc.t0_timestamp)))
    info = msgspec.convert({"map_load_time": msgspec.to_builtins(stamp),
                            **spec.ros_map_metadata()}, RosMapMetaData)
    header = RosHeader(stamp=stamp, frame_id=frame_id)
    return RosForecast(
        **_header_fields(fc, frame_id),
        grids=[RosOccupancyGrid(header=header, info=info, data=step.reshape(-1).tolist())
               for step in occ])


def forecast_tensors(fc: Any) -> list[tuple[str, np.ndarray]]:
    """The binary form's tensors, in body order."""
    tensors = [("probs", np.asarray(fc.probs, dtype="<f4")),
               ("no_evidence", np.asarray(fc.no_evidence, dtype=bool)),
               ("timestamps", np.asarray(fc.timestamps, dtype="<f8"))]
    if fc.compensation is not None:
        tensors.append(("compensation", np.asarray(fc.compensation, dtype="<f4")))
    return tensors


_DATATYPE = {np.dtype("<f4"): "FP32", np.dtype("<f8"): "FP64", np.dtype(bool): "BOOL"}


def datatype(a: np.ndarray) -> str:
    """The KServe datatype of a tensor of the forecast's."""
    return _DATATYPE[a.dtype]


def binary_outputs(tensors: list[tuple[str, np.ndarray]]) -> tuple[list[BinaryOutput], list[bytes]]:
    """The binary form's ``outputs`` list and the tensors' raw bytes, in body order."""
    blobs = [np.ascontiguousarray(a).tobytes() for _, a in tensors]
    return [BinaryOutput(name=name, datatype=datatype(a), shape=list(a.shape),
                         parameters=BinaryData(len(b)))
            for (name, a), b in zip(tensors, blobs)], blobs


def encode_binary(header: Any, blobs: list[bytes]) -> tuple[bytes, int]:
    """A JSON header (a wire shape) then the raw tensors. Returns the body and the header length
    (for :data:`HEADER_LENGTH`)."""
    head = encode_json(header)
    return head + b"".join(blobs), len(head)


def _numpy_scalar(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_ENCODER = msgspec.json.Encoder(enc_hook=_numpy_scalar)


def encode_json(obj: Any) -> bytes:
    """An answer (a wire shape of :mod:`ogm_service.schemas`) as JSON."""
    return _ENCODER.encode(obj)


def decode_binary(body: bytes, header_length: int) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Inverse of :func:`encode_binary` (clients and tests)."""
    doc = json.loads(body[:header_length])
    out, pos = {}, header_length
    dtypes = {v: k for k, v in _DATATYPE.items()}
    for o in doc.get("outputs", []):
        n = o["parameters"]["binary_data_size"]
        out[o["name"]] = np.frombuffer(body[pos:pos + n], dtype=dtypes[o["datatype"]]).reshape(o["shape"])
        pos += n
    if pos != len(body):
        raise ValueError(f"binary response has {len(body) - pos} bytes past its tensors")
    return doc, out


def decode_quantised(block: dict[str, Any]) -> np.ndarray:
    """The uint8 values of the compact JSON form's probabilities (clients and tests)."""
    return np.frombuffer(base64.b64decode(block["data"]), dtype=np.uint8).reshape(block["shape"])


def decode_probs(block: dict[str, Any]) -> np.ndarray:
    """The compact JSON form's probabilities as float32, within half a step (1/510) of the
    runtime's."""
    return decode_quantised(block).astype(np.float32) * np.float32(block["scale"])


def decode_mask(block: dict[str, Any]) -> np.ndarray:
    bits = np.frombuffer(base64.b64decode(block["data"]), dtype=np.uint8)
    n = int(np.prod(block["shape"]))
    return np.unpackbits(bits, bitorder=block["bitorder"])[:n].astype(bool).reshape(block["shape"])
