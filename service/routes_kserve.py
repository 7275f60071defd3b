"""The KServe v2 (Open Inference Protocol) inference routes, as Triton's stock client calls them:
``POST /v2/models/{name}/infer`` and ``POST /v2/models/{name}/versions/{version}/infer``.
Triton's sequence parameters name the stream (:mod:`ogm_service.kserve`); health and model
metadata are :mod:`ogm_service.routes_health`'s."""

from __future__ import annotations

import dataclasses

from fastapi import APIRouter, Request
from fastapi.responses import Response

from . import kserve
from .answers import infer_answer
from .codec import HEADER_LENGTH
from .guard import ApiError, read_body
from .openapi import HEADER_LENGTH_PARAMETER, answer, binary_content, json_content
from .schemas import MAX_WAIT_LIMIT_S, InferRequestBody, InferResponseBody
from .state import Owner, ServiceState, State
from .streams import (check_route_key, close_stream, keep_if_client_waits, open_stream,
                      requested_setup, run_scan)

router = APIRouter(prefix="/v2/models/{name}", tags=["models"])

INFER_DOC = {
    "requestBody": {"required": True, "content": {
        **json_content(InferRequestBody),
        **binary_content(InferRequestBody, "Binary tensor extension: the JSON request "
                         "(InferRequestBody, inputs with parameters.binary_data_size) of "
                         "Inference-Header-Content-Length bytes, then the inputs' raw "
                         "little-endian bytes in the order listed")}},
    "parameters": [HEADER_LENGTH_PARAMETER,
                   {"name": "OGM-Stream", "in": "header", "required": False,
                    "schema": {"type": "string"},
                    "description": "Routing key for a front with several replicas: the "
                                   "sequence_id"}],
}
INFER_ANSWERS = {200: answer("KServe v2 inference answer (JSON, or the binary tensor "
                             "extension's form when binary_data is set)", {
    **json_content(InferResponseBody),
    **binary_content(InferResponseBody, "The JSON answer (InferResponseBody, outputs with "
                     "parameters.binary_data_size) of Inference-Header-Content-Length bytes, "
                     "then those outputs' raw little-endian bytes in the order listed")})}


async def _infer(state: ServiceState, owner: str, name: str, version: str | None,
                 request: Request) -> Response:
    entry = state.model(name, version)
    settings = state.settings
    body = await read_body(request)
    req: kserve.InferRequest = await state.off_loop(
        kserve.parse_infer, body, request.headers.get(HEADER_LENGTH), settings.max_points,
        settings.max_abs_timestamp_s, MAX_WAIT_LIMIT_S)
    del body
    kserve.check_outputs(req, entry.prototype.model.metadata.is_diff)
    sid = req.sequence_id
    if sid is None:
        raise ApiError(400, f"model {name!r} keeps state per vehicle: send Triton's "
                            "sequence_id (and sequence_start=true on a sequence's first "
                            "request)", "no_sequence")
    check_route_key(request, sid, "sequence_id")
    if req.sensor is not None and not req.sequence_start:
        raise ApiError(422, "parameter 'sensor' is read only with sequence_start=true: a "
                            "stream keeps the sensor setup it was opened with", "validation")
    s = state.registry.find(sid, owner)
    if s is not None and s.model != entry.name:
        raise ApiError(409, f"sequence {sid!r} is a stream of model {s.model!r}, not "
                            f"{entry.name!r}; end it first", "stream_exists")
    scan = req.scan
    opened = s is None
    if s is None:
        if not req.sequence_start:
            raise ApiError(404, f"no sequence {sid!r} (never started, ended, expired after "
                                "its idle TTL, or its replica restarted): send this request "
                                "again with sequence_start=true", "unknown_stream")
        # A setup outside the model's limits (409) or malformed (422) is refused here, before
        # the stream exists.
        s = await open_stream(state, owner, entry.name, settings.default_mode,
                              settings.frame_id, stream_id=sid, sensor=req.sensor)
    elif req.sequence_start:
        if req.sensor is not None:
            have = s.predictor.preprocess.sensor_setup()
            want = requested_setup(state, s.model, req.sensor) or \
                entry.prototype.preprocess.sensor_setup()
            if want != have:
                raise ApiError(409, f"sequence {sid!r} is open with another sensor setup (a "
                                    "stream keeps its setup): end it (sequence_end) before "
                                    "starting it with this one", "stream_exists")
        state.registry.touch(s)
        scan = dataclasses.replace(scan, reset=True)
    try:
        outcome = await run_scan(state, s, scan)
        if opened:
            await keep_if_client_waits(state, request, s)
    except BaseException:
        # A refused first scan (a full queue: 503) or a client gone: the stream this request
        # opened is closed before the answer, so that a refusal opens nothing.
        if opened:
            close_stream(state, s)
        raise
    if req.sequence_end:
        close_stream(state, s)
    return await state.off_loop(infer_answer, s, entry, req, outcome)


@router.post("/infer", openapi_extra=INFER_DOC, responses=INFER_ANSWERS)
async def model_infer(name: str, request: Request, state: State, owner: Owner) -> Response:
    return await _infer(state, owner, name, None, request)


@router.post("/versions/{version}/infer", openapi_extra=INFER_DOC, responses=INFER_ANSWERS)
async def model_version_infer(name: str, version: str, request: Request, state: State,
                              owner: Owner) -> Response:
    return await _infer(state, owner, name, version, request)
