"""Regenerate the pictures of docs/envs.md under docs/img/ (64x64 frames shown 2x, as the encoder sees them).

    .venv/bin/python docs/make_env_images.py

Per env: one random episode as `dpn collect` records it, the start and the goal image of every
task, and one state at 64x64 next to 128x128. Everything is seeded, so the files only change when
an env changes.
"""

from __future__ import annotations

import sys
from pathlib import Path

# Run as `python docs/make_env_images.py`: put the repository root (not docs/) first on sys.path.
ROOT = Path(__file__).resolve().parent.parent
sys.path[:] = [str(ROOT), *(p for p in sys.path if Path(p or ".").resolve() != ROOT / "docs")]

import numpy as np  # noqa: E402
from PIL import Image  # noqa: E402

from sim import pusher, reacher, rope  # noqa: E402
from sim.collect import DEFAULTS, collect_episode  # noqa: E402
from sim.mujoco_env import MujocoEnv  # noqa: E402

IMG = ROOT / "docs" / "img"
ENVS: dict[str, type[MujocoEnv]] = {
    "reacher": reacher.ReacherEnv,
    "pusher": pusher.PusherEnv,
    "rope": rope.RopeEnv,
}
NUM_TASKS = {"reacher": reacher.NUM_TASKS, "pusher": pusher.NUM_TASKS, "rope": rope.NUM_TASKS}
EPISODE_EVERY = {"reacher": 2, "pusher": 3, "rope": 2}  # which frames of the episode to show


def up(img: np.ndarray, k: int) -> np.ndarray:
    return np.kron(img, np.ones((k, k, 1), dtype=np.uint8))


def pad(img: np.ndarray) -> np.ndarray:
    return np.pad(img, ((2, 2), (2, 2), (0, 0)), constant_values=255)


def save(tiles: list[list[np.ndarray]], name: str) -> None:
    rows = [np.concatenate(row, axis=1) for row in tiles]
    Image.fromarray(np.concatenate(rows, axis=0)).save(IMG / name)
    print(f"wrote docs/img/{name}")


def episode(name: str) -> None:
    """A random episode; for pusher and rope the first one (by index) in which the object or rope moves."""
    env = ENVS[name](image_size=64)
    length = DEFAULTS[name].length
    for index in range(1, 100):
        ep = collect_episode(env, seed=0, index=index, length=length)
        moved = np.linalg.norm(ep["true_pos"][-1] - ep["true_pos"][0], axis=-1).max()
        if name == "reacher" or moved > 0.03:
            break
    env.close()
    save([[pad(up(f, 2)) for f in ep["images"][:: EPISODE_EVERY[name]]]], f"{name}_episode.png")


def tasks(name: str) -> None:
    """Start frame (reset with seed = task) above the goal image, six tasks per row pair."""
    starts, goals = [], []
    for task in range(NUM_TASKS[name]):
        env = ENVS[name](task=task, image_size=64)
        env.reset(seed=task)
        starts.append(pad(up(env.render(), 2)))
        goals.append(pad(up(env.goal_image(), 2)))
        env.close()
    rows = []
    for first in range(0, len(starts), 6):
        rows += [starts[first : first + 6], goals[first : first + 6]]
    save(rows, f"{name}_tasks.png")


def sizes(name: str) -> None:
    small, big = ENVS[name](image_size=64), ENVS[name](image_size=128)
    small.reset(seed=5)
    big.reset(seed=5)
    save([[pad(up(small.render(), 2)), pad(big.render())]], f"{name}_sizes.png")
    small.close()
    big.close()


def main() -> int:
    IMG.mkdir(parents=True, exist_ok=True)
    for name in ENVS:
        episode(name)
        tasks(name)
        sizes(name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
