"""The interface every trainable metric implements, and the registry `dpn train --method` picks from.

A method owns an `encoder` built with `metric.encoder.build_encoder(encoder_config)`; that encoder
alone is exported, so whatever else the method trains (dynamics, decoders) stays in the run folder.

Validation keys named `action_mse_d<i>` are also logged divided by the mean-action floor of action
dimension i (Var(a_i) over the training data), so every method that predicts actions is judged
against the model that ignores the images.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import TYPE_CHECKING, NamedTuple, Protocol, cast

import numpy as np
import torch
from torch import Tensor, nn

from metric.encoder import EncoderConfig
from trainer.config import METHOD_NAMES, MethodName

if TYPE_CHECKING:
    from trainer.config import TrainConfig


class Batch(NamedTuple):
    """One batch of segments on the training device."""

    obs_start: Tensor  # uint8 [B,S,S,3]
    actions: Tensor  # float32 [B,H,A]
    obs_end: Tensor  # uint8 [B,S,S,3]
    state_start: Tensor  # float32 [B,D]
    state_end: Tensor  # float32 [B,D]
    # Only a sampler that draws goals fills these (trainer.temporal.GoalSegment); the others leave None.
    goal: Tensor | None = None  # uint8 [B,S,S,3]
    goal_steps: Tensor | None = None  # int64 [B]


class SegmentLike(Protocol):
    """What `to_batch` reads: a `sim.dataset.Segment`, or a method's own (trainer.temporal.GoalSegment)."""

    @property
    def obs_start(self) -> np.ndarray: ...
    @property
    def actions(self) -> np.ndarray: ...
    @property
    def obs_end(self) -> np.ndarray: ...
    @property
    def state_start(self) -> np.ndarray: ...
    @property
    def state_end(self) -> np.ndarray: ...


def to_batch(segment: SegmentLike, device: torch.device | str) -> Batch:
    def put(array: np.ndarray) -> Tensor:
        return torch.from_numpy(np.ascontiguousarray(array)).to(device, non_blocking=True)

    goal, goal_steps = getattr(segment, "goal", None), getattr(segment, "goal_steps", None)
    return Batch(
        obs_start=put(segment.obs_start),
        actions=put(segment.actions.astype(np.float32, copy=False)),
        obs_end=put(segment.obs_end),
        state_start=put(segment.state_start.astype(np.float32, copy=False)),
        state_end=put(segment.state_end.astype(np.float32, copy=False)),
        goal=None if goal is None else put(goal),
        goal_steps=None if goal_steps is None else put(goal_steps),
    )


class Method(nn.Module):
    """A metric learner: `loss` drives training, `validate` measures it on held-out segments."""

    encoder: nn.Module
    encoder_config: EncoderConfig
    reward_reduction: str = "sum"
    trainable: bool = True

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        """Scalar loss to minimise, and the terms to log."""
        raise NotImplementedError

    def validate(self, batch: Batch) -> dict[str, float]:
        """Held-out metrics; called under torch.no_grad() (a method that needs grads enables them itself)."""
        raise NotImplementedError

    def set_step(self, step: int) -> None:
        """Told the index of the training step about to run, for a loss that follows a schedule (default: none)."""

    def after_validation(self, step: int, metrics: dict[str, float]) -> str | None:
        """Told each validation's metrics (with the `_over_floor` keys), e.g. to open a gated schedule; a line to log."""
        return None

    def schedule_state(self) -> dict[str, int]:
        """What of the schedule `--resume` must restore (JSON, kept in state.json; default: nothing)."""
        return {}

    def load_schedule_state(self, state: dict[str, int]) -> None:
        """Restore `schedule_state` on `--resume` (not on `--init-from`: its schedule starts afresh)."""

    # A method whose batches need more than length-H windows (goals, say) defines
    # `segment_sampler(episodes, indices, horizon)`, returning an object with `sample(batch, rng)`;
    # trainer.train then draws training and validation batches from it instead of a SegmentSampler.


MethodFactory = Callable[["TrainConfig", int, int], Method]


class MethodUnavailable(Exception):
    """A registered method whose implementation is not importable (yet)."""


def _dpn(config: TrainConfig, action_dim: int, horizon: int) -> Method:
    from trainer.dpn import DPN

    return DPN(config, action_dim, horizon)


def _from_baselines(attr: str) -> MethodFactory:
    def build(config: TrainConfig, action_dim: int, horizon: int) -> Method:
        try:
            module = importlib.import_module("trainer.baselines")
        except ModuleNotFoundError as exc:
            if exc.name != "trainer.baselines":
                raise
            raise MethodUnavailable(
                f"method {attr!r} not available: trainer/baselines.py does not exist yet"
            ) from exc
        factory = getattr(module, "METHODS", {}).get(attr) or getattr(module, f"build_{attr}", None)
        if factory is None:
            raise MethodUnavailable(f"method {attr!r} not available: trainer.baselines defines no {attr!r}")
        method: Method = factory(config, action_dim, horizon)
        return method

    return build


def _temporal(config: TrainConfig, action_dim: int, horizon: int) -> Method:
    from trainer.temporal import TemporalDistance

    return TemporalDistance(config, action_dim, horizon)


# Keyed by trainer.config's MethodName, where the names are spelt: mypy refuses a key spelt otherwise.
METHODS: dict[MethodName, MethodFactory] = {
    "dpn": _dpn,
    "inverse": _from_baselines("inverse"),
    "vae": _from_baselines("vae"),
    "pixel": _from_baselines("pixel"),
    "temporal": _temporal,
}


def build_method(name: str, config: TrainConfig, action_dim: int, horizon: int) -> Method:
    if name not in METHOD_NAMES:
        raise MethodUnavailable(f"unknown method {name!r} (choose from {', '.join(METHODS)})")
    return METHODS[cast(MethodName, name)](config, action_dim, horizon)
