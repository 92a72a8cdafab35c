"""Replace an environment's reward with the reward service's, for a gymnasium env or an SB3 VecEnv.

Frames and autoreset: SB3's VecEnvs reset an env inside `step_wait` as soon as it is done, so a wrapper
around the VecEnv can no longer render the terminal state. Each env is therefore wrapped in `FrameInInfo`
*below* the VecEnv: it renders right after `env.step` (before any autoreset) and puts the frame in
`info["image"]`. `ServiceRewardVecEnv` pops those frames (so they never reach a replay buffer) and sends
them all in one request per vector step. The terminal step's frame is thus the terminal state's, the
same state as `info["terminal_observation"]`.

Versions: by default a wrapper pins the version that was active when it was made, so a run never mixes
two metrics. With `follow_active=True` it sends unpinned requests; when a reply names a new version the
wrapper's `on_version_change` hooks run (`clients.relabel.ReplayRelabeler` uses that to recompute the
replay buffer's rewards). Every step's version is kept in `info["model_version"]` and `version_log`.

Reward transform: the service serves each model's reward, -distance for models exported today
(`"neg-distance"`) or the paper's -exp(distance) (`"paper"`), as its manifest says (docs/service.md,
"The served reward"). `transform=None` hands the learner the reward as served; `"paper"` or
`"neg-distance"` asks the service for that one instead. Every reply also carries the distance:
`info["service_reward"]` keeps the reward the learner got, `info["dpn_distance"]` the distance.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn

from clients.core import RewardSource
from metric.reward import REWARD_TRANSFORMS, RewardTransform, reward_from_distance

__all__ = [  # RewardSource lives in clients.core, next to the clients that implement it
    "DISTANCE_KEY",
    "IMAGE_KEY",
    "DistanceRewardVecEnv",
    "EnvRewardVecEnv",
    "FrameInInfo",
    "RewardSource",
    "ServiceReward",
    "ServiceRewardVecEnv",
    "VersionTracker",
    "check_transform",
]

log = logging.getLogger("clients.wrappers")

IMAGE_KEY = "image"
DISTANCE_KEY = "dpn_distance"


def check_transform(transform: str | None) -> RewardTransform | None:
    """`transform` if it is None (the model's) or one the service knows; ValueError naming them."""
    if transform is not None and transform not in REWARD_TRANSFORMS:
        raise ValueError(
            f"reward transform must be one of {', '.join(REWARD_TRANSFORMS)} or None, got {transform!r}"
        )
    return transform


VersionHook = Callable[[int | None, int], None]


class VersionTracker:
    """Which version a wrapper asks for, which computed its last reply, and who hears of a change."""

    def __init__(self, client: RewardSource, version: int | None, follow_active: bool) -> None:
        if follow_active and version is not None:
            raise ValueError("give either version (pin it) or follow_active=True, not both")
        self.follow_active = follow_active
        # Pinned by default: to the given version, else to the one active now.
        self.pinned: int | None = None if follow_active else (version or client.active_version())
        self.current: int | None = self.pinned
        self.log: list[int] = []
        self.hooks: list[VersionHook] = []

    def saw(self, version: int) -> None:
        self.log.append(version)
        if version != self.current:
            old, self.current = self.current, version
            if old is not None:
                log.warning("reward model version changed %s -> %s", old, version)
            for hook in self.hooks:
                hook(old, version)


class FrameInInfo(gym.Wrapper[Any, Any, Any, Any]):
    """Puts `env.render()` (uint8 [H, W, 3]) into `info["image"]` after every step and reset."""

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        info[IMAGE_KEY] = self._frame()
        return obs, info

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        info[IMAGE_KEY] = self._frame()  # before any autoreset: the frame of this (maybe terminal) state
        return obs, reward, terminated, truncated, info

    def _frame(self) -> np.ndarray:
        frame = self.env.render()
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3:
            raise ValueError(
                "FrameInInfo needs an env made with render_mode='rgb_array' (uint8 [H, W, 3] frames)"
            )
        return frame


class ServiceReward(gym.Wrapper[Any, Any, Any, Any]):
    """A gymnasium env whose reward is the service's reward of its rendered frame for `goal_id`.

    `info` keeps the env's own reward (`env_reward`), `goal_distance` (from the env) and gains
    `model_version`, `service_reward` (the reward returned) and `dpn_distance` (the latent distance behind
    it). The reward is per `transform` (see the module docstring). One request per step.
    """

    def __init__(
        self,
        env: gym.Env[Any, Any],
        client: RewardSource,
        goal_id: str,
        *,
        version: int | None = None,
        follow_active: bool = False,
        transform: RewardTransform | None = None,
    ) -> None:
        super().__init__(env)
        self.client = client
        self.goal_id = goal_id
        self.versions = VersionTracker(client, version, follow_active)
        self.transform = check_transform(transform)

    def step(self, action: Any) -> tuple[Any, SupportsFloat, bool, bool, dict[str, Any]]:
        obs, env_reward, terminated, truncated, info = self.env.step(action)
        frame = self.env.render()
        result = self.client.reward(
            np.asarray(frame)[None],
            goal_id=self.goal_id,
            version=self.versions.pinned,
            reward_transform=self.transform,
        )
        self.versions.saw(result.version)
        info.update(
            env_reward=float(env_reward),
            model_version=result.version,
            service_reward=float(result.rewards[0]),
            dpn_distance=float(result.distances[0]),
        )
        return obs, float(result.rewards[0]), terminated, truncated, info


class ServiceRewardVecEnv(VecEnvWrapper):
    """An SB3 VecEnv whose rewards come from the service: one batched request per vector step.

    The wrapped VecEnv's envs must be wrapped in `FrameInInfo` (see `clients.envs.make_vec_env`).

    Args:
        venv: the VecEnv of FrameInInfo-wrapped envs.
        client: the reward service client.
        goal_id: registered goal all envs are rewarded against.
        version: pin this version (default: the one active now) ...
        follow_active: ... or follow the active version (then relabel a replay buffer on a change).
        transform: None (the model's served reward), or `paper` / `neg-distance` asked of the service.
    """

    def __init__(
        self,
        venv: VecEnv,
        client: RewardSource,
        goal_id: str,
        *,
        version: int | None = None,
        follow_active: bool = False,
        transform: RewardTransform | None = None,
    ) -> None:
        super().__init__(venv)
        self.client = client
        self.goal_id = goal_id
        self.versions = VersionTracker(client, version, follow_active)
        self.transform = check_transform(transform)
        self.requests = 0
        self.last_images: np.ndarray | None = None  # frames of the last step, uint8 [num_envs, H, W, 3]

    @property
    def version_log(self) -> list[int]:
        """The model version that computed each vector step's rewards."""
        return self.versions.log

    def pin(self, version: int) -> None:
        """Pin later steps to `version` (a learner hands its workers the version it pinned)."""
        self.versions.pinned = version

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        for info in self.venv.reset_infos:
            info.pop(IMAGE_KEY, None)
        self.reset_infos = self.venv.reset_infos  # VecEnvWrapper keeps a list of its own, never filled
        return obs

    def step_wait(self) -> VecEnvStepReturn:
        obs, env_rewards, dones, infos = self.venv.step_wait()
        try:
            images = np.stack([info.pop(IMAGE_KEY) for info in infos])
        except KeyError:
            raise ValueError(
                "an env's info has no 'image': wrap each env in clients.wrappers.FrameInInfo"
            ) from None
        result = self.client.reward(
            images, goal_id=self.goal_id, version=self.versions.pinned, reward_transform=self.transform
        )
        self.requests += 1
        if len(result.rewards) != self.num_envs:
            raise RuntimeError(f"the service sent {len(result.rewards)} rewards for {self.num_envs} images")
        self.last_images = images
        self.versions.saw(result.version)
        for i, info in enumerate(infos):
            info["env_reward"] = float(env_rewards[i])
            info["model_version"] = result.version
            info["service_reward"] = float(result.rewards[i])
            info[DISTANCE_KEY] = float(result.distances[i])
        return obs, np.asarray(result.rewards, dtype=np.float32), dones, infos

    def rewards_for(self, images: np.ndarray, version: int) -> np.ndarray:
        """This wrapper's rewards (its goal and transform) of `images` under `version`, in one request."""
        result = self.client.reward(
            images, goal_id=self.goal_id, version=version, reward_transform=self.transform
        )
        return np.asarray(result.rewards, dtype=np.float32)


class DistanceRewardVecEnv(VecEnvWrapper):
    """Rewards recomputed from info["dpn_distance"] under `transform`, for a VecEnv whose service
    rewards were computed elsewhere.

    Sim workers reward their frames with the model's served reward and send the distance along in
    info; a learner that wants another transform wraps its WorkerVecEnv in this (the workers need not
    know). The formula is the service's own (`metric.reward.reward_from_distance`).
    """

    def __init__(self, venv: VecEnv, transform: RewardTransform) -> None:
        super().__init__(venv)
        check_transform(transform)
        self.transform = transform

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        self.reset_infos = self.venv.reset_infos
        return obs

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        try:
            distances = np.array([info[DISTANCE_KEY] for info in infos], dtype=np.float32)
        except KeyError:
            raise ValueError(
                f"an env's info has no {DISTANCE_KEY!r}: DistanceRewardVecEnv needs service-rewarded envs"
            ) from None
        rewards = reward_from_distance(torch.from_numpy(distances), self.transform).numpy()
        for info, reward in zip(infos, rewards, strict=True):
            info["service_reward"] = float(reward)
        return obs, rewards, dones, infos


class EnvRewardVecEnv(VecEnvWrapper):
    """The oracle: keeps the env's own reward, drops the frames, and records it in info like the service path."""

    def reset(self) -> VecEnvObs:
        obs = self.venv.reset()
        for info in self.venv.reset_infos:
            info.pop(IMAGE_KEY, None)
        self.reset_infos = self.venv.reset_infos  # VecEnvWrapper keeps a list of its own, never filled
        return obs

    def step_wait(self) -> VecEnvStepReturn:
        obs, rewards, dones, infos = self.venv.step_wait()
        for i, info in enumerate(infos):
            info.pop(IMAGE_KEY, None)
            info["env_reward"] = float(rewards[i])
        return obs, rewards, dones, infos
