"""How well could a_t be read from the true state, if a metric's latent held it? An upper bound for DPN.

    python experiments/true_state_probe.py --data data/gym-reacher-k4

DPN's validation action MSE asks for a_t from (o_t, o_{t+1}) and, with `join_state`, the state s_t.
This probe asks the same of exact quantities instead of frames: an MLP (2 x 256, Adam, 3,000 steps)
from the inputs below to a_t, fitted on 80 % of the steps and scored on the rest, as MSE / Var(a) per
action dim (the validation's "of the floor"):

- `state + next angles`: s_t and the first `--angle-dims` entries of s_{t+1} (gym Reacher-v5: the
  cos and sin of both joints), what a latent that tracks the arm's pose gives g;
- `state + next points`: s_t and the true points at t+1 (Reacher-v5: the fingertip), a latent
  that tracks the points only;
- `points + next points`: no state, what a frames-only method (the inverse model) can use.

Where the first reads near 0 and DPN stays at the floor, the loss is in learning, not in the data.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

from sim.dataset import Dataset


def probe(x: np.ndarray, y: np.ndarray, seed: int = 0, steps: int = 3000) -> np.ndarray:
    """Held-out MSE / Var(a) per action dim of an MLP from x [N, D] to y [N, A]."""
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(y))
    train, test = order[: int(0.8 * len(y))], order[int(0.8 * len(y)) :]
    x = (x - x[train].mean(0)) / (x[train].std(0) + 1e-6)
    xt, yt = torch.tensor(x, dtype=torch.float32), torch.tensor(y, dtype=torch.float32)
    torch.manual_seed(seed)
    net = torch.nn.Sequential(
        torch.nn.Linear(x.shape[1], 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
        torch.nn.Linear(256, y.shape[1]),
    )  # fmt: skip
    opt = torch.optim.Adam(net.parameters(), 1e-3)
    for _ in range(steps):
        batch = torch.from_numpy(rng.choice(train, 256))
        loss = ((net(xt[batch]) - yt[batch]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        mse = ((net(xt[test]) - yt[test]) ** 2).mean(0).numpy()
    return mse / y[test].var(0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--angle-dims", type=int, default=4, help="leading state entries that are the pose")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    e = Dataset.open(args.data).load()
    s, a = e["states"], e["actions"]
    if "true_pos" not in e:
        raise SystemExit(f"--data {args.data}: has no true_pos")
    p = e["true_pos"].reshape(*e["true_pos"].shape[:2], -1)
    inputs = {
        "state + next angles": np.concatenate([s[:, :-1], s[:, 1:, : args.angle_dims]], -1),
        "state + next points": np.concatenate([s[:, :-1], p[:, 1:]], -1),
        "points + next points": np.concatenate([p[:, :-1], p[:, 1:]], -1),
    }
    y = a.reshape(-1, a.shape[-1])
    print(f"| {args.data} | " + " | ".join(f"a{d} MSE / floor" for d in range(y.shape[1])) + " |")
    print("|---|" + "---:|" * y.shape[1])
    for name, x in inputs.items():
        ratio = probe(x.reshape(-1, x.shape[-1]), y)
        print(f"| {name} | " + " | ".join(f"{r:.2f}" for r in ratio) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
