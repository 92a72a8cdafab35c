"""`dpn train`: fit a metric on a random-interaction dataset, log it, and export its encoder.

    dpn train --data data/reacher48 --method dpn --preset cpu --steps 10000 --name reach

Writes, under the run folder (default runs/<name>): `train.csv` and `val.csv` (one row per log or
validation step), TensorBoard scalars in `tb/`, and the training state `state.safetensors` +
`state.json` that `--resume` continues from; then exports the encoder alone as the next version of
`<repo>/<name>`. `--init-from RUN` starts from another run's weights instead (same architecture;
fresh optimiser and step count; horizon, lr and the planner may differ: a curriculum step).
The method's model lives in its own module; this file only loops and logs.
`--nproc K` (or `torchrun --nproc_per_node=K -m trainer.train ...`) trains data-parallel on K
processes; trainer/distributed.py says how the work is shared.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tyro
from tqdm import tqdm

from metric.checkpoint import Manifest, save_version, version_path
from sim.dataset import Dataset, DatasetError, SegmentSampler
from trainer import distributed
from trainer.config import METHOD_NAMES, PRESETS, TrainConfig, preset_config
from trainer.distributed import SINGLE, Rank
from trainer.methods import Method, MethodUnavailable, build_method, to_batch
from trainer.point_weights import fit_episodes, motion_weights, weighted_encoder
from trainer.run_state import (
    RANKS_JSON,
    STATE_JSON,
    STATE_TENSORS,
    CsvLog,
    UsageError,
    config_dict,
    load_state,
    load_weights,
    save_state,
)

FLOOR_RATIO_WARN = 0.9


def _flag(argv: list[str], name: str, default: str) -> str:
    """The value of `--name V` or `--name=V` in argv (the last one wins, as in tyro)."""
    value = default
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def parse_config(argv: list[str]) -> TrainConfig:
    preset, method = _flag(argv, "--preset", "cpu"), _flag(argv, "--method", "dpn")
    if preset not in PRESETS:
        raise UsageError(f"--preset: unknown preset {preset!r} (choose from {', '.join(PRESETS)})")
    return tyro.cli(TrainConfig, default=preset_config(preset, method), args=argv, prog="dpn train")


def check_config(config: TrainConfig) -> None:
    if config.data is None:
        raise UsageError("--data: required (a dataset folder written by `dpn collect`)")
    if not Path(config.data).is_dir():
        raise UsageError(f"--data: {config.data} is not a folder")
    if config.method not in METHOD_NAMES:
        raise UsageError(
            f"--method: unknown method {config.method!r} (choose from {', '.join(METHOD_NAMES)})"
        )
    for field in (
        "steps",
        "nproc",
        "batch_size",
        "horizon",
        "val_every",
        "log_every",
        "save_every",
        "val_segments",
    ):
        if getattr(config, field) < 1:
            raise UsageError(f"--{field.replace('_', '-')}: must be >= 1, got {getattr(config, field)}")
    for field in ("plan_points", "plan_points_from", "plan_points_gate", "point_noise", "point_motion_power"):
        if getattr(config, field) < 0:
            raise UsageError(f"--{field.replace('_', '-')}: must be >= 0, got {getattr(config, field)}")
    feature_points = config.encoder.feature_points and config.method in ("dpn", "inverse")  # VAE: a head
    if config.point_motion_power > 0 and not feature_points:
        raise UsageError(
            f"--point-motion-power: weights feature points; --method {config.method} has none (use 0)"
        )
    if config.encoder.point_weights:
        raise UsageError("--encoder.point-weights: set at export by --point-motion-power, not trained")
    if config.lr <= 0:
        raise UsageError(f"--lr: must be > 0, got {config.lr}")
    if config.huber_delta <= 0:
        raise UsageError(f"--huber-delta: must be > 0, got {config.huber_delta}")
    if not 0.0 < config.val_fraction < 1.0:
        raise UsageError(f"--val-fraction: must be in (0, 1), got {config.val_fraction}")
    if config.init_from is not None and not (Path(config.init_from) / STATE_JSON).is_file():
        raise UsageError(f"--init-from: {config.init_from} holds no training state ({STATE_JSON})")
    if config.device not in ("auto", "cpu", "cuda"):
        raise UsageError(f"--device: must be auto, cpu or cuda, got {config.device!r}")
    if config.device == "cuda" and not torch.cuda.is_available():
        raise UsageError("--device: cuda requested but no CUDA device is available")
    gpus = torch.cuda.device_count() if config.device != "cpu" and torch.cuda.is_available() else 0
    if gpus and config.nproc > gpus:
        raise UsageError(
            f"--nproc: {config.nproc} processes need as many GPUs (nccl), found {gpus}; or --device cpu"
        )


def action_floors(actions: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Var(a_i) per action dim (the MSE of predicting the mean action), and the same for H-step sums."""
    per_step = actions.reshape(-1, actions.shape[-1]).var(axis=0)
    windows = np.lib.stride_tricks.sliding_window_view(actions, horizon, axis=1).sum(axis=-1)
    summed = windows.reshape(-1, actions.shape[-1]).var(axis=0)
    return per_step.astype(np.float64), summed.astype(np.float64)


