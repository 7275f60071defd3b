"""What every route shares: one :class:`ServiceState` per app, made by the app factory and handed
to the routes as a FastAPI dependency (no module-level state: several apps in one process, as in
tests, do not meet)."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Annotated, Any, Callable

from fastapi import Depends, Request

from .catalog import ModelCatalog, ModelEntry, UnknownModel
from .guard import PRINCIPAL_KEY, ApiError
from .metrics import ServiceMetrics
from .registry import Stream, StreamRegistry
from .scheduler import InferenceScheduler
from .settings import ServiceSettings

# Parsing and encoding run on a pool of their own: off the event loop, not queued behind
# inference, and with a fixed number of threads (each thread may keep its own malloc arena).
IO_THREADS = 2


@dataclass
class ServiceState:
    settings: ServiceSettings
    catalog: ModelCatalog
    metrics: ServiceMetrics
    registry: StreamRegistry
    scheduler: InferenceScheduler
    io_pool: ThreadPoolExecutor
    ready: asyncio.Event

    @classmethod
    def create(cls, settings: ServiceSettings, catalog: ModelCatalog) -> "ServiceState":
        metrics = ServiceMetrics()
        registry: StreamRegistry

        def on_expire(_: Stream) -> None:
            metrics.expired.inc()
            metrics.active_streams.set(len(registry))

        registry = StreamRegistry(settings.max_streams, settings.stream_ttl_s,
                                  per_owner=settings.max_streams_per_principal,
                                  on_expire=on_expire)
        scheduler = InferenceScheduler(settings.workers, settings.max_queue,
                                       settings.max_pending_per_stream, catalog.execute, metrics)
        return cls(settings=settings, catalog=catalog, metrics=metrics, registry=registry,
                   scheduler=scheduler, io_pool=ThreadPoolExecutor(IO_THREADS,
                                                                   thread_name_prefix="ogm-io"),
                   ready=asyncio.Event())

    async def off_loop(self, fn: Callable[..., Any], *args: Any) -> Any:
        """``fn(*args)`` on the parsing and encoding pool."""
        return await asyncio.get_running_loop().run_in_executor(self.io_pool, fn, *args)

    def require_ready(self) -> None:
        if not self.ready.is_set():
            raise ApiError(503, "models are still loading", "not_ready", 1)

    def model(self, name: str, version: str | None = None) -> ModelEntry:
        """The model ``name`` (at ``version`` when given), else a 404."""
        try:
            entry = self.catalog.get(name)
        except UnknownModel as e:
            raise ApiError(404, str(e), "unknown_model") from None
        if version is not None and version != entry.version:
            raise ApiError(404, f"model {name!r} has version {entry.version!r}, not {version!r}",
                           "unknown_model")
        return entry

    def shutdown(self) -> None:
        self.scheduler.shutdown()
        self.io_pool.shutdown(wait=False, cancel_futures=True)


def service_state(request: Request) -> ServiceState:
    return request.app.state.ogm


def principal(request: Request) -> str:
    """The caller's principal, which :class:`ogm_service.guard.Gate` authenticated."""
    return request.scope[PRINCIPAL_KEY]


State = Annotated[ServiceState, Depends(service_state)]
Owner = Annotated[str, Depends(principal)]
