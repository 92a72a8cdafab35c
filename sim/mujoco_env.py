"""What the three MuJoCo envs share: argument checks, spaces, headless rendering, the episode loop's
shape (reset, step) and cached goal images rendered from a second MjData.

Each env builds its model and calls `MujocoEnv.__init__`, which checks the arguments, sizes the
offscreen buffer to one frame, makes the episode's `data` and a `goal_data` for rendering goal images
(so `goal_image()` never touches the episode), builds the spaces from the class's `OBS_HIGH` and
creates the `mujoco.Renderer` lazily on the first frame. An env then defines only what is its own:
how an episode starts (`_start_episode`), what an action does (`_act`, if not motor controls),
the observation, the info with its true distances, and what the goal image shows (`_pose_goal`).
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

from collections.abc import Hashable
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
import numpy.typing as npt
from gymnasium import spaces

from sim.dataset import MAX_IMAGE_SIZE, MIN_IMAGE_SIZE

Array = npt.NDArray[np.float32]
Frame = npt.NDArray[np.uint8]
# Every env here takes two numbers in [-1, 1]: two joint torques (reacher), or a velocity (pusher) or a
# position (rope) in the table's plane.
ACTION_DIM = 2


def check_int(name: str, value: object, low: int, high: int) -> int:
    """`value` as an int in [low, high], or a ValueError naming `name` and the range."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not low <= value <= high:
        raise ValueError(f"{name} must be an int in [{low}, {high}], got {value!r}")
    return int(value)


def check_task(task: object, num_tasks: int) -> int | None:
    """None (random episodes) or a task index in [0, num_tasks - 1]."""
    return None if task is None else check_int("task", task, 0, num_tasks - 1)


class MujocoEnv(gym.Env[Array, Array]):
    """Base of the dpn envs: one fixed top-down camera named "top", frames as uint8 [S, S, 3].

    Subclasses set `NUM_TASKS`, `OBS_HIGH` and `TRUE_POS_NAMES`, and define `_start_episode`,
    `_obs`, `_info`, `true_positions()` (float32 [K, 2] in the order of `TRUE_POS_NAMES`),
    `_goal_key` and `_pose_goal`; `_act`, `_reward` and `state()` when the defaults do not fit.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012  (gym.Env declares it)
    TRUE_POS_NAMES: ClassVar[tuple[str, ...]] = ()
    NUM_TASKS: ClassVar[int] = 0
    OBS_HIGH: ClassVar[Array]
    """Observation bounds: observations are clipped to [-OBS_HIGH, OBS_HIGH], the observation space."""

    def __init__(
        self,
        model: mujoco.MjModel,
        task: int | None,
        image_size: int,
        render_mode: str | None,
        frame_skip: int,
    ) -> None:
        self.task = check_task(task, self.NUM_TASKS)
        self.image_size = check_int("image_size", image_size, MIN_IMAGE_SIZE, MAX_IMAGE_SIZE)
        self.frame_skip = check_int("frame_skip", frame_skip, 1, 1000)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.model = model
        # The offscreen buffer is exactly one frame: no larger buffer to clear every render.
        self.model.vis.global_.offwidth = self.image_size
        self.model.vis.global_.offheight = self.image_size
        self.data = mujoco.MjData(self.model)
        self.goal_data = mujoco.MjData(self.model)
        self.metadata = {**type(self).metadata, "render_fps": 1.0 / self.dt}
        self._camera = self.model.camera("top").id
        self._renderer: mujoco.Renderer | None = None
        self._goal_cache: tuple[Hashable, Frame] | None = None
        self.action_space = spaces.Box(-1.0, 1.0, shape=(ACTION_DIM,), dtype=np.float32)
        self.observation_space = spaces.Box(-self.OBS_HIGH, self.OBS_HIGH, dtype=np.float32)

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.model.opt.timestep) * self.frame_skip

    def state(self) -> Array:
        """Full physical state: (qpos, qvel), float32 [nq + nv]."""
        return np.concatenate([self.data.qpos, self.data.qvel]).astype(np.float32)

    def true_positions(self) -> Array:
        """Ground-truth points for evaluation, float32 [K, 2] in the order of TRUE_POS_NAMES."""
        raise NotImplementedError

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Array, dict[str, Any]]:
        super().reset(seed=seed, options=options)
        mujoco.mj_resetData(self.model, self.data)
        self._start_episode()
        return self._obs(), self._info()

    def step(self, action: Array) -> tuple[Array, float, bool, bool, dict[str, Any]]:
        self._act(np.clip(action, -1.0, 1.0))
        info = self._info()
        return self._obs(), self._reward(info), False, False, info

    def goal_image(self) -> Frame:
        """Frame of the goal state that `_pose_goal` sets up; rendered again only when `_goal_key()` changes."""
        key = self._goal_key()
        if self._goal_cache is None or self._goal_cache[0] != key:
            goal = self.goal_data
            mujoco.mj_resetData(self.model, goal)
            self._pose_goal(goal)
            mujoco.mj_forward(self.model, goal)
            self._goal_cache = (key, self.render_data(goal))
        return self._goal_cache[1].copy()

    def render(self) -> Frame | None:
        if self.render_mode is None:
            gym.logger.warn("render() called with render_mode=None; pass render_mode='rgb_array'")
            return None
        return self.render_data(self.data)

    def render_data(self, data: mujoco.MjData) -> Frame:
        """Frame of any MjData of this model (positions must be current: call mj_forward first)."""
        if self._renderer is None:  # lazily: envs used without images never create a GL context
            self._renderer = mujoco.Renderer(self.model, self.image_size, self.image_size)
        self._renderer.update_scene(data, camera=self._camera)
        return self._renderer.render()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def _start_episode(self) -> None:
        """Lay out a new episode in `data` (reset to the model's defaults): the task's, or a random one
        drawn from `self.np_random`; positions-derived quantities current (mj_forward)."""
        raise NotImplementedError

    def _act(self, action: npt.NDArray[Any]) -> None:
        """One env step of `data` under `action` (already clipped to [-1, 1]): motor controls here."""
        self.data.ctrl[:] = action
        mujoco.mj_step(self.model, self.data, nstep=self.frame_skip)
        # mj_step leaves positions-derived quantities one substep stale; refresh them so that the
        # info, the true positions and the rendered frame all describe the state in the observation.
        mujoco.mj_forward(self.model, self.data)

    def _reward(self, info: dict[str, Any]) -> float:
        """The oracle reward of a step: minus the true distance to the goal."""
        return -info["goal_distance"]

    def _obs(self) -> Array:
        raise NotImplementedError

    def _info(self) -> dict[str, Any]:
        """The step's info; "goal_distance" is the true distance to the goal (metres)."""
        raise NotImplementedError

    def _goal_key(self) -> Hashable:
        """What defines the goal image: a new value renders it again."""
        raise NotImplementedError

    def _pose_goal(self, goal: mujoco.MjData) -> None:
        """Put the goal state into `goal` (freshly reset); goal_image() then runs mj_forward and renders."""
        raise NotImplementedError
