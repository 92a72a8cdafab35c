"""What every router shares: the live service injected with Depends, admin auth, body and reply codecs."""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, TypeVar

import numpy as np
from anyio import to_thread
from fastapi import Depends, Query, Request, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel, BeforeValidator, Field, ValidationError

from metric.wire import NPY_MEDIA_TYPE, WireError, decode_npy, decode_png, decode_png_batch, encode_npy
from service.api.schemas import ErrorBody, GoalIdStr
from service.echo import echo
from service.errors import ServiceError
from service.goal_ops import check_token
from service.goals import GoalStore
from service.inference import Inference
from service.registry import Registry, ServedVersion
from service.settings import Settings
from service.telemetry import Metrics

M = TypeVar("M", bound=BaseModel)


@dataclass
class ServiceState:
    """The parts one running service is made of (held in app.state.service)."""

    settings: Settings
    metrics: Metrics
    goals: GoalStore
    registry: Registry
    inference: Inference


async def get_service(request: Request) -> ServiceState:
    # async on purpose: FastAPI runs a plain-def dependency in its thread pool, which cost every
    # request a thread hand-off (about 0.5 ms here; bench/rl.py).
    service: ServiceState = request.app.state.service
    return service


ServiceDep = Annotated[ServiceState, Depends(get_service)]


# As a dependency it puts the bearer scheme into the OpenAPI (securitySchemes, and `security` on each
# admin operation); auto_error=False: the 401 and its message are check_token's.
bearer = HTTPBearer(auto_error=False, description="the server's DPN_ADMIN_TOKEN")
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]


async def require_admin(service: ServiceDep, credentials: BearerDep) -> None:
    """401 unless the request carries `Authorization: Bearer <admin_token>`."""
    check_token(
        service.settings,
        credentials.credentials if credentials is not None else None,
        "an 'Authorization: Bearer <token>' header",
    )


AdminDep = Depends(require_admin)

CANONICAL_VERSION = re.compile(r"[1-9][0-9]*")


def canonical_version(value: object) -> object:
    """A query parameter is text, so it is read strictly: plain decimal digits ("01", "1.0", "+1",
    " 1" are 422s; pydantic alone would take them all for 1)."""
    if isinstance(value, str) and not CANONICAL_VERSION.fullmatch(value):
        raise ValueError("must be a whole number >= 1 in plain decimal digits, such as 2")
    return value


QueryVersion = Annotated[
    Annotated[int, Field(ge=1), BeforeValidator(canonical_version)] | None,
    Query(description="pinned version (npy bodies)"),
]
# The rule is in the schema only: the route checks it, so a bad id is wire.md's 400 naming it.
QueryGoalId = Annotated[GoalIdStr | None, Query(description="registered goal (npy bodies)")]


async def resolve(service: ServiceState, model: str | None, version: int | None) -> ServedVersion:
    """The version a request runs on; a pinned version that must be loaded first is loaded off the loop."""
    served = service.registry.resolve_loaded(model, version)
    if served is None:
        return await to_thread.run_sync(service.registry.resolve, model, version)
    return served


ACCEPTED = f"use application/json or {NPY_MEDIA_TYPE}"


def body_kind(request: Request) -> str:
    """'json' or 'npy' by Content-Type; 415 for anything else, a missing one included (wire.md)."""
    given = request.headers.get("content-type")
    if given is None:
        raise ServiceError(415, f"the request has no Content-Type: {ACCEPTED}")
    content_type = given.split(";")[0].strip().lower()
    if content_type == "application/json":
        return "json"
    if content_type == NPY_MEDIA_TYPE:
        return "npy"
    raise ServiceError(415, f"Content-Type {echo(content_type)} is not accepted: {ACCEPTED}")


def error_message(error: Mapping[str, Any], located: bool = False) -> str:
    """One pydantic error as "field 'images.0': <msg>"; `located`: its loc starts with where FastAPI
    found it (body, query, path, header), as in a RequestValidationError."""
    loc, kind = list(error["loc"]), "field"
    if located and loc:
        place = str(loc.pop(0))
        kind = "field" if place == "body" else f"{place} parameter"
    where = ".".join(str(p) for p in loc) or "body"
    # An unknown key is part of the loc: it is the client's text, so it is cut short.
    return f"{kind} {echo(where)}: {error['msg']}"


