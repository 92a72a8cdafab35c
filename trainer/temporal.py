"""Temporal distance: an encoder whose served distance counts the steps from o to g (docs/temporal.md).

The value of reaching g from o is V(o, g) = -d(f(o), f(g)), with d the served distance itself
(`metric.reward.distance`: the Huber loss summed over latent dims, the manifest's delta), so what
the service returns is what was trained; nothing is folded in at export. V is fitted by an
IQL-style expectile TD loss with hindsight goals (Hilbert representations, Park et al. 2024):

    q   = -1 + gamma * V_bar(o_{t+1}, g)        (V_bar: an EMA copy of f; V(g, g) = 0 by construction)
    adv = q - V_bar(o_t, g)
    L   = |tau - 1[adv < 0]| * (q - V(o_t, g))^2

With tau > 0.5 the fit leans to the best of the returns seen from o_t, so on random-action data V
approaches the shortest-path value -(1 - gamma^k) / (1 - gamma), not the random walk's hitting
time. Goals are a later frame of the same episode (`temporal_future_goals` of them) or a frame of a
random training episode. Episodes are short (reacher: 10 steps), so only the random goals teach
distances longer than one episode: their TD targets chain through states that several episodes
share (TD stitching). What no action changes within an episode (the reacher's block) makes every
goal from another episode unreachable, so d ranks such content above everything else
(docs/ablations/temporal.md, "Reacher against DPN": it wins with the block fixed, as in an RL task, and loses
across episodes).
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Mapping
from typing import Any, NamedTuple

import numpy as np
import torch
from torch import Tensor

from metric.encoder import EncoderConfig, build_encoder
from metric.reward import distance
from trainer.methods import Batch, Method, MethodUnavailable


class GoalSegment(NamedTuple):
    """One step `(o_t, a_t, o_{t+1})` with a hindsight goal; `trainer.methods.to_batch` reads it like a Segment."""

    obs_start: np.ndarray  # uint8 [B,S,S,3]
    actions: np.ndarray  # float32 [B,1,A]
    obs_end: np.ndarray  # uint8 [B,S,S,3]
    state_start: np.ndarray  # float32 [B,D]
    state_end: np.ndarray  # float32 [B,D]
    goal: np.ndarray  # uint8 [B,S,S,3]
    goal_steps: np.ndarray  # int64 [B]: steps from o_t to the goal in its episode; -1 for a random goal


class GoalSampler:
    """Steps of the given episodes, each with a future frame of its episode or a random frame as goal."""

    def __init__(
        self, episodes: Mapping[str, np.ndarray], indices: np.ndarray, future_fraction: float
    ) -> None:
        if len(indices) == 0:
            raise ValueError("no episodes to sample from")
        self.episodes = episodes
        self.indices = np.asarray(indices)
        self.length = int(episodes["actions"].shape[1])
        self.future_fraction = future_fraction

    def sample(self, batch: int, rng: np.random.Generator) -> GoalSegment:
        ep = self.indices[rng.integers(len(self.indices), size=batch)]
        t = rng.integers(self.length, size=batch)
        # Uniform over the frames after o_t (HILP's trajectory goals); o_t itself teaches nothing,
        # since d(f(g), f(g)) = 0 holds for any f.
        future = t + 1 + (rng.random(batch) * (self.length - t)).astype(np.int64)
        is_future = rng.random(batch) < self.future_fraction
        goal_ep = np.where(is_future, ep, self.indices[rng.integers(len(self.indices), size=batch)])
        goal_t = np.where(is_future, future, rng.integers(self.length + 1, size=batch))
        e = self.episodes
        return GoalSegment(
            obs_start=e["images"][ep, t],
            actions=e["actions"][ep, t][:, None],
            obs_end=e["images"][ep, t + 1],
            state_start=e["states"][ep, t],
            state_end=e["states"][ep, t + 1],
            goal=e["images"][goal_ep, goal_t],
            goal_steps=np.where(is_future, future - t, -1).astype(np.int64),
        )


def _ranks(x: Tensor) -> Tensor:
    return x.argsort().argsort().to(torch.float64)


def spearman(a: Tensor, b: Tensor) -> float:
    """Spearman rank correlation (ties broken by order: the step counts here are integers)."""
    ra, rb = _ranks(a), _ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()).clamp_min(1e-12))


def polyak(target: torch.nn.Module, encoder: torch.nn.Module, rate: float) -> None:
    """Move the target encoder's weights `rate` of the way to the encoder's."""
    with torch.no_grad():
        for p_bar, p in zip(target.parameters(), encoder.parameters(), strict=True):
            p_bar.lerp_(p, rate)


def frozen_copy(encoder: torch.nn.Module) -> torch.nn.Module:
    target = copy.deepcopy(encoder)
    for p in target.parameters():
        p.requires_grad_(False)
    return target


def check_temporal_options(cfg: Any, method: str) -> None:
    """MethodUnavailable (one usage line from `dpn train`) naming the first `--temporal-*` option out of range."""
    for flag, value, ok in (
        ("--temporal-expectile", cfg.temporal_expectile, 0.0 < cfg.temporal_expectile < 1.0),
        ("--temporal-discount", cfg.temporal_discount, 0.0 < cfg.temporal_discount < 1.0),
        ("--temporal-future-goals", cfg.temporal_future_goals, 0.0 <= cfg.temporal_future_goals <= 1.0),
        ("--temporal-target-ema", cfg.temporal_target_ema, 0.0 < cfg.temporal_target_ema <= 1.0),
        ("--temporal-head-dim", cfg.temporal_head_dim, cfg.temporal_head_dim >= 0),
    ):
        if not ok:
            raise MethodUnavailable(f"{method}: {flag} {value} is out of range")


def step_count_terms(
    encoder: torch.nn.Module, target: torch.nn.Module, batch: Batch, delta: float, gamma: float, tau: float
) -> tuple[Tensor, Tensor, dict[str, float]]:
    """The expectile TD loss of V(o, g) = -d(f(o), f(g)) on a batch with goals; also d and the logged terms.

    Used by `--method temporal` and by DPN's step-count term (`--temporal-weight`).
    """
    if batch.goal is None:
        raise ValueError("the step-count loss needs batches with goals (GoalSampler's)")
    with torch.no_grad():
        emb = target(torch.cat([batch.obs_start, batch.obs_end, batch.goal]))
        x, x_next, x_goal = emb.chunk(3)
        q = -1.0 + gamma * -distance(x_next, x_goal, delta, "sum")
        adv = q - -distance(x, x_goal, delta, "sum")
    both = encoder(torch.cat([batch.obs_start, batch.goal]))
    v = -distance(both[: len(batch.obs_start)], both[len(batch.obs_start) :], delta, "sum")
    weight = torch.where(adv >= 0, tau, 1.0 - tau)
    loss = (weight * (q - v).pow(2)).mean()
    logs = {"loss": loss.item(), "v_mean": v.mean().item(), "adv_pos": (adv >= 0).float().mean().item()}
    return loss, -v.detach(), logs


def step_count_checks(d: Tensor, batch: Batch) -> dict[str, float]:
    """What validation logs of the distance d to the batch's goals: its rank of in-episode offsets, its means."""
    assert batch.goal_steps is not None
    logs: dict[str, float] = {}
    future = batch.goal_steps > 0
    if int(future.sum()) > 2:
        # Within-episode steps upper-bound the true distance; how well d ranks them is the readable check.
        logs["future_goal_spearman"] = spearman(d[future], batch.goal_steps[future].double())
        logs["d_future"] = d[future].mean().item()
    if int((~future).sum()) > 0:
        logs["d_random"] = d[~future].mean().item()
    return logs


