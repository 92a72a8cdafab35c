"""The DPN distance and the rewards served from it.

    distance  d(o, g) = L_delta(f(o) - f(g))      (the Huber loss summed over latent dims)
    reward    r = -d          "neg-distance": the served default of models exported today
              r = -exp(d)     "paper": the paper's reward (Yu et al. 2019, section 4)

Each model's manifest names its transform (`Manifest.reward_transform`), so a pinned version always
returns the same numbers; a request may ask for the other one. Why -d by default (docs/service.md,
"The served reward"): with 64 feature-point coordinates DPN's distances between reacher frames run
~5-13, so -exp(d) spans -1e2..-6e5 per step and SAC learned nothing from it.
"""

from __future__ import annotations

from typing import Literal, get_args

import torch

HUBER_DELTA = 0.85  # the paper's delta, from UPN
# exp() of a float32 overflows past ~88; rewards are capped well before that so SAC never sees -inf.
MAX_EXPONENT = 50.0

Reduction = Literal["sum", "mean"]
RewardTransform = Literal["neg-distance", "paper"]
REWARD_TRANSFORMS: tuple[RewardTransform, ...] = get_args(RewardTransform)
# What `save_version` writes into a new manifest unless told otherwise. A manifest without the
# field predates it and was served with the paper's reward, which it keeps (Manifest's default).
EXPORT_TRANSFORM: RewardTransform = "neg-distance"


def huber(x: torch.Tensor, delta: float = HUBER_DELTA) -> torch.Tensor:
    """Elementwise d_DPN(x, delta): x^2/2 inside |x| <= delta, linear outside."""
    ax = x.abs()
    return torch.where(ax <= delta, 0.5 * x * x, delta * ax - 0.5 * delta * delta)


def distance(
    emb_obs: torch.Tensor, emb_goal: torch.Tensor, delta: float = HUBER_DELTA, reduction: Reduction = "sum"
) -> torch.Tensor:
    """Huber distance per row between embeddings [N, D] and a goal [D] or [N, D]."""
    d = huber(emb_obs - emb_goal, delta)
    # The paper sums over dimensions; "mean" exists for the pixel baseline, whose 12k-dim sum would
    # saturate the exponential for every frame.
    return d.sum(dim=-1) if reduction == "sum" else d.mean(dim=-1)


def reward_from_distance(dist: torch.Tensor, transform: RewardTransform = "paper") -> torch.Tensor:
    """The reward of each distance under `transform` (see the module docstring)."""
    if transform == "neg-distance":
        return -dist
    if transform == "paper":
        return -torch.exp(dist.clamp(max=MAX_EXPONENT))
    raise ValueError(f"reward transform must be one of {', '.join(REWARD_TRANSFORMS)}, got {transform!r}")


def reward(
    emb_obs: torch.Tensor,
    emb_goal: torch.Tensor,
    delta: float = HUBER_DELTA,
    reduction: Reduction = "sum",
    transform: RewardTransform = "paper",
) -> torch.Tensor:
    return reward_from_distance(distance(emb_obs, emb_goal, delta, reduction), transform)
