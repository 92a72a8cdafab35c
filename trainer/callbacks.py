"""The pieces `trainer.train`'s loop calls: logs, validation, the floor warning, the training state, export.

The loop only steps the optimiser and says when: every step (`on_step`), every `--log-every`
steps (`on_log`), every `--val-every` (`on_validation`), every `--save-every` (`on_save`), each
also at the last step, and once before and after (`on_start`, `on_end`). The shape is Stable
Baselines3's callbacks (stable_baselines3/common/callbacks.py) and DrQ-v2's training loop.

The rule of data-parallel runs is here, once: a callback runs on rank 0 alone unless it says
`every_rank` (a collective call must run on every rank). The callbacks share the `TrainRun` the
loop keeps; they run in list order, so a callback reads what one before it wrote in the same event
(`Validation` fills `run.val` before `Logs` writes it).
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch
from tqdm import tqdm

from metric.checkpoint import Manifest, save_version, version_path
from sim.dataset import Dataset
from trainer import distributed
from trainer.config import TrainConfig, config_dict
from trainer.distributed import Rank
from trainer.methods import Method, to_batch
from trainer.point_weights import fit_episodes, motion_weights, weighted_encoder
from trainer.run_state import RANKS_JSON, STATE_JSON, STATE_TENSORS, CsvLog, save_state

FLOOR_RATIO_WARN = 0.9
BAR_KEYS = ("loss", "action_mse", "kl", "plan_before", "plan_after")  # the training scalars the bar shows


@dataclass
class TrainRun:
    """What the loop and its callbacks share: set up by trainer.train, `step` kept current by the loop."""

    config: TrainConfig
    rank: Rank
    name: str
    run_dir: Path
    method: Method
    optimizer: torch.optim.Optimizer
    rng: np.random.Generator
    device: torch.device
    dataset: Dataset
    episodes: dict[str, np.ndarray]
    train_idx: np.ndarray
    floors: tuple[np.ndarray, np.ndarray]
    """The mean-action floor per action dim, per step and for H-step sums: the validation segments'
    MSE of the training mean (trainer.train.action_floors; set with them)."""
    val_segments: list[Any]
    log: Callable[[str], None]
    step: int = 0
    started: float = field(default_factory=time.monotonic)
    train_row: dict[str, float] = field(default_factory=dict)
    """The training scalars of the last log step, averaged over the steps since the one before."""
    val: dict[str, float] = field(default_factory=dict)
    """The last validation's metrics."""
    manifest: Manifest | None = None
    """The exported version (rank 0, at the end)."""
    write: Callable[[str], None] = print
    """A line printed without breaking the progress bar."""


class TrainCallback:
    """A piece the training loop calls; each hook does nothing unless overridden."""

    every_rank: ClassVar[bool] = False
    """Whether every rank runs it; otherwise rank 0 alone (validation, logs, the state and the export)."""

    def on_start(self, run: TrainRun) -> None:
        """Before the first step (after a resume: before the first step still to run)."""

    def on_step(self, run: TrainRun, terms: dict[str, float]) -> None:
        """After each optimiser step, with the loss terms the method returned."""

    def on_log(self, run: TrainRun) -> None:
        """Every `log_every` steps and at the last."""

    def on_validation(self, run: TrainRun) -> None:
        """Every `val_every` steps and at the last (`Validation`, first, fills `run.val`)."""

    def on_save(self, run: TrainRun) -> None:
        """Every `save_every` steps and at the last."""

    def on_end(self, run: TrainRun) -> None:
        """After the last step."""


class CallbackList:
    """The callbacks this rank runs, called in order."""

    def __init__(self, callbacks: Iterable[TrainCallback], rank: Rank) -> None:
        self.callbacks = [c for c in callbacks if c.every_rank or rank.is_main]

    def on_start(self, run: TrainRun) -> None:
        for c in self.callbacks:
            c.on_start(run)

    def on_step(self, run: TrainRun, terms: dict[str, float]) -> None:
        for c in self.callbacks:
            c.on_step(run, terms)

    def on_log(self, run: TrainRun) -> None:
        for c in self.callbacks:
            c.on_log(run)

    def on_validation(self, run: TrainRun) -> None:
        for c in self.callbacks:
            c.on_validation(run)

    def on_save(self, run: TrainRun) -> None:
        for c in self.callbacks:
            c.on_save(run)

    def on_end(self, run: TrainRun) -> None:
        for c in self.callbacks:
            c.on_end(run)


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


