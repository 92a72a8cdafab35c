"""`dpn train`'s flags: the shared options once, each method's own only under `--method` that method.

    dpn train --data data/reacher48 --method vae --vae-beta 2          # VAE's own option
    dpn train --method vae --help                                      # shared options + VAE's group
    dpn train --config job.json --seed 3                               # a job file, one flag changed

The flags are trainer.config's option groups, laid out by tyro: the job and training options at the
top level, `--encoder.*` as its own group, validation and the method's options as groups whose flags
keep their plain names (`--beta`, `--n-plan-steps`, `--vae-beta`). `--method` and `--preset` are read
from argv before tyro runs (`_flag`), as they decide which flags exist and what their defaults are.
A method's flag given for another method, or a field the trainer fills in itself, is refused in one
line.
"""

from __future__ import annotations

import dataclasses
import inspect
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

import torch
import tyro

from metric.encoder import EncoderConfig
from trainer.config import (
    METHOD_NAMES,
    METHOD_OPTIONS,
    PRESET_NAMES,
    DPNOptions,
    InverseOptions,
    MethodName,
    RunOptions,
    TemporalOptions,
    TrainConfig,
    TrainingOptions,
    UsageError,
    VAEOptions,
    ValidationOptions,
    option_names,
    preset_config,
    read_config,
)
from trainer.run_state import STATE_JSON


@dataclass(frozen=True)
class EncoderOptions(EncoderConfig):
    """The encoder's flags: its architecture, less what the trainer sets."""

    image_size: tyro.conf.Suppress[int] = 64
    """Follows the dataset (not a flag)."""
    point_weights: tyro.conf.Suppress[bool] = False
    """Set at export by --point-motion-power (not a flag)."""


@dataclass(frozen=True)
class Args(TrainingOptions, RunOptions):
    """Train a goal metric on a random-interaction dataset and export its encoder to the model repository.
    The options of a method are listed by `dpn train --method METHOD --help`. A data check runs first
    (sim/data_check.py); `--force` trains on a dataset it finds showing no action."""

    config: Path | None = None
    """A JSON job file (trainer.config.write_config) to run instead of a preset; flags beside it override it."""
    encoder: Annotated[EncoderConfig, tyro.conf.arg(constructor=EncoderOptions)] = field(
        default_factory=EncoderConfig
    )
    """Encoder architecture (the image size follows the dataset; point weights are set at export)."""
    validation: Annotated[ValidationOptions, tyro.conf.OmitArgPrefixes] = field(
        default_factory=ValidationOptions
    )
    """Validation, logs and the training state."""


@dataclass(frozen=True)
class DPNArgs(Args):
    dpn: Annotated[DPNOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=DPNOptions)
    """DPN: the planner, the latent dynamics g, the inference net q and the action decoder h."""
    temporal: Annotated[TemporalOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=TemporalOptions)
    """DPN's step-count term (with --temporal-weight > 0): the temporal method's TD loss and its head."""


@dataclass(frozen=True)
class InverseArgs(Args):
    inverse: Annotated[InverseOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=InverseOptions)
    """The inverse model and its forward-consistency loss."""


@dataclass(frozen=True)
class VAEArgs(Args):
    vae: Annotated[VAEOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=VAEOptions)
    """The VAE baseline."""


@dataclass(frozen=True)
class TemporalArgs(Args):
    temporal: Annotated[TemporalOptions, tyro.conf.OmitArgPrefixes] = field(default_factory=TemporalOptions)
    """The temporal distance, a goal-conditioned TD value (docs/temporal.md)."""


ARGS: dict[MethodName, type[Args]] = {
    "dpn": DPNArgs,
    "inverse": InverseArgs,
    "vae": VAEArgs,
    "pixel": Args,
    "temporal": TemporalArgs,
}
# Fields the trainer fills in: no flags; given anyway, the line that says who sets them.
NOT_FLAGS = {
    "state-dim": "set from the dataset when --join-state is on",
    "encoder.image-size": "the image size follows the dataset",
    "encoder.point-weights": "set at export by --point-motion-power",
}


def _flag(argv: list[str], name: str, default: str) -> str:
    """The value of `--name V` or `--name=V` in argv (the last one wins, as in tyro)."""
    value = default
    for i, arg in enumerate(argv):
        if arg == name and i + 1 < len(argv):
            value = argv[i + 1]
        elif arg.startswith(name + "="):
            value = arg.split("=", 1)[1]
    return value


def _groups(cls: type[Args]) -> dict[str, type]:
    """The fields of `cls` that hold an option group (validation, the method's), by name."""
    hints = typing.get_type_hints(cls)
    kinds = (ValidationOptions, *(g for groups in METHOD_OPTIONS.values() for g in groups))
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if hints[f.name] in kinds}


