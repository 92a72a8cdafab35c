"""Each metric's distance to the goal along SAC's final rollouts: does it fall only when the object nears its goal?

    python experiments/rollout_metrics.py --runs runs/rl/pusher-dpnsteps10/runs runs/pusher-temporal/runs \
        --models runs/m22/models-pusher/dpnsteps10-s0/1 runs/m22/models-pusher/dpn-s0/1 --out runs/m22/rollouts-pusher

The paper's Fig. rope_metric, measured: every `trajectory.npz` under `--runs` (the frames of one
final-policy rollout, its goal image and the true distance per frame) is scored by every model in
`--models` in process, with the served formula (`metric.reward.distance`, the manifest's Huber delta
and reduction). A final policy pushes the object within a few steps and then moves the effector
alone, so two numbers per rollout in which the object moved at least `--moved` metres:

- *approach*: the Spearman of the metric against the true distance over the frames until the true
  distance first comes within 10 % of its range of its minimum;
- *effector share*: the metric's range over the frames after that, the object settled, over its
  range on the whole rollout. 0: it moves only with the object; 1: the effector alone moves it as
  much as the push did.

Writes table.md, rollouts.json and a plot of each metric along each rollout (min-max scaled).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from metric.checkpoint import load_version
from metric.reward import distance


def rollout_distances(model_dir: Path, images: np.ndarray, goal: np.ndarray) -> np.ndarray:
    model = load_version(model_dir)
    with torch.no_grad():
        emb = model.encoder(torch.from_numpy(np.concatenate([images, goal[None]])))
        d = distance(emb[:-1], emb[-1], model.manifest.huber_delta, model.manifest.reward_reduction)
    return d.numpy().astype(np.float64)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--runs", type=Path, nargs="+", required=True, help="folders searched for trajectory.npz"
    )
    parser.add_argument("--models", type=Path, nargs="+", required=True, help="version folders")
    parser.add_argument(
        "--moved", type=float, default=0.005, help="metres the object must move for the second column"
    )
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()

    rollouts = sorted(p for root in args.runs for p in root.rglob("trajectory.npz"))
    if not rollouts:
        print("--runs: no trajectory.npz found", file=sys.stderr)
        return 2
    names = [f"{m.parent.name}:{m.name}" for m in args.models]
    records = []
    for path in rollouts:
        with np.load(path) as z:
            images, goal, true = z["images"], z["goal_image"], z["true_distance"].astype(np.float64)
        moved = float(np.ptp(true))
        if moved < args.moved:
            continue
        settled = int(np.argmax(true <= true.min() + 0.1 * moved))
        scores = {}
        for name, model in zip(names, args.models, strict=True):
            d = rollout_distances(model, images, goal)
            head = slice(0, settled + 1)
            approach = float(spearmanr(d[head], true[head]).statistic) if settled >= 3 else np.nan
            share = float(np.ptp(d[settled:]) / max(np.ptp(d), 1e-12))
            scores[name] = {"approach": approach, "effector_share": share}
        records.append({"rollout": str(path.parent), "moved": moved, "settled_at": settled, "scores": scores})

    lines = [
        f"| metric | approach Spearman | effector share | rollouts (object moved ≥ {args.moved} m) |",
        "|---|---:|---:|---:|",
    ]
    for name in names:
        approach = [r["scores"][name]["approach"] for r in records]
        share = [r["scores"][name]["effector_share"] for r in records]
        lines.append(
            f"| {name} | {np.nanmean(approach):.3f} | {np.mean(share):.3f} | {len(records)} of {len(rollouts)} |"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "table.md").write_text("\n".join(lines) + "\n")
    (args.out / "rollouts.json").write_text(json.dumps(records, indent=1))
    print("\n".join(lines))
    _plot(rollouts, names, args.models, args.out / "metric_along_rollouts.png")
    return 0


def _plot(rollouts: list[Path], names: list[str], models: list[Path], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cols = min(4, len(rollouts))
    rows = -(-len(rollouts) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.4 * rows), squeeze=False)
    scale = lambda x: (x - x.min()) / max(np.ptp(x), 1e-12)  # noqa: E731
    for ax, rollout in zip(axes.flat, rollouts, strict=False):
        with np.load(rollout) as z:
            images, goal, true = z["images"], z["goal_image"], z["true_distance"]
        ax.plot(scale(true), "k--", label="true")
        for name, model in zip(names, models, strict=True):
            ax.plot(scale(rollout_distances(model, images, goal)), label=name)
        ax.set_title("/".join(rollout.parent.parts[-3:]), fontsize=7)
    axes.flat[0].legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


if __name__ == "__main__":
    sys.exit(main())
