"""`create_app(settings)`: the FastAPI app with its registry, batcher, goal store and Zenoh front end."""

from __future__ import annotations

import logging
import math
import sqlite3
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from functools import partial

import torch
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from metric.malloc import keep_freed_memory
from metric.wire import WireError
from metric.zenoh_config import endpoint_host, is_loopback
from service.api import embed, goals, health, inspect, models, reward
from service.api.deps import ServiceState, error_message
from service.api.openapi import http_error, settings_aware_openapi
from service.batcher import Batcher
from service.errors import ServiceError
from service.goals import GoalStore
from service.inference import Inference
from service.memory import limit_malloc_arenas
from service.middleware import BodyLimit, RequestMetrics
from service.registry import Registry
from service.settings import Settings
from service.telemetry import Metrics

log = logging.getLogger("dpn.service")


def goal_count(goals: GoalStore) -> float:
    """dpn_goals, counted at each scrape so that replicas sharing one goals database agree; NaN if
    the database cannot be read (closed at shutdown, locked): a gauge is not worth a failed /metrics."""
    try:
        return float(len(goals))
    except sqlite3.Error:
        return math.nan


def build_service(settings: Settings) -> tuple[ServiceState, Batcher]:
    metrics = Metrics()
    goal_store = GoalStore(settings.goals_db)
    metrics.goals.set_function(partial(goal_count, goal_store))
    registry = Registry(settings, goal_store, metrics)
    batcher = Batcher(settings.max_batch, settings.max_delay_ms, metrics, settings.max_queue_images)
    registry.on_model_thread = batcher.run
    inference = Inference(registry, batcher, goal_store, settings.max_batch)
    return ServiceState(settings, metrics, goal_store, registry, inference), batcher


def decide_goal_writes(settings: Settings) -> Settings:
    """`admin_goal_writes` left unset is on where the service listens beyond loopback (logged), else off."""
    if settings.admin_goal_writes is not None:
        return settings
    exposed = [] if is_loopback(settings.host) else [f"HTTP on {settings.host}"]
    if settings.zenoh:
        exposed += [f"zenoh on {e}" for e in settings.zenoh_listen if not is_loopback(endpoint_host(e))]
    if exposed:
        refused = "" if settings.admin_token else "; DPN_ADMIN_TOKEN is unset, so every goal write is refused"
        log.info(
            "goal writes need the admin token: the service listens beyond loopback (%s), which makes "
            "admin_goal_writes the default (--admin-goal-writes False to keep them open)%s",
            ", ".join(exposed),
            refused,
        )
    return settings.model_copy(update={"admin_goal_writes": bool(exposed)})


def create_app(settings: Settings) -> FastAPI:
    """The service as an ASGI app; its lifespan starts and stops the background parts."""
    settings = decide_goal_writes(settings)
    service, batcher = build_service(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if settings.torch_threads:
            torch.set_num_threads(settings.torch_threads)
        if settings.keep_freed_memory:
            keep_freed_memory()
        if settings.malloc_arenas:
            limit_malloc_arenas(settings.malloc_arenas)  # before the batcher and Zenoh threads start
        batcher.start()
        service.registry.start()
        zenoh_server = None
        if settings.zenoh:
            from service.zenoh_server import ZenohServer  # zenoh is only loaded when it is used

            zenoh_server = ZenohServer(settings, service.registry, service.inference, service.metrics)
            zenoh_server.start()
        app.state.zenoh = zenoh_server
        try:
            yield
        finally:
            if zenoh_server is not None:
                zenoh_server.stop()
            service.registry.stop()
            batcher.stop()
            service.goals.close()

    app = FastAPI(
        title="dpn-reward",
        version="1",
        summary="DPN goal-image rewards: embeddings and rewards from a model repository",
        lifespan=lifespan,
    )
    app.state.service = service
    app.state.batcher = batcher
    for module in (embed, reward, goals, models, inspect):
        app.include_router(module.router, prefix="/v1")
    app.include_router(inspect.frames_router(settings), prefix="/v1")
    app.include_router(health.router)
    if settings.ui:
        from service.ui import mount_console  # the /ui pages, their assets and their CSP header

        mount_console(app)
    app.openapi = settings_aware_openapi(app, settings)  # type: ignore[method-assign]
    app.add_exception_handler(HTTPException, http_error)

    @app.exception_handler(ServiceError)
    async def service_error(request: Request, exc: ServiceError) -> JSONResponse:
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        if exc.status == 503:
            headers = {"Retry-After": "1"}
        return JSONResponse(exc.body(), status_code=exc.status, headers=headers)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        # FastAPI's default is a list of error objects; every error here is {"detail": "<message>"}.
        return JSONResponse({"detail": error_message(exc.errors()[0], located=True)}, status_code=422)

    @app.exception_handler(WireError)
    async def wire_error(request: Request, exc: WireError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=400)

    app.add_middleware(
        BodyLimit,
        max_bytes=settings.max_body_bytes,
        max_inflight=settings.max_inflight,
        body_timeout_s=settings.body_timeout_s,
        metrics=service.metrics,
    )
    app.add_middleware(RequestMetrics, metrics=service.metrics)  # outermost: it also counts 413s
    return app
