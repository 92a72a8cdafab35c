"""One random-interaction episode: T uniformly random actions and the T+1 frames around them.

With an action repeat K each random action is held for K env steps and recorded once: the episode's
frames are the env's every K-th frame (the first before any action) and its actions the held ones,
so one recorded step moves the scene K times as far (`dpn collect --action-repeat`, docs/data.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sim.gym_env import MAX_ATTEMPTS, EpisodeEnded


def episode_rngs(seed: int, index: int, attempt: int = 0) -> tuple[int, np.random.Generator]:
    """(reset seed, action generator) of episode `index`: derived from (seed, index) only.

    `attempt` > 0 redraws an episode that a gym env ended early, still reproducibly."""
    entropy = [seed, index] if attempt == 0 else [seed, index, attempt]
    env_seq, action_seq = np.random.SeedSequence(entropy).spawn(2)
    return int(env_seq.generate_state(1)[0]), np.random.default_rng(action_seq)


def collect_episode(
    env: Any, seed: int, index: int, length: int, action_repeat: int = 1
) -> dict[str, np.ndarray]:
    """One episode of uniformly random actions: T actions and the T+1 frames, states and positions.

    Our envs never end an episode early; a gym env that does (EpisodeEnded) gets the episode redrawn
    from the next attempt's seed, since a dataset's episodes all have T actions."""
    for attempt in range(MAX_ATTEMPTS):
        try:
            return _episode(env, *episode_rngs(seed, index, attempt), length, action_repeat)
        except EpisodeEnded:
            continue
    raise ValueError(
        f"--length {length}: the env ended {MAX_ATTEMPTS} random episodes (index {index}) before "
        "their last action; collect shorter episodes"
    )


def _episode(
    env: Any, reset_seed: int, rng: np.random.Generator, length: int, action_repeat: int = 1
) -> dict[str, np.ndarray]:
    env.reset(seed=reset_seed)
    space = env.action_space
    # Drawn before stepping and independent of K: the same seed gives the same actions at any repeat.
    actions = rng.uniform(space.low, space.high, size=(length, *space.shape)).astype(np.float32)
    frames, states, true_pos = [env.render()], [env.state()], [env.true_positions()]
    for action in actions:
        for _ in range(action_repeat):
            env.step(action)
        frames.append(env.render())
        states.append(env.state())
        true_pos.append(env.true_positions())
    episode = {
        "images": np.stack(frames),
        "actions": actions,
        "states": np.stack(states).astype(np.float32),
        **{name: np.asarray(value, dtype=np.float32) for name, value in env.episode_extras().items()},
    }
    if true_pos[0] is not None:  # a gym env without --true-pos has none
        episode["true_pos"] = np.stack(true_pos).astype(np.float32)
    return episode
