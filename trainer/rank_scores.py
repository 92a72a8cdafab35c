"""How well a metric ranks states: Spearman correlation of its distances with true distance.

The pieces `dpn eval-metric` (trainer/evaluate.py) and the ablation scripts share: held-out frames,
the pair sets every metric is scored on, metric and true distance functions, the three Spearman
columns (random pairs, to goal frames, local pairs), the two progress columns, and the untrained
control encoder.

The progress columns look at what an RL reward hands the policy: for each goal frame and every
one-step transition of the held-out episodes, the change of the metric's distance to the goal
against the change of the true distance (docs/results.md, "Which offline measure predicts RL"):

    progress         Spearman of the two changes: does a step that brings the truth closer bring the
                     metric closer, whatever else moves? (scale-free)
    progress signal  cov(change of metric, change of truth) / std(change of truth): the part of the
                     per-step change of -distance (the neg-distance reward) that true progress
                     explains, in reward units. SAC's entropy bonus starts at about one unit per
                     step, so a reward whose signal is far below that is slow to learn from.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import NamedTuple

import numpy as np
import torch
from scipy.stats import spearmanr
from torch import nn

from metric.checkpoint import LoadedModel
from metric.encoder import EncoderConfig, build_encoder
from metric.reward import HUBER_DELTA, Reduction, distance


class EvalError(Exception):
    """Bad input to eval-metric; the message names the argument or file."""


DistanceFn = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""Distances between frames given by two equal-length arrays of frame indices."""


class MetricModel(NamedTuple):
    """An encoder and how its reward reduces latent differences: all a distance needs."""

    encoder: nn.Module
    huber_delta: float = HUBER_DELTA
    reward_reduction: Reduction = "sum"

    @classmethod
    def from_loaded(cls, loaded: LoadedModel) -> MetricModel:
        m = loaded.manifest
        return cls(loaded.encoder, m.huber_delta, m.reward_reduction)


class EvalFrames(NamedTuple):
    """All frames of the held-out episodes, flattened episode-major: frame i = (episode[i], step[i])."""

    images: np.ndarray  # uint8 [N,S,S,3]
    true_pos: np.ndarray  # float32 [N,K,2]
    episode: np.ndarray  # int [N], dataset episode index
    step: np.ndarray  # int [N]
    frames_per_episode: int


class PairSets(NamedTuple):
    """Frame indices every metric is scored on, drawn once so that all rows see the same pairs."""

    pairs: tuple[np.ndarray, np.ndarray]
    goals: np.ndarray  # [G]
    local: tuple[np.ndarray, np.ndarray]
    steps: tuple[np.ndarray, np.ndarray]  # every one-step transition (frame, next frame)


def eval_frames(episodes: Mapping[str, np.ndarray], indices: np.ndarray) -> EvalFrames:
    images = episodes["images"][indices]
    e, t1 = images.shape[:2]
    return EvalFrames(
        images=images.reshape(e * t1, *images.shape[2:]),
        true_pos=episodes["true_pos"][indices].reshape(e * t1, *episodes["true_pos"].shape[2:]),
        episode=np.repeat(np.asarray(indices), t1),
        step=np.tile(np.arange(t1), e),
        frames_per_episode=t1,
    )


