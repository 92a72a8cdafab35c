"""Serve the feature points that move most: per-point weights fitted on training episodes, no labels.

A trained DPN latent on the reacher is a linear code of the arm (docs/ablations/latent_shape.md):
each feature point follows some point of it, and between two poses no point of a 2-link arm moves
farther than the elbow or the fingertip, the fingertip most often (docs/ablations/point_norms.md).
Weighting each point by (its mean displacement per step / the largest one)^power makes the served
distance lean on the points that move most per action, the end effector's, with nothing but the
training images (docs/ablations/motion_weights.md). The weights live in the exported encoder
(`EncoderConfig.point_weights`); training itself never sees them.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from torch import nn

from metric.encoder import ConvSoftArgmaxEncoder, EncoderConfig
from trainer.rank_scores import embed

FIT_EPISODES = 400
"""Training episodes whose steps measure each point's motion (all of them when there are fewer)."""


def fit_episodes(images: np.ndarray, train_idx: np.ndarray) -> np.ndarray:
    """Frames [E, T+1, S, S, 3] of up to FIT_EPISODES training episodes, the same ones for a dataset."""
    n = min(FIT_EPISODES, len(train_idx))
    return images[np.sort(np.random.default_rng(0).choice(train_idx, n, replace=False))]


@torch.no_grad()
def motion_weights(
    encoder: nn.Module, episodes: np.ndarray, power: float, batch_size: int = 256
) -> torch.Tensor:
    """Per feature point, (its mean displacement between consecutive frames / the largest) ** power,
    times one factor that keeps the points' summed squared motion per step what it was unweighted.

    The weights move the latent's motion onto the points that move most; the factor keeps how much
    it moves in all, so the reward's scale stays: SAC on a reward 9x smaller ended 3x farther from
    the goal (docs/results.md).
    """
    n_episodes, length = episodes.shape[:2]
    if length < 2:
        raise ValueError(f"episodes of {length} frame: the feature points have no step to move in")
    device = str(next(encoder.parameters()).device)  # a model trained on a GPU is weighted there
    was_training = encoder.training
    points = embed(encoder, episodes.reshape(-1, *episodes.shape[2:]), batch_size, device).double()
    encoder.train(was_training)
    points = points.view(n_episodes, length, -1, 2)
    motion = (points[:, 1:] - points[:, :-1]).norm(dim=-1).mean(dim=(0, 1))
    if not torch.isfinite(motion).all() or motion.max() <= 0:
        raise ValueError("the feature points do not move over the training episodes: no motion to weight by")
    # A point that never moves gets a tiny weight, never 0: every weight stays a positive float32.
    weights = (motion / motion.max()).pow(power).clamp_min(1e-12)
    return (weights * ((motion**2).sum() / ((weights * motion) ** 2).sum()).sqrt()).float()


def weighted_encoder(
    encoder: nn.Module, config: EncoderConfig, weights: torch.Tensor
) -> tuple[ConvSoftArgmaxEncoder, EncoderConfig]:
    """A copy of `encoder` whose output points are scaled by `weights` [C], and its config."""
    if not isinstance(encoder, ConvSoftArgmaxEncoder) or not config.feature_points:
        raise ValueError("point weights need a latent of feature points (conv_softargmax, head_dim 0)")
    weighted_config = dataclasses.replace(config, point_weights=True)
    out = ConvSoftArgmaxEncoder(weighted_config)
    state = {k: v for k, v in copy.deepcopy(encoder.state_dict()).items() if k != "point_weights"}
    out.load_state_dict({**state, "point_weights": weights.to(torch.float32).cpu()})
    return out.to(next(encoder.parameters()).device), weighted_config
