"""The FastAPI application: routes and error bodies (authentication, body limits and metrics are
:class:`ogm_service.guard.Gate`'s).

Routes (``/openapi.json`` documents every body and shape):

* KServe Open Inference Protocol v2: ``GET /v2/health/live``, ``GET /v2/health/ready``,
  ``GET /v2``, ``GET /v2/models/{name}``, ``GET /v2/models/{name}/ready``,
  ``POST /v2/models/{name}/infer`` (each also under ``/versions/{version}``; see
  :mod:`ogm_service.kserve`: Triton's sequence parameters name the stream).
* Streams: ``POST /v1/streams`` (a server-assigned id), ``PUT /v1/streams/{id}`` (the client's
  own), ``GET /v1/streams``, ``GET|DELETE /v1/streams/{id}``, ``POST /v1/streams/{id}/scans``
  (see :mod:`ogm_service.codec` for the wire forms).

Behind several replicas the front routes by stream id: the path's, or the ``OGM-Stream`` header
(:data:`ROUTE_HEADER`) where the path has none (v2 inference). A request whose header names
another stream than the path or the sequence is refused (400), since it was routed by the header
and may have reached a replica that does not hold the stream it addresses.
* ``GET /metrics`` (Prometheus text format).

Every error is ``{"error": "..."}`` with a 4xx/5xx status; 429 and 503 carry ``Retry-After``
(and ``retry_after_s`` in the body). With tokens set, every route but ``/v2/health/*`` needs
``Authorization: Bearer <token>``; a stream belongs to the principal that created it.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from typing import Any

import msgspec
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from ogm_infer import __version__
from ogm_infer.errors import ConfigMismatch

from . import codec, kserve
from .auth import Authenticator
from .catalog import ModelCatalog, UnknownModel, classify
from .guard import PRINCIPAL_KEY, ApiError, Gate, QuietLoopErrors
from .metrics import ServiceMetrics
from .registry import (CLIENT_ID_RE, Stream, StreamLimitReached, StreamNotFound,
                       StreamRegistry, TimestampRefused, admit_timestamp)
from .scheduler import InferenceScheduler, Outcome, QueueFull, StreamBacklog, StreamClosed
from .schemas import ErrorBody, ModelMetadataBody, PushResponse, RosPushResponse, StreamInfo
from .settings import ServiceSettings

# Parsing and encoding run on a pool of their own: off the event loop, not queued behind
# inference, and with a fixed number of threads (each thread may keep its own malloc arena).
IO_THREADS = 2
# The front's routing key (deploy/nginx/ogm.conf hashes on it where the path has no stream id).
ROUTE_HEADER = "ogm-stream"


def create_app(settings: ServiceSettings, catalog: ModelCatalog | None = None) -> FastAPI:
    """The service. ``catalog`` defaults to loading ``settings.models`` at startup."""
    metrics = ServiceMetrics()
    catalog = catalog or ModelCatalog(settings)

    def on_expire(s: Stream) -> None:
        metrics.expired.inc()
        metrics.active_streams.set(len(registry))

    registry = StreamRegistry(settings.max_streams, settings.stream_ttl_s,
                              per_owner=settings.max_streams_per_principal, on_expire=on_expire)
    scheduler = InferenceScheduler(settings.workers, settings.max_queue,
                                   settings.max_pending_per_stream, catalog.execute, metrics)
    io_pool = ThreadPoolExecutor(IO_THREADS, thread_name_prefix="ogm-io")
    ready = asyncio.Event()

    async def off_loop(fn, *args):
        return await asyncio.get_running_loop().run_in_executor(io_pool, fn, *args)

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        asyncio.get_running_loop().set_exception_handler(QuietLoopErrors())
        # Loading the models is blocking (onnxruntime sessions, checksums): off the loop.
        await scheduler.run_blocking(catalog.load)
        ready.set()
        sweeper = asyncio.create_task(_sweep(registry, min(settings.stream_ttl_s / 2, 5.0)))
        try:
            yield
        finally:
            sweeper.cancel()
            scheduler.shutdown()
            io_pool.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(title="ogm-serve", version=__version__, lifespan=lifespan,
                  description="Multi-step occupancy grid prediction: lidar scans and poses in, "
                              "predicted grids out. Grid and pose conventions: "
                              "ogm_infer.geometry.",
                  responses={k: {"model": ErrorBody} for k in (400, 401, 404, 408, 409, 413, 415,
                                                               422, 429, 503)})

    # --- errors -------------------------------------------------------------------------------
    def error_response(exc: ApiError) -> JSONResponse:
        metrics.rejected.labels(exc.reason).inc()
        return JSONResponse(exc.body(), status_code=exc.status, headers=exc.headers)

    @app.exception_handler(ApiError)
    async def _api_error(_: Request, exc: ApiError) -> JSONResponse:
        return error_response(exc)

    @app.exception_handler(codec.BodyError)
    async def _body_error(_: Request, exc: codec.BodyError) -> JSONResponse:
        return error_response(ApiError(exc.status, str(exc), "bad_body"))

    @app.exception_handler(RequestValidationError)
    async def _validation(_: Request, exc: RequestValidationError) -> JSONResponse:
        parts = ["{}: {}".format(".".join(str(p) for p in e.get("loc", ())), e.get("msg"))
                 for e in exc.errors()]
        return error_response(ApiError(422, "invalid request: " + "; ".join(parts), "validation"))

    @app.exception_handler(StarletteHTTPException)
    async def _http(_: Request, exc: StarletteHTTPException) -> JSONResponse:
        return error_response(ApiError(exc.status_code, str(exc.detail), f"http_{exc.status_code}",
                                       headers=getattr(exc, "headers", None)))

    # --- health and model metadata (KServe v2) ------------------------------------------------
    # HEAD too: some load balancers' probes use it.
    @app.api_route("/v2/health/live", methods=["GET", "HEAD"], tags=["health"])
    async def live() -> dict[str, bool]:
        return {"live": True}

    @app.api_route("/v2/health/ready", methods=["GET", "HEAD"], tags=["health"],
                   responses={503: {"model": ErrorBody, "description": "models still loading"}})
    async def health_ready() -> Any:
        if not ready.is_set():
            return JSONResponse({"ready": False}, status_code=503)
        return {"ready": True}

    @app.get("/v2", tags=["models"])
    async def server_metadata() -> dict[str, Any]:
        return {"name": "ogm-serve", "version": __version__,
                "extensions": ["binary_tensor_data", "sequence", "streams"], "models": catalog.names()}

    @app.get("/v2/models/{name}", tags=["models"], response_model=ModelMetadataBody)
    async def model_metadata(name: str) -> dict[str, Any]:
        return _model(name).kserve_metadata()

    @app.get("/v2/models/{name}/versions/{version}", tags=["models"],
             response_model=ModelMetadataBody)
    async def model_version_metadata(name: str, version: str) -> dict[str, Any]:
        return _model(name, version).kserve_metadata()

    # 200 means ready and anything else not (tritonclient's is_model_ready reads the status).
    @app.get("/v2/models/{name}/ready", tags=["models"],
             responses={503: {"description": "models still loading"}})
    async def model_ready(name: str) -> JSONResponse:
        _model(name)
        return JSONResponse({"name": name, "ready": ready.is_set()},
                            status_code=200 if ready.is_set() else 503)

    @app.get("/v2/models/{name}/versions/{version}/ready", tags=["models"],
             responses={503: {"description": "models still loading"}})
    async def model_version_ready(name: str, version: str) -> JSONResponse:
        _model(name, version)
        return JSONResponse({"name": name, "ready": ready.is_set()},
                            status_code=200 if ready.is_set() else 503)

    def _model(name: str, version: str | None = None):
        try:
            entry = catalog.get(name)
        except UnknownModel as e:
            raise ApiError(404, str(e), "unknown_model") from None
        if version is not None and version != entry.version:
            raise ApiError(404, f"model {name!r} has version {entry.version!r}, not {version!r}",
                           "unknown_model")
        return entry

    # --- streams ------------------------------------------------------------------------------
    def info(s: Stream) -> dict[str, Any]:
        return {"stream_id": s.id, "model": s.model, "mode": s.mode, "frame_id": s.frame_id,
                "frames_seen": s.frames_seen, "scans_superseded": s.skipped,
                "scans_stale": s.stale, "last_timestamp": s.last_accepted_timestamp(),
                "pending": len(s.pending) + len(s.running), "created_at": s.created_wall,
                "idle_s": registry.idle_s(s), "expires_in_s": registry.expires_in_s(s)}

    def stream(request: Request, stream_id: str) -> Stream:
        check_route_key(request, stream_id, "the path")
        try:
            return registry.get(stream_id, request.scope[PRINCIPAL_KEY])
        except StreamNotFound as e:
            raise ApiError(404, str(e), "unknown_stream") from None

    def check_route_key(request: Request, stream_id: str, where: str) -> None:
        key = request.headers.get(ROUTE_HEADER)
        if key is not None and key != stream_id:
            raise ApiError(400, f"header OGM-Stream is {key[:64]!r} but {where} names stream "
                                f"{stream_id!r}; the front routes by it, so they must agree",
                           "route_key")

    async def open_stream(owner: str, model: str, mode: str | None, frame_id: str,
                          output_frame: str = "ego", stream_id: str | None = None) -> Stream:
        """``mode`` None: the model's native mode (its formulation's)."""
        _require_ready(ready)
        entry = _model(model)
        try:
            registry.reserve(owner)
        except StreamLimitReached as e:
            raise ApiError(429, str(e), "stream_limit", e.retry_after_s) from None
        try:
            predictor = await scheduler.run_blocking(entry.new_predictor, mode, output_frame)
        except ConfigMismatch as e:   # a mode this model was not trained for
            registry.release(owner)
            raise ApiError(409, str(e), "mode_mismatch") from None
        except BaseException:
            registry.release(owner)
            raise
        # Another request may have opened the same client id while the predictor loaded.
        if stream_id is not None and registry.find(stream_id, owner) is not None:
            registry.release(owner)
            raise ApiError(409, f"stream {stream_id!r} was opened by a concurrent request",
                           "stream_exists")
        s = registry.add(owner, entry.name, predictor.mode_name, frame_id, predictor, stream_id)
        metrics.active_streams.set(len(registry))
        return s

    def close_stream(s: Stream) -> None:
        try:
            registry.remove(s)
        except StreamNotFound:
            return
        scheduler.cancel(s)
        metrics.active_streams.set(len(registry))

    async def run_scan(s: Stream, scan: codec.Scan) -> Outcome:
        """Admit a parsed scan to its stream and wait for its outcome; refusals are ApiErrors
        and leave the stream as it was."""
        if s.closed:
            raise ApiError(404, f"stream {s.id!r} was deleted", "unknown_stream")
        try:
            # Load first: a scan refused for load must not count towards a clock restart.
            scheduler.check(s)
            restart = admit_timestamp(s, scan.timestamp, scan.reset,
                                      s.predictor.config.max_gap_s, settings.rewind_after)
            future = scheduler.submit(
                s, scan, settings.max_wait_s if scan.max_wait_s is None else scan.max_wait_s,
                restart=None if not restart else
                "reset requested by the client" if scan.reset else
                f"{settings.rewind_after} scans in a row far behind the stream's clock: "
                "restarted on the new clock")
        except QueueFull as e:
            raise ApiError(503, str(e), "queue_full", e.retry_after_s) from None
        except StreamBacklog as e:
            raise ApiError(429, str(e), "stream_backlog", e.retry_after_s) from None
        except TimestampRefused as e:
            raise ApiError(409, str(e), "non_monotonic") from None
        try:
            return await asyncio.shield(future)
        except StreamClosed as e:
            raise ApiError(410, str(e), "stream_deleted") from None
        except Exception as e:  # the runtime's typed errors for this scan
            status, reason = classify(e)
            raise ApiError(status, f"{type(e).__name__}: {e}", reason) from None
        finally:
            registry.touch(s)

    create_doc = {"requestBody": {"required": False, "content": {
        codec.JSON: {"schema": {"$ref": "#/components/schemas/CreateStream"}}}}}

    @app.post("/v1/streams", tags=["streams"], status_code=201, response_model=StreamInfo,
              openapi_extra=create_doc,
              responses={429: {"model": ErrorBody, "description": "stream limit or quota"}})
    async def create_stream(request: Request) -> JSONResponse:
        raw = await _read_body(request)
        body = codec.decode(codec.CreateStream, raw, "body") if raw.strip() else codec.CreateStream()
        s = await open_stream(request.scope[PRINCIPAL_KEY], body.model or catalog.default_name,
                              body.mode or settings.default_mode,
                              body.frame_id or settings.frame_id, body.output_frame)
        return JSONResponse(info(s), status_code=201,
                            headers={"Location": f"/v1/streams/{s.id}"})

    @app.put("/v1/streams/{stream_id}", tags=["streams"], response_model=StreamInfo,
             openapi_extra=create_doc,
             responses={201: {"model": StreamInfo, "description": "opened"},
                        409: {"model": ErrorBody, "description": "open with other settings"},
                        429: {"model": ErrorBody, "description": "stream limit or quota"}})
    async def put_stream(stream_id: str, request: Request) -> JSONResponse:
        """Open a stream with the client's own id (the vehicle's name), in the caller's
        namespace: 201 when opened, 200 when it is open already with these settings (a repeated
        PUT is harmless), 409 when open with others. A front with several replicas routes by
        this id."""
        if not CLIENT_ID_RE.fullmatch(stream_id):
            raise ApiError(422, f"stream id {stream_id[:64]!r} must be 1-64 of A-Z a-z 0-9 "
                                "_ . : -", "validation")
        check_route_key(request, stream_id, "the path")
        raw = await _read_body(request)
        body = codec.decode(codec.CreateStream, raw, "body") if raw.strip() else codec.CreateStream()
        owner = request.scope[PRINCIPAL_KEY]
        s = registry.find(stream_id, owner)
        if s is not None:
            differ = [f"{k} is {have!r}, not {want!r}" for k, have, want in
                      (("model", s.model, body.model), ("mode", s.mode, body.mode),
                       ("frame_id", s.frame_id, body.frame_id),
                       ("output_frame", s.predictor.config.output_frame, body.output_frame))
                      if want is not None and want != have]
            if differ:
                raise ApiError(409, f"stream {stream_id!r} is open with other settings: "
                                    + "; ".join(differ) + " (DELETE it first)", "stream_exists")
            registry.touch(s)
            return JSONResponse(info(s), status_code=200)
        s = await open_stream(owner, body.model or catalog.default_name,
                              body.mode or settings.default_mode,
                              body.frame_id or settings.frame_id, body.output_frame,
                              stream_id=stream_id)
        return JSONResponse(info(s), status_code=201,
                            headers={"Location": f"/v1/streams/{s.id}"})

    @app.get("/v1/streams", tags=["streams"], response_model=list[StreamInfo])
    async def list_streams(request: Request) -> list[dict[str, Any]]:
        """The caller's own streams."""
        registry.expire()
        return [info(s) for s in registry.streams(request.scope[PRINCIPAL_KEY])]

    @app.get("/v1/streams/{stream_id}", tags=["streams"], response_model=StreamInfo)
    async def stream_status(stream_id: str, request: Request) -> dict[str, Any]:
        return info(stream(request, stream_id))

    @app.delete("/v1/streams/{stream_id}", tags=["streams"], response_model=StreamInfo)
    async def delete_stream(stream_id: str, request: Request) -> dict[str, Any]:
        s = stream(request, stream_id)
        close_stream(s)
        return info(s)

    push_doc = {
        "requestBody": {"required": True, "content": {
            codec.JSON: {"schema": {"$ref": "#/components/schemas/JsonScan"}},
            codec.BINARY: {"schema": {"type": "string", "format": "binary", "description":
                "JSON header (BinaryScanHeader) of Inference-Header-Content-Length bytes, then "
                "num_points x 4 little-endian float32 [x, y, z, reflectance] (KITTI .bin)"}}}},
        "parameters": [{"name": codec.HEADER_LENGTH, "in": "header", "required": False,
                        "schema": {"type": "integer"},
                        "description": "Length of the JSON header of a binary push"}],
        "responses": {"200": {"description": "The scan was observed (Accept picks the form)",
                              "content": {
            codec.JSON: {"schema": {"$ref": "#/components/schemas/PushResponse"}},
            codec.ROS_JSON: {"schema": {"$ref": "#/components/schemas/RosPushResponse"}},
            codec.BINARY: {"schema": {"type": "string", "format": "binary", "description":
                "JSON header (PushResponse without probs/no_evidence, plus KServe-style "
                "'outputs': probs FP32 [tau_p,H,W], no_evidence BOOL [H,W], timestamps FP64 "
                "[tau_p], compensation FP32 [tau_p,H,W] for Diff models) of "
                "Inference-Header-Content-Length bytes, then those tensors, raw little-endian"}}}}},
    }

    @app.post("/v1/streams/{stream_id}/scans", tags=["streams"], openapi_extra=push_doc,
              responses={406: {"model": ErrorBody, "description": "no acceptable response type"},
                         410: {"model": ErrorBody, "description": "stream deleted meanwhile"}})
    async def push_scan(stream_id: str, request: Request) -> Response:
        media = codec.negotiate(request.headers.get("accept"))
        if media is None:
            raise ApiError(406, f"cannot answer in {request.headers.get('accept')!r}; accept one "
                                f"of {list(codec.RESPONSE_TYPES)}", "not_acceptable")
        s = stream(request, stream_id)
        body = await _read_body(request)
        scan = await off_loop(codec.parse_scan, body, request.headers.get("content-type"),
                              request.headers.get(codec.HEADER_LENGTH), settings.max_points,
                              settings.max_abs_timestamp_s)
        del body
        outcome = await run_scan(s, scan)
        return await off_loop(_encode, s, scan, outcome, media)

    # --- KServe v2 inference ------------------------------------------------------------------
    infer_doc = {
        "requestBody": {"required": True, "content": {
            codec.JSON: {"schema": {"$ref": "#/components/schemas/InferRequestBody"}},
            codec.BINARY: {"schema": {"type": "string", "format": "binary", "description":
                "Binary tensor extension: the JSON request (InferRequestBody, inputs with "
                "parameters.binary_data_size) of Inference-Header-Content-Length bytes, then "
                "the inputs' raw little-endian bytes in the order listed"}}}},
        "parameters": [{"name": codec.HEADER_LENGTH, "in": "header", "required": False,
                        "schema": {"type": "integer"}},
                       {"name": "OGM-Stream", "in": "header", "required": False,
                        "schema": {"type": "string"},
                        "description": "Routing key for a front with several replicas: the "
                                       "sequence_id"}],
        "responses": {"200": {"description": "KServe v2 inference answer (JSON, or the binary "
                                             "tensor extension's form when binary_data is set)"}},
    }

    async def infer(name: str, version: str | None, request: Request) -> Response:
        entry = _model(name, version)
        body = await _read_body(request)
        req: kserve.InferRequest = await off_loop(
            kserve.parse_infer, body, request.headers.get(codec.HEADER_LENGTH),
            settings.max_points, settings.max_abs_timestamp_s, codec.MAX_WAIT_LIMIT_S)
        del body
        kserve.check_outputs(req, entry.prototype.model.metadata.is_diff)
        sid = req.sequence_id
        if sid is None:
            raise ApiError(400, f"model {name!r} keeps state per vehicle: send Triton's "
                                "sequence_id (and sequence_start=true on a sequence's first "
                                "request)", "no_sequence")
        check_route_key(request, sid, "sequence_id")
        owner = request.scope[PRINCIPAL_KEY]
        s = registry.find(sid, owner)
        if s is not None and s.model != entry.name:
            raise ApiError(409, f"sequence {sid!r} is a stream of model {s.model!r}, not "
                                f"{entry.name!r}; end it first", "stream_exists")
        scan = req.scan
        if s is None:
            if not req.sequence_start:
                raise ApiError(404, f"no sequence {sid!r} (never started, ended, expired after "
                                    "its idle TTL, or its replica restarted): send this request "
                                    "again with sequence_start=true", "unknown_stream")
            s = await open_stream(owner, entry.name, settings.default_mode, settings.frame_id,
                                  stream_id=sid)
        elif req.sequence_start:
            registry.touch(s)
            scan = dataclasses.replace(scan, reset=True)
        outcome = await run_scan(s, scan)
        if req.sequence_end:
            close_stream(s)
        return await off_loop(_encode_infer, s, entry, req, outcome)

    @app.post("/v2/models/{name}/infer", tags=["models"], openapi_extra=infer_doc)
    async def model_infer(name: str, request: Request) -> Response:
        return await infer(name, None, request)

    @app.post("/v2/models/{name}/versions/{version}/infer", tags=["models"],
              openapi_extra=infer_doc)
    async def model_version_infer(name: str, version: str, request: Request) -> Response:
        return await infer(name, version, request)

    @app.get("/metrics", tags=["metrics"])
    async def prometheus() -> Response:
        return Response(metrics.render(), media_type=metrics.content_type)

    def openapi() -> dict[str, Any]:
        # The push and create routes read their bodies themselves, so FastAPI cannot see the
        # types that document them: add them (and the types they refer to) to the components.
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description,
                              routes=app.routes)
            components = doc.setdefault("components", {}).setdefault("schemas", {})
            for model in (PushResponse, RosPushResponse):
                schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
                components.update(schema.pop("$defs", {}))
                components[model.__name__] = schema
            _, request_types = msgspec.json.schema_components(
                (*codec.REQUEST_TYPES, kserve.InferRequestBody), ref_template="#/components/schemas/{name}")
            components.update(request_types)
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    app.add_middleware(Gate, settings=settings, metrics=metrics,
                       auth=Authenticator(settings.principals))
    return app


