"""The application factory: the shared :class:`~ogm_service.state.ServiceState`, the routers
(``/v1`` streams: :mod:`~ogm_service.routes_streams`; ``/v2`` KServe inference:
:mod:`~ogm_service.routes_kserve`; health, metadata and metrics:
:mod:`~ogm_service.routes_health`), the error answers (:mod:`~ogm_service.errors`), the OpenAPI
document (:mod:`~ogm_service.openapi`) and the :class:`~ogm_service.guard.Gate` middleware
(authentication, body limits, the JSON 500).

Every error is ``{"error": "..."}`` with a 4xx/5xx status; 429 and 503 carry ``Retry-After``
(and ``retry_after_s`` in the body). With tokens set, every route but ``/v2/health/*`` needs
``Authorization: Bearer <token>``; a stream belongs to the principal that created it.
"""

from __future__ import annotations

import asyncio
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI

from . import routes_health, routes_kserve, routes_streams
from .auth import Authenticator
from .catalog import ModelCatalog
from .errors import install_error_answers
from .guard import Gate, QuietLoopErrors
from .openapi import ERROR_STATUSES, build_openapi, errors
from .registry import StreamRegistry
from .runtime import __version__
from .settings import ServiceSettings
from .state import ServiceState


def create_app(settings: ServiceSettings, catalog: ModelCatalog | None = None) -> FastAPI:
    """The service. ``catalog`` defaults to loading ``settings.models`` at startup."""
    state = ServiceState.create(settings, catalog or ModelCatalog(settings))

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        asyncio.get_running_loop().set_exception_handler(QuietLoopErrors())
        # Loading the models is blocking (onnxruntime sessions, checksums): off the loop.
        await state.scheduler.run_blocking(state.catalog.load)
        state.ready.set()
        sweeper = asyncio.create_task(_sweep(state.registry, min(settings.stream_ttl_s / 2, 5.0)))
        try:
            yield
        finally:
            sweeper.cancel()
            state.shutdown()

    app = FastAPI(title="ogm-serve", version=__version__, lifespan=lifespan,
                  description="Multi-step occupancy grid prediction: lidar scans and poses in, "
                              "predicted grids out. Grid and pose conventions: "
                              "ogm_infer.geometry.",
                  responses=errors(*ERROR_STATUSES))
    app.state.ogm = state
    for router in (routes_health.router, routes_streams.router, routes_kserve.router):
        app.include_router(router)
    install_error_answers(app, state.metrics)

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = build_openapi(app)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    app.add_middleware(Gate, settings=settings, metrics=state.metrics,
                       auth=Authenticator(settings.principals))
    return app


async def _sweep(registry: StreamRegistry, period_s: float) -> None:
    while True:
        await asyncio.sleep(period_s)
        registry.expire()
