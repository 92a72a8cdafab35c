"""/healthz, /readyz and /metrics (outside /v1: probes and scrapers expect them at the root)."""

from __future__ import annotations

from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST

from service.api.deps import ServiceDep
from service.api.schemas import Health, Readiness

router = APIRouter(tags=["health"])


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """The process is alive and answering."""
    return Health(status="alive")


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}})
async def readyz(service: ServiceDep) -> Response:
    """A model version is loaded, verified and warmed up (503 until then)."""
    registry = service.registry
    active = {}
    for name in registry.names():
        state = registry.state(name)
        active[name] = state.active.version if state and state.active else None
    ready = registry.ready()
    body = Readiness(ready=ready, active=active)
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


@router.get("/metrics", response_class=Response)
async def metrics(service: ServiceDep) -> Response:
    """Prometheus metrics of this instance."""
    return Response(service.metrics.render(), media_type=CONTENT_TYPE_LATEST)
