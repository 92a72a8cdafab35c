"""Held-out reacher episodes with one fixed block (task 0): the block RL sees, pairs that differ in the arm alone.

Written with sim.collect's own episode function and sim.dataset's writer; seed 1 so no episode is a
training one. usage: python collect_fixed.py OUT EPISODES
"""

import sys
from pathlib import Path

import gymnasium
import numpy as np

import sim
from sim.collect import collect_episode
from sim.dataset import DatasetWriter, write_shard

out, n = Path(sys.argv[1]), int(sys.argv[2])
env = gymnasium.make(sim.REACHER_ID, disable_env_checker=True, task=0, image_size=48).unwrapped
eps = [collect_episode(env, 1, i, 10) for i in range(n)]
arrays = {k: np.stack([e[k] for e in eps]) for k in eps[0]}
with DatasetWriter(out, overwrite=True) as w:
    w.add(write_shard(w.staging, 0, arrays))
    w.commit(
        {
            "env": "reacher",
            "env_id": sim.REACHER_ID,
            "env_kwargs": {"task": 0, "image_size": 48},
            "length": 10,
            "image_size": 48,
            "action_dim": 2,
            "state_dim": 4,
            "true_pos_names": ["fingertip"],
            "dt": 0.1,
            "seed": 1,
            "policy": "uniform random actions in the action space",
        }
    )
print(out, {k: v.shape for k, v in arrays.items()})
