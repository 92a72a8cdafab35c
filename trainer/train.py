"""`dpn train`: fit a metric on a random-interaction dataset, log it, and export its encoder.

    dpn train --data data/reacher48 --method dpn --preset cpu --steps 10000 --name reach

Writes, under the run folder (default runs/<name>): `train.csv` and `val.csv` (one row per log or
validation step), TensorBoard scalars in `tb/`, and the training state `state.safetensors` +
`state.json` that `--resume` continues from; then exports the encoder alone as the next version of
`<repo>/<name>`. `--init-from RUN` starts from another run's weights instead (same architecture;
fresh optimiser and step count; horizon, lr and the planner may differ: a curriculum step).
The method's model lives in its own module, the flags in trainer/cli.py; this file sets the run up
and loops; what happens on the way (logs, validation, the training state, the export) are the
callbacks of trainer/callbacks.py.
`--nproc K` (or `torchrun --nproc_per_node=K -m trainer.train ...`) trains data-parallel on K
processes; trainer/distributed.py says how the work is shared.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from metric.checkpoint import Manifest, version_path
from sim.dataset import Dataset, DatasetError, SegmentSampler
from trainer import distributed
from trainer.callbacks import CallbackList, TrainCallback, TrainRun, default_callbacks, export
from trainer.cli import check_config, parse_config
from trainer.config import TrainConfig, UsageError
from trainer.distributed import SINGLE, LossFn, Rank
from trainer.fail_fast import FAIL_FAST_EXIT, FailedFast
from trainer.methods import Method, MethodUnavailable, build_method, to_batch
from trainer.run_state import load_state, load_weights

__all__ = ["check_config", "parse_config", "resolve_for_dataset", "train", "train_rank"]


def resolve_for_dataset(config: TrainConfig, manifest: dict[str, Any]) -> TrainConfig:
    """The fields the trainer fills in from the dataset's manifest: the image size, the latent action
    size where the config leaves it to the actions (0), and the state size when g joins the state.
    `dpn experiment` calls it too, to predict what a run will record."""
    encoder = dataclasses.replace(config.encoder, image_size=int(manifest["image_size"]))
    config = dataclasses.replace(config, encoder=encoder)
    if config.latent_action_dim == 0:
        actions = manifest.get("arrays", {}).get("actions", {}).get("shape", [0])
        config = dataclasses.replace(config, latent_action_dim=int(manifest.get("action_dim", actions[-1])))
    if config.join_state:
        states = manifest.get("arrays", {}).get("states", {}).get("shape", [0])  # if state_dim is absent
        state_dim = int(manifest.get("state_dim", states[-1]))
        # Only DPN's g reads the state; the other methods record its size as they always did.
        if state_dim == 0 and config.method == "dpn":  # imported episodes without states.npy
            raise UsageError("--join-state: the dataset records no states; train it with --no-join-state")
        config = dataclasses.replace(config, state_dim=state_dim)
    return config


def action_floors(
    train_actions: np.ndarray, val_actions: np.ndarray, horizon: int
) -> tuple[np.ndarray, np.ndarray]:
    """Per action dim, the validation MSE of predicting the training mean action: per step, and for
    H-step sums. On the validation segments themselves, so that a model that learned nothing reads
    1.00 of it: their own variance differs from the training set's by sampling (512 segments: up to
    12 % on a dim), and a constant once read 0.88, below the floor warning's bar."""
    mean = train_actions.reshape(-1, train_actions.shape[-1]).mean(axis=0)
    windows = np.lib.stride_tricks.sliding_window_view(train_actions, horizon, axis=1).sum(axis=-1)
    summed_mean = windows.reshape(-1, train_actions.shape[-1]).mean(axis=0)
    per_step = ((val_actions - mean) ** 2).reshape(-1, val_actions.shape[-1]).mean(axis=0)
    summed = ((val_actions.sum(axis=1) - summed_mean) ** 2).mean(axis=0)
    return per_step.astype(np.float64), summed.astype(np.float64)


def train(config: TrainConfig, log: Any = print) -> Manifest:
    """Run one single-process training job from a checked config; returns the exported version's manifest."""
    manifest = train_rank(config, log, SINGLE)
    assert manifest is not None  # rank 0 always exports
    return manifest


