"""Spearman of each model's served distance with a step-count proxy on held-out reacher pairs.

Proxy: max over the two joints of |wrapped angle difference| / (99th percentile of that joint's
change per step over the training episodes): the fewest steps at the largest per-step motion seen.
usage: python steps_truth.py MODEL_DIR...
"""

import os
import sys

import numpy as np
import torch
from scipy.stats import spearmanr

from metric.checkpoint import load_version, read_manifest
from metric.reward import distance
from sim.dataset import Dataset
from trainer.rank_scores import embed

torch.set_num_threads(1)

ds = Dataset.open(os.environ.get("DATA", "data/reacher48"), verify=False)
ep = ds.load()
tr, va = ds.split(float(os.environ.get("VAL", "0.1")), 0)


def wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


q = ep["states"][..., :2]
step = np.percentile(np.abs(wrap(np.diff(q[tr], axis=1))).reshape(-1, 2), 99, axis=0)
print("99th pct per-step joint change (rad):", np.round(step, 3))
frames = ep["images"][va].reshape(-1, 48, 48, 3)
qv = q[va].reshape(-1, 2)
block = np.repeat(ep["target_pos"][va], 11, axis=0)  # the block, fixed within an episode
rng = np.random.default_rng(0)
i, j = rng.integers(len(frames), size=(2, 2000))
steps = np.max(np.abs(wrap(qv[i] - qv[j])) / step, axis=1)
print(
    f"proxy steps: median {np.median(steps):.1f}, 90th pct {np.percentile(steps, 90):.1f}, max {steps.max():.1f}"
)
for path in sys.argv[1:]:
    m = read_manifest(path)
    e = embed(load_version(path).encoder, frames, 256, "cpu")
    d = distance(e[i], e[j], m.huber_delta, m.reward_reduction).numpy()
    bd = np.linalg.norm(block[i] - block[j], axis=1)
    print(
        f"{path}: spearman(d, step proxy) {spearmanr(d, steps)[0]:.3f}, spearman(d, block distance) {spearmanr(d, bd)[0]:.3f}, median d {np.median(d):.2f}"
    )