def parse_json(raw: bytes, schema: type[M]) -> M:
    try:
        return schema.model_validate_json(raw)
    except ValidationError as exc:
        raise ServiceError(422, error_message(exc.errors()[0])) from exc


def parse_npy(raw: bytes, what: str = "body") -> np.ndarray:
    try:
        return decode_npy(raw)
    except WireError as exc:
        raise ServiceError(400, f"{what}: {exc}") from exc
    except (ValueError, OverflowError) as exc:  # a shape whose size overflows int64 (metric.wire)
        raise ServiceError(400, f"{what}: npy shape is impossibly large ({exc})") from exc


async def decode_pngs(texts: list[str], what: str, max_batch: int) -> np.ndarray:
    """Base64 PNGs -> uint8 [N, H, W, 3], decoded in a worker thread (it is CPU work)."""
    if len(texts) > max_batch:
        raise ServiceError(
            413,
            f"batch of {len(texts)} images is over max_batch {max_batch}; split it",
            {"max_batch": max_batch},
        )
    try:
        return await to_thread.run_sync(decode_png_batch, texts, what)
    except WireError as exc:
        raise ServiceError(400, str(exc)) from exc


def decode_one_png(text: str, what: str) -> np.ndarray:
    try:
        return decode_png(text, what)
    except WireError as exc:
        raise ServiceError(400, str(exc)) from exc


def wants_npy(request: Request) -> bool:
    return NPY_MEDIA_TYPE in request.headers.get("accept", "")


def version_headers(served: ServedVersion) -> dict[str, str]:
    return {"X-Model-Name": served.name, "X-Model-Version": str(served.version)}


def reply(
    request: Request,
    response: Response,
    served: ServedVersion,
    body: Callable[[], BaseModel],
    array: np.ndarray,
    headers: dict[str, str] | None = None,
) -> Any:
    """The JSON body, or `array` as npy when the client accepts it; both name the version (and
    carry `headers`).

    `body` is built only for a JSON reply: a batch of 64 embeddings as a validated pydantic model
    costs ~0.1 ms that an npy reply does not need."""
    headers = {**version_headers(served), **(headers or {})}
    if wants_npy(request):
        return Response(encode_npy(array), media_type=NPY_MEDIA_TYPE, headers=headers)
    response.headers.update(headers)
    return body()


def body_doc(schema: type[BaseModel], npy: str) -> dict[str, Any]:
    """OpenAPI for a body that is either `schema` as JSON or an npy array."""
    return {
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {
                    "schema": schema.model_json_schema(ref_template="#/components/schemas/{model}")
                },
                NPY_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary", "description": npy}},
            },
        }
    }


def npy_reply_doc(description: str) -> dict[int | str, dict[str, Any]]:
    return {
        200: {
            "content": {NPY_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}},
            "description": description,
        }
    }


def _errors(texts: dict[int, str]) -> dict[int | str, dict[str, Any]]:
    return {code: {"description": text, "model": ErrorBody} for code, text in texts.items()}


ERRORS = _errors(
    {
        400: "bad image (size, dtype, shape, undecodable PNG), bad npy, bad goal id",
        404: "unknown model, version or goal",
        409: "pinned version refused at load, or keep_versions=1 leaves no slot for it",
        413: "body over max_body_bytes, or batch over max_batch (the body then has max_batch)",
        422: "JSON malformed, a field or parameter missing, of the wrong type or unknown",
        503: "overloaded, no version loaded yet, or no slot free for a pinned version (retry)",
    }
)
# What a route that reads a body may answer besides.
BODY_ERRORS = {
    **ERRORS,
    **_errors(
        {
            408: "the body stalled for body_timeout_s",
            415: "Content-Type missing, or not application/json or application/x-npy",
        }
    ),
}
ADMIN_ERRORS = _errors({401: "no admin token, or the wrong one (WWW-Authenticate: Bearer)"})