def _open(config: TrainConfig) -> tuple[Dataset, dict[str, np.ndarray], np.ndarray, np.ndarray]:
    """The dataset, its episodes in memory, and the (train, validation) episode indices."""
    try:
        dataset = Dataset.open(config.data or "")
        episodes = dataset.load()
        return dataset, episodes, *dataset.split(config.val_fraction, config.split_seed)
    except (DatasetError, ValueError) as exc:
        raise UsageError(f"--data: {exc}") from exc


def _step(run: TrainRun, sampler: Any, loss_fn: LossFn) -> dict[str, float]:
    """One optimiser step on a fresh batch; the loss terms to log."""
    config, method = run.config, run.method
    batch = to_batch(sampler.sample(config.batch_size, run.rng), run.device)
    method.set_step(run.step)
    loss, terms = loss_fn(batch)
    run.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if config.grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(method.parameters(), config.grad_clip)
    run.optimizer.step()
    return terms


def _export_untrained(method: Method, config: TrainConfig, name: str, dataset: Dataset, rank: Rank,
                      log: Callable[[str], None]) -> Manifest | None:  # fmt: skip
    """A method with nothing to train (the pixel distance): exported as built, by rank 0."""
    if not rank.is_main:
        return None
    manifest = export(method, config, name, dataset, 0, {}, rank.world_size)
    log(f"exported {config.method} (no training): {version_path(config.repo, name, manifest.version)}")
    return manifest


def _method(
    config: TrainConfig, rank: Rank, episodes: dict[str, np.ndarray], device: torch.device
) -> tuple[Method, np.random.Generator]:
    """The method, built alike on every rank, and this rank's sampling RNG."""
    length, action_dim = episodes["actions"].shape[1:]
    if config.horizon > length:
        raise UsageError(f"--horizon: must be <= the episode length {length}, got {config.horizon}")
    torch.manual_seed(config.seed)  # the same seed on every rank: identical initial weights
    try:
        method = build_method(config.method, config, int(action_dim), config.horizon).to(device)
    except MethodUnavailable as exc:
        raise UsageError(f"--method: {exc}") from exc
    return method, distributed.sampling_rng(config.seed, rank)


def validation_segments(sampler: Any, count: int, seed: int, batch_size: int) -> list[Any]:
    """The fixed held-out segments every validation scores: `count` of them from a generator seeded
    with the training seed + 1, in chunks of 4 batches (the same segments again on --resume)."""
    rng, chunk = np.random.default_rng(seed + 1), 4 * batch_size
    return [sampler.sample(min(chunk, count - i), rng) for i in range(0, count, chunk)]


def _start(run: TrainRun, val_idx: np.ndarray) -> None:
    """The fixed validation segments, and the state `--resume` (or the weights `--init-from`) names."""
    config = run.config
    make_sampler = getattr(run.method, "segment_sampler", SegmentSampler)
    val_sampler = make_sampler(run.episodes, val_idx, config.horizon)
    run.val_segments = validation_segments(val_sampler, config.val_segments, config.seed, config.batch_size)
    val_actions = np.concatenate([segment.actions for segment in run.val_segments])
    run.floors = action_floors(run.episodes["actions"][run.train_idx], val_actions, val_actions.shape[1])
    if config.resume:
        world, fingerprint = run.rank.world_size, run.dataset.fingerprint
        run.step = load_state(run.run_dir, run.method, run.optimizer, run.rng, config, world, fingerprint)
        if run.step:
            run.rng = distributed.sampling_rng(config.seed, run.rank, run.step, restored=run.rng)
    elif config.init_from is not None:
        from_step = load_weights(Path(config.init_from), run.method)
        run.log(
            f"initialised from {config.init_from} (its step {from_step}); optimiser and step start afresh"
        )


def fit(run: TrainRun, sampler: Any, loss_fn: LossFn, callbacks: Iterable[TrainCallback]) -> None:
    """The training loop: optimiser steps up to `--steps`; the callbacks do everything else, when told."""
    config = run.config
    calls = CallbackList(callbacks, run.rank)
    calls.on_start(run)
    while run.step < config.steps:
        terms = _step(run, sampler, loss_fn)
        run.step += 1
        calls.on_step(run, terms)
        last = run.step == config.steps
        if run.step % config.log_every == 0 or last:
            calls.on_log(run)
        if run.step % config.val_every == 0 or last:
            calls.on_validation(run)
        if run.step % config.save_every == 0 or last:
            calls.on_save(run)
    calls.on_end(run)


