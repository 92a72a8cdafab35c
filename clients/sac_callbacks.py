"""`dpn rl`'s callbacks: periodic evaluation on local envs and the log of training episodes.

Both judge the policy by the env's *true* `goal_distance`, never by the learned reward.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import Any

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from clients.envs import make_vec_env

log = logging.getLogger("clients.sac")

DISTRACTOR = "distractor_displacement"
"""The `info` key of envs whose task has a distractor (pusher): evaluations also report its final value."""


class Evaluation(BaseCallback):
    """Every `every` steps: deterministic episodes on local envs; logs their final true goal distance."""

    def __init__(
        self,
        every: int,
        env: str,
        task: int,
        episodes: int,
        seed: int,
        writer: Any,
        versions: Callable[[], int | None],
        flush: Callable[[], None] = lambda: None,
    ) -> None:
        super().__init__()
        self.every, self.writer, self.versions, self.flush = every, writer, versions, flush
        self.envs = make_vec_env(env, task, 64, episodes, render=False)
        self.seed = seed + 10_000  # evaluation episodes are never the training ones
        self.next_at = self.every
        self.results: list[dict[str, float | None]] = []

    def evaluate(self) -> dict[str, float | None]:
        self.envs.seed(self.seed)
        obs = self.envs.reset()
        final = np.full(self.envs.num_envs, np.nan)
        distractor = np.full(self.envs.num_envs, np.nan)
        while np.isnan(final).any():
            actions, _ = self.model.predict(obs, deterministic=True)  # type: ignore[arg-type]
            obs, _, dones, infos = self.envs.step(actions)
            for i in np.flatnonzero(dones):
                if np.isnan(final[i]):
                    final[i] = infos[i]["goal_distance"]
                    distractor[i] = infos[i].get(DISTRACTOR, np.nan)
        row = {
            "timesteps": float(self.num_timesteps),
            "final_goal_distance": float(final.mean()),
            "final_goal_distance_std": float(final.std()),
            # How far the policy moved what it should have left alone (pusher); None without a distractor.
            f"final_{DISTRACTOR}": None if np.isnan(distractor).all() else float(np.nanmean(distractor)),
            "model_version": float(self.versions() or 0),
        }
        self.results.append(row)
        self.writer.writerow(row)
        self.flush()
        self.logger.record("eval/final_goal_distance", row["final_goal_distance"])
        log.info(
            "eval at %d steps: final goal distance %.4f m", self.num_timesteps, row["final_goal_distance"]
        )
        return row

    def _on_step(self) -> bool:
        if self.num_timesteps >= self.next_at:
            self.next_at += self.every
            self.evaluate()
        return True


class EpisodeLog(BaseCallback):
    """Every finished training episode: its final true goal distance, return and model version."""

    def __init__(self, writer: Any, flush: Callable[[], None] = lambda: None) -> None:
        super().__init__()
        self.writer, self.flush = writer, flush
        self.returns: np.ndarray | None = None
        self.episodes = 0

    def _on_step(self) -> bool:
        rewards, dones, infos = self.locals["rewards"], self.locals["dones"], self.locals["infos"]
        if self.returns is None:
            self.returns = np.zeros(len(rewards))
        self.returns += rewards
        for i in np.flatnonzero(dones):
            info = infos[i]
            self.writer.writerow(
                {
                    "timesteps": self.num_timesteps,
                    "env": int(i),
                    "final_goal_distance": info["goal_distance"],
                    "return": float(self.returns[i]),
                    "env_return_last": info.get("env_reward", float("nan")),
                    "model_version": info.get("model_version", 0),
                }
            )
            self.logger.record("train/final_goal_distance", info["goal_distance"])
            self.returns[i] = 0.0
            self.episodes += 1
        if dones.any():
            self.flush()
        return True
