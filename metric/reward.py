"""The DPN reward: r(o, g) = -exp(L_delta(f(o) - f(g))), with L_delta the Huber loss summed over latent dims."""

from __future__ import annotations

from typing import Literal

import torch

HUBER_DELTA = 0.85  # the paper's delta, from UPN
# exp() of a float32 overflows past ~88; rewards are capped well before that so SAC never sees -inf.
MAX_EXPONENT = 50.0

Reduction = Literal["sum", "mean"]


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


def reward_from_distance(dist: torch.Tensor) -> torch.Tensor:
    return -torch.exp(dist.clamp(max=MAX_EXPONENT))


def reward(
    emb_obs: torch.Tensor, emb_goal: torch.Tensor, delta: float = HUBER_DELTA, reduction: Reduction = "sum"
) -> torch.Tensor:
    return reward_from_distance(distance(emb_obs, emb_goal, delta, reduction))
