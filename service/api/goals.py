"""/v1/goals: goal images by id, stored in SQLite and embedded once per model version."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Path, Request, Response

from metric.wire import NPY_MEDIA_TYPE, encode_npy, encode_png
from service import goal_ops
from service.api.deps import (
    ADMIN_ERRORS,
    BODY_ERRORS,
    ERRORS,
    BearerDep,
    ServiceDep,
    body_doc,
    body_kind,
    decode_one_png,
    npy_reply_doc,
    parse_json,
    parse_npy,
    require_admin,
)
from service.api.schemas import GOAL_ID_SCHEMA, GoalInfo, GoalList, GoalRequest
from service.goal_ops import goal_dict, goal_id_or_400
from service.goals import GOAL_ID_RULE, Goal

router = APIRouter(prefix="/goals", tags=["goals"])

# The rule is in the schema only: the route checks it, so that a bad id is wire.md's 400 naming it.
GoalId = Path(description=f"goal id: {GOAL_ID_RULE}", json_schema_extra=GOAL_ID_SCHEMA)


async def goal_writer(service: ServiceDep, credentials: BearerDep) -> None:
    """Goal writes need the admin token only when admin_goal_writes is set (the OpenAPI then says
    the bearer scheme is required, else optional: service/api/openapi.py)."""
    if service.settings.admin_goal_writes:
        await require_admin(service, credentials)


def info(goal: Goal, with_image: bool = False) -> GoalInfo:
    return GoalInfo.model_validate(
        {**goal_dict(goal), "image": encode_png(goal.image) if with_image else None}
    )


@router.put(
    "/{goal_id}",
    response_model=GoalInfo,
    responses={**ADMIN_ERRORS, **BODY_ERRORS},
    dependencies=[Depends(goal_writer)],
    openapi_extra=body_doc(GoalRequest, "uint8 [H, W, 3] (or [1, H, W, 3]) npy array"),
)
async def put_goal(request: Request, service: ServiceDep, goal_id: str = GoalId) -> GoalInfo:
    """Register (or replace) a goal image under an id."""
    goal_id_or_400(goal_id)
    kind = body_kind(request)
    raw = await request.body()
    image = decode_one_png(parse_json(raw, GoalRequest).image, "image") if kind == "json" else parse_npy(raw)
    return info(goal_ops.put_goal(service.registry, goal_id, image))


@router.get("", response_model=GoalList)
async def list_goals(service: ServiceDep) -> GoalList:
    """List the registered goals (without their images)."""
    return GoalList(goals=[info(g) for g in service.goals.all()])


@router.get("/{goal_id}", response_model=GoalInfo, responses={**ERRORS, **npy_reply_doc("uint8 [H, W, 3]")})
async def get_goal(request: Request, service: ServiceDep, goal_id: str = GoalId) -> Any:
    """One goal with its image (base64 PNG, or npy by Accept)."""
    goal = goal_ops.get_goal(service.registry, goal_id)
    if NPY_MEDIA_TYPE in request.headers.get("accept", ""):
        return Response(encode_npy(goal.image), media_type=NPY_MEDIA_TYPE)
    return info(goal, with_image=True)


@router.delete(
    "/{goal_id}",
    response_model=GoalInfo,
    responses={**ADMIN_ERRORS, **ERRORS},
    dependencies=[Depends(goal_writer)],
)
async def delete_goal(service: ServiceDep, goal_id: str = GoalId) -> GoalInfo:
    """Remove a goal; returns what was removed."""
    return info(goal_ops.delete_goal(service.registry, goal_id))
