"""POST /v1/embed: images -> embeddings."""

from __future__ import annotations

import asyncio
from typing import Any

from fastapi import APIRouter, Query, Request, Response

from service.api.deps import (
    BODY_ERRORS,
    QueryVersion,
    ServiceDep,
    body_doc,
    body_kind,
    decode_pngs,
    npy_reply_doc,
    parse_json,
    parse_npy,
    reply,
    resolve,
)
from service.api.schemas import EmbedRequest, EmbedResponse

router = APIRouter(tags=["inference"])


@router.post(
    "/embed",
    response_model=EmbedResponse,
    responses={**BODY_ERRORS, **npy_reply_doc("float32 [N, D] embeddings when Accept: application/x-npy")},
    openapi_extra=body_doc(
        EmbedRequest, "uint8 [N, H, W, 3] npy array; model and version as query parameters"
    ),
)
async def embed(
    request: Request,
    response: Response,
    service: ServiceDep,
    model: str | None = Query(default=None, description="model name (npy bodies)"),
    version: QueryVersion = None,
) -> Any:
    """Embed images with the active (or pinned) version of a model."""
    raw = await request.body()
    if body_kind(request) == "json":
        body = parse_json(raw, EmbedRequest)
        images = await decode_pngs(body.images, "images", service.settings.max_batch)
        model, version = body.model or model, body.version or version
    else:
        images = parse_npy(raw)
    job = service.inference.start_embed(images, await resolve(service, model, version))
    embeddings = job.finish(await asyncio.wrap_future(job.future))
    served = job.served

    def result() -> EmbedResponse:
        return EmbedResponse(embeddings=embeddings.tolist(), model=served.name, version=served.version)

    return reply(request, response, served, result, embeddings)
