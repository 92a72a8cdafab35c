"""A run folder's files: the CSV logs and the training state that `--resume` continues from.

The state is weights, optimiser moments and RNG states as safetensors, and everything else as JSON:
never a pickle, so a run folder is as safe to open as a model version.
"""

from __future__ import annotations

import csv
import json
import os
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from metric.encoder import EncoderConfig
from trainer.config import TrainConfig, UsageError, config_dict  # the last two also imported from here
from trainer.methods import Method

STATE_TENSORS = "state.safetensors"
STATE_JSON = "state.json"
RANKS_JSON = "ranks.json"  # every rank's final weight checksums (rank 0 writes it)
# Fields that may differ between a run and its --resume: they say how far and where, not what.
RESUME_FREE_FIELDS = {
    *("steps", "resume", "init_from", "device", "threads", "nproc", "repo", "name", "out"),
    *("val_every", "log_every", "save_every", "floor_warn_fraction", "fail_fast_fraction"),
    *("point_motion_power", "reward_transform"),  # how the exported version is served, not how it trains
}
# A schedule that starts at a step: (what it sets, the step it starts at, what else delays it). Its fields may differ on
# --resume while neither run's schedule has started by the saved step, as the steps so far are then
# the same under both (this turns a finished run into the first part of a curriculum).
SCHEDULES = (("plan_points", "plan_points_from", "plan_points_gate"),)


def _idle_until(step: int, config: dict[str, Any], defaults: dict[str, Any], value: str, start: str) -> bool:
    """Whether a schedule (`value` set from step `start` on) had no effect on steps 0 .. step-1."""
    return not config.get(value, defaults[value]) or int(config.get(start, defaults[start])) >= step


class CsvLog:
    """Append-only wide CSV whose columns are fixed by its first row (kept across --resume)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.columns: list[str] | None = None
        if path.is_file():
            with open(path, newline="") as fh:
                self.columns = next(csv.reader(fh), None)

    def keep_until(self, step: int) -> None:
        """Drop rows logged after `step` (a resumed run logs them again from its saved state)."""
        if self.columns is None:
            return
        with open(self.path, newline="") as fh:
            rows = list(csv.DictReader(fh))
        kept = [r for r in rows if float(r.get("step") or 0) <= step]
        if len(kept) == len(rows):
            return
        tmp = self.path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, self.columns, extrasaction="ignore", restval="")
            writer.writeheader()
            writer.writerows(kept)
        os.replace(tmp, self.path)

    def write(self, row: dict[str, float]) -> None:
        new = self.columns is None
        if self.columns is None:
            self.columns = list(row)
        with open(self.path, "a", newline="") as fh:
            writer = csv.DictWriter(fh, self.columns, extrasaction="ignore", restval="")
            if new:
                writer.writeheader()
            writer.writerow(row)


def save_state(
    run_dir: Path,
    method: Method,
    optimizer: torch.optim.Optimizer,
    step: int,
    rng: np.random.Generator,
    config: TrainConfig,
    world_size: int = 1,
    dataset_fingerprint: str = "",
) -> None:
    """Weights, optimiser moments and RNGs as safetensors; everything else as JSON. Never a pickle."""
    tensors = {f"model.{k}": v.detach().cpu().contiguous() for k, v in method.state_dict().items()}
    opt = optimizer.state_dict()
    scalars: dict[str, dict[str, Any]] = {}
    for idx, entry in opt["state"].items():
        for key, value in entry.items():
            if torch.is_tensor(value):
                tensors[f"optim.{idx}.{key}"] = value.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(idx), {})[key] = value
    tensors["rng.torch"] = torch.get_rng_state()
    if torch.cuda.is_available():
        tensors["rng.cuda"] = torch.cuda.get_rng_state()
    meta = {
        "step": step,
        "world_size": world_size,
        "dataset_fingerprint": dataset_fingerprint,
        "config": config_dict(config),
        "param_groups": opt["param_groups"],
        "optim_scalars": scalars,
        "schedule": method.schedule_state(),
        "numpy_rng": rng.bit_generator.state,
    }
    tmp = run_dir / f"{STATE_TENSORS}.tmp"
    save_file(tensors, str(tmp), metadata={"step": str(step)})
    (run_dir / f"{STATE_JSON}.tmp").write_text(json.dumps(meta, indent=1))
    os.replace(tmp, run_dir / STATE_TENSORS)
    os.replace(run_dir / f"{STATE_JSON}.tmp", run_dir / STATE_JSON)


def _read_state(run_dir: Path, flag: str) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """A run folder's state.json and state.safetensors; unreadable is a usage error of `flag`."""
    try:
        return json.loads((run_dir / STATE_JSON).read_text()), load_file(str(run_dir / STATE_TENSORS))
    except (OSError, json.JSONDecodeError, SafetensorError) as exc:
        raise UsageError(f"{flag}: no readable training state in {run_dir} ({exc})") from exc


