"""MuJoCo environments, random-interaction collection and the dataset format."""

import os

# Set before anything imports mujoco: render headless. For Mesa's software rasterizer (no GPU),
# rendering tiny frames in the calling thread beats its thread pool, and keeps collection
# workers from oversubscribing the cores.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

import gymnasium

REACHER_ID = "dpn/Reacher-v0"
PUSHER_ID = "dpn/Pusher-v0"
ROPE_ID = "dpn/Rope-v0"

if REACHER_ID not in gymnasium.registry:
    gymnasium.register(id=REACHER_ID, entry_point="sim.reacher:ReacherEnv", max_episode_steps=50)
# The paper's path length for pushing is 100 steps; for the rope, 5 steps of a parallel-jaw gripper. Ours only
# pushes, so a rope episode gets 10 pushes, the length of the random videos.
if PUSHER_ID not in gymnasium.registry:
    gymnasium.register(id=PUSHER_ID, entry_point="sim.pusher:PusherEnv", max_episode_steps=100)
if ROPE_ID not in gymnasium.registry:
    gymnasium.register(id=ROPE_ID, entry_point="sim.rope:RopeEnv", max_episode_steps=10)
