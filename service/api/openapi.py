"""What the OpenAPI document says that the routes alone cannot: the parts that follow the settings,
and the `Allow` list of a 405."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException
from starlette.routing import Match

from service.echo import echo
from service.settings import Settings

GOAL_WRITES = (("/v1/goals/{goal_id}", "put"), ("/v1/goals/{goal_id}", "delete"))
BATCHES = ("/v1/embed", "/v1/reward", "/v1/points")


def settings_aware_openapi(app: FastAPI, settings: Settings) -> Callable[[], dict[str, Any]]:
    """`app.openapi` for this server's settings.

    A JSON batch holds at most max_batch images (more are a 413 naming it). Goal writes declare the
    bearer scheme (their dependency reads it), which is required only where the server sets
    admin_goal_writes: elsewhere a token is accepted and not needed, which OpenAPI writes as the
    alternative of no security at all (`{}`)."""
    default = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        spec = default()  # cached in app.openapi_schema: the edits below are cached with it
        for path in BATCHES:
            body = spec["paths"][path]["post"]["requestBody"]["content"]["application/json"]["schema"]
            body["properties"]["images"]["maxItems"] = settings.max_batch
        if not settings.admin_goal_writes:
            for path, method in GOAL_WRITES:
                operation = spec["paths"][path][method]
                operation["security"] = [*operation.get("security", []), {}]
        return spec

    return openapi


METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE")


def allowed_methods(request: Request) -> list[str]:
    """Every method some route serves at this path. Starlette's 405 names only the methods of the
    first route whose path matched (`Allow: PUT` on /v1/goals/{id}, which GET and DELETE serve too).

    Each method is asked of the router as a request would be (a route's `matches`), since FastAPI
    nests included routers in routes of its own."""
    routes = request.app.router.routes
    return [
        method
        for method in METHODS
        if any(route.matches({**request.scope, "method": method})[0] == Match.FULL for route in routes)
    ]


async def http_error(request: Request, exc: Exception) -> Response:
    assert isinstance(exc, HTTPException)
    if exc.status_code != 405:
        return await http_exception_handler(request, exc)
    allow = ", ".join(allowed_methods(request))
    return JSONResponse(
        {"detail": f"method {echo(request.method)} is not supported here; use {allow}"},
        status_code=405,
        headers={"Allow": allow},
    )
