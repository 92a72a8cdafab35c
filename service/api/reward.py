"""POST /v1/reward: images and a goal -> DPN rewards and distances."""

from __future__ import annotations

import asyncio
from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Query, Request, Response

from metric.reward import RewardTransform
from service.api.deps import (
    BODY_ERRORS,
    QueryGoalId,
    QueryVersion,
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
from service.goal_ops import goal_id_or_400

router = APIRouter(tags=["inference"])

QueryTransform = Annotated[
    RewardTransform | None,
    Query(description="npy bodies: neg-distance or paper (default: the model's manifest's)"),
]


@router.post(
    "/reward",
    response_model=RewardResponse,
    responses={
        **BODY_ERRORS,
        **npy_reply_doc(
            "float32 [N, 2] (reward, distance) rows when Accept: application/x-npy; the transform used is "
            "in the X-Reward-Transform header"
        ),
    },
    openapi_extra=body_doc(
        RewardRequest,
        "uint8 [N, H, W, 3] npy array; goal_id, model, version, reward_transform as query parameters, or "
        "goal_in_batch=true to take the last row as the goal image",
    ),
)
async def reward(
    request: Request,
    response: Response,
    service: ServiceDep,
    model: str | None = Query(default=None, description="model name (npy bodies)"),
    version: QueryVersion = None,
    goal_id: QueryGoalId = None,
    goal_in_batch: bool = Query(default=False, description="npy bodies: the last row is the goal image"),
    reward_transform: QueryTransform = None,
) -> Any:
    """Rewards of images against a registered goal or a goal image: -d ("neg-distance") or -exp(d)
    ("paper") of the Huber distance d = Huber(f(o) - f(g)), by the model's manifest unless asked."""
    goal_image: np.ndarray | None = None
    kind = body_kind(request)
    raw = await request.body()
    if kind == "json":
        body = parse_json(raw, RewardRequest)
        model, version = body.model or model, body.version or version
        # `is not None`, not `or`: an empty goal_id breaks the id rule, and must not fall through.
        goal_id = body.goal_id if body.goal_id is not None else goal_id
        reward_transform = body.reward_transform or reward_transform
    if goal_id is not None:
        # Before any image is decoded, and before the id is looked up (or quoted in a 404).
        goal_id_or_400(goal_id)
    if kind == "json":
        images = await decode_pngs(body.images, "images", service.settings.max_batch)
        if body.goal_image is not None:
            goal_image = decode_one_png(body.goal_image, "goal_image")
    else:
        images = parse_npy(raw)
        if goal_in_batch:
            if images.ndim != 4 or len(images) < 2:
                raise ServiceError(
                    400, "goal_in_batch needs an [N+1, H, W, 3] array: N images, then the goal"
                )
            images, goal_image = images[:-1], images[-1]
    job = service.inference.start_reward(
        images,
        await resolve(service, model, version),
        goal_id=goal_id,
        goal_image=goal_image,
        transform=reward_transform,
    )
    rewards, distances = job.finish(await asyncio.wrap_future(job.future))
    served = job.served

    def result() -> RewardResponse:
        return RewardResponse(
            rewards=rewards.tolist(),
            distances=distances.tolist(),
            model=served.name,
            version=served.version,
            reward_transform=job.transform,
        )

    table = np.stack([rewards, distances], axis=1)
    return reply(request, response, served, result, table, {"X-Reward-Transform": job.transform})