def train_rank(
    config: TrainConfig,
    log: Any = print,
    rank: Rank = SINGLE,
    callbacks: Iterable[TrainCallback] | None = None,
) -> Manifest | None:
    """This rank's part of a training job; rank 0 returns the exported manifest, the others None.

    `callbacks` (default: trainer.callbacks.default_callbacks()) are what happens on the way."""
    distributed.set_threads(config.threads, rank)
    log = distributed.main_log(log, rank)
    device = distributed.device_for(config.device, rank)
    dataset, episodes, train_idx, val_idx = _open(config)
    config = resolve_for_dataset(config, dataset.manifest)
    name = config.name or config.method
    shard = distributed.share(train_idx, rank)
    if len(shard) == 0:
        raise UsageError(
            f"--nproc: {len(train_idx)} training episodes cannot be shared among {rank.world_size} processes"
        )
    method, rng = _method(config, rank, episodes, device)
    if not method.trainable:
        return _export_untrained(method, config, name, dataset, rank, log)

    run_dir = Path(config.out or Path("runs") / name)
    run_dir.mkdir(parents=True, exist_ok=True)
    optimizer = torch.optim.Adam(method.parameters(), lr=config.lr)
    run = TrainRun(config, rank, name, run_dir, method, optimizer, rng, device, dataset, episodes,
                   train_idx, floors=(np.ones(0), np.ones(0)), val_segments=[], log=log)  # fmt: skip
    _start(run, val_idx)  # the validation segments, and the floors measured on them
    # A method whose batches carry more than windows (trainer.temporal's goals) brings its own sampler.
    sampler = getattr(method, "segment_sampler", SegmentSampler)(episodes, shard, config.horizon)
    distributed.init(rank, device)
    loss_fn = distributed.wrap(method, device, rank)
    log(f"{config.method} on {config.data} ({len(train_idx)} train / {len(val_idx)} val episodes, "
        f"{config.encoder.image_size}px), device {device}, mean-action floor per dim {np.round(run.floors[0], 4).tolist()}")  # fmt: skip
    if rank.distributed:
        log(f"data-parallel on {rank.world_size} processes, {len(shard)} training episodes each (rank 0)")
    run.started = time.monotonic()
    fit(run, sampler, loss_fn, default_callbacks() if callbacks is None else callbacks)
    return run.manifest


def check_data(config: TrainConfig, force: bool, rank: Rank = SINGLE) -> None:
    """sim.data_check's lines; a dataset whose frames show no action dim at all is refused unless
    `--force` (or `--resume`: that run was started already)."""
    from sim.data_check import print_check

    report = print_check(Path(config.data or ""), write=distributed.main_log(print, rank))
    if report is not None and report.verdict == "none" and not (force or config.resume):
        raise UsageError(
            "--data: the data check sees no action in the frames (advice above); "
            "collect again as advised, or pass --force to train anyway"
        )


def run_rank(argv: list[str], spawned: bool = False) -> int:
    """Parse, check and train as the rank the environment names (SINGLE outside torchrun)."""
    rank = SINGLE
    try:
        try:
            rank = distributed.from_env()
        except ValueError as exc:
            raise UsageError(f"torchrun environment: {exc}") from exc
        force = "--force" in argv  # a run-only choice: no config field, so records stay as they were
        argv = [a for a in argv if a != "--force"]
        config = parse_config(argv)
        check_config(config)
        if not spawned:  # the spawning process checked it already
            check_data(config, force, rank)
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
    except FailedFast as exc:  # trainer.fail_fast: the state is saved, --resume continues
        print(f"dpn train: stopped: {exc}", file=sys.stderr)
        return FAIL_FAST_EXIT
    finally:
        distributed.shutdown()
    return 0


def main(argv: list[str]) -> int:
    return run_rank(argv)


if __name__ == "__main__":  # torchrun --nproc_per_node=K -m trainer.train ...
    sys.exit(main(sys.argv[1:]))
