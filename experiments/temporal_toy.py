"""The toy chain of docs/ablations/temporal.md, "A toy chain": Spearman of the trained distance with the step
count, over all pairs and over pairs farther apart than an episode. Usage: KEY=VALUE overrides of the
tiny preset, e.g. `python experiments/temporal_toy.py temporal_expectile=0.5`."""

import dataclasses
import sys
import time

import numpy as np
import torch
from scipy.stats import spearmanr

from metric.encoder import EncoderConfig
from metric.reward import distance
from trainer.config import PRESETS
from trainer.methods import to_batch
from trainer.temporal import TemporalDistance

torch.set_num_threads(1)
SIZE, N = 16, 12
POS = -0.8 + 1.6 * (
    0.3 * np.arange(N) / (N - 1) + 0.7 * (np.arange(N) / (N - 1)) ** 2
)  # steps widen to the right


def frames(idx):
    x = POS[idx]
    grid = np.linspace(-1, 1, SIZE)
    gx = np.exp(-((grid - x[..., None]) ** 2) / 0.02)[..., None, :]
    gy = np.exp(-(grid**2) / 0.02)[:, None]
    blob = (255 * gx * gy).astype(np.uint8)
    return np.stack([blob, blob // 2, 255 - blob], axis=-1)


def chain(episodes=200, length=5, seed=0):
    rng = np.random.default_rng(seed)
    idx = np.empty((episodes, length + 1), np.int64)
    idx[:, 0] = rng.integers(N, size=episodes)
    actions = rng.choice([-1.0, 1.0], (episodes, length, 1)).astype(np.float32)
    for t in range(length):
        idx[:, t + 1] = np.clip(idx[:, t] + actions[:, t, 0].astype(np.int64), 0, N - 1)
    st = idx[..., None].astype(np.float32)
    return {"images": frames(idx), "actions": actions, "states": st, "true_pos": st[..., None].repeat(2, -1)}


def score(m):
    i, j = np.triu_indices(N, 1)
    with torch.no_grad():
        e = m.encoder(torch.from_numpy(frames(np.arange(N))))
    d = distance(e[i], e[j], m.delta).numpy()
    far = j - i > 5
    return round(spearmanr(d, j - i)[0], 3), round(spearmanr(d[far], (j - i)[far])[0], 3)


ov = dict(a.split("=") for a in sys.argv[1:])
steps = int(ov.pop("steps", 1500))
cfg = dataclasses.replace(
    PRESETS["tiny"],
    encoder=EncoderConfig(image_size=SIZE, channels=(8, 8), strides=(2, 1)),
    **{k: type(getattr(PRESETS["tiny"], k))(v) for k, v in ov.items()},
)
torch.manual_seed(0)
ep = chain()
m = TemporalDistance(cfg, 1, 1)
s = m.segment_sampler(ep, np.arange(len(ep["actions"])), 1)
print(
    "untrained",
    score(m)[0],
    "pos-dist",
    spearmanr(
        np.abs(POS[np.triu_indices(N, 1)[0]] - POS[np.triu_indices(N, 1)[1]]),
        np.triu_indices(N, 1)[1] - np.triu_indices(N, 1)[0],
    )[0],
)
opt = torch.optim.Adam(m.parameters(), lr=cfg.lr)
rng = np.random.default_rng(0)
val = to_batch(s.sample(256, np.random.default_rng(1)), "cpu")
t0 = time.time()
for step in range(steps):
    m.set_step(step)
    loss, logs = m.loss(to_batch(s.sample(cfg.batch_size, rng), "cpu"))
    opt.zero_grad()
    loss.backward()
    opt.step()
    if step % 250 == 0 or step == steps - 1:
        with torch.no_grad():
            v = m.validate(val)
        print(
            step,
            f"{time.time() - t0:.0f}s",
            {k: round(x, 3) for k, x in v.items()},
            "chain(all, far)",
            score(m),
        )
sp = score(m)
print(
    "final",
    sp,
    np.round(
        distance(
            *[m.encoder(torch.from_numpy(frames(np.array([0, k])))).detach()[[0]] for k in [0]], m.delta
        ).numpy(),
        2,
    )
    if False
    else "",
)
with torch.no_grad():
    e = m.encoder(torch.from_numpy(frames(np.arange(N))))
print("d from 0:", np.round(distance(e, e[0], m.delta).numpy(), 2))
