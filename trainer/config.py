"""`dpn train` configuration: one dataclass, three presets, every field overridable from the CLI.

`--preset` picks the defaults (`paper`, `cpu`, `tiny`); any other flag then overrides one field of
that preset, e.g. `dpn train --preset cpu --n-plan-steps 10 --encoder.channels 16 16 16 16`.
`docs/method.md` says which numbers come from the paper and which from our measurements.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from metric.encoder import EncoderConfig
from metric.reward import EXPORT_TRANSFORM, RewardTransform

PlanInit = Literal["posterior", "prior", "zero"]


@dataclass(frozen=True)
class TrainConfig:
    """Train a goal metric on a random-interaction dataset and export its encoder to the model repository."""

    data: Path | None = None
    """Dataset folder written by `dpn collect` (required)."""
    method: str = "dpn"
    """Which metric to learn: dpn, inverse, vae, pixel or temporal."""
    preset: str = "cpu"
    """Defaults to start from: paper (the paper's numbers), cpu (our measured winner), tiny (tests)."""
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

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    """Encoder architecture (image_size always follows the dataset)."""
    horizon: int = 1
    """Actions per training segment T (the segment is o_t, a_t..a_{t+T-1}, o_{t+T})."""
    batch_size: int = 32
    """Segments per optimiser step."""
    lr: float = 1e-3
    """Adam learning rate (the paper: 5e-4)."""
    grad_clip: float = 0.0
    """Clip the global gradient norm of the outer update (0: off)."""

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
    latent_action_dim: int = 2
    """Size of the latent action z per step."""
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
    state_dim: int = 0
    """Size of that joint state (set from the dataset when join_state is on)."""
    huber_delta: float = 0.85
    """Huber delta of the planning loss and of the served reward (the paper: 0.85)."""
    plan_points: int = 0
    """Feature points of the goal the planner's loss sees per training segment, drawn at random (0: all; the paper)."""
    plan_points_from: int = 0
    """Training step from which `plan_points` applies; all points before it (0: from the start)."""
    plan_points_gate: float = 0.0
    """Start `plan_points` at the first validation from `plan_points_from` on with action MSE / floor <= this in every dim (0: no gate)."""
    point_motion_power: float = 0.0
    """Export each feature point weighted by (its mean motion per step over training episodes / the largest)^this (0: unweighted; the paper)."""
    reward_transform: RewardTransform = EXPORT_TRANSFORM
    """The reward the exported version serves by default: neg-distance (-d) or paper (-exp(d)); docs/service.md."""
    point_noise: float = 0.0
    """Std of Gaussian noise added to every feature-point coordinate of both frames in training, not validation (0: off; the paper)."""

    vae_beta: float = 1.0
    """VAE baseline: weight of its KL term."""
    inverse_forward_weight: float = 0.1
    """Inverse-model baseline: weight of the forward-consistency loss (Pathak et al.)."""
    temporal_expectile: float = 0.95
    """Temporal distance: expectile tau of its TD loss (0.5: the behaviour's value; toward 1: the shortest path; HILP: 0.95)."""
    temporal_discount: float = 0.99
    """Temporal distance: discount gamma; the trained d of a goal k steps away is (1 - gamma^k) / (1 - gamma)."""
    temporal_future_goals: float = 0.625
    """Temporal distance: fraction of goals drawn from the same episode's later frames, the rest at random (HILP: 0.625)."""
    temporal_target_ema: float = 0.02
    """Temporal distance: Polyak rate of the target encoder that forms the TD targets (HILP: 0.005, too slow for our step budgets)."""
    temporal_head_dim: int = 32
    """Temporal distance: linear head on the feature points, the served latent (0: the points; HILP's latent: 32)."""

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


_PAPER = TrainConfig(
    preset="paper",
    steps=20000,
    encoder=EncoderConfig(
        channels=(64, 64, 64, 64),
        strides=(1, 1, 1, 1),
        norm="none",
        activation="relu",
        sharpness=1.0,
    ),
    horizon=5,
    lr=5e-4,
    beta=0.5,
    decoder_std=1.0,
    n_plan_steps=20,
    alpha_init=0.05,
    planner_grad_clip=0.0,
    plan_init="posterior",
)

# plan_points 8 once both joints are learned: more points on the fingertip, at no cost to the
# arm's pose or the action loss (docs/method.md, findings 21-23). The outer clip at the gradient
# norm's median (~1) is what lets every seed learn both joints; it slows them, hence 10,000 steps
# (finding 24). The exported points are weighted by their motion per step to the 4th power, which
# makes the served distance the end effector's (finding 28: powers 4-16 rank alike on training
# episodes; 4 keeps more points in the reward, and SAC ended closer with it than with 8).
_CPU = TrainConfig(
    preset="cpu",
    steps=10000,
    grad_clip=1.0,
    encoder=EncoderConfig(
        channels=(32, 32, 32, 32), strides=(2, 2, 1, 1), norm="layer", activation="silu", sharpness=10.0
    ),
    horizon=1,
    batch_size=32,
    lr=1e-3,
    residual_dynamics=True,
    join_state=True,
    n_plan_steps=20,
    alpha_init=0.25,
    planner_grad_clip=25.0,
    plan_init="zero",
    plan_points=8,
    plan_points_gate=0.05,
    point_motion_power=4.0,
)

# 1,500 steps: at 600 the first joint was learned by 2 of 4 seeds, at 1,500 by 4 of 4 (~60 CPU s, issue 4).
_TINY = dataclasses.replace(
    _CPU,
    preset="tiny",
    steps=1500,
    grad_clip=0.0,  # the clip slows learning, and 1,500 steps have none to spare
    plan_points=0,  # its gate would not open in 1,500 steps: off, so tests set plan_points themselves
    plan_points_gate=0.0,
    point_motion_power=0.0,  # a regression test of learning: it checks the trained points themselves
    val_every=500,
    val_segments=128,
    log_every=20,
    save_every=500,
)

PRESETS: dict[str, TrainConfig] = {"paper": _PAPER, "cpu": _CPU, "tiny": _TINY}
METHOD_NAMES = ("dpn", "inverse", "vae", "pixel", "temporal")

# The presets are DPN's. The baselines keep what they were measured with (docs/results.md): the
# `cpu` preset's steps and clip from before DPN's clip, which was tested on DPN alone, and unweighted
# points (the motion weights lift DPN's latent, a code of the arm, not the inverse model's: finding 28).
BASELINE_OVERRIDES: dict[str, dict[str, Any]] = {
    "cpu": {"steps": 8000, "grad_clip": 0.0, "point_motion_power": 0.0},
}


# The temporal distance keeps the baselines' `cpu` settings but its steps: 4,000 is what its
# reacher row was measured with, on a budget that shared two cores (docs/method.md, "Temporal distance").
TEMPORAL_OVERRIDES: dict[str, dict[str, Any]] = {"cpu": {"steps": 4000}}


def preset_config(preset: str, method: str = "dpn") -> TrainConfig:
    """The defaults of `dpn train --preset PRESET --method METHOD`."""
    overrides = BASELINE_OVERRIDES.get(preset, {}) if method != "dpn" else {}
    if method == "temporal":
        overrides = {**overrides, **TEMPORAL_OVERRIDES.get(preset, {})}
    return dataclasses.replace(PRESETS[preset], **overrides)
