"""The ``/v1`` streams API: ``POST /v1/streams`` (a server-assigned id), ``PUT /v1/streams/{id}``
(the client's own), ``GET /v1/streams``, ``GET|DELETE /v1/streams/{id}``,
``POST /v1/streams/{id}/scans`` (see :mod:`ogm_service.codec` for the wire forms)."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import Response

from . import codec
from .answers import StructResponse, push_answer
from .guard import ApiError, read_body
from .openapi import HEADER_LENGTH_PARAMETER, answer, binary_content, errors, json_content
from .registry import CLIENT_ID_RE, CLIENT_ID_RULE, Stream
from .schemas import (BinaryPushHeader, BinaryScanHeader, CreateStream, JsonScan, PushResponse,
                      RosPushResponse, StreamInfo)
from .state import Owner, ServiceState, State
from .streams import (check_route_key, close_stream, keep_if_client_waits, open_stream,
                      owned_stream, requested_setup, run_scan, stream_info)

router = APIRouter(prefix="/v1/streams", tags=["streams"])

CREATE_DOC = {"requestBody": {"required": False, "content": json_content(CreateStream)}}
STREAM_LIMIT = errors(429, description="stream limit or quota")
PUSH_DOC = {
    "requestBody": {"required": True, "content": {
        **json_content(JsonScan),
        **binary_content(BinaryScanHeader, "JSON header (BinaryScanHeader) of "
                         "Inference-Header-Content-Length bytes, then num_points x 4 "
                         "little-endian float32 [x, y, z, reflectance] (KITTI .bin)")}},
    "parameters": [HEADER_LENGTH_PARAMETER],
}
PUSH_ANSWERS = {200: answer("The scan was observed (Accept picks the form)", {
    **json_content(PushResponse),
    codec.ROS_JSON: json_content(RosPushResponse)[codec.JSON],
    **binary_content(BinaryPushHeader, "JSON header (BinaryPushHeader) of "
                     "Inference-Header-Content-Length bytes, then its outputs' tensors, raw "
                     "little-endian")}),
    **errors(406, description="no acceptable response type"),
    **errors(410, description="stream deleted meanwhile")}


async def _create_body(request: Request) -> CreateStream:
    raw = await read_body(request)
    return codec.decode(CreateStream, raw, "body") if raw.strip() else CreateStream()


def _created(state: ServiceState, s: Stream) -> StructResponse:
    return StructResponse(stream_info(state, s), status_code=201,
                          headers={"Location": f"/v1/streams/{s.id}"})


@router.post("", status_code=201, openapi_extra=CREATE_DOC,
             responses={201: answer("opened", json_content(StreamInfo)), **STREAM_LIMIT})
async def create_stream(request: Request, state: State, owner: Owner) -> StructResponse:
    body = await _create_body(request)
    settings = state.settings
    s = await open_stream(state, owner, body.model or state.catalog.default_name,
                          body.mode or settings.default_mode, body.frame_id or settings.frame_id,
                          body.output_frame,
                          sensor=body.sensor.fields() if body.sensor else None)
    await keep_if_client_waits(state, request, s)
    return _created(state, s)


@router.put("/{stream_id}", openapi_extra=CREATE_DOC,
            responses={200: answer("open already with these settings", json_content(StreamInfo)),
                       201: answer("opened", json_content(StreamInfo)),
                       **errors(409, description="open with other settings"), **STREAM_LIMIT})
async def put_stream(stream_id: str, request: Request, state: State,
                     owner: Owner) -> StructResponse:
    """Open a stream with the client's own id (the vehicle's name), in the caller's namespace:
    201 when opened, 200 when it is open already with these settings (a repeated PUT is
    harmless), 409 when open with others. A front with several replicas routes by this id."""
    if not CLIENT_ID_RE.fullmatch(stream_id):
        raise ApiError(422, f"stream id {stream_id[:64]!r} must be {CLIENT_ID_RULE}",
                       "validation")
    check_route_key(request, stream_id, "the path")
    body = await _create_body(request)
    s = state.registry.find(stream_id, owner)
    if s is not None:
        differ = [f"{k} is {have!r}, not {want!r}" for k, have, want in
                  (("model", s.model, body.model), ("mode", s.mode, body.mode),
                   ("frame_id", s.frame_id, body.frame_id),
                   ("output_frame", s.predictor.config.output_frame, body.output_frame))
                  if want is not None and want != have]
        have = s.predictor.preprocess.sensor_setup()
        if body.sensor is not None and \
                (requested_setup(state, s.model, body.sensor.fields()) or have) != have:
            differ.append("sensor differs from the stream's (a stream keeps its setup)")
        if differ:
            raise ApiError(409, f"stream {stream_id!r} is open with other settings: "
                                + "; ".join(differ) + " (DELETE it first)", "stream_exists")
        state.registry.touch(s)
        return StructResponse(stream_info(state, s))
    settings = state.settings
    s = await open_stream(state, owner, body.model or state.catalog.default_name,
                          body.mode or settings.default_mode, body.frame_id or settings.frame_id,
                          body.output_frame, stream_id=stream_id,
                          sensor=body.sensor.fields() if body.sensor else None)
    await keep_if_client_waits(state, request, s)
    return _created(state, s)


@router.get("",
            responses={200: answer("the caller's own streams", json_content(list[StreamInfo]))})
async def list_streams(state: State, owner: Owner) -> StructResponse:
    """The caller's own streams."""
    state.registry.expire()
    return StructResponse([stream_info(state, s) for s in state.registry.streams(owner)])


@router.get("/{stream_id}",
            responses={200: answer("the stream", json_content(StreamInfo))})
async def stream_status(stream_id: str, request: Request, state: State,
                        owner: Owner) -> StructResponse:
    return StructResponse(stream_info(state, owned_stream(state, request, owner, stream_id)))


@router.delete("/{stream_id}",
               responses={200: answer("closed", json_content(StreamInfo))})
async def delete_stream(stream_id: str, request: Request, state: State,
                        owner: Owner) -> StructResponse:
    s = owned_stream(state, request, owner, stream_id)
    close_stream(state, s)
    return StructResponse(stream_info(state, s))


@router.post("/{stream_id}/scans", openapi_extra=PUSH_DOC, responses=PUSH_ANSWERS)
async def push_scan(stream_id: str, request: Request, state: State, owner: Owner) -> Response:
    media = codec.negotiate(request.headers.get("accept"))
    if media is None:
        raise ApiError(406, f"cannot answer in {request.headers.get('accept')!r}; accept one "
                            f"of {list(codec.RESPONSE_TYPES)}", "not_acceptable")
    s = owned_stream(state, request, owner, stream_id)
    body = await read_body(request)
    settings = state.settings
    scan = await state.off_loop(codec.parse_scan, body, request.headers.get("content-type"),
                                request.headers.get(codec.HEADER_LENGTH), settings.max_points,
                                settings.max_abs_timestamp_s)
    del body
    outcome = await run_scan(state, s, scan)
    return await state.off_loop(push_answer, s, scan, outcome, media)
