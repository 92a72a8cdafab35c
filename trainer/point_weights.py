"""Serve the feature points that move most: per-point weights fitted on training frames, no labels.

A trained DPN latent on the reacher is a linear code of the arm (docs/method.md, finding 25): each
feature point follows some point of it, and no point of a 2-link arm moves farther than the
fingertip, which sweeps the widest ring. Weighting each point by (its spread / the largest
spread)^power makes the served distance lean on the points that move most over the data, the end
effector's, with nothing but the training images (finding 28). The weights live in the exported
encoder (`EncoderConfig.point_weights`); training itself never sees them.
"""

from __future__ import annotations

import copy
import dataclasses

import numpy as np
import torch
from torch import nn

from metric.encoder import ConvSoftArgmaxEncoder, EncoderConfig

FIT_EPISODES = 400
"""Training episodes whose frames measure the spread (all of them when there are fewer)."""


def fit_frames(images: np.ndarray, train_idx: np.ndarray) -> np.ndarray:
    """The frames [N, S, S, 3] of up to FIT_EPISODES training episodes, the same ones for a dataset."""
    n = min(FIT_EPISODES, len(train_idx))
    chosen = np.sort(np.random.default_rng(0).choice(train_idx, n, replace=False))
    return images[chosen].reshape(-1, *images.shape[2:])


@torch.no_grad()
def spread_weights(
    encoder: nn.Module, frames: np.ndarray, power: float, batch_size: int = 256
) -> torch.Tensor:
    """Per feature point, (RMS distance from its mean position / the largest one) ** power, in (0, 1]."""
    if len(frames) < 2:
        raise ValueError(f"{len(frames)} frame: the feature points do not move, no spread to weight by")
    was_training = encoder.training
    encoder.eval()
    points = torch.cat(
        [
            encoder(torch.from_numpy(frames[i : i + batch_size])).double()
            for i in range(0, len(frames), batch_size)
        ]
    )
    encoder.train(was_training)
    spread = points.view(len(points), -1, 2).var(dim=0).sum(dim=-1).sqrt()
    if not torch.isfinite(spread).all() or spread.max() <= 0:
        raise ValueError("the feature points do not move over the training frames: no spread to weight by")
    # A point that never moves gets a tiny weight, never 0: every weight stays a positive float32.
    return (spread / spread.max()).pow(power).clamp_min(1e-12).float()


def weighted_encoder(
    encoder: nn.Module, config: EncoderConfig, weights: torch.Tensor
) -> tuple[ConvSoftArgmaxEncoder, EncoderConfig]:
    """A copy of `encoder` whose output points are scaled by `weights` [C], and its config."""
    if not isinstance(encoder, ConvSoftArgmaxEncoder) or config.head_dim:
        raise ValueError("point weights need a latent of feature points (conv_softargmax, head_dim 0)")
    weighted_config = dataclasses.replace(config, point_weights=True)
    out = ConvSoftArgmaxEncoder(weighted_config)
    state = {k: v for k, v in copy.deepcopy(encoder.state_dict()).items() if k != "point_weights"}
    out.load_state_dict({**state, "point_weights": weights.to(torch.float32).cpu()})
    return out.to(next(encoder.parameters()).device), weighted_config