def _require_ready(ready: asyncio.Event) -> None:
    if not ready.is_set():
        raise ApiError(503, "models are still loading", "not_ready", 1)


async def _sweep(registry: StreamRegistry, period_s: float) -> None:
    while True:
        await asyncio.sleep(period_s)
        registry.expire()


async def _read_body(request: Request) -> bytes:
    """The whole body; :class:`ogm_service.guard.Gate` enforces the limit and the deadline."""
    buf = bytearray()
    async for chunk in request.stream():
        buf += chunk
    return bytes(buf)


def _encode(s: Stream, scan: codec.Scan, out: Outcome, media: str) -> Response:
    res = out.result
    doc: dict[str, Any] = {
        "stream_id": s.id, "status": out.status, "scan_timestamp": scan.timestamp,
        "frames_seen": out.frames_seen, "reset": res.reset, "reset_reason": res.reason,
        "mode": s.mode, "steps": res.steps, "background_steps": res.background_steps,
        "timing": {"queue_s": out.queue_s, "inference_s": out.inference_s},
    }
    fc = res.forecast if out.status == "forecast" else None
    if media == codec.BINARY:
        tensors = []
        if fc is not None:
            doc["forecast"] = codec.forecast_header(fc, s.frame_id)
            tensors = codec.forecast_tensors(fc)
        else:
            doc["forecast"] = None
        body, n = codec.encode_binary(doc, tensors)
        return Response(body, media_type=codec.BINARY, headers={codec.HEADER_LENGTH: str(n)})
    if fc is None:
        doc["forecast"] = None
    elif media == codec.ROS_JSON:
        doc["forecast"] = codec.forecast_ros(fc, s.frame_id)
    else:
        doc["forecast"] = codec.forecast_json(fc, s.frame_id)
    return Response(json.dumps(doc, allow_nan=False).encode(), media_type=media)


