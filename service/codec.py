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

import numpy as np

from ogm_infer.geometry import GridSpec, Pose2D, to_ros_occupancy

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
    """One parsed push: points ``(N, 4)`` float32 in the sensor frame, the sensor's pose, time."""

    points: np.ndarray
    pose: Pose2D
    timestamp: float


# --- requests -----------------------------------------------------------------------------------
def parse_scan(body: bytes, content_type: str | None, header_length: str | None,
               max_points: int) -> Scan:
    """Parse a push body of either form; every problem is a :class:`BodyError` naming it."""
    media = (content_type or "").split(";")[0].strip().lower()
    if media == BINARY:
        if header_length is None:
            raise BodyError(f"{BINARY} push needs the {HEADER_LENGTH} header (length of the "
                            "JSON header in bytes)")
        return _parse_binary(body, header_length, max_points)
    if media == JSON:
        return _parse_json(body, max_points)
    raise BodyError(f"unsupported Content-Type {content_type!r}: send {BINARY} (JSON header + "
                    f"float32 points) or {JSON}", status=415)


def _parse_binary(body: bytes, header_length: str, max_points: int) -> Scan:
    try:
        n_header = int(header_length)
    except ValueError:
        raise BodyError(f"{HEADER_LENGTH} must be an integer, got {header_length!r}") from None
    if not 0 < n_header <= len(body):
        raise BodyError(f"{HEADER_LENGTH} is {n_header} but the body has {len(body)} bytes")
    header = _load_json(body[:n_header], "JSON header")
    meta = _scan_fields(header, binary=True)
    n_points = meta["num_points"]
    _check_count(n_points, max_points)
    payload = memoryview(body)[n_header:]
    if len(payload) != n_points * POINT_BYTES:
        raise BodyError(f"header says num_points={n_points} ({n_points * POINT_BYTES} bytes of "
                        f"float32 x 4) but {len(payload)} bytes follow the header (truncated or "
                        "malformed body)")
    points = np.frombuffer(payload, dtype=POINT_DTYPE).reshape(n_points, 4).astype(np.float32)
    return _finish(points, meta)


def _parse_json(body: bytes, max_points: int) -> Scan:
    doc = _load_json(body, "JSON body")
    meta = _scan_fields(doc, binary=False)
    raw = doc.get("points")
    if not isinstance(raw, list):
        raise BodyError("field 'points' must be a list of [x, y, z, reflectance] rows")
    _check_count(len(raw), max_points)
    if any(not isinstance(r, list) or len(r) != 4 for r in raw):
        raise BodyError("every row of 'points' must be a list of 4 numbers [x, y, z, reflectance]")
    try:
        arr = np.array(raw, dtype=np.float64).reshape(len(raw), 4)
    except (TypeError, ValueError):
        raise BodyError("'points' must hold numbers only") from None
    return _finish(arr.astype(np.float32), meta)


