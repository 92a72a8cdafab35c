"""Keep an SB3 replay buffer on one metric: on a model-version change, recompute all its rewards.

`ReplayRelabeler` is an SB3 callback for an off-policy learner (SAC) whose env is a
`ServiceRewardVecEnv` made with `follow_active=True`. It keeps the frame of every transition in the
buffer, in a ring of the buffer's shape (`buffer_size x n_envs x H x W x 3` uint8: 12 KiB a transition
at 64x64, so size the buffer to what memory allows). SB3 calls the callback after `env.step` and before
the transition is stored, so when the wrapper reports a new version the rows in the buffer are all from
the old one: they are re-rewarded with the new version (pinned, in chunks of `chunk` images), and the
new step's own reward, already from the new version, is stored after them. Relabelled rewards go
under the wrapper's reward transform (the model's served one, or the one it asks for), like the
rewards it steps with.
"""

from __future__ import annotations

import logging
from typing import NamedTuple

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from clients.wrappers import ServiceRewardVecEnv

log = logging.getLogger("clients.relabel")


class Relabel(NamedTuple):
    old_version: int | None
    new_version: int
    transitions: int  # rewards recomputed
    at_step: int  # learner timestep of the change


class ReplayRelabeler(BaseCallback):
    """Stores frames next to SAC's replay buffer and relabels its rewards when the metric version changes."""

    def __init__(self, wrapper: ServiceRewardVecEnv, chunk: int = 256, verbose: int = 0) -> None:
        super().__init__(verbose)
        if not wrapper.versions.follow_active:
            raise ValueError(
                "relabelling is for a wrapper that follows the active version (follow_active=True)"
            )
        self.wrapper = wrapper
        self.chunk = chunk
        self.frames: np.ndarray | None = None
        self.buffer_version: int | None = None
        self.relabels: list[Relabel] = []

    def _on_step(self) -> bool:
        buffer = self.model.replay_buffer  # type: ignore[attr-defined]
        images = self.wrapper.last_images
        if images is None:
            return True
        if self.frames is None:
            self.frames = np.zeros((buffer.buffer_size, *images.shape), dtype=np.uint8)
        version = self.wrapper.versions.current
        assert version is not None  # a step has been rewarded
        if self.buffer_version is not None and version != self.buffer_version:
            self.relabel(version)
        self.buffer_version = version
        self.frames[buffer.pos] = images  # the row SB3 is about to write
        return True

    def relabel(self, version: int) -> None:
        """Recompute every stored reward with `version`."""
        buffer = self.model.replay_buffer  # type: ignore[attr-defined]
        assert self.frames is not None
        rows = buffer.buffer_size if buffer.full else buffer.pos
        if rows:
            flat = self.frames[:rows].reshape(-1, *self.frames.shape[2:])
            # The wrapper's own transform: relabelled rows must be on the scale of the new ones.
            rewards = np.concatenate(
                [
                    self.wrapper.rewards_for(flat[i : i + self.chunk], version)
                    for i in range(0, len(flat), self.chunk)
                ]
            )
            buffer.rewards[:rows] = rewards.reshape(rows, -1)
        self.relabels.append(
            Relabel(self.buffer_version, version, rows * self.frames.shape[1], self.num_timesteps)
        )
        log.warning(
            "replay buffer relabelled: %d rewards recomputed with version %d (was %s)",
            rows * self.frames.shape[1],
            version,
            self.buffer_version,
        )