def validate(
    method: Method, segments: list[Any], device: torch.device, floors: tuple[np.ndarray, np.ndarray]
) -> dict[str, float]:
    """Mean of the method's validation metrics over fixed held-out segments, plus MSE / floor."""
    method.eval()
    totals: dict[str, float] = defaultdict(float)
    count = 0
    with torch.no_grad():
        for segment in segments:
            n = len(segment.actions)
            for key, value in method.validate(to_batch(segment, device)).items():
                totals[key] += value * n
            count += n
    method.train()
    metrics = {k: v / count for k, v in totals.items()}
    for key in list(metrics):
        for prefix, floor in (("action_mse_d", floors[0]), ("summed_action_mse_d", floors[1])):
            if key.startswith(prefix) and key[len(prefix) :].isdigit():
                metrics[f"{key}_over_floor"] = metrics[key] / max(
                    float(floor[int(key[len(prefix) :])]), 1e-12
                )
    return metrics


def floor_dims(metrics: dict[str, float]) -> list[int]:
    """Action dims whose validation MSE sits at the mean-action floor."""
    prefix = "action_mse_d"
    return sorted(
        int(k[len(prefix) : -len("_over_floor")])
        for k, v in metrics.items()
        if k.startswith(prefix) and k.endswith("_over_floor") and v > FLOOR_RATIO_WARN
    )


def export(
    method: Method,
    config: TrainConfig,
    name: str,
    dataset: Dataset,
    step: int,
    val: dict[str, float],
    world_size: int = 1,
    fit: np.ndarray | None = None,
) -> Manifest:
    """Write the trained encoder as the next version of `name`; with `fit` (training episodes' frames)
    and point_motion_power, its points weighted by their motion over those steps (trainer.point_weights)."""
    finite = {k: float(v) for k, v in val.items() if math.isfinite(v)}
    encoder, encoder_config = method.encoder, method.encoder_config
    if config.point_motion_power > 0 and fit is not None:
        weights = motion_weights(encoder, fit, config.point_motion_power)
        encoder, encoder_config = weighted_encoder(encoder, encoder_config, weights)
    return save_version(
        config.repo, name, encoder, encoder_config, config.method,
        dataset_fingerprint=dataset.fingerprint, steps_trained=step, validation_metrics=finite,
        training_config={**config_dict(config), "world_size": world_size}, huber_delta=config.huber_delta,
        reward_reduction=method.reward_reduction, reward_transform=config.reward_transform,
    )  # fmt: skip


def train(config: TrainConfig, log: Any = print) -> Manifest:
    """Run one single-process training job from a checked config; returns the exported version's manifest."""
    manifest = train_rank(config, log, SINGLE)
    assert manifest is not None  # rank 0 always exports
    return manifest


