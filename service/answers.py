"""The answers the routes send, built from the wire shapes of :mod:`ogm_service.schemas`."""

from __future__ import annotations

from typing import Any

from fastapi.responses import Response

from . import codec, kserve
from .catalog import ModelEntry
from .registry import Stream
from .scheduler import Outcome
from .schemas import (BinaryPushHeader, InferAnswerParameters, PushResponse, RosPushResponse,
                      Timing)


class StructResponse(Response):
    """A wire shape (or a list of them) as JSON."""

    media_type = codec.JSON

    def render(self, content: Any) -> bytes:
        return codec.encode_json(content)


def push_answer(s: Stream, scan: codec.Scan, out: Outcome, media: str) -> Response:
    """A push's answer in ``media`` (one of :data:`ogm_service.codec.RESPONSE_TYPES`)."""
    res = out.result
    fields: dict[str, Any] = {
        "stream_id": s.id, "status": out.status, "scan_timestamp": scan.timestamp,
        "frames_seen": out.frames_seen, "reset": res.reset, "reset_reason": res.reason,
        "mode": s.mode, "steps": res.steps, "background_steps": res.background_steps,
        "timing": Timing(queue_s=out.queue_s, inference_s=out.inference_s)}
    fc = res.forecast if out.status == "forecast" else None
    if media == codec.BINARY:
        outputs, blobs = codec.binary_outputs([] if fc is None else codec.forecast_tensors(fc))
        header = BinaryPushHeader(
            **fields, forecast=None if fc is None else codec.forecast_header(fc, s.frame_id),
            outputs=outputs)
        body, n = codec.encode_binary(header, blobs)
        return Response(body, media_type=codec.BINARY, headers={codec.HEADER_LENGTH: str(n)})
    if media == codec.ROS_JSON:
        doc: Any = RosPushResponse(
            **fields, forecast=None if fc is None else codec.forecast_ros(fc, s.frame_id))
    else:
        doc = PushResponse(
            **fields, forecast=None if fc is None else codec.forecast_json(fc, s.frame_id))
    return Response(codec.encode_json(doc), media_type=media)


def infer_answer(s: Stream, entry: ModelEntry, req: kserve.InferRequest, out: Outcome
                 ) -> Response:
    """A KServe v2 inference answer: JSON, or the binary tensor extension's form."""
    res = out.result
    fc = res.forecast if out.status == "forecast" else None
    params = InferAnswerParameters(
        sequence_id=s.id, status=out.status, frames_seen=out.frames_seen, reset=bool(res.reset),
        scan_timestamp=req.scan.timestamp, queue_s=out.queue_s, inference_s=out.inference_s,
        frame_id=s.frame_id, reset_reason=res.reason or None)
    tensors: dict[str, Any] = {}
    if fc is not None:
        # KServe parameters are flat scalars: the t0 frame of the grids, spelled out.
        params.t0_x, params.t0_y, params.t0_yaw = (float(fc.t0_pose.x), float(fc.t0_pose.y),
                                                   float(fc.t0_pose.yaw))
        params.t0_timestamp, params.calibrated = float(fc.t0_timestamp), bool(fc.calibrated)
        tensors = dict(codec.forecast_tensors(fc))
    body, n = kserve.encode_answer(entry.name, entry.version, params, tensors, req)
    if n is None:
        return Response(body, media_type=codec.JSON)
    return Response(body, media_type=codec.BINARY, headers={codec.HEADER_LENGTH: str(n)})
