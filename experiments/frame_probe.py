"""How well can a supervised CNN read a_t from the frames (and the state)? A learned upper bound for DPN.

    python experiments/frame_probe.py --data data/gym-pusher-vel-obl135 --state

DPN's validation action MSE asks its planner for a_t from (o_t, o_{t+1}) and, with `join_state`, the
state s_t, learning only from the DPN objective. This probe fits a plain CNN to the same question
with the actions as labels: input o_t and o_{t+1} - o_t stacked (6 channels), three strided convs,
an MLP (with `--state`, s_t joined before it), MSE on the actions, Adam. Scored every 1,000 steps
on 1,024 held-out steps (the dataset's 10 % validation episodes) as MSE / the mean-action floor per
dim, as `dpn train` reports it; the best score over the run is what it can read (later ones overfit
a small dataset). Where it stays near 1 too, the frames do not hold the action for a model of this
size on this much data, and no objective can be asked for it; where it reads low and DPN does not,
the loss is in DPN's learning. experiments/true_state_probe.py is the same question of exact
quantities instead of frames.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from sim.dataset import Dataset


class FrameProbe(nn.Module):
    def __init__(self, size: int, state_dim: int, action_dim: int) -> None:
        super().__init__()
        self.convs = nn.Sequential(
            nn.Conv2d(6, 32, 5, 2, 2), nn.SiLU(), nn.Conv2d(32, 64, 3, 2, 1), nn.SiLU(),
            nn.Conv2d(64, 64, 3, 2, 1), nn.SiLU(), nn.Flatten(),
        )  # fmt: skip
        features = self.convs(torch.zeros(1, 6, size, size)).shape[1]
        self.head = nn.Sequential(nn.Linear(features + state_dim, 256), nn.SiLU(), nn.Linear(256, action_dim))

    def forward(self, frames: Tensor, state: Tensor) -> Tensor:
        return self.head(torch.cat([self.convs(frames), state], dim=1))


def probe(
    data: Path, steps: int, use_state: bool, seed: int = 0, every: int = 1000
) -> list[tuple[int, np.ndarray]]:
    """(step, MSE / floor per action dim) every `every` steps."""
    torch.manual_seed(seed)
    dataset = Dataset.open(data, verify=False)
    episodes = dataset.load()
    train, val = (torch.from_numpy(i) for i in dataset.split(0.1, 0))
    images = torch.from_numpy(episodes["images"]).permute(0, 1, 4, 2, 3)  # uint8 [E, T+1, 3, S, S]
    actions = torch.from_numpy(episodes["actions"])
    states = torch.from_numpy(episodes.get("states", np.zeros((*actions.shape[:2], 0), np.float32)))
    states = states if use_state else states[..., :0]

    def batch(idx: Tensor, n: int, gen: torch.Generator) -> tuple[Tensor, Tensor, Tensor]:
        ep = idx[torch.randint(len(idx), (n,), generator=gen)]
        t = torch.randint(actions.shape[1], (n,), generator=gen)
        now, after = images[ep, t].float() / 255, images[ep, t + 1].float() / 255
        return torch.cat([now, after - now], dim=1), states[ep, t], actions[ep, t]

    model = FrameProbe(images.shape[-1], states.shape[-1], actions.shape[-1])
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    gen = torch.Generator().manual_seed(seed)
    x_val, s_val, a_val = batch(val, 1024, torch.Generator().manual_seed(seed + 1))
    floor = ((a_val - actions[train].reshape(-1, actions.shape[-1]).mean(0)) ** 2).mean(0)
    scores = []
    for step in range(1, steps + 1):
        x, s, a = batch(train, 64, gen)
        loss = ((model(x, s) - a) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        if step % every == 0:
            with torch.no_grad():
                scores.append((step, (((model(x_val, s_val) - a_val) ** 2).mean(0) / floor).numpy()))
    return scores


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="a dpn collect dataset folder")
    parser.add_argument("--steps", type=int, default=4000, help="Adam steps of 64 pairs")
    parser.add_argument("--state", action="store_true", help="join s_t, as DPN's join_state does")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--every", type=int, default=1000, help="score on the held-out steps every N steps")
    args = parser.parse_args(argv)
    if not 1 <= args.every <= args.steps:
        parser.error(f"--every must be in 1..--steps ({args.steps}), got {args.every}")
    torch.set_num_threads(1)
    scores = probe(args.data, args.steps, args.state, args.seed, args.every)
    for step, ratio in scores:
        print(f"step {step}: MSE / floor per dim " + ", ".join(f"{r:.2f}" for r in ratio))
    best = np.min(np.stack([r for _, r in scores]), axis=0)
    print(
        f"{args.data} ({'frames + state' if args.state else 'frames'}): best per dim "
        + ", ".join(f"{r:.2f}" for r in best)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
