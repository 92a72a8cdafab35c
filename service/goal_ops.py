"""Goal writes and the admin-token check, shared by the HTTP routes and the Zenoh queryables.

Both front ends validate a goal the same way (id rule, uint8 [H, W, 3], a square the served models
take), store it, drop the embeddings cached for its old image, and honour `admin_goal_writes`.
"""

from __future__ import annotations

import secrets

import numpy as np

from service.errors import ServiceError
from service.goals import Goal, check_goal_id
from service.registry import Registry
from service.settings import Settings


def check_token(settings: Settings, given: str | None, how: str) -> None:
    """401 unless `given` is the admin token; `how` says where the caller should put it."""
    token = settings.admin_token
    if token is None:
        raise ServiceError(401, "admin calls are disabled: the server has no DPN_ADMIN_TOKEN")
    if not given:
        raise ServiceError(401, f"this call needs the admin token ({how})")
    if not secrets.compare_digest(given.strip().encode(), token.get_secret_value().encode()):
        raise ServiceError(401, "the admin token is wrong")


def goal_id_or_400(goal_id: str) -> str:
    try:
        check_goal_id(goal_id)
    except ValueError as exc:
        raise ServiceError(400, str(exc)) from exc
    return goal_id


def as_goal_image(image: np.ndarray) -> np.ndarray:
    """uint8 [H, W, 3] (a [1, H, W, 3] batch of one is accepted too), else 400 naming what came."""
    if image.ndim == 4 and len(image) == 1:
        image = image[0]
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[-1] != 3:
        raise ServiceError(
            400, f"a goal image must be uint8 [H, W, 3], got {image.dtype} {list(image.shape)}"
        )
    return image


def put_goal(registry: Registry, goal_id: str, image: np.ndarray) -> Goal:
    """Validate and store a goal (replacing any of that id); 400 naming the problem."""
    goal_id_or_400(goal_id)
    image = as_goal_image(image)
    sizes = {served.image_size for served in registry.active_versions()}
    if sizes and (image.shape[0] != image.shape[1] or image.shape[0] not in sizes):
        raise ServiceError(
            400,
            f"goal image is {image.shape[1]}x{image.shape[0]} but the served models take {sorted(sizes)} squares",
        )
    goal = registry.goals.put(goal_id, image)
    registry.forget_goal(goal_id)
    return goal


def get_goal(registry: Registry, goal_id: str) -> Goal:
    goal = registry.goals.get(goal_id_or_400(goal_id))
    if goal is None:
        raise ServiceError(404, f"unknown goal_id {goal_id!r}")
    return goal


def delete_goal(registry: Registry, goal_id: str) -> Goal:
    """Remove a goal; returns what was removed (404 if there was none)."""
    goal = registry.goals.get(goal_id_or_400(goal_id))
    if goal is None or not registry.goals.delete(goal_id):
        raise ServiceError(404, f"unknown goal_id {goal_id!r}")
    registry.forget_goal(goal_id)
    return goal


def goal_dict(goal: Goal) -> dict[str, object]:
    """The JSON fields of a goal without its image (GoalInfo in service/api/schemas.py)."""
    h, w = goal.image.shape[:2]
    return {
        "goal_id": goal.goal_id,
        "height": h,
        "width": w,
        "revision": goal.revision,
        "updated_at": goal.updated_at,
    }