def sample_pair_sets(frames: EvalFrames, n_pairs: int, n_goals: int, rng: np.random.Generator) -> PairSets:
    n, t1 = len(frames.images), frames.frames_per_episode
    if n < 2 or t1 < 2:
        raise EvalError(f"held-out set too small: {n} frames, {t1} per episode")
    # One stream per set: asking for more goals leaves the pairs as they were.
    pair_rng, goal_rng, local_rng = rng.spawn(3)
    a = pair_rng.integers(n, size=n_pairs)
    b = (a + pair_rng.integers(1, n, size=n_pairs)) % n  # never a frame with itself
    goals = goal_rng.choice(n, size=min(n_goals, n), replace=False)
    gap = local_rng.integers(1, min(3, t1 - 1) + 1, size=n_pairs)
    episode = local_rng.integers(n // t1, size=n_pairs)
    start = local_rng.integers(0, t1 - gap)
    first = episode * t1 + start
    before = np.flatnonzero(frames.step < t1 - 1)
    return PairSets((a, b), goals, (first, first + gap), (before, before + 1))


def true_distance(pos_a: np.ndarray, pos_b: np.ndarray) -> np.ndarray:
    """Euclidean distance between corresponding true points [..., K, 2], averaged over the K points."""
    return np.linalg.norm(pos_a - pos_b, axis=-1).mean(axis=-1)


def true_distance_fn(frames: EvalFrames) -> DistanceFn:
    return lambda a, b: true_distance(frames.true_pos[a], frames.true_pos[b])


@torch.no_grad()
def embed(encoder: nn.Module, images: np.ndarray, batch_size: int = 256, device: str = "cpu") -> torch.Tensor:
    """Embeddings [N, D] on the CPU of uint8 frames [N, S, S, 3], in batches."""
    encoder.eval().to(device)
    out = [
        encoder(torch.from_numpy(np.ascontiguousarray(images[i : i + batch_size])).to(device)).float().cpu()
        for i in range(0, len(images), batch_size)
    ]
    return torch.cat(out)


def metric_distance_fn(
    model: MetricModel, images: np.ndarray, batch_size: int = 256, device: str = "cpu"
) -> DistanceFn:
    emb = embed(model.encoder, images, batch_size, device)

    def dist(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        ia, ib = torch.from_numpy(np.asarray(a)), torch.from_numpy(np.asarray(b))
        return distance(emb[ia], emb[ib], model.huber_delta, model.reward_reduction).numpy()

    return dist


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rho; NaN when either side is constant (a collapsed metric ranks nothing)."""
    if np.ptp(x) == 0 or np.ptp(y) == 0:
        return math.nan
    return float(spearmanr(x, y).statistic)


def progress_signal(metric_change: np.ndarray, true_change: np.ndarray) -> float:
    """cov(metric change, true change) / std(true change); NaN when the truth never changes."""
    spread = float(np.std(true_change))
    if spread == 0:
        return math.nan
    return float(
        np.mean((metric_change - metric_change.mean()) * (true_change - true_change.mean())) / spread
    )


def spearman_scores(metric: DistanceFn, truth: DistanceFn, n_frames: int, sets: PairSets) -> dict[str, float]:
    """The Spearman columns (and the spread over goals) and the progress columns of one metric."""
    per_goal, progress, signal = [], [], []
    everyone = np.arange(n_frames)
    first, second = sets.steps
    for g in sets.goals:
        goal = np.full_like(everyone, g)
        m, t = metric(everyone, goal), truth(everyone, goal)
        others = everyone != g
        per_goal.append(spearman(m[others], t[others]))
        # Changes of the distances to the goal along each transition: what a -distance reward hands SAC.
        dm, dt = m[second] - m[first], t[second] - t[first]
        progress.append(spearman(dm, dt))
        signal.append(progress_signal(dm, dt))
    return {
        "pairs": spearman(metric(*sets.pairs), truth(*sets.pairs)),
        "goals": float(np.mean(per_goal)),
        "goals_std": float(np.std(per_goal)),
        "local": spearman(metric(*sets.local), truth(*sets.local)),
        "progress": _nanmean(progress),
        "progress_signal": _nanmean(signal),
    }


def _nanmean(values: list[float]) -> float:
    finite = [v for v in values if not math.isnan(v)]
    return float(np.mean(finite)) if finite else math.nan


def spearman_table(
    models: Mapping[str, MetricModel],
    episodes: Mapping[str, np.ndarray],
    indices: np.ndarray,
    n_pairs: int = 2000,
    n_goals: int = 5,
    seed: int = 0,
    batch_size: int = 256,
    device: str = "cpu",
) -> dict[str, dict[str, float]]:
    """Spearman scores of every model on the frames of episodes `indices`, all on the same pairs."""
    frames = eval_frames(episodes, indices)
    sets = sample_pair_sets(frames, n_pairs, n_goals, np.random.default_rng(seed))
    truth = true_distance_fn(frames)
    return {
        label: spearman_scores(
            metric_distance_fn(m, frames.images, batch_size, device), truth, len(frames.images), sets
        )
        for label, m in models.items()
    }


def control_model(config: EncoderConfig, seed: int, huber_delta: float = HUBER_DELTA) -> MetricModel:
    """An untrained encoder of `config`'s architecture with seeded random weights."""
    generator_state = torch.random.get_rng_state()
    torch.manual_seed(seed)
    encoder = build_encoder(config).eval()
    torch.random.set_rng_state(generator_state)
    return MetricModel(encoder, huber_delta, "sum")