def load_state(
    run_dir: Path,
    method: Method,
    optimizer: torch.optim.Optimizer,
    rng: np.random.Generator,
    config: TrainConfig,
    world_size: int = 1,
    dataset_fingerprint: str = "",
) -> int:
    meta, tensors = _read_state(run_dir, "--resume")
    saved_data = meta.get("dataset_fingerprint") or dataset_fingerprint  # older states did not record it
    if saved_data != dataset_fingerprint:
        raise UsageError(
            f"--resume: the saved run trained on dataset {saved_data[:12]}, but {config.data} now holds "
            f"{dataset_fingerprint[:12]} (collected again?); start afresh without --resume"
        )
    if int(meta["step"]) > config.steps:
        raise UsageError(
            f"--steps: the saved run is already at step {meta['step']}, past --steps {config.steps}"
        )
    saved, current = dict(meta["config"]), config_dict(config)
    # An option added after the run was saved did not exist then: the run had its default.
    defaults = config_dict(TrainConfig())
    if isinstance(saved.get("encoder"), dict):
        saved["encoder"] = {**EncoderConfig().to_dict(), **saved["encoder"]}
    differs = {
        k for k in current if k not in RESUME_FREE_FIELDS and saved.get(k, defaults.get(k)) != current[k]
    }
    for fields in SCHEDULES:
        if all(_idle_until(int(meta["step"]), cfg, defaults, *fields[:2]) for cfg in (saved, current)):
            differs -= set(fields)
    if differs:
        raise UsageError(
            f"--resume: options differ from the saved run in {sorted(differs)}; pass the same ones"
        )
    if int(meta.get("world_size", 1)) != world_size:
        raise UsageError(
            f"--nproc: the saved run trained on {meta.get('world_size', 1)} processes, this one has {world_size}"
        )
    method.load_state_dict({k[6:]: v for k, v in tensors.items() if k.startswith("model.")})
    state: dict[int, dict[str, Any]] = defaultdict(dict)
    for key, value in tensors.items():
        if key.startswith("optim."):
            _, idx, name = key.split(".", 2)
            state[int(idx)][name] = value
    for idx, entry in meta["optim_scalars"].items():
        state[int(idx)].update(entry)
    optimizer.load_state_dict({"state": dict(state), "param_groups": meta["param_groups"]})
    method.load_schedule_state(meta.get("schedule", {}))
    torch.set_rng_state(tensors["rng.torch"])
    if "rng.cuda" in tensors and torch.cuda.is_available():
        torch.cuda.set_rng_state(tensors["rng.cuda"])
    rng.bit_generator.state = meta["numpy_rng"]
    return int(meta["step"])


def load_weights(run_dir: Path, method: Method) -> int:
    """`--init-from`: another run's weights into `method` (nothing else); returns the step they were saved at.

    The architecture must match exactly; options that change no parameter shape (horizon, lr, batch
    size, planner settings) may differ, which is what a curriculum or a fine-tuning run wants.
    """
    meta, tensors = _read_state(run_dir, "--init-from")
    weights = {k[6:]: v for k, v in tensors.items() if k.startswith("model.")}
    own = method.state_dict()
    missing, extra = sorted(set(own) - set(weights)), sorted(set(weights) - set(own))
    shapes = sorted(k for k in set(own) & set(weights) if own[k].shape != weights[k].shape)
    if missing or extra or shapes:
        what = "; ".join(
            f"{label}: {', '.join(keys[:4])}{' ...' if len(keys) > 4 else ''}"
            for label, keys in (("missing", missing), ("unexpected", extra), ("other shape", shapes))
            if keys
        )
        saved = meta.get("config", {})
        raise UsageError(
            f"--init-from: {run_dir} holds another architecture (method {saved.get('method')!r}, "
            f"encoder {saved.get('encoder')}): {what}"
        )
    method.load_state_dict(weights)
    return int(meta.get("step", 0))
