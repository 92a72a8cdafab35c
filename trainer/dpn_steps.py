"""DPN's step-count term (`--temporal-weight`; docs/method.md, "A step-count term for manipulation").

DPN's objective asks the feature points for whatever recovers the action from two frames. On the
pusher and the rope that is the end effector alone, and training moves every point onto it
(docs/ablations/manipulation.md). The term adds the temporal method's TD loss (trainer/temporal.py)
on a linear head over the same points: the served distance then counts the steps between frames,
and an object, which takes many steps to move, weighs in it by construction. The planner still
plans on the points; the head, not the points, is the served latent.
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

from torch import Tensor, nn

from metric.encoder import EncoderConfig
from trainer.methods import Batch, MethodUnavailable
from trainer.temporal import check_temporal_options, frozen_copy, polyak, step_count_checks, step_count_terms

if TYPE_CHECKING:
    from trainer.config import TrainConfig


def served_encoder_config(config: TrainConfig, horizon: int) -> EncoderConfig:
    """The encoder DPN trains and exports: the preset's, or with the term its points under a linear head."""
    if config.temporal_weight < 0:
        raise MethodUnavailable(f"dpn: --temporal-weight {config.temporal_weight} must be >= 0")
    if config.temporal_weight == 0:
        return config.encoder
    check_temporal_options(config, "dpn")  # the term is the temporal method's loss, with its options
    for ok, why in (
        (horizon == 1, f"learns from single steps (--horizon 1), got --horizon {horizon}"),
        (config.encoder.feature_points, "needs feature points (conv_softargmax, head_dim 0)"),
        (
            config.point_motion_power == 0,
            "serves a head, which point weights cannot scale: --point-motion-power 0",
        ),
    ):
        if not ok:
            raise MethodUnavailable(f"dpn: --temporal-weight {why}")
    return dataclasses.replace(config.encoder, head_dim=config.temporal_head_dim)


class StepCountTerm(nn.Module):
    """The TD loss of V(o, g) = -d(f(o), f(g)) with its own target encoder (an EMA copy of f)."""

    def __init__(self, config: TrainConfig, encoder: nn.Module) -> None:
        super().__init__()
        self.target = frozen_copy(encoder)
        self.delta = float(config.huber_delta)
        self.gamma = float(config.temporal_discount)
        self.tau = float(config.temporal_expectile)
        self.ema = float(config.temporal_target_ema)
        self.future_fraction = float(config.temporal_future_goals)

    def loss(self, encoder: nn.Module, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        loss, _, logs = step_count_terms(encoder, self.target, batch, self.delta, self.gamma, self.tau)
        return loss, {f"steps_{k}": v for k, v in logs.items()}

    def validate(self, encoder: nn.Module, batch: Batch) -> dict[str, float]:
        _, d, logs = step_count_terms(encoder, self.target, batch, self.delta, self.gamma, self.tau)
        return {f"steps_{k}": v for k, v in {**logs, **step_count_checks(d, batch)}.items()}

    def update_target(self, encoder: nn.Module) -> None:
        polyak(self.target, encoder, self.ema)
