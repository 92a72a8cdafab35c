"""POST /v1/reward: images and a goal -> DPN rewards and distances."""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
from fastapi import APIRouter, Query, Request, Response

from service.api.deps import (
    ERRORS,
    ServiceDep,
    body_doc,
    body_kind,
    decode_one_png,
    decode_pngs,
    npy_reply_doc,
    parse_json,
    parse_npy,
    reply,
    resolve,
)
from service.api.schemas import RewardRequest, RewardResponse
from service.errors import ServiceError

router = APIRouter(tags=["inference"])


@router.post(
    "/reward",
    response_model=RewardResponse,
    responses={
        **ERRORS,
        **npy_reply_doc("float32 [N, 2] (reward, distance) rows when Accept: application/x-npy"),
    },
    openapi_extra=body_doc(
        RewardRequest,
        "uint8 [N, H, W, 3] npy array; goal_id, model, version as query parameters, or goal_in_batch=true "
        "to take the last row as the goal image",
    ),
)
async def reward(
    request: Request,
    response: Response,
    service: ServiceDep,
    model: str | None = Query(default=None, description="model name (npy bodies)"),
    version: int | None = Query(default=None, ge=1, description="pinned version (npy bodies)"),
    goal_id: str | None = Query(default=None, description="registered goal (npy bodies)"),
    goal_in_batch: bool = Query(default=False, description="npy bodies: the last row is the goal image"),
) -> Any:
    """Rewards -exp(Huber(f(o) - f(g))) of images against a registered goal or a goal image."""
    raw = await request.body()
    goal_image: np.ndarray | None = None
    if body_kind(request) == "json":
        body = parse_json(raw, RewardRequest)
        images = await decode_pngs(body.images, "images", service.settings.max_batch)
        if body.goal_image is not None:
            goal_image = decode_one_png(body.goal_image, "goal_image")
        model, version, goal_id = body.model or model, body.version or version, body.goal_id or goal_id
    else:
        images = parse_npy(raw)
        if goal_in_batch:
            if images.ndim != 4 or len(images) < 2:
                raise ServiceError(
                    400, "goal_in_batch needs an [N+1, H, W, 3] array: N images, then the goal"
                )
            images, goal_image = images[:-1], images[-1]
    job = service.inference.start_reward(
        images, await resolve(service, model, version), goal_id=goal_id, goal_image=goal_image
    )
    rewards, distances = job.finish(await asyncio.wrap_future(job.future))
    served = job.served

    def result() -> RewardResponse:
        return RewardResponse(
            rewards=rewards.tolist(), distances=distances.tolist(), model=served.name, version=served.version
        )

    return reply(request, response, served, result, np.stack([rewards, distances], axis=1))