def to_args(config: TrainConfig) -> Args:
    """`config` as the flags of its method (the defaults tyro shows and starts from)."""
    cls = ARGS[config.method]
    groups = _groups(cls)
    flat = {n for f in (RunOptions, TrainingOptions) for n in option_names(f)}
    values: dict[str, Any] = {n: getattr(config, n) for n in flat}
    for name, group in groups.items():
        values[name] = group(**{n: getattr(config, n) for n in option_names(group)})
    return cls(**values)


def from_args(args: Args, base: TrainConfig) -> TrainConfig:
    """The flags as a config; the options of other methods keep `base`'s values."""
    values: dict[str, Any] = {}
    groups = _groups(type(args))
    for f in dataclasses.fields(args):
        value = getattr(args, f.name)
        if f.name in groups:
            values.update({n: getattr(value, n) for n in option_names(type(value))})
        elif f.name == "encoder":
            values["encoder"] = EncoderConfig.from_dict(value.to_dict())  # EncoderOptions -> the plain one
        elif f.name != "config":
            values[f.name] = value
    return dataclasses.replace(base, **values)


def _refuse_foreign_flags(argv: list[str], method: str) -> None:
    """A field the trainer fills in, or another method's option, given as a flag: one line."""
    names = {m: {n for group in groups for n in option_names(group)} for m, groups in METHOD_OPTIONS.items()}
    own = names.get(typing.cast(MethodName, method), set())
    owners: dict[str, list[str]] = {}
    for other, theirs in names.items():
        for name in theirs - own:
            owners.setdefault(name.replace("_", "-"), []).append(other)
    for arg in argv:
        if not arg.startswith("--"):
            continue
        flag = arg[2:].split("=", 1)[0].replace("_", "-")
        bare = flag[3:] if flag.startswith("no-") else flag.replace("encoder.no-", "encoder.", 1)  # a bool's
        if bare in NOT_FLAGS:
            raise UsageError(f"--{bare}: not a flag ({NOT_FLAGS[bare]})")
        if bare in owners:
            methods = "|".join(owners[bare])
            raise UsageError(f"--{flag}: an option of --method {methods}, not of --method {method}")


def parse_config(argv: list[str]) -> TrainConfig:
    """`dpn train` argv as a config: `--config FILE` (a `write_config` file) or the preset gives the defaults."""
    file = _flag(argv, "--config", "")
    base = read_config(Path(file)) if file else None
    preset = _flag(argv, "--preset", base.preset if base else "cpu")
    method = _flag(argv, "--method", base.method if base else "dpn")
    if method not in METHOD_NAMES:
        raise UsageError(f"--method: unknown method {method!r} (choose from {', '.join(METHOD_NAMES)})")
    if base is None:
        base = preset_config(preset, method)
    elif preset != base.preset:
        raise UsageError("--preset: the --config file holds its preset's values already; edit the file")
    else:  # --method beside --config: the file's values, for that method
        base = dataclasses.replace(base, method=typing.cast(MethodName, method))
    _refuse_foreign_flags(argv, method)
    cls = ARGS[base.method]
    args = tyro.cli(
        cls,
        default=to_args(base),
        args=argv,
        prog="dpn train",
        description=inspect.cleandoc(Args.__doc__ or ""),
    )
    return from_args(args, base)


_AT_LEAST_ONE = (
    "steps",
    "nproc",
    "batch_size",
    "horizon",
    "val_every",
    "log_every",
    "save_every",
    "val_segments",
)
_NOT_NEGATIVE = ("plan_points", "plan_points_from", "plan_points_gate", "point_noise", "point_motion_power")


def check_config(config: TrainConfig) -> None:
    """What tyro's types cannot say about the flags: one UsageError naming the first bad one."""
    if config.data is None:
        raise UsageError("--data: required (a dataset folder written by `dpn collect`)")
    if not Path(config.data).is_dir():
        raise UsageError(f"--data: {config.data} is not a folder")
    if config.method not in METHOD_NAMES:
        raise UsageError(
            f"--method: unknown method {config.method!r} (choose from {', '.join(METHOD_NAMES)})"
        )
    if config.preset not in PRESET_NAMES:
        raise UsageError(
            f"--preset: unknown preset {config.preset!r} (choose from {', '.join(PRESET_NAMES)})"
        )
    for name in _AT_LEAST_ONE:
        if getattr(config, name) < 1:
            raise UsageError(f"--{name.replace('_', '-')}: must be >= 1, got {getattr(config, name)}")
    for name in _NOT_NEGATIVE:
        if getattr(config, name) < 0:
            raise UsageError(f"--{name.replace('_', '-')}: must be >= 0, got {getattr(config, name)}")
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
    if not 0.0 <= config.fail_fast_fraction <= 1.0:
        raise UsageError(f"--fail-fast-fraction: must be in [0, 1] (0: off), got {config.fail_fast_fraction}")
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
