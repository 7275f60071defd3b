"""The KServe v2 (Open Inference Protocol) inference request and answer, as Triton's stock
``tritonclient.http`` sends and reads them.

A request names three input tensors, ``points`` FP32 [N, 4] (x, y, z, reflectance in the sensor
frame), ``pose`` FP64 [3] (x, y, yaw of the sensor in the world frame) and ``timestamp`` FP64
[1], each either as ``data`` in the JSON (flat row-major, or points as rows of 4) or, with the
binary tensor extension, as ``parameters.binary_data_size`` bytes after a JSON header of
``Inference-Header-Content-Length`` bytes, in the order the inputs are listed.

The model keeps state per vehicle, so a request must carry Triton's sequence parameters:
``sequence_id`` (uint64 or string) names the stream in the caller's namespace (the same
namespace as ``PUT /v1/streams/{id}``: sequence 7 is stream ``"7"``), ``sequence_start`` opens it
(or restarts one that exists), ``sequence_end`` closes it after this request. ``timeout`` (Triton's,
microseconds) is the scan's freshness deadline (``max_wait_s``); ``priority`` is accepted and
ignored (one stream's scans run in order anyway). ``sensor``, with ``sequence_start``, is the new
stream's sensor setup: KServe parameters are scalars, so it is a JSON string of the record
``POST /v1/streams`` takes as ``sensor`` (:class:`~ogm_service.schemas.SensorRequest`, decoded by
that one definition).

The answer lists ``probs`` FP32 [tau_p, H, W], ``no_evidence`` BOOL [H, W], ``timestamps`` FP64
[tau_p] (and ``compensation`` FP32 [tau_p, H, W] for Diff models), or the outputs the request
asked for, each in binary or JSON as ``binary_data`` (per output) or ``binary_data_output`` (the
request's default) says; what the forecast means besides its tensors (status, reset, the t0
pose and frame) is in the answer's ``parameters``. A scan that gives no forecast (``warming_up``,
``superseded``, ``stale``) is answered with no outputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from .codec import (HEADER_LENGTH, BodyError, Scan, datatype, decode, encode_binary, encode_json,
                    make_scan)
from .registry import CLIENT_ID_RE, CLIENT_ID_RULE
from .schemas import (BinaryData, InferAnswerParameters, InferInput, InferOutput, InferRequestBody,
                      InferResponseBody, RequestParameters, SensorRequest)

INPUTS = {"points": ("FP32", np.dtype("<f4")), "pose": ("FP64", np.dtype("<f8")),
          "timestamp": ("FP64", np.dtype("<f8"))}
MAX_SEQUENCE_ID = 2**64 - 1


@dataclass(frozen=True)
class InferRequest:
    scan: Scan
    sequence_id: str | None     # the stream id; None: the request named no sequence
    sequence_start: bool
    sequence_end: bool
    request_id: str | None
    # (name, binary) per output to answer with; None: every output, binary by default_binary
    outputs: tuple[tuple[str, bool], ...] | None
    default_binary: bool
    # The sensor parameter's fields (SensorRequest.fields()); None: the request has none
    sensor: dict[str, Any] | None = None


def parse_infer(body: bytes, header_length: str | None, max_points: int,
                max_abs_timestamp_s: float, max_wait_limit_s: float) -> InferRequest:
    """An inference request of either form; every problem is a :class:`BodyError` naming it."""
    if header_length is not None:
        if not header_length.isdigit() or len(header_length) > 9:
            raise BodyError(f"{HEADER_LENGTH} must be a non-negative integer, got "
                            f"{header_length[:40]!r}")
        n_header = int(header_length)
        if not 0 < n_header <= len(body):
            raise BodyError(f"{HEADER_LENGTH} is {n_header} but the body has {len(body)} bytes")
    else:
        n_header = len(body)
    head_raw = memoryview(body)[:n_header]
    # Every number of a tensor's JSON data but the last is followed by a comma: this bounds the
    # numbers before any is decoded (a 16 MiB body of "0," would otherwise be 8 M Python floats).
    if bytes(head_raw).count(b",") > 4 * max_points + 256:
        raise BodyError(f"JSON request has more numbers than {max_points} points take, the "
                        "limit", status=413)
    req: InferRequestBody = decode(InferRequestBody, head_raw, "inference request")
    tensors = _inputs(req.inputs, memoryview(body)[n_header:], max_points)
    params = req.parameters or RequestParameters()
    pose = tensors["pose"]
    max_wait_s = None
    if params.timeout is not None:
        max_wait_s = params.timeout / 1e6
        if max_wait_s > max_wait_limit_s:
            raise BodyError(f"parameter 'timeout' is {params.timeout} us, more than the limit "
                            f"of {max_wait_limit_s:g} s", status=422)
    scan = make_scan(tensors["points"], (float(pose[0]), float(pose[1]), float(pose[2])),
                     float(tensors["timestamp"][0]), max_abs_timestamp_s,
                     reset=False, max_wait_s=max_wait_s,
                     names=("pose[0] (x)", "pose[1] (y)", "pose[2] (yaw)", "timestamp"))
    outputs = None
    if req.outputs is not None:
        names = [o.name for o in req.outputs]
        if len(set(names)) != len(names):
            raise BodyError(f"outputs name one tensor twice: {names}", status=422)
        outputs = tuple((o.name, params.binary_data_output if o.parameters is None
                         or o.parameters.binary_data is None else o.parameters.binary_data)
                        for o in req.outputs)
    return InferRequest(scan=scan, sequence_id=_sequence_id(params.sequence_id),
                        sequence_start=params.sequence_start, sequence_end=params.sequence_end,
                        request_id=req.id, outputs=outputs,
                        default_binary=params.binary_data_output, sensor=_sensor(params.sensor))


def _sensor(raw: str | None) -> dict[str, Any] | None:
    """The fields of the ``sensor`` parameter's JSON text. Text that is no JSON is a 422 here,
    not decode's 400: the request itself was read, one parameter's value is wrong."""
    if raw is None:
        return None
    try:
        return decode(SensorRequest, raw.encode(), "parameter 'sensor' (a JSON string of the "
                      "sensor record POST /v1/streams takes)").fields()
    except BodyError as e:
        raise BodyError(str(e), status=422) from None


def _sequence_id(v: int | str | None) -> str | None:
    # 0 and "" are Triton's "no sequence".
    if v is None or v == 0 or v == "":
        return None
    if isinstance(v, int):
        if v > MAX_SEQUENCE_ID:
            raise BodyError(f"parameter 'sequence_id' {v} does not fit a uint64", status=422)
        return str(v)
    if not CLIENT_ID_RE.fullmatch(v):
        raise BodyError(f"parameter 'sequence_id' {v[:64]!r} must be {CLIENT_ID_RULE}",
                        status=422)
    return v


def _inputs(inputs: list[InferInput], payload: memoryview, max_points: int) -> dict[str, np.ndarray]:
    names = [t.name for t in inputs]
    unknown = [n for n in names if n not in INPUTS]
    missing = [n for n in INPUTS if n not in names]
    if unknown or missing or len(set(names)) != len(names):
        raise BodyError(f"inputs must be points FP32 [N, 4], pose FP64 [3] and timestamp FP64 "
                        f"[1], each once; got {names}", status=422)
    out, pos = {}, 0
    for t in inputs:
        datatype, dtype = INPUTS[t.name]
        if t.datatype != datatype:
            raise BodyError(f"input '{t.name}' must be {datatype}, got {t.datatype[:16]!r}",
                            status=422)
        want = [-1, 4] if t.name == "points" else [3] if t.name == "pose" else [1]
        if len(t.shape) != len(want) or any(w != -1 and s != w for s, w in zip(t.shape, want)):
            raise BodyError(f"input '{t.name}' must have shape {want} (-1: any), got {t.shape}",
                            status=422)
        if t.name == "points":
            n = t.shape[0]
            if n > max_points:
                raise BodyError(f"scan has {n} points, more than the limit of {max_points}",
                                status=413)
            if n == 0:
                raise BodyError("scan has no points; a scan must hold at least one", status=422)
        count = math.prod(t.shape)
        size = None if t.parameters is None else t.parameters.binary_data_size
        if size is not None:
            if t.data is not None:
                raise BodyError(f"input '{t.name}' has both data and binary_data_size", status=422)
            if size != count * dtype.itemsize:
                raise BodyError(f"input '{t.name}' {datatype} {t.shape} takes "
                                f"{count * dtype.itemsize} bytes, binary_data_size says {size}",
                                status=422)
            if pos + size > len(payload):
                raise BodyError(f"input '{t.name}' needs {size} bytes of binary data at offset "
                                f"{pos} but {len(payload) - pos} follow the JSON header "
                                "(truncated body)")
            arr = np.frombuffer(payload[pos:pos + size], dtype=dtype).reshape(t.shape)
            pos += size
        elif t.data is not None:
            arr = _json_data(t, dtype, count)
        else:
            raise BodyError(f"input '{t.name}' has neither data nor binary_data_size", status=422)
        out[t.name] = arr.astype(dtype.type, copy=True)
    if pos != len(payload):
        raise BodyError(f"{len(payload) - pos} bytes follow the inputs' binary data (the "
                        "binary_data_size values do not add up to the body)")
    return out


def _json_data(t: InferInput, dtype: np.dtype, count: int) -> np.ndarray:
    rows = [v for v in t.data if isinstance(v, list)]
    if rows and len(rows) != len(t.data):
        raise BodyError(f"input '{t.name}' data mixes numbers and rows", status=422)
    if rows:  # nested: rows of the last dimension
        if any(len(r) != t.shape[-1] for r in rows) or len(t.shape) != 2:
            raise BodyError(f"input '{t.name}' data rows must hold {t.shape[-1]} numbers each",
                            status=422)
        flat = [x for r in rows for x in r]
    else:
        flat = t.data
    if len(flat) != count:
        raise BodyError(f"input '{t.name}' has shape {t.shape} ({count} values) but its data "
                        f"holds {len(flat)}", status=422)
    # Points are FP32: a number past float32's range must be refused, not become inf.
    arr = np.array(flat, dtype=np.float64)
    if dtype == np.dtype("<f4") and np.any(np.abs(arr[np.isfinite(arr)]) > np.finfo(np.float32).max):
        raise BodyError(f"input '{t.name}' holds a number out of FP32 range", status=422)
    return arr.reshape(t.shape)


# --- answers ------------------------------------------------------------------------------------
def output_names(is_diff: bool) -> list[str]:
    return ["probs", "no_evidence", "timestamps", *(["compensation"] if is_diff else [])]


def check_outputs(req: InferRequest, is_diff: bool) -> None:
    """Refuse a request for an output this model does not have, before its scan is pushed."""
    if req.outputs is None:
        return
    known = output_names(is_diff)
    bad = [n for n, _ in req.outputs if n not in known]
    if bad:
        raise BodyError(f"unknown output(s) {bad}; this model answers {known}", status=422)


def encode_answer(model_name: str, model_version: str, params: InferAnswerParameters,
                  tensors: dict[str, np.ndarray], req: InferRequest) -> tuple[bytes, int | None]:
    """The answer's body and, when it has binary tensors, its JSON header's length."""
    wanted = req.outputs if req.outputs is not None else \
        tuple((name, req.default_binary) for name in tensors)
    outputs, blobs = [], []
    for name, as_binary in wanted:
        if name not in tensors:  # no forecast: no outputs
            continue
        a = tensors[name]
        if as_binary:
            blob = np.ascontiguousarray(a).tobytes()
            outputs.append(InferOutput(name=name, datatype=datatype(a), shape=list(a.shape),
                                       parameters=BinaryData(len(blob))))
            blobs.append(blob)
        else:
            outputs.append(InferOutput(name=name, datatype=datatype(a), shape=list(a.shape),
                                       data=a.reshape(-1).tolist()))
    answer = InferResponseBody(model_name=model_name, model_version=model_version,
                               id=req.request_id, parameters=params, outputs=outputs)
    if not blobs:
        return encode_json(answer), None
    return encode_binary(answer, blobs)
