"""`dpn train` configuration: option groups, the flat `TrainConfig` they make, presets, and its JSON form.

The options are declared once, in groups: the job (`RunOptions`), what every method trains with
(`TrainingOptions`), each method's own (`DPNOptions`, `InverseOptions`, `VAEOptions`,
`TemporalOptions`) and validation, logs and checkpoints (`ValidationOptions`). `TrainConfig` is
all of them in one flat frozen dataclass: what the methods read, and what a run records
(`config_dict`: state.json, the manifest's training_config). trainer/cli.py turns the groups into
`dpn train`'s flags, a method's own only under that method.

A preset is a file, trainer/presets/<name>.toml: its values, and per method what differs for it.
docs/method.md, "Presets", says which numbers come from the paper and which from our measurements.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import tomllib
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, get_args

import tyro

from metric.encoder import EncoderConfig
from metric.reward import EXPORT_TRANSFORM, RewardTransform

PlanInit = Literal["posterior", "prior", "zero"]
MethodName = Literal["dpn", "inverse", "vae", "pixel", "temporal"]
PresetName = Literal["paper", "cpu", "manipulation", "tiny"]
# The one spelling of the method names: trainer.methods registers these, `dpn experiment` imports them.
METHOD_NAMES: tuple[MethodName, ...] = get_args(MethodName)
PRESET_NAMES: tuple[PresetName, ...] = get_args(PresetName)
PRESET_DIR = Path(__file__).parent / "presets"


class UsageError(Exception):
    """Bad input to `dpn train`: printed as one line, exit code 2."""


@dataclass(frozen=True)
class RunOptions:
    """The job: what to train on, where it goes, how it runs."""

    data: Path | None = None
    """Dataset folder written by `dpn collect` (required)."""
    method: MethodName = "dpn"
    """Which metric to learn (its own options: `dpn train --method M --help`)."""
    preset: PresetName = "cpu"
    """Defaults to start from (trainer/presets/<name>.toml): paper (the paper's numbers), cpu (our measured winner on reacher), manipulation (cpu with DPN's step-count term: pusher, rope), tiny (tests)."""
    steps: int = 6000
    """Total optimiser steps (with --resume: the total to reach, counting the steps already done)."""
    repo: Path = Path("models")
    """Model repository the trained encoder is exported to."""
    name: str | None = None
    """Model name in the repository (default: the method's name)."""
    out: Path | None = None
    """Run folder for logs and the training state (default: runs/<name>)."""
    seed: int = 0
    """Seeds the initial weights and the segment sampling."""
    split_seed: int = 0
    """Seeds the train/validation split by episode (kept apart from --seed so every seed holds out the same episodes)."""
    resume: bool = False
    """Continue from the training state in the run folder."""
    init_from: Path | None = None
    """Start from the weights of another run folder's training state (fresh optimiser, step 0): curricula, fine-tuning."""
    device: str = "auto"
    """auto (CUDA when available, else CPU), cpu or cuda."""
    threads: int = 0
    """torch CPU threads per process (0: torch's default; with several processes, the cores shared among them)."""
    nproc: int = 1
    """Local processes to train on with DistributedDataParallel (1: no DDP; under torchrun leave it at 1)."""


@dataclass(frozen=True)
class TrainingOptions:
    """What every method trains with."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """Encoder architecture (the image size follows the dataset; point weights are set at export)."""
    horizon: int = 1
    """Actions per training segment T (the segment is o_t, a_t..a_{t+T-1}, o_{t+T})."""
    batch_size: int = 32
    """Segments per optimiser step."""
    lr: float = 1e-3
    """Adam learning rate (the paper: 5e-4)."""
    grad_clip: float = 0.0
    """Clip the global gradient norm of the outer update (0: off)."""
    huber_delta: float = 0.85
    """Huber delta of the served reward, DPN's planning loss and the temporal TD loss (the paper: 0.85)."""
    reward_transform: RewardTransform = EXPORT_TRANSFORM
    """The reward the exported version serves by default: neg-distance (-d) or paper (-exp(d)); docs/service.md."""


@dataclass(frozen=True)
class DPNOptions:
    """The planner, the latent dynamics g, the inference net q and the action decoder h (--method dpn)."""

    hidden: int = 128
    """Hidden units of the latent dynamics g (the paper: 128)."""
    small_hidden: int = 16
    """Hidden units of the inference net q(z|a) and the action decoder h (the paper: 16)."""
    mlp_activation: Literal["relu", "silu", "tanh"] = "relu"
    """Nonlinearity of the MLPs g, q and h."""
    residual_dynamics: bool = False
    """g predicts x_{t+1} - x_t instead of x_{t+1} (the paper: False)."""
    dynamics_init_scale: float = 0.1
    """With residual_dynamics: scale of g's last-layer init, so g starts close to x_hat = x."""
    latent_action_dim: int = 0
    """Size of the latent action z per step; 0: the dataset's action dim (a smaller z cannot carry
    independent random actions, so a fixed 2 left 5 of a 7-joint arm's dims undecodable)."""
    beta: float = 0.5
    """Weight of KL(q(z|a) || N(0, I)) (the paper: 0.5)."""
    decoder_std: float = 1.0
    """Fixed std of the Gaussian action decoder (the paper: 1; below sqrt(Var(a)/beta) q can smuggle the action)."""
    log_std_min: float = -5.0
    """Lower clamp on q's log-std (as the authors' code does)."""
    log_std_max: float = 2.0
    """Upper clamp on q's log-std."""
    n_plan_steps: int = 20
    """Gradient-descent steps of the planner n_p (the paper: 20)."""
    alpha_init: float = 0.25
    """Initial learned step size alpha_i of every planner step (the paper: 0.05)."""
    learn_alpha: bool = True
    """Train the step sizes alpha_i (the paper: True); off, each keeps its start (alpha_init, or --init-from's)."""
    planner_grad_clip: float = 25.0
    """Clip each segment's planner gradient dL_plan/dz' to this L2 norm (0: off; the paper: off)."""
    plan_init: PlanInit = "zero"
    """Planner start z'^(0): posterior (z ~ q(z|a), the paper), prior (z ~ N(0, I)) or zero."""
    join_state: bool = False
    """g also sees the joint state at the segment's start (as the authors' code joins it to the latent)."""
    state_dim: tyro.conf.Suppress[int] = 0
    """Size of that joint state (set from the dataset when join_state is on: not a flag)."""
    plan_points: int = 0
    """Feature points of the goal the planner's loss sees per training segment, drawn at random (0: all; the paper)."""
    plan_points_from: int = 0
    """Training step from which `plan_points` applies; all points before it (0: from the start)."""
    plan_points_gate: float = 0.0
    """Start `plan_points` at the first validation from `plan_points_from` on with action MSE / floor <= this in every dim (0: no gate)."""
    point_motion_power: float = 0.0
    """Export each feature point weighted by (its mean motion per step over training episodes / the largest)^this (0: unweighted; the paper)."""
    point_noise: float = 0.0
    """Std of Gaussian noise added to every feature-point coordinate of both frames in training, not validation (0: off; the paper)."""
    temporal_weight: float = 0.0
    """Weight of a step-count term: the temporal method's TD loss on a linear head over the feature points, then the served latent (0: off; the paper; docs/method.md)."""


@dataclass(frozen=True)
class InverseOptions:
    """The inverse model and its forward-consistency loss (--method inverse)."""

    hidden: int = 128
    """Hidden units of the inverse and forward models."""
    inverse_forward_weight: float = 0.1
    """Weight of the forward-consistency loss (Pathak et al.)."""
    point_motion_power: float = 0.0
    """Export each feature point weighted by (its mean motion per step over training episodes / the largest)^this (0: unweighted)."""


@dataclass(frozen=True)
class VAEOptions:
    """The VAE baseline (--method vae)."""

    vae_beta: float = 1.0
    """Weight of the VAE's KL term."""


@dataclass(frozen=True)
class TemporalOptions:
    """The temporal distance, a goal-conditioned TD value (--method temporal; docs/temporal.md)."""

    temporal_expectile: float = 0.95
    """Expectile tau of the TD loss (0.5: the behaviour's value; toward 1: the shortest path; HILP: 0.95)."""
    temporal_discount: float = 0.99
    """Discount gamma; the trained d of a goal k steps away is (1 - gamma^k) / (1 - gamma)."""
    temporal_future_goals: float = 0.625
    """Fraction of goals drawn from the same episode's later frames, the rest at random (HILP: 0.625)."""
    temporal_target_ema: float = 0.02
    """Polyak rate of the target encoder that forms the TD targets (HILP: 0.005, too slow for our step budgets)."""
    temporal_head_dim: int = 32
    """Linear head on the feature points, the served latent (0: the points; HILP's latent: 32)."""


@dataclass(frozen=True)
class ValidationOptions:
    """Validation, logs and the training state."""

    val_fraction: float = 0.1
    """Fraction of episodes held out for validation."""
    val_every: int = 500
    """Validate every this many steps (and at the end)."""
    val_segments: int = 512
    """Fixed held-out segments each validation evaluates."""
    log_every: int = 50
    """Write training scalars every this many steps."""
    save_every: int = 1000
    """Write the training state every this many steps (and at the end)."""
    floor_warn_fraction: float = 0.5
    """Warn when, past this fraction of the steps, validation action MSE is above 0.9 x the mean-action floor."""
    fail_fast_fraction: float = 0.0
    """Stop, state saved, exit 3, when past this fraction of the steps (and step 1000) validation action MSE is above 0.9 x the floor in every dim (0: off)."""


# Listed last-first: a dataclass orders the fields of its bases from the last base to the first.
@dataclass(frozen=True)
class TrainConfig(
    ValidationOptions, TemporalOptions, InverseOptions, VAEOptions, DPNOptions, TrainingOptions, RunOptions
):
    """One training job: every option of every group (the class defaults mean what a record made
    before an option existed did)."""


# Each method's own options; a method absent takes none. The fields of the other methods' groups
# keep their preset values, so every run records every field.
METHOD_OPTIONS: dict[MethodName, tuple[type, ...]] = {
    # DPN's step-count term (--temporal-weight) is the temporal method's loss, with its options.
    "dpn": (DPNOptions, TemporalOptions),
    "inverse": (InverseOptions,),
    "vae": (VAEOptions,),
    "temporal": (TemporalOptions,),
}


def option_names(group: type) -> set[str]:
    return {f.name for f in dataclasses.fields(group)}


def config_dict(config: TrainConfig) -> dict[str, Any]:
    """The flat JSON form a run records (state.json, the manifest's training_config): one key per field."""
    data = dataclasses.asdict(config)
    data["encoder"] = config.encoder.to_dict()
    return json.loads(json.dumps(data, default=str))


def _typed(name: str, hint: Any, value: Any) -> Any:
    """A JSON or TOML value as the field's type: paths as Path, ints as floats where floats go, Literals checked."""
    literal = typing.get_origin(hint) is Literal
    if value is None:
        return None
    if hint is Path or (not literal and Path in get_args(hint)):
        return Path(value)
    if literal and value not in get_args(hint):
        raise UsageError(f"{name}: {value!r} is not one of {', '.join(map(str, get_args(hint)))}")
    if hint is float and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def _replace(base: TrainConfig, values: Mapping[str, Any]) -> TrainConfig:
    """`base` with `values` (config_dict's keys, the encoder's a table of its own) typed and checked."""
    hints = typing.get_type_hints(TrainConfig)
    unknown = sorted(set(values) - set(hints))
    if unknown:
        raise UsageError(f"{unknown[0]}: not a training option (unknown keys: {', '.join(unknown)})")
    typed = {k: _typed(k, hints[k], v) for k, v in values.items() if k != "encoder"}
    if "encoder" in values:
        try:
            typed["encoder"] = EncoderConfig.from_dict({**base.encoder.to_dict(), **values["encoder"]})
        except (TypeError, ValueError) as exc:
            raise UsageError(f"encoder: {exc}") from exc
    return dataclasses.replace(base, **typed)


def _merged(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """`base` with `over`'s values, tables merged key by key."""
    out = dict(base)
    for key, value in over.items():
        out[key] = (
            _merged(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
        )
    return out


@functools.cache
def preset_file(preset: str) -> dict[str, Any]:
    """trainer/presets/<preset>.toml as read: its values, and under `method` each method's overrides;
    a file with `base = "NAME"` holds only what differs from that preset."""
    if preset not in PRESET_NAMES:
        raise UsageError(f"--preset: unknown preset {preset!r} (choose from {', '.join(PRESET_NAMES)})")
    with open(PRESET_DIR / f"{preset}.toml", "rb") as fh:
        values = tomllib.load(fh)
    base = values.pop("base", None)
    return values if base is None else _merged(preset_file(str(base)), values)


def preset_config(preset: str, method: str = "dpn") -> TrainConfig:
    """The defaults of `dpn train --preset PRESET --method METHOD`: the preset file's values, then its
    `[method.METHOD]` table's."""
    if method not in METHOD_NAMES:
        raise UsageError(f"--method: unknown method {method!r} (choose from {', '.join(METHOD_NAMES)})")
    values = dict(preset_file(preset))
    overrides = dict(values.pop("method", {}).get(method, {}))
    if "encoder" in overrides:
        overrides["encoder"] = {**values.get("encoder", {}), **overrides["encoder"]}
    base = TrainConfig(preset=typing.cast(PresetName, preset), method=typing.cast(MethodName, method))
    return _replace(base, {**values, **overrides})


def config_from_dict(data: Mapping[str, Any]) -> TrainConfig:
    """The inverse of `config_dict`; a key left out takes its value from the preset and method named."""
    base = preset_config(str(data.get("preset", "cpu")), str(data.get("method", "dpn")))
    return _replace(base, data)


def write_config(path: Path, config: TrainConfig) -> None:
    """A training job as the JSON file `dpn train --config FILE` runs."""
    Path(path).write_text(json.dumps(config_dict(config), indent=1) + "\n")


def read_config(path: Path) -> TrainConfig:
    """The job in a `write_config` file (or one written by hand: keys left out follow its preset)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise UsageError(f"--config: cannot read {path} ({exc})") from exc
    if not isinstance(data, dict):
        raise UsageError(f"--config: {path} holds no JSON object")
    return config_from_dict(data)


PRESETS: dict[str, TrainConfig] = {name: preset_config(name) for name in PRESET_NAMES}
