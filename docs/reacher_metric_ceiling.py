"""What Spearman score can a metric of the arm's pose reach on the reacher? (docs/ablations/metric_ceiling.md)

Scores distances computed from the ground-truth joint angles, not from images, with the same
held-out split, pairs and goals as `dpn eval-metric` (trainer.rank_scores), against the same true
distance (fingertip to fingertip):

    .venv/bin/python docs/reacher_metric_ceiling.py --data data/reacher48 --goals 20

A learned encoder's feature points sit on parts of the arm; these rows say what a perfect encoder of
each kind would score, so a learned row is read against them rather than against 1.0.

With `--names` (as `dpn eval-metric` takes them, from `--repo`), it also scores those models against
four true distances on the same pairs: the fingertip, the arm's pose (16 points along both links),
elbow + fingertip, and the joint angles. With `--point-norms` as well, it scores each model's
feature points under other reductions than the served Huber sum (docs/ablations/point_norms.md): the
p-norm over the points' displacements, p = 2, 4, 8 and the largest one. With `--pca` as well, it
adds the L2 distance in the latent's top 1-4 principal components (and the top 4 whitened), fitted on the frames of 400
training episodes (no labels: docs/ablations/latent_shape.md), and prints each model's spectrum.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch

from metric.reward import Reduction, distance
from sim.dataset import Dataset
from sim.reacher import arm_points
from trainer.evaluate import load_models, parse_names
from trainer.rank_scores import (
    DistanceFn,
    EvalFrames,
    MetricModel,
    PairSets,
    embed,
    eval_frames,
    metric_distance_fn,
    sample_pair_sets,
    spearman_scores,
    true_distance_fn,
)


def point_norm(order: float) -> Callable[[torch.Tensor], torch.Tensor]:
    """The `order`-norm over feature points of each point's displacement, of differences [N, 2K]."""
    return lambda d: d.view(len(d), -1, 2).norm(dim=-1).norm(p=order, dim=-1)


# Reductions of a latent difference [N, D] (D = 2 x feature points) into one distance per row.
REDUCTIONS: dict[str, Callable[[torch.Tensor], torch.Tensor] | None] = {
    "Huber sum (served)": None,  # the model's own: its manifest's delta and reduction
    "point p = 2": point_norm(2),
    "point p = 4": point_norm(4),
    "point p = 8": point_norm(8),
    "largest point": point_norm(float("inf")),
}


def wrapped(delta: np.ndarray) -> np.ndarray:
    """Joint-angle differences folded into [-pi, pi]: the hinges are unlimited."""
    return (delta + np.pi) % (2 * np.pi) - np.pi


