"""A run's last validation per action dim against the mean-action floor as `dpn train` now defines it.

    python experiments/refloor_val.py --data data/gym-pusher-vel-k2 --run runs/gym/pusher-vel-s0 --seed 0

Runs trained before 2026-12-24 divided their validation action MSE by Var(a) of the training data;
the floor is now the MSE of the training mean on the validation segments themselves
(trainer.train.action_floors, docs/method.md), which a model that learned nothing reads as 1.00. The
segments are redrawn as `dpn train` draws them (the split's validation episodes, 512 segments from
trainer.train.validation_segments with the `cpu` preset's batch of 32, horizon 1), so val.csv's raw `action_mse_d<i>`
columns can be divided by the new floor without training again.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

from sim.dataset import Dataset, SegmentSampler
from trainer.train import action_floors, validation_segments


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="the run's dataset")
    parser.add_argument("--run", type=Path, required=True, help="the run folder (its val.csv)")
    parser.add_argument("--seed", type=int, required=True, help="the run's training seed")
    parser.add_argument("--step", type=int, default=None, help="the validation step (default: the last)")
    parser.add_argument("--val-segments", type=int, default=512)
    args = parser.parse_args(argv)
    dataset = Dataset.open(args.data, verify=False)
    episodes = dataset.load()
    train, val = dataset.split(0.1, 0)
    segments = validation_segments(SegmentSampler(episodes, val, 1), args.val_segments, args.seed, 32)
    val_actions = np.concatenate([s.actions for s in segments])
    floor, _ = action_floors(episodes["actions"][train], val_actions, 1)
    old = episodes["actions"][train].reshape(-1, val_actions.shape[-1]).var(axis=0)
    rows = list(csv.DictReader((args.run / "val.csv").open()))
    row = rows[-1] if args.step is None else next(r for r in rows if int(r["step"]) == args.step)
    mse = np.array([float(row[f"action_mse_d{d}"]) for d in range(val_actions.shape[-1])])
    print(f"{args.run} step {row['step']}")
    print("  / Var(a) of the training data: " + ", ".join(f"{v:.2f}" for v in mse / old))
    print(
        "  / the mean action's MSE on the validation segments: " + ", ".join(f"{v:.2f}" for v in mse / floor)
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
