"""Embed and reward requests, independent of the transport: validate, pick the version, batch, reduce.

Both front ends (HTTP in service/api, Zenoh in service/zenoh_server.py) call `start_*`, wait on the
job's future (the event loop awaits it, a Zenoh worker blocks on it), then call `finish`.
"""

from __future__ import annotations

from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np
import torch

from metric.reward import REWARD_TRANSFORMS, RewardTransform, distance, reward_from_distance
from metric.wire import WireError, check_image_batch
from service.batcher import Batcher
from service.echo import echo
from service.errors import ServiceError
from service.goals import Goal, GoalStore
from service.registry import Registry, ServedVersion


@dataclass(frozen=True)
class EmbedJob:
    served: ServedVersion
    future: Future[np.ndarray]

    def finish(self, embeddings: np.ndarray) -> np.ndarray:
        return embeddings


@dataclass(frozen=True)
class RewardJob:
    served: ServedVersion
    future: Future[np.ndarray]
    count: int  # observation rows; a goal image, if embedded in the same pass, is row `count`
    goal_embedding: np.ndarray | None
    goal: Goal | None  # a registered goal whose embedding this pass computes (cached afterwards)
    transform: RewardTransform  # the request's, else the manifest's (metric/reward.py)

    def finish(self, embeddings: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rewards [N], distances [N]) float32, with the manifest's Huber delta and reduction."""
        goal = self.goal_embedding
        if goal is None:
            goal = embeddings[self.count]
            if self.goal is not None:
                self.served.cache_goal(self.goal, goal)
        manifest = self.served.manifest
        dist = distance(
            torch.from_numpy(np.array(embeddings[: self.count])),
            torch.from_numpy(np.array(goal)),
            manifest.huber_delta,
            manifest.reward_reduction,
        )
        return reward_from_distance(dist, self.transform).numpy(), dist.numpy()


class Inference:
    """The shared request logic over a registry, a batcher and the goal store."""

    def __init__(self, registry: Registry, batcher: Batcher, goals: GoalStore, max_batch: int) -> None:
        self.registry = registry
        self.batcher = batcher
        self.goals = goals
        self.max_batch = max_batch

    def check_count(self, count: int) -> None:
        if count > self.max_batch:
            raise ServiceError(
                413,
                f"batch of {count} images is over max_batch {self.max_batch}; split it",
                {"max_batch": self.max_batch},
            )

    def check_images(self, images: np.ndarray, served: ServedVersion, what: str = "images") -> np.ndarray:
        try:
            check_image_batch(images, what)
        except WireError as exc:
            raise ServiceError(400, str(exc)) from exc
        self.check_count(len(images))
        size = served.image_size
        if images.shape[1:3] != (size, size):
            raise ServiceError(
                400,
                f"{what} are {images.shape[2]}x{images.shape[1]} but model {served.name!r} version "
                f"{served.version} takes {size}x{size}",
            )
        return images

    def start_embed(self, images: np.ndarray, served: ServedVersion, inline: bool = False) -> EmbedJob:
        """`served` comes from `registry.resolve` (which may load a pinned version: slow).

        `inline`: the caller's thread may run the pass itself when the batcher is idle
        (`Batcher.submit`); never from the event loop.
        """
        self.check_images(images, served)
        return EmbedJob(served, self.batcher.submit(served, images, inline))

    def start_reward(
        self,
        images: np.ndarray,
        served: ServedVersion,
        goal_id: str | None = None,
        goal_image: np.ndarray | None = None,
        inline: bool = False,
        transform: str | None = None,
    ) -> RewardJob:
        """`transform`: the request's reward transform; None serves the manifest's."""
        if (goal_id is None) == (goal_image is None):
            raise ServiceError(400, "give exactly one of goal_id and goal_image")
        chosen = reward_transform(transform, served)
        self.check_images(images, served)
        goal: Goal | None = None
        if goal_id is not None:
            goal = self.goals.get(goal_id)
            if goal is None:
                raise ServiceError(
                    404, f"unknown goal_id {echo(goal_id)}; PUT /v1/goals/<goal_id> registers it"
                )
            goal_image = goal.image
            cached = served.goal_embedding(goal)
            if cached is not None:
                return RewardJob(
                    served, self.batcher.submit(served, images, inline), len(images), cached, None, chosen
                )
        assert goal_image is not None
        what = f"goal {goal_id!r}" if goal_id is not None else "goal_image"
        goal_batch = goal_image[None] if goal_image.ndim == 3 else goal_image
        self.check_images(goal_batch, served, what)
        if len(goal_batch) != 1:
            raise ServiceError(400, f"{what} must be one image, got {len(goal_batch)}")
        # The goal rides in the same forward pass as the observations.
        rows = np.concatenate([images, goal_batch])
        return RewardJob(served, self.batcher.submit(served, rows, inline), len(images), None, goal, chosen)


def reward_transform(requested: object, served: ServedVersion) -> RewardTransform:
    """The transform a reward request is answered with: the one it names, else its model's."""
    if requested is None:
        return served.manifest.reward_transform
    if requested not in REWARD_TRANSFORMS:
        shown = echo(requested) if isinstance(requested, str) else type(requested).__name__
        raise ServiceError(
            422, f"reward_transform must be one of {', '.join(REWARD_TRANSFORMS)}, got {shown}"
        )
    return requested