def _encode_infer(s: Stream, entry: Any, req: kserve.InferRequest, out: Outcome) -> Response:
    res = out.result
    fc = res.forecast if out.status == "forecast" else None
    params: dict[str, Any] = {
        "sequence_id": s.id, "status": out.status, "frames_seen": out.frames_seen,
        "reset": bool(res.reset), "scan_timestamp": req.scan.timestamp,
        "queue_s": out.queue_s, "inference_s": out.inference_s, "frame_id": s.frame_id}
    if res.reason:
        params["reset_reason"] = res.reason
    tensors: dict[str, Any] = {}
    if fc is not None:
        # KServe parameters are flat scalars: the t0 frame of the grids, spelled out.
        params.update({"t0_x": fc.t0_pose.x, "t0_y": fc.t0_pose.y, "t0_yaw": fc.t0_pose.yaw,
                       "t0_timestamp": float(fc.t0_timestamp), "calibrated": bool(fc.calibrated)})
        tensors = dict(codec.forecast_tensors(fc))
    doc: dict[str, Any] = {"model_name": entry.name, "model_version": entry.version}
    if req.request_id is not None:
        doc["id"] = req.request_id
    doc["parameters"] = params
    body, n = kserve.encode_answer(doc, tensors, req)
    if n is None:
        return Response(body, media_type=codec.JSON)
    return Response(body, media_type=codec.BINARY, headers={codec.HEADER_LENGTH: str(n)})
