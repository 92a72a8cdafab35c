"""True points of gymnasium's own envs, for `dpn collect --env gym:<id> --true-pos sim.gym_points:<fn>`.

Each function takes the unwrapped env and returns {name: point}; they are the worked examples of the
`--true-pos` hook (docs/data.md) and what the README's Pusher-v5 numbers are measured against.
"""

from __future__ import annotations

from typing import Any

import numpy as np


def pusher_v5(env: Any) -> dict[str, np.ndarray]:
    """Pusher-v5: the object to push and the arm's fingertip, world coordinates in metres (3-D)."""
    return {
        "object": np.array(env.data.body("object").xpos, dtype=np.float64),
        "fingertip": np.array(env.data.body("tips_arm").xpos, dtype=np.float64),
    }


def reacher_v5(env: Any) -> dict[str, np.ndarray]:
    """Reacher-v5: the fingertip in the arena's plane (2-D, metres)."""
    return {"fingertip": np.array(env.data.body("fingertip").xpos[:2], dtype=np.float64)}


def pusher_v5_goal_distance(env: Any) -> float:
    """Pusher-v5: how far the object is from the goal on the table (metres), for `dpn rl --goal-distance`."""
    return float(np.linalg.norm(env.data.body("object").xpos[:2] - env.data.body("goal").xpos[:2]))


def reacher_v5_goal_distance(env: Any) -> float:
    """Reacher-v5: how far the fingertip is from the target (metres)."""
    return float(np.linalg.norm(env.data.body("fingertip").xpos[:2] - env.data.body("target").xpos[:2]))
