"""Environments by short name, VecEnvs of them with frames in info, and their goals on the service."""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, SupportsFloat

import gymnasium as gym
import numpy as np
from PIL import Image, UnidentifiedImageError
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

from clients.results import UNNAMED_TRANSFORM, GoalInfo, ModelInfo
from clients.wrappers import FrameInInfo

# Every env takes a `task` (None: random per reset), renders frames and has `goal_image()` and
# `info["goal_distance"]` (metres), which is all `dpn rl` needs. A `gym:<id>` env has neither: its
# goal is an image the user gives and its goal distance a function of theirs (GymOptions).
ENVS = {"reacher": "dpn/Reacher-v0", "pusher": "dpn/Pusher-v0", "rope": "dpn/Rope-v0"}
GYM_PREFIX = "gym:"
DEFAULT_IMAGE_SIZE = 64


@dataclass(frozen=True)
class GymOptions:
    """How `dpn rl` builds a `gym:<id>` env: as `dpn collect` did (same kwargs, camera), plus the truth."""

    env_kwargs_json: str = "{}"
    imports: tuple[str, ...] = ()
    camera: str | None = None
    goal_distance: str | None = None
    """module:function of the unwrapped env -> true distance to the goal (metres), for evaluation."""
    control: str = "env"
    """"env" or "joint-velocity": the actions the dataset was collected in (sim/gym_control.py)."""
    joint_speed: float = 2.0
    """With control "joint-velocity": the joint speed of action 1, as collected."""
    views: str | None = None
    """A JSON list of free cameras tiled into one frame (sim/gym_views.py), as collected."""


# Keyed by env name: the evaluation callback builds its envs from the name alone.
_GYM_OPTIONS: dict[str, GymOptions] = {}


def set_gym_options(name: str, options: GymOptions) -> None:
    """Options every later `make_env(name, ...)` of this `gym:<id>` env is built with."""
    _GYM_OPTIONS[name] = options


class SquareFrames(gym.Wrapper[Any, Any, Any, Any]):
    """render() as [size, size, 3] (centre crop + Pillow resize), the frames the model was trained on."""

    def __init__(self, env: gym.Env[Any, Any], size: int) -> None:
        super().__init__(env)
        self.size = size

    def render(self) -> Any:
        from sim.gym_env import to_square

        frame = self.env.render()
        return to_square(np.asarray(frame), self.size) if isinstance(frame, np.ndarray) else frame


class GoalDistanceInfo(gym.Wrapper[Any, Any, Any, Any]):
    """Puts the user's true goal distance, `fn(env.unwrapped)`, into `info["goal_distance"]`."""

    def __init__(self, env: gym.Env[Any, Any], fn: Callable[[Any], float], ref: str) -> None:
        super().__init__(env)
        self.fn, self.ref = fn, ref

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        try:
            info["goal_distance"] = float(self.fn(self.env.unwrapped))
        except Exception as exc:
            raise ValueError(
                f"--goal-distance {self.ref}: raised {type(exc).__name__}: {str(exc)[:300]}"
            ) from None
        return obs, reward, terminated, truncated, info


def make_gym(name: str, image_size: int, render: bool) -> gym.Env[Any, Any]:
    """A `gym:<id>` env with `info["goal_distance"]`, rendering square frames if `render`."""
    from sim.gym_env import GymSpec, import_modules, load_function, make_gym_env

    options = _GYM_OPTIONS.get(name, GymOptions())
    if options.goal_distance is None:
        raise ValueError(f"--goal-distance: {name} has no goal distance of its own; name a module:function")
    fn = load_function(options.goal_distance, "--goal-distance")
    env_id = name.removeprefix(GYM_PREFIX)
    spec = GymSpec(
        env_id, options.env_kwargs_json, options.imports, image_size, options.camera, views=options.views
    )
    if render:
        env, _ = make_gym_env(spec)
        env = SquareFrames(env, image_size)
    else:
        import_modules(options.imports)
        env = gym.make(spec.env_id, **spec.env_kwargs)
    if options.control == "joint-velocity":
        from sim.gym_control import JointVelocityActions

        env = JointVelocityActions(env, options.joint_speed)
    return GoalDistanceInfo(env, fn, options.goal_distance)


class GoalWriter(Protocol):
    def put_goal(self, goal_id: str, image: Any) -> GoalInfo: ...


class ModelReader(Protocol):
    def model_info(self, name: str | None = None) -> ModelInfo: ...


def check_gym_flags(config: Any, gym_env: bool) -> None:
    """`dpn rl`'s gym:<id> flags (clients.sac.Config): required with such an env, refused without one."""
    if not gym_env:
        flags = {
            "--env-kwargs": config.env_kwargs not in ("", "{}"),
            "--import": bool(config.imports),
            "--camera": config.camera is not None,
            "--views": config.views is not None,
            "--goal-distance": config.goal_distance is not None,
            "--control": config.control != "env",
        }
        given = [flag for flag, value in flags.items() if value]
        if given:
            raise ValueError(f"{given[0]}: only for --env gym:<id> ({config.env} has its own)")
    else:
        from sim.gym_env import parse_env_kwargs
        from sim.gym_views import parse_views

        parse_env_kwargs(config.env_kwargs)
        if config.views is not None:
            parse_views(config.views)
        if config.goal_distance is None:
            raise ValueError(
                "--goal-distance: required with gym:<id> (module:function, true distance to the goal)"
            )
        if config.reward != "env" and config.goal_image is None:
            raise ValueError("--goal-image: required with gym:<id> (the env has no goal image of its own)")
        if config.workers != "none":
            raise ValueError("--workers: gym:<id> envs run in the learner (--workers none)")
        if config.control == "joint-velocity" and not config.joint_speed > 0:
            raise ValueError(f"--joint-speed must be > 0, got {config.joint_speed}")
    if config.goal_image is not None and not Path(config.goal_image).is_file():
        raise ValueError(f"--goal-image: {config.goal_image}: no such file")


def env_id(name: str) -> str:
    if name.startswith(GYM_PREFIX):
        return name
    if name in ENVS:
        return ENVS[name]
    if name in ENVS.values():
        return name
    raise ValueError(f"env {name!r} is unknown; use one of {sorted(ENVS)}")


def make_env(name: str, task: int | None, image_size: int, render: bool = True) -> gym.Env[Any, Any]:
    """One env; with `render`, wrapped in FrameInInfo so its frames ride in info."""
    import sim  # noqa: F401  (registers the dpn/ envs)

    if name.startswith(GYM_PREFIX):
        env_ = make_gym(name, image_size, render)
        return FrameInInfo(env_) if render else env_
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


def read_goal_image(path: Path, image_size: int) -> np.ndarray:
    """`--goal-image`: an image file as the uint8 [S, S, 3] goal (centre crop + resize like the frames)."""
    from sim.gym_env import to_square

    try:
        with Image.open(path) as image:
            frame = np.asarray(image.convert("RGB"), dtype=np.uint8)
    except (OSError, UnidentifiedImageError) as exc:
        raise ValueError(f"--goal-image {path}: not a readable image ({exc})") from None
    return to_square(frame, image_size)


def register_goal_image(client: GoalWriter, path: Path, image_size: int) -> str:
    """PUT the `--goal-image` file on the service under an id naming its content; returns the id."""
    image = read_goal_image(path, image_size)
    goal_id = f"image-{hashlib.sha256(image.tobytes()).hexdigest()[:16]}-{image_size}px"
    client.put_goal(goal_id, image)
    return goal_id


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
