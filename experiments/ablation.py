"""One ablation row: train with `dpn train` options, then score the encoder's metric on held-out frames.

    python experiments/ablation.py --tag LN0 -- --data data/reacher48 --preset cpu --steps 6000 --seed 0

Appends one JSON line to runs/ablation.jsonl: the options, steps, wall time, validation action
MSE / floor per dim, and Spearman of metric distance vs true fingertip distance over (a) random
pairs, (b) distances to 5 goal frames, (c) local pairs 1-3 steps apart in one episode.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import load_file
from scipy.stats import spearmanr

from metric.checkpoint import load_version, version_path
from metric.encoder import build_encoder
from metric.reward import distance
from sim.dataset import Dataset
from trainer.config import TrainConfig
from trainer.train import check_config, parse_config, train


def embed(encoder: torch.nn.Module, images: np.ndarray) -> torch.Tensor:
    with torch.no_grad():
        return torch.cat([encoder(torch.from_numpy(images[i : i + 512])) for i in range(0, len(images), 512)])


def spearmans(
    encoder: torch.nn.Module, data: Path, config: TrainConfig, reduction: str = "sum"
) -> dict[str, float]:
    dataset = Dataset.open(data)
    episodes = dataset.load()
    _, val_idx = dataset.split(config.val_fraction, config.split_seed)  # the episodes training held out
    images = episodes["images"][val_idx]  # [E,T+1,S,S,3]
    pos = episodes["true_pos"][val_idx][:, :, 0]  # fingertip [E,T+1,2]
    e, t1 = images.shape[:2]
    emb = embed(encoder, images.reshape(-1, *images.shape[2:])).view(e, t1, -1)
    flat_emb, flat_pos = emb.reshape(e * t1, -1), pos.reshape(e * t1, 2)
    rng = np.random.default_rng(123)
    i, j = rng.integers(e * t1, size=(2, 5000))

    def metric(a: torch.Tensor, b: torch.Tensor) -> np.ndarray:
        return distance(a, b, config.huber_delta, reduction).numpy()  # type: ignore[arg-type]

    pairs = spearmanr(metric(flat_emb[i], flat_emb[j]), np.linalg.norm(flat_pos[i] - flat_pos[j], axis=-1))[0]
    goals = []
    for g in rng.choice(e * t1, size=5, replace=False):
        d = metric(flat_emb, flat_emb[g][None])
        goals.append(spearmanr(d, np.linalg.norm(flat_pos - flat_pos[g], axis=-1))[0])
    md, td = [], []
    for k in (1, 2, 3):
        md.append(metric(emb[:, k:].reshape(-1, emb.shape[-1]), emb[:, :-k].reshape(-1, emb.shape[-1])))
        td.append(np.linalg.norm(pos[:, k:] - pos[:, :-k], axis=-1).reshape(-1))
    local = spearmanr(np.concatenate(md), np.concatenate(td))[0]
    scores = {"pairs": float(pairs), "goals": float(np.mean(goals)), "local": float(local)}
    if flat_emb.shape[1] < 1024:  # feature points, not pixels
        scores.update(
            point_census(flat_emb.numpy(), episodes["states"][val_idx][:, :, 0].reshape(-1), flat_pos)
        )
    return scores


def point_census(points: np.ndarray, shoulder: np.ndarray, tip: np.ndarray) -> dict[str, float]:
    """How many moving feature points a linear map of the fingertip / elbow position explains (R^2 > 0.9).

    The elbow sits 0.08 m from the shoulder (docs/envs.md): its position is a function of q0 alone.
    """
    elbow = 0.08 * np.stack((np.cos(shoulder), np.sin(shoulder)), axis=-1)
    xy = points.reshape(len(points), -1, 2)

    def r2(target: np.ndarray, x: np.ndarray) -> float:
        design = np.c_[x, np.ones(len(x))]
        coef, *_ = np.linalg.lstsq(design, target, rcond=None)
        return float(1 - (target - design @ coef).var(0).sum() / target.var(0).sum())

    moving = [k for k in range(xy.shape[1]) if xy[:, k].std(0).mean() > 0.05]
    return {
        "points_moving": len(moving),
        "points_tip": sum(r2(tip, xy[:, k]) > 0.9 for k in moving),
        "points_elbow": sum(r2(elbow, xy[:, k]) > 0.9 for k in moving),
    }


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--tag", required=True)
    parser.add_argument("--log", type=Path, default=Path("runs/ablation.jsonl"))
    parser.add_argument("--untrained", action="store_true", help="score the random-init encoder only")
    parser.add_argument(
        "--score-run", type=Path, help="score the encoder in this run folder's training state"
    )
    args, rest = parser.parse_known_args()
    rest = [a for a in rest if a != "--"]
    config = parse_config(rest)
    check_config(config)
    torch.set_num_threads(max(1, config.threads))
    row: dict[str, object] = {"tag": args.tag, "argv": rest, "seed": config.seed}
    if args.score_run is not None or args.untrained:
        # The preset's architecture at the dataset's frame size: random init, or a run's trained weights.
        torch.manual_seed(config.seed)
        size = int(Dataset.open(config.data or "").manifest["image_size"])
        encoder = build_encoder(dataclasses.replace(config.encoder, image_size=size))
        if args.score_run is not None:
            tensors = load_file(str(args.score_run / "state.safetensors"))
            encoder.load_state_dict({k[14:]: v for k, v in tensors.items() if k.startswith("model.encoder.")})
            row["steps"] = json.loads((args.score_run / "state.json").read_text())["step"]
        row.update(spearmans(encoder.eval(), config.data or Path(), config))
    else:
        started = time.monotonic()
        manifest = train(config, log=lambda *_: None)
        row["wall_s"] = round(time.monotonic() - started, 1)
        row["steps"] = manifest.steps_trained
        vm = manifest.validation_metrics
        row["mse_over_floor"] = [
            round(vm[k], 3) for k in sorted(vm) if k.startswith("action_mse_d") and k.endswith("_over_floor")
        ]
        row["summed_over_floor"] = [
            round(vm[k], 3)
            for k in sorted(vm)
            if k.startswith("summed_action_mse_d") and k.endswith("_over_floor")
        ]
        row["noplan_over_floor"] = [
            round(vm[k] / vm[k.replace("noplan_", "")] * vm[k.replace("noplan_", "") + "_over_floor"], 3)
            for k in sorted(vm)
            if k.startswith("action_mse_noplan_d")
        ]
        row["kl"] = round(vm.get("kl", float("nan")), 4)
        row["feature_std"] = round(vm.get("feature_std", float("nan")), 4)
        loaded = load_version(version_path(config.repo, manifest.name, manifest.version))
        row.update(spearmans(loaded.encoder, config.data or Path(), config, manifest.reward_reduction))
    line = json.dumps(row)
    print(line)
    args.log.parent.mkdir(parents=True, exist_ok=True)
    with open(args.log, "a") as fh:
        fh.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
