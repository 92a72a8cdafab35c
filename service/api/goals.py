"""/v1/goals: goal images by id, stored in SQLite and embedded once per model version."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, Path, Request, Response

from metric.wire import NPY_MEDIA_TYPE, encode_npy, encode_png
from service.api.deps import (
    ERRORS,
    Service,
    ServiceDep,
    body_doc,
    body_kind,
    decode_one_png,
    npy_reply_doc,
    parse_json,
    parse_npy,
    require_admin,
)
from service.api.schemas import GoalInfo, GoalList, GoalRequest
from service.errors import ServiceError
from service.goals import GOAL_ID_RULE, Goal, check_goal_id

router = APIRouter(prefix="/goals", tags=["goals"])

GoalId = Path(description=f"goal id: {GOAL_ID_RULE}")


def goal_writer(request: Request, service: ServiceDep) -> None:
    """Goal writes need the admin token only when admin_goal_writes is set."""
    if service.settings.admin_goal_writes:
        require_admin(request, service)


def info(goal: Goal, with_image: bool = False) -> GoalInfo:
    h, w = goal.image.shape[:2]
    return GoalInfo(
        goal_id=goal.goal_id,
        height=h,
        width=w,
        revision=goal.revision,
        updated_at=goal.updated_at,
        image=encode_png(goal.image) if with_image else None,
    )


def accepted_sizes(service: Service) -> set[int]:
    return {served.image_size for served in service.registry.active_versions()}


@router.put(
    "/{goal_id}",
    response_model=GoalInfo,
    responses=ERRORS,
    dependencies=[Depends(goal_writer)],
    openapi_extra=body_doc(GoalRequest, "uint8 [H, W, 3] (or [1, H, W, 3]) npy array"),
)
async def put_goal(request: Request, service: ServiceDep, goal_id: str = GoalId) -> GoalInfo:
    """Register (or replace) a goal image under an id."""
    try:
        check_goal_id(goal_id)
    except ValueError as exc:
        raise ServiceError(400, str(exc)) from exc
    raw = await request.body()
    if body_kind(request) == "json":
        image = decode_one_png(parse_json(raw, GoalRequest).image, "image")
    else:
        image = parse_npy(raw)
        if image.ndim == 4 and len(image) == 1:
            image = image[0]
        if image.dtype.name != "uint8" or image.ndim != 3 or image.shape[-1] != 3:
            raise ServiceError(
                400, f"a goal image must be uint8 [H, W, 3], got {image.dtype} {list(image.shape)}"
            )
    sizes = accepted_sizes(service)
    if sizes and (image.shape[0] != image.shape[1] or image.shape[0] not in sizes):
        raise ServiceError(
            400,
            f"goal image is {image.shape[1]}x{image.shape[0]} but the served models take {sorted(sizes)} squares",
        )
    goal = service.goals.put(goal_id, image)
    service.registry.forget_goal(goal_id)
    service.metrics.goals.set(len(service.goals))
    return info(goal)


@router.get("", response_model=GoalList)
async def list_goals(service: ServiceDep) -> GoalList:
    """List the registered goals (without their images)."""
    return GoalList(goals=[info(g) for g in service.goals.all()])


@router.get("/{goal_id}", response_model=GoalInfo, responses={**ERRORS, **npy_reply_doc("uint8 [H, W, 3]")})
async def get_goal(request: Request, service: ServiceDep, goal_id: str = GoalId) -> Any:
    """One goal with its image (base64 PNG, or npy by Accept)."""
    goal = service.goals.get(goal_id)
    if goal is None:
        raise ServiceError(404, f"unknown goal_id {goal_id!r}")
    if NPY_MEDIA_TYPE in request.headers.get("accept", ""):
        return Response(encode_npy(goal.image), media_type=NPY_MEDIA_TYPE)
    return info(goal, with_image=True)


@router.delete("/{goal_id}", response_model=GoalInfo, responses=ERRORS, dependencies=[Depends(goal_writer)])
async def delete_goal(service: ServiceDep, goal_id: str = GoalId) -> GoalInfo:
    """Remove a goal; returns what was removed."""
    goal = service.goals.get(goal_id)
    if goal is None or not service.goals.delete(goal_id):
        raise ServiceError(404, f"unknown goal_id {goal_id!r}")
    service.registry.forget_goal(goal_id)
    service.metrics.goals.set(len(service.goals))
    return info(goal)