# The true distances learned models are also scored against (row name in the table above: short name).
TRUTHS = {
    "16 points spread evenly along the arm": "arm pose",
    "elbow + fingertip positions (equal weight)": "elbow + fingertip",
    "joint angles, L2 (wrapped)": "joint angles",
}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="data/reacher48")
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--split-seed", type=int, default=0)
    parser.add_argument("--pairs", type=int, default=2000)
    parser.add_argument("--goals", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repo", type=Path, default=Path("models"))
    parser.add_argument("--names", default="", help="also score these models against four true distances")
    parser.add_argument(
        "--point-norms", action="store_true", help="with --names: also score other reductions of the points"
    )
    parser.add_argument(
        "--pca", action="store_true", help="with --point-norms: also the latent's top principal components"
    )
    args = parser.parse_args()
    if args.point_norms and not args.names:
        parser.error("--point-norms scores the models of --names: give some")
    if args.pca and not args.point_norms:
        parser.error("--pca adds rows to the --point-norms table: give --point-norms")

    dataset = Dataset.open(args.data)
    episodes = dataset.load()
    train, val = dataset.split(args.val_fraction, args.split_seed)
    frames = eval_frames(episodes, val)
    q = episodes["states"][val][..., :2].reshape(-1, 2).astype(np.float64)
    sets = sample_pair_sets(frames, args.pairs, args.goals, np.random.default_rng(args.seed))
    truth = true_distance_fn(frames)
    points = arm_points(q, per_link=8)
    elbow, tip = points[:, 7], points[:, 15]

    def rows() -> dict[str, Callable[[np.ndarray, np.ndarray], np.ndarray]]:
        def joints(order: float) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
            return lambda a, b: np.linalg.norm(wrapped(q[a] - q[b]), ord=order, axis=-1)

        def pts(p: np.ndarray, order: float = 1) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
            return lambda a, b: np.linalg.norm(np.linalg.norm(p[a] - p[b], axis=-1), ord=order, axis=-1)

        return {
            "joint angles, L2 (wrapped)": joints(2),
            "joint angles, L-inf (wrapped): steps to reach at full speed": joints(np.inf),
            "elbow position only": lambda a, b: np.linalg.norm(elbow[a] - elbow[b], axis=-1),
            "elbow + fingertip positions (equal weight)": pts(np.stack([elbow, tip], axis=1)),
            "16 points spread evenly along the arm": pts(points),
            "16 points along the arm, p = 4 over their displacements": pts(points, 4),
            "16 points along the arm, the largest displacement": pts(points, np.inf),
            "elbow + 2 x fingertip": pts(np.stack([elbow, tip, tip], axis=1)),
            "fingertip position (the true distance itself)": lambda a, b: np.linalg.norm(
                tip[a] - tip[b], axis=-1
            ),
        }

    print(
        f"held-out: {len(val)} episodes of {args.data} (split {args.val_fraction}, seed {args.split_seed})\n"
    )
    print("| distance from the true state | pairs | goals (± over goals) | local |")
    print("|---|---:|---:|---:|")
    table = rows()
    for name, fn in table.items():
        s = spearman_scores(fn, truth, len(frames.images), sets)
        print(f"| {name} | {s['pairs']:.3f} | {s['goals']:.3f} ± {s['goals_std']:.3f} | {s['local']:.3f} |")
    if not args.names:
        return
    truths = {"fingertip": truth, **{k: table[k] for k in TRUTHS}}
    print("\n| model | " + " | ".join(f"{TRUTHS.get(k, k)}: pairs / goals / local" for k in truths) + " |")
    print("|---|" + "---|" * len(truths))
    for loaded in load_models(args.repo, parse_names(args.names)):
        metric = metric_distance_fn(MetricModel.from_loaded(loaded), frames.images)
        cells = [spearman_scores(metric, fn, len(frames.images), sets) for fn in truths.values()]
        print(f"| {loaded.manifest.name}:{loaded.manifest.version} | " + " | ".join(map(cell, cells)) + " |")
    if args.point_norms:
        fit = None
        if args.pca:
            fit = eval_frames(episodes, np.random.default_rng(args.seed).choice(train, 400, replace=False))
        joints_xy = np.concatenate([elbow, tip], axis=1)
        point_norm_table(
            args, frames, sets, truth, table["16 points spread evenly along the arm"], fit, joints_xy
        )


def served_distance(diff: torch.Tensor, delta: float, reduction: Reduction) -> torch.Tensor:
    """The reward's own distance (metric.reward), of latent differences [N, D]."""
    return distance(diff, torch.zeros_like(diff[0]), delta, reduction)


def cell(scores: dict[str, float]) -> str:
    return f"{scores['pairs']:.3f} / {scores['goals']:.3f} / {scores['local']:.3f}"


def reduced_distance(emb: torch.Tensor, reduce: Callable[[torch.Tensor], torch.Tensor]) -> DistanceFn:
    return lambda a, b: reduce(emb[torch.from_numpy(a)] - emb[torch.from_numpy(b)]).numpy()


def point_norm_table(
    args: argparse.Namespace,
    frames: EvalFrames,
    sets: PairSets,
    tip: DistanceFn,
    arm: DistanceFn,
    fit: EvalFrames | None = None,
    joints_xy: np.ndarray | None = None,
) -> None:
    """Each model's feature points under every reduction, against the fingertip and the arm's pose.

    With `fit` (training frames), also the L2 distance in the top principal components of the latent.
    """
    print("\n| model | reduction | fingertip: pairs / goals / local | arm pose: pairs / goals / local |")
    print("|---|---|---|---|")
    for loaded in load_models(args.repo, parse_names(args.names)):
        config = loaded.manifest.encoder_config()
        if not config.feature_points:
            # A linear head (the VAE's) mixes the points: its dims are not (x, y) pairs.
            print(
                f"| {loaded.manifest.name}:{loaded.manifest.version} | (latent is not feature points) | | |"
            )
            continue
        emb = embed(loaded.encoder, frames.images).double()
        m = loaded.manifest
        served = partial(served_distance, delta=m.huber_delta, reduction=m.reward_reduction)
        reductions = dict(REDUCTIONS)
        if fit is not None:
            basis, spectrum = principal_axes(embed(loaded.encoder, fit.images).double())
            print(f"| {m.name}:{m.version} | spectrum / largest: {np.round(spectrum[:8], 3).tolist()} | | |")
            if joints_xy is not None:
                r2 = linear_fit_r2(emb.numpy(), joints_xy)
                print(
                    f"| {m.name}:{m.version} | points linear in (elbow, fingertip), R² > 0.95: "
                    f"{int((r2 > 0.95).sum())} of {len(r2)} moving (median R² {np.median(r2):.3f}) | | |"
                )
            for k in (1, 2, 3, 4):
                reductions[f"top {k} principal components, L2"] = partial(project_norm, basis=basis[:, :k])
            # Whitened: every axis at unit variance (the ratios scale all distances alike).
            whitened = basis[:, :4] / torch.from_numpy(spectrum[:4]).sqrt()
            reductions["top 4 principal components, whitened, L2"] = partial(project_norm, basis=whitened)
        for name, reduce in reductions.items():
            metric = reduced_distance(emb, reduce or served)
            cells = [spearman_scores(metric, t, len(frames.images), sets) for t in (tip, arm)]
            print(f"| {m.name}:{m.version} | {name} | " + " | ".join(map(cell, cells)) + " |")


def principal_axes(emb: torch.Tensor) -> tuple[torch.Tensor, np.ndarray]:
    """Principal axes [D, D] of embeddings [N, D], largest first, and their variances over the largest."""
    variances, axes = torch.linalg.eigh(torch.cov((emb - emb.mean(0)).T))
    variances, axes = variances.flip(0), axes.flip(1)
    return axes, (variances / variances[0]).numpy()


def linear_fit_r2(emb: np.ndarray, joints_xy: np.ndarray, min_std: float = 0.05) -> np.ndarray:
    """R² of a linear fit of each moving feature point's (x, y) on the true elbow and fingertip (x, y).

    Every point of a rigid 2-link arm is such a function, so a point that tracks the arm fits at ~1.
    """
    design = np.concatenate([joints_xy, np.ones((len(joints_xy), 1))], axis=1)
    r2 = []
    for xy in emb.reshape(len(emb), -1, 2).transpose(1, 0, 2):
        if xy.std(axis=0).max() < min_std:
            continue  # a point that does not move says nothing about the arm
        coef, *_ = np.linalg.lstsq(design, xy, rcond=None)
        r2.append(1 - ((xy - design @ coef) ** 2).sum() / ((xy - xy.mean(axis=0)) ** 2).sum())
    return np.array(r2)


def project_norm(diff: torch.Tensor, basis: torch.Tensor) -> torch.Tensor:
    return (diff @ basis).norm(dim=-1)


if __name__ == "__main__":
    main()