class TemporalDistance(Method):
    """f trained so that the served distance d(f(o), f(g)) tracks the steps from o to g."""

    reward_reduction = "sum"
    trainable = True

    def __init__(self, cfg: Any, action_dim: int, horizon: int) -> None:
        super().__init__()
        if horizon != 1:
            raise MethodUnavailable(
                f"temporal learns from single steps (--horizon 1), got --horizon {horizon}"
            )
        check_temporal_options(cfg, "temporal")
        base: EncoderConfig = cfg.encoder
        if base.kind != "conv_softargmax":
            raise MethodUnavailable(f"temporal needs a conv_softargmax encoder, got kind {base.kind!r}")
        # Feature points lie in [-1, 1]: 64 of them cap d near 86, and far goals need d ~ 1/(1-gamma).
        # A linear head unbounds the latent; 0 keeps the points themselves (an ablation).
        self.encoder_config = dataclasses.replace(base, head_dim=int(cfg.temporal_head_dim))
        self.encoder = build_encoder(self.encoder_config)
        self.target = frozen_copy(self.encoder)
        self.delta = float(cfg.huber_delta)
        self.gamma = float(cfg.temporal_discount)
        self.tau = float(cfg.temporal_expectile)
        self.ema = float(cfg.temporal_target_ema)
        self.future_fraction = float(cfg.temporal_future_goals)

    def segment_sampler(
        self, episodes: Mapping[str, np.ndarray], indices: np.ndarray, horizon: int
    ) -> GoalSampler:
        """trainer.train's hook: this method's batches carry goals (`GoalSegment`)."""
        return GoalSampler(episodes, indices, self.future_fraction)

    def set_step(self, step: int) -> None:
        # Polyak update before each step but the first; equal to updating after each optimiser step.
        if step > 0:
            polyak(self.target, self.encoder, self.ema)

    def _terms(self, batch: Batch) -> tuple[Tensor, Tensor, dict[str, float]]:
        return step_count_terms(self.encoder, self.target, batch, self.delta, self.gamma, self.tau)

    def loss(self, batch: Batch) -> tuple[Tensor, dict[str, float]]:
        loss, _, logs = self._terms(batch)
        return loss, logs

    @torch.no_grad()
    def validate(self, batch: Batch) -> dict[str, float]:
        _, d, logs = self._terms(batch)
        return {**logs, **step_count_checks(d, batch)}
