"""Environments by short name, VecEnvs of them with frames in info, and their goals on the service."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from clients.results import UNNAMED_TRANSFORM, GoalInfo, ModelInfo
from clients.wrappers import FrameInInfo

# Every env takes a `task` (None: random per reset), renders frames and has `goal_image()` and
# `info["goal_distance"]` (metres), which is all `dpn rl` needs.
ENVS = {"reacher": "dpn/Reacher-v0", "pusher": "dpn/Pusher-v0", "rope": "dpn/Rope-v0"}
DEFAULT_IMAGE_SIZE = 64


class GoalWriter(Protocol):
    def put_goal(self, goal_id: str, image: Any) -> GoalInfo: ...


class ModelReader(Protocol):
    def model_info(self, name: str | None = None) -> ModelInfo: ...


def env_id(name: str) -> str:
    if name in ENVS:
        return ENVS[name]
    if name in ENVS.values():
        return name
    raise ValueError(f"env {name!r} is unknown; use one of {sorted(ENVS)}")


def make_env(name: str, task: int | None, image_size: int, render: bool = True) -> gym.Env[Any, Any]:
    """One env; with `render`, wrapped in FrameInInfo so its frames ride in info."""
    import sim  # noqa: F401  (registers the dpn/ envs)

    env = gym.make(
        env_id(name), task=task, image_size=image_size, render_mode="rgb_array" if render else None
    )
    return FrameInInfo(env) if render else env


def env_factories(
    name: str, task: int | None, image_size: int, n_envs: int, render: bool = True
) -> list[Callable[[], gym.Env[Any, Any]]]:
    return [lambda: make_env(name, task, image_size, render) for _ in range(n_envs)]


def make_vec_env(name: str, task: int | None, image_size: int, n_envs: int, render: bool = True) -> VecEnv:
    """A DummyVecEnv of `n_envs` envs in this process (seed it with `.seed(s)`: env i gets s + i)."""
    return DummyVecEnv(env_factories(name, task, image_size, n_envs, render))


def goal_image(name: str, task: int, image_size: int) -> np.ndarray:
    """The goal frame of a fixed task (reacher: the arm at rest with its fingertip on the target)."""
    env = make_env(name, task, image_size, render=True)
    try:
        env.reset(seed=0)
        image: np.ndarray = env.unwrapped.goal_image()  # type: ignore[attr-defined]
        return image
    finally:
        env.close()


def goal_id_for(name: str, task: int, image_size: int) -> str:
    return f"{name}-task{task}-{image_size}px"


def register_goal(client: GoalWriter, name: str, task: int, image_size: int) -> str:
    """Render task `task`'s goal and PUT it on the service (idempotent); returns its goal_id."""
    goal_id = goal_id_for(name, task, image_size)
    client.put_goal(goal_id, goal_image(name, task, image_size))
    return goal_id


def model_manifest(client: ModelReader, model: str | None, version: int | None) -> dict[str, Any]:
    """The manifest of a model version (the active one if `version` is None); ValueError if none is loaded."""
    info = client.model_info(model)
    wanted = version or info.active
    row = info.version(wanted) if wanted is not None else None
    if row is None or row.manifest is None:
        raise ValueError(
            f"model {info.name!r} has no loaded version {wanted}; loaded: "
            f"{[v.version for v in info.versions if v.loaded]}"
        )
    return row.manifest


def model_image_size(client: ModelReader, model: str | None, version: int | None) -> int:
    """The image side a model version takes (from its manifest), to render frames at that size."""
    return int(model_manifest(client, model, version)["input"]["image_size"])


def served_transform(client: ModelReader, model: str | None, version: int | None) -> str:
    """The reward transform a model version serves by default (its manifest's; "paper" before the field)."""
    return str(model_manifest(client, model, version).get("reward_transform", UNNAMED_TRANSFORM))