def train_rank(config: TrainConfig, log: Any = print, rank: Rank = SINGLE) -> Manifest | None:
    """This rank's part of a training job; rank 0 returns the exported manifest, the others None."""
    distributed.set_threads(config.threads, rank)
    log = log if rank.is_main else distributed.silent
    device = distributed.device_for(config.device, rank)
    try:
        dataset = Dataset.open(config.data or "")
        episodes = dataset.load()
        train_idx, val_idx = dataset.split(config.val_fraction, config.split_seed)
    except (DatasetError, ValueError) as exc:
        raise UsageError(f"--data: {exc}") from exc
    size = int(episodes["images"].shape[2])
    config = dataclasses.replace(config, encoder=dataclasses.replace(config.encoder, image_size=size))
    length, action_dim = episodes["actions"].shape[1:]
    if config.join_state:
        if episodes["states"].shape[-1] == 0:  # imported episodes without states.npy
            raise UsageError("--join-state: the dataset records no states; train it with --no-join-state")
        config = dataclasses.replace(config, state_dim=int(episodes["states"].shape[-1]))
    if config.horizon > length:
        raise UsageError(f"--horizon: must be <= the episode length {length}, got {config.horizon}")
    name = config.name or config.method
    shard = distributed.share(train_idx, rank)
    if len(shard) == 0:
        raise UsageError(
            f"--nproc: {len(train_idx)} training episodes cannot be shared among {rank.world_size} processes"
        )
    torch.manual_seed(config.seed)  # the same seed on every rank: identical initial weights
    try:
        method = build_method(config.method, config, int(action_dim), config.horizon).to(device)
    except MethodUnavailable as exc:
        raise UsageError(f"--method: {exc}") from exc
    rng = np.random.default_rng(distributed.sampling_seed(config.seed, rank))
    if not rank.is_main:
        torch.manual_seed(distributed.sampling_seed(config.seed, rank))
    if not method.trainable:
        if not rank.is_main:
            return None
        manifest = export(method, config, name, dataset, 0, {}, rank.world_size)
        log(f"exported {config.method} (no training): {version_path(config.repo, name, manifest.version)}")
        return manifest

    run_dir = Path(config.out or Path("runs") / name)
    run_dir.mkdir(parents=True, exist_ok=True)
    floors = action_floors(episodes["actions"][train_idx], config.horizon)
    # A method whose batches carry more than windows (trainer.temporal's goals) brings its own sampler.
    make_sampler = getattr(method, "segment_sampler", SegmentSampler)
    sampler = make_sampler(episodes, shard, config.horizon)
    val_sampler = make_sampler(episodes, val_idx, config.horizon)
    val_rng = np.random.default_rng(config.seed + 1)
    chunk = 4 * config.batch_size
    val_segments = [
        val_sampler.sample(min(chunk, config.val_segments - i), val_rng)
        for i in range(0, config.val_segments, chunk)
    ]
    optimizer = torch.optim.Adam(method.parameters(), lr=config.lr)
    step = 0
    if config.resume:
        step = load_state(run_dir, method, optimizer, rng, config, rank.world_size, dataset.fingerprint)
    if config.init_from is not None and not config.resume:
        from_step = load_weights(Path(config.init_from), method)
        log(f"initialised from {config.init_from} (its step {from_step}); optimiser and step start afresh")
    if step and not rank.is_main:
        # Only rank 0's RNGs are in the state; the others start fresh streams from the step reached.
        rng = np.random.default_rng(distributed.sampling_seed(config.seed, rank, step))
        torch.manual_seed(distributed.sampling_seed(config.seed, rank, step))
    if not config.resume and rank.is_main:
        for stale in ("train.csv", "val.csv"):
            (run_dir / stale).unlink(missing_ok=True)
    from torch.utils.tensorboard import SummaryWriter  # slow import: only once training really starts

    distributed.init(rank, device)
    loss_fn = distributed.wrap(method, device, rank)
    if rank.is_main:
        writer = SummaryWriter(str(run_dir / "tb"), purge_step=step if config.resume else None)
        train_csv, val_csv = CsvLog(run_dir / "train.csv"), CsvLog(run_dir / "val.csv")
        for csv_log in (train_csv, val_csv):
            csv_log.keep_until(step)  # rows logged after the saved state come again
    log(f"{config.method} on {config.data} ({len(train_idx)} train / {len(val_idx)} val episodes, {size}px), "
        f"device {device}, floor Var(a) per dim {np.round(floors[0], 4).tolist()}")  # fmt: skip
    if rank.distributed:
        log(f"data-parallel on {rank.world_size} processes, {len(shard)} training episodes each (rank 0)")
    val: dict[str, float] = {}
    sums: dict[str, float] = defaultdict(float)
    started, n_logged = time.monotonic(), 0
    warned = False
    bar = tqdm(
        total=config.steps, initial=step, desc=f"train {name}", dynamic_ncols=True, leave=True,
        disable=not rank.is_main,
    )  # fmt: skip
    while step < config.steps:
        batch = to_batch(sampler.sample(config.batch_size, rng), device)
        method.set_step(step)
        loss, terms = loss_fn(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(method.parameters(), config.grad_clip)
        optimizer.step()
        step += 1
        bar.update(1)
        for key, value in terms.items():
            sums[key] += value
        n_logged += 1
        if not rank.is_main:  # validation, logs and the training state are rank 0's alone
            continue
        if step % config.log_every == 0 or step == config.steps:
            row = {k: v / n_logged for k, v in sums.items()}
            for i, alpha in enumerate(getattr(method, "alpha_values", list)()):
                row[f"alpha_{i}"] = alpha
            row["wall_s"] = time.monotonic() - started
            for key, value in row.items():
                writer.add_scalar(f"train/{key}", value, step)
            train_csv.write({"step": step, **row})
            shown = {
                k: f"{row[k]:.3g}"
                for k in ("loss", "action_mse", "kl", "plan_before", "plan_after")
                if k in row
            }
            bar.set_postfix(shown)
            sums.clear()
            n_logged = 0
        if step % config.val_every == 0 or step == config.steps:
            val = validate(method, val_segments, device, floors)
            for key, value in val.items():
                writer.add_scalar(f"val/{key}", value, step)
            val_csv.write({"step": step, "wall_s": time.monotonic() - started, **val})
            ratios = [
                f"{val[k]:.2f}" for k in sorted(val) if k.startswith("action_mse_d") and k.endswith("_floor")
            ]
            if ratios:
                bar.write(
                    f"step {step}: val action MSE / floor per dim {', '.join(ratios)}, kl {val.get('kl', 0):.3g}"
                )
            message = method.after_validation(step, val)
            if message:
                bar.write(message)
            stuck = floor_dims(val)
            if stuck and step >= config.floor_warn_fraction * config.steps and not warned:
                warned = True
                bar.write(
                    f"WARNING: step {step}: validation action MSE is above {FLOOR_RATIO_WARN} x the mean-action "
                    f"floor in dims {stuck}: the planner is not carrying the goal image to those actions"
                )
        if step % config.save_every == 0 or step == config.steps:
            save_state(run_dir, method, optimizer, step, rng, config, rank.world_size, dataset.fingerprint)
    bar.close()
    distributed.check_ranks_agree(method, rank, run_dir / RANKS_JSON)  # collective: every rank calls it
    if not rank.is_main:
        return None
    writer.close()
    if not val:  # resumed at --steps exactly: nothing ran, but the version still gets its metrics
        val = validate(method, val_segments, device, floors)
    fit = fit_episodes(episodes["images"], train_idx) if config.point_motion_power > 0 else None
    manifest = export(method, config, name, dataset, step, val, rank.world_size, fit)
    wall = time.monotonic() - started
    log(f"trained {step} steps in {wall:.0f} s this session")
    if floor_dims(val):
        log(f"WARNING: final validation action MSE sits at the mean-action floor in dims {floor_dims(val)}")
    log(f"wrote {run_dir / 'train.csv'}, {run_dir / 'val.csv'}, {run_dir / 'tb'}")
    log(f"wrote training state {run_dir / STATE_TENSORS} + {STATE_JSON} (for --resume)")
    log(f"exported {version_path(config.repo, name, manifest.version)} (version {manifest.version})")
    return manifest


def run_rank(argv: list[str], spawned: bool = False) -> int:
    """Parse, check and train as the rank the environment names (SINGLE outside torchrun)."""
    rank = SINGLE
    try:
        try:
            rank = distributed.from_env()
        except ValueError as exc:
            raise UsageError(f"torchrun environment: {exc}") from exc
        config = parse_config(argv)
        check_config(config)
        if config.nproc > 1 and not spawned:
            if rank.distributed:
                raise UsageError(
                    f"--nproc: already one of {rank.world_size} torchrun processes; leave it at 1"
                )
            return distributed.spawn(argv, config.nproc)
        train_rank(config, rank=rank)
    except UsageError as exc:
        if rank.is_main:  # every rank fails alike: one line, not K
            print(f"dpn train: error: {exc}", file=sys.stderr)
        return 2
    finally:
        distributed.shutdown()
    return 0


def main(argv: list[str]) -> int:
    return run_rank(argv)


if __name__ == "__main__":  # torchrun --nproc_per_node=K -m trainer.train ...
    sys.exit(main(sys.argv[1:]))
