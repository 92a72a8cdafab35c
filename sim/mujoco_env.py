"""Plumbing shared by the MuJoCo envs: argument checks, headless rendering, a second MjData for goals.

Each env builds its model, then calls `MujocoEnv.__init__`, which sizes the offscreen buffer to one
frame, makes the episode's `data` and a `goal_data` for rendering goal images (so `goal_image()`
never touches the episode), and creates the `mujoco.Renderer` lazily on the first frame.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless rendering

from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float32]
Frame = npt.NDArray[np.uint8]
MIN_IMAGE_SIZE, MAX_IMAGE_SIZE = 16, 128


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

    Subclasses define the spaces, `reset`, `step`, `state()`, `true_positions()` (float32 [K, 2] in
    the order of `TRUE_POS_NAMES`), `goal_image()` and `target` (what `dpn collect` stores as
    `target_pos`).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}  # noqa: RUF012  (gym.Env declares it)
    TRUE_POS_NAMES: ClassVar[tuple[str, ...]] = ()

    def __init__(
        self, model: mujoco.MjModel, image_size: int, render_mode: str | None, frame_skip: int
    ) -> None:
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

    @property
    def dt(self) -> float:
        """Seconds of simulated time per env step."""
        return float(self.model.opt.timestep) * self.frame_skip

    def state(self) -> Array:
        """Full physical state, float32 [D]."""
        raise NotImplementedError

    def true_positions(self) -> Array:
        """Ground-truth points for evaluation, float32 [K, 2] in the order of TRUE_POS_NAMES."""
        raise NotImplementedError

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

    def _reset_rng(self, seed: int | None, options: dict[str, Any] | None) -> None:
        super().reset(seed=seed, options=options)
        mujoco.mj_resetData(self.model, self.data)