def _load_json(raw: bytes | memoryview, what: str) -> dict[str, Any]:
    try:
        doc = json.loads(bytes(raw), parse_constant=_reject_constant)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BodyError(f"{what} is not valid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise BodyError(f"{what} must be a JSON object")
    return doc


def _reject_constant(name: str) -> float:
    raise BodyError(f"non-finite number {name} in the JSON; poses, timestamps and points must be "
                    "finite")


def _scan_fields(doc: dict[str, Any], binary: bool) -> dict[str, Any]:
    allowed = {"timestamp", "pose"} | ({"num_points"} if binary else {"points"})
    unknown = set(doc) - allowed
    if unknown:
        raise BodyError(f"unknown field(s) {sorted(unknown)}; expected {sorted(allowed)}")
    ts = _number(doc.get("timestamp"), "timestamp")
    pose = doc.get("pose")
    if not isinstance(pose, dict) or set(pose) != {"x", "y", "yaw"}:
        raise BodyError("field 'pose' must be an object {x, y, yaw}: the sensor's pose in the "
                        "world frame, metres and radians (ogm_infer.geometry)")
    out = {"timestamp": ts, "pose": Pose2D(*(_number(pose[k], f"pose.{k}") for k in ("x", "y", "yaw")))}
    if binary:
        n = doc.get("num_points")
        if not isinstance(n, int) or isinstance(n, bool) or n < 0:
            raise BodyError("field 'num_points' must be a non-negative integer")
        out["num_points"] = n
    return out


def _number(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise BodyError(f"field '{name}' must be a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise BodyError(f"field '{name}' must be finite, got {v}")
    return float(v)


def _check_count(n: int, max_points: int) -> None:
    if n > max_points:
        raise BodyError(f"scan has {n} points, more than the limit of {max_points}", status=413)


def _finish(points: np.ndarray, meta: dict[str, Any]) -> Scan:
    bad = ~np.isfinite(points)
    if bad.any():
        row = int(np.argwhere(bad)[0][0])
        raise BodyError(f"{int(bad.any(axis=1).sum())} point(s) with NaN or inf values "
                        f"(first at row {row})", status=422)
    return Scan(points=points, pose=meta["pose"], timestamp=meta["timestamp"])


def encode_binary_scan(points: np.ndarray, pose: Pose2D, timestamp: float) -> tuple[bytes, dict[str, str]]:
    """A push body in the binary form, and its headers (for clients in Python and the tests)."""
    pts = np.ascontiguousarray(points, dtype=POINT_DTYPE)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"points must be (N, 4), got {pts.shape}")
    header = json.dumps({"timestamp": float(timestamp),
                         "pose": {"x": pose.x, "y": pose.y, "yaw": pose.yaw},
                         "num_points": int(pts.shape[0])}).encode()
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


def quantise(probs: np.ndarray) -> np.ndarray:
    """Probabilities to uint8 ``round(p * 255)``; decode with ``q / 255``."""
    return np.rint(np.clip(probs, 0.0, 1.0) * 255.0).astype(np.uint8)


def _b64(a: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def forecast_header(fc: Any, frame_id: str) -> dict[str, Any]:
    """What every form of a forecast carries besides its grids."""
    return {"frame": {"frame_id": frame_id, "t0_pose": pose_dict(fc.t0_pose),
                      "t0_timestamp": float(fc.t0_timestamp), "kind": fc.frame,
                      "grid_pose": pose_dict(fc.frame_pose)},
            "grid": fc.spec.to_dict(),
            "timestamps": [float(t) for t in fc.timestamps],
            "calibrated": bool(fc.calibrated)}


def forecast_json(fc: Any, frame_id: str) -> dict[str, Any]:
    """Compact JSON: uint8 probabilities and a bit-packed mask, both base64."""
    probs = np.asarray(fc.probs)
    mask = np.asarray(fc.no_evidence, dtype=bool)
    return {
        **forecast_header(fc, frame_id),
        "probs": {"encoding": "uint8", "scale": 1.0 / 255.0, "shape": list(probs.shape),
                  "order": "C", "data": _b64(quantise(probs))},
        "no_evidence": {"encoding": "packbits", "bitorder": "big", "shape": list(mask.shape),
                        "order": "C", "data": _b64(np.packbits(mask, axis=None, bitorder="big"))},
    }


def ros_stamp(t: float) -> dict[str, int]:
    sec = math.floor(t)
    return {"sec": int(sec), "nanosec": int(round((t - sec) * 1e9)) % 1_000_000_000}


def forecast_ros(fc: Any, frame_id: str) -> dict[str, Any]:
    """One ``nav_msgs/OccupancyGrid`` per predicted step, int8 0..100, -1 without evidence.

    Every grid is expressed in the sensor frame at t0, so each header carries the t0 stamp (a TF
    lookup of ``frame_id`` at that stamp finds the right frame); the step's own time is in
    ``timestamps``."""
    spec: GridSpec = fc.spec
    occ = to_ros_occupancy(np.asarray(fc.probs), np.asarray(fc.no_evidence, dtype=bool), spec)
    stamp = ros_stamp(float(fc.t0_timestamp))
    info = {"map_load_time": stamp, **spec.ros_map_metadata()}
    return {
        **forecast_header(fc, frame_id),
        "grids": [{"header": {"stamp": stamp, "frame_id": frame_id}, "info": info,
                   "data": step.reshape(-1).tolist()} for step in occ],
    }


def forecast_tensors(fc: Any) -> list[tuple[str, np.ndarray]]:
    """The binary form's tensors, in body order."""
    tensors = [("probs", np.asarray(fc.probs, dtype="<f4")),
               ("no_evidence", np.asarray(fc.no_evidence, dtype=bool)),
               ("timestamps", np.asarray(fc.timestamps, dtype="<f8"))]
    if fc.compensation is not None:
        tensors.append(("compensation", np.asarray(fc.compensation, dtype="<f4")))
    return tensors


_DATATYPE = {np.dtype("<f4"): "FP32", np.dtype("<f8"): "FP64", np.dtype(bool): "BOOL"}


def encode_binary(doc: dict[str, Any], tensors: list[tuple[str, np.ndarray]]) -> tuple[bytes, int]:
    """``doc`` plus a KServe-style ``outputs`` list as the JSON header, then the raw tensors.
    Returns the body and the header length (for :data:`HEADER_LENGTH`)."""
    blobs = [np.ascontiguousarray(a).tobytes() for _, a in tensors]
    doc = dict(doc)
    doc["outputs"] = [{"name": name, "datatype": _DATATYPE[a.dtype], "shape": list(a.shape),
                       "parameters": {"binary_data_size": len(b)}}
                      for (name, a), b in zip(tensors, blobs)]
    header = json.dumps(doc).encode()
    return header + b"".join(blobs), len(header)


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
