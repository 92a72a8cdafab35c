"""MuJoCo environments, random-interaction collection and the dataset format."""

import os

# Set before anything imports mujoco: render headless. For Mesa's software rasterizer (no GPU),
# rendering tiny frames in the calling thread beats its thread pool, and keeps collection
# workers from oversubscribing the cores.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

import gymnasium

REACHER_ID = "dpn/Reacher-v0"

if REACHER_ID not in gymnasium.registry:
    gymnasium.register(id=REACHER_ID, entry_point="sim.reacher:ReacherEnv", max_episode_steps=50)