class ProgressBar(TrainCallback):
    """The tqdm bar, with the main training scalars averaged since the last log step."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = defaultdict(float)
        self.count = 0

    def on_start(self, run: TrainRun) -> None:
        self.bar = tqdm(
            total=run.config.steps, initial=run.step, desc=f"train {run.name}", dynamic_ncols=True, leave=True
        )
        run.write = self.bar.write

    def on_step(self, run: TrainRun, terms: dict[str, float]) -> None:
        self.bar.update(1)
        for key in BAR_KEYS:
            if key in terms:
                self.sums[key] += terms[key]
        self.count += 1

    def on_log(self, run: TrainRun) -> None:
        self.bar.set_postfix({k: f"{v / self.count:.3g}" for k, v in self.sums.items()})
        self.sums.clear()
        self.count = 0

    def on_end(self, run: TrainRun) -> None:
        self.bar.close()
        run.write = run.log
        run.log(f"trained {run.step} steps in {time.monotonic() - run.started:.0f} s this session")


class Validation(TrainCallback):
    """Validates on the fixed held-out segments into `run.val`, prints MSE / floor, tells the method."""

    def on_validation(self, run: TrainRun) -> None:
        run.val = val = validate(run.method, run.val_segments, run.device, run.floors)
        ratios = [
            f"{val[k]:.2f}" for k in sorted(val) if k.startswith("action_mse_d") and k.endswith("_floor")
        ]
        if ratios:
            run.write(
                f"step {run.step}: val action MSE / floor per dim {', '.join(ratios)}, kl {val.get('kl', 0):.3g}"
            )
        message = run.method.after_validation(run.step, val)  # may open a gated schedule
        if message:
            run.write(message)

    def on_end(self, run: TrainRun) -> None:
        if not run.val:  # resumed at --steps exactly: nothing ran, but the version still gets its metrics
            run.val = validate(run.method, run.val_segments, run.device, run.floors)


class Logs(TrainCallback):
    """train.csv, val.csv and TensorBoard scalars in tb/ (kept across --resume up to the saved step)."""

    def __init__(self) -> None:
        self.sums: dict[str, float] = defaultdict(float)
        self.count = 0

    def on_start(self, run: TrainRun) -> None:
        from torch.utils.tensorboard import SummaryWriter  # slow import: only once training really starts

        if not run.config.resume:
            for stale in ("train.csv", "val.csv"):
                (run.run_dir / stale).unlink(missing_ok=True)
        purge = run.step if run.config.resume else None
        self.writer = SummaryWriter(str(run.run_dir / "tb"), purge_step=purge)
        self.train_csv, self.val_csv = CsvLog(run.run_dir / "train.csv"), CsvLog(run.run_dir / "val.csv")
        for csv_log in (self.train_csv, self.val_csv):
            csv_log.keep_until(run.step)  # rows logged after the saved state come again

    def on_step(self, run: TrainRun, terms: dict[str, float]) -> None:
        for key, value in terms.items():
            self.sums[key] += value
        self.count += 1

    def on_log(self, run: TrainRun) -> None:
        row = {k: v / self.count for k, v in self.sums.items()}
        for i, alpha in enumerate(getattr(run.method, "alpha_values", list)()):
            row[f"alpha_{i}"] = alpha
        row["wall_s"] = time.monotonic() - run.started
        for key, value in row.items():
            self.writer.add_scalar(f"train/{key}", value, run.step)
        self.train_csv.write({"step": run.step, **row})
        run.train_row = row
        self.sums.clear()
        self.count = 0

    def on_validation(self, run: TrainRun) -> None:
        for key, value in run.val.items():
            self.writer.add_scalar(f"val/{key}", value, run.step)
        self.val_csv.write({"step": run.step, "wall_s": time.monotonic() - run.started, **run.val})
        self.writer.flush()  # a run that FailFast stops next never reaches on_end's close

    def on_end(self, run: TrainRun) -> None:
        self.writer.close()
        run.log(f"wrote {run.run_dir / 'train.csv'}, {run.run_dir / 'val.csv'}, {run.run_dir / 'tb'}")


class FloorWarning(TrainCallback):
    """Warns (once) when, past `floor_warn_fraction` of the steps, an action dim's validation MSE is
    still at the mean-action floor: the planner is not carrying the goal image to that action."""

    def __init__(self) -> None:
        self.warned = False

    def on_validation(self, run: TrainRun) -> None:
        stuck = floor_dims(run.val)
        if stuck and run.step >= run.config.floor_warn_fraction * run.config.steps and not self.warned:
            self.warned = True
            run.write(
                f"WARNING: step {run.step}: validation action MSE is above {FLOOR_RATIO_WARN} x the mean-action "
                f"floor in dims {stuck}: the planner is not carrying the goal image to those actions"
            )

    def on_end(self, run: TrainRun) -> None:
        stuck = floor_dims(run.val)
        if stuck:
            run.log(f"WARNING: final validation action MSE sits at the mean-action floor in dims {stuck}")


class Checkpoint(TrainCallback):
    """The training state `--resume` continues from (trainer.run_state)."""

    def on_save(self, run: TrainRun) -> None:
        save_state(
            run.run_dir, run.method, run.optimizer, run.step, run.rng, run.config,
            run.rank.world_size, run.dataset.fingerprint,
        )  # fmt: skip

    def on_end(self, run: TrainRun) -> None:
        run.log(f"wrote training state {run.run_dir / STATE_TENSORS} + {STATE_JSON} (for --resume)")


class RanksAgree(TrainCallback):
    """Every rank's final weight checksums to ranks.json; differing ranks stop the export."""

    every_rank = True  # a collective call

    def on_end(self, run: TrainRun) -> None:
        distributed.check_ranks_agree(run.method, run.rank, run.run_dir / RANKS_JSON)


class Export(TrainCallback):
    """The trained encoder as the next version of the model (points weighted by their motion, if asked)."""

    def on_end(self, run: TrainRun) -> None:
        config = run.config
        fit = fit_episodes(run.episodes["images"], run.train_idx) if config.point_motion_power > 0 else None
        run.manifest = manifest = export(
            run.method, config, run.name, run.dataset, run.step, run.val, run.rank.world_size, fit
        )
        run.log(
            f"exported {version_path(config.repo, run.name, manifest.version)} (version {manifest.version})"
        )


def default_callbacks() -> list[TrainCallback]:
    """What `dpn train` runs, in this order: Validation fills run.val before the others read it, the
    logs have the validation's row before FailFast may stop the run (trainer.fail_fast), the ranks'
    check comes before the export, and at the end each says what it wrote in the order shown."""
    from trainer.fail_fast import FailFast  # it builds on this module

    return [
        ProgressBar(),
        Validation(),
        FloorWarning(),
        Logs(),
        FailFast(),
        Checkpoint(),
        RanksAgree(),
        Export(),
    ]
