"""Does a dataset show its actions? A check in seconds, before an hour of training finds out.

What it measures, on up to `MAX_EPISODES` episodes (numpy only, so `dpn collect` and `dpn train` run
it without torch):

* per-step pixel change: the mean absolute difference of consecutive frames (0..255) and the
  fraction of pixels whose value changes by more than `CHANGED_LEVEL` in some channel;
* how far the moving things move: per episode, the pixels that differ from the episode's median
  frame (its background) are the moving blobs; the step-to-step shift of their centroid, in pixels;
* whether actions can be read from frame pairs at all: a ridge regression from random ReLU features
  of the downsampled pair (o_t, o_{t+1} - o_t, and that step's change from the one before) to a_t,
  fitted on some episodes and scored (R^2 per action dim) on others. DPN must recover a_t from the
  pair (its validation action MSE is exactly this), so an action this cheap probe cannot see at all,
  in frames that barely move, is one a training run does not learn.

The verdict per action dim is 'ok', 'weak' or 'none' by the probe's R^2; the dataset's is 'none' only
when every dim is and the frames barely move (thresholds below, measured on our datasets and on the
gym Pusher dataset that did not learn: docs/data.md, "Checking a dataset before training").
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

MAX_EPISODES = 400  # enough for a stable R^2 (~3,000 training pairs), few enough for a few seconds
CHANGED_LEVEL = 8  # a channel changing by more than this (of 255) is a changed pixel, not render noise
PROBE_SIDE = 12  # frames are area-averaged to PROBE_SIDE x PROBE_SIDE before the probe
PROBE_FEATURES = 1024  # random ReLU features of the pair, at most (half the training pairs if fewer)
PROBE_RIDGES = (0.01, 0.1, 1.0, 10.0)  # ridge penalties tried, as shares of the features' mean variance
HOLDOUT = 0.25  # share of the episodes the probe is scored on
# Fewer training pairs than this and 1,024 features fit noise (R^2 < 0 on anything): no verdict.
MIN_PROBE_PAIRS = 1000
# R^2 of the probe per action dim, measured (docs/data.md): pusher48 0.41/0.28, rope48 0.47/0.47,
# reacher48 0.25 (shoulder) / -0.01 (elbow: a torque on the light distal link, which DPN learns last
# and with the joint state's help), gym-pusher48 (7 dims, nothing learned in 10,000 steps) -0.00..0.02.
# 'ok' is below every dim a pixel-only probe sees in our envs; 'weak' above the gym dims' best.
R2_OK = 0.15
R2_WEAK = 0.05
# The probe has little power on a small dataset (200 episodes of 32 px reacher or pusher: R^2 < 0.05 in
# both dims, though both learn), so 'none' overall also needs frames that barely move: gym-pusher48
# 0.43/255 and 0.66 px per step; our datasets >= 1.05/255 and >= 0.96 px at any size tried.
LITTLE_CHANGE = 0.7
LITTLE_MOTION_PX = 1.0


@dataclass
class CheckReport:
    """What the check measured and what it makes of it."""

    episodes: int
    length: int
    image_size: int
    action_repeat: int
    mean_abs_diff: float
    """Mean |o_{t+1} - o_t| over pixels and channels, 0..255."""
    changed_fraction: float
    """Share of pixels that change by more than CHANGED_LEVEL in some channel, per step."""
    displacement: float
    """Median step-to-step shift of the moving pixels' centroid, in pixels."""
    r2: list[float]
    """The probe's held-out R^2 per action dim."""
    joint_speeds: bool = False
    """Whether the actions are joint speeds already (`dpn collect --control joint-velocity`)."""
    verdicts: list[str] = field(default_factory=list)
    advice: list[str] = field(default_factory=list)

    @property
    def verdict(self) -> str:
        """'ok' if every dim is; 'none' if none shows and the frames barely move; 'unmeasured' if too
        few pairs; else 'weak'."""
        if "?" in self.verdicts:
            return "unmeasured"
        if all(v == "ok" for v in self.verdicts):
            return "ok"
        return "none" if all(v == "none" for v in self.verdicts) and self.little_motion else "weak"

    @property
    def little_motion(self) -> bool:
        """Whether the frames barely change from step to step (both measures below their bars)."""
        return self.mean_abs_diff < LITTLE_CHANGE and self.displacement < LITTLE_MOTION_PX

    def lines(self) -> list[str]:
        if self.verdict == "unmeasured":
            probe = (
                f"data check: too few episodes for the action probe ({self.episodes}; it needs "
                f"~{MIN_PROBE_PAIRS / (1 - HOLDOUT):.0f} steps in all): no verdict"
            )
            return [self._motion_line(), probe]
        dims = ", ".join(
            f"d{i} {r:.2f} {v}" for i, (r, v) in enumerate(zip(self.r2, self.verdicts, strict=True))
        )
        head = [
            self._motion_line(),
            f"data check: actions from frame pairs, held-out R^2 per dim: {dims} -> {self.verdict}",
        ]
        return head + [f"data check: advice: {a}" for a in self.advice]

    def _motion_line(self) -> str:
        return (
            f"data check ({self.episodes} episodes of {self.length} steps, {self.image_size} px, "
            f"action repeat {self.action_repeat}): per step {self.mean_abs_diff:.2f}/255 mean pixel change, "
            f"{100 * self.changed_fraction:.2f}% of pixels change, "
            f"moving blobs shift {self.displacement:.2f} px"
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "episodes": self.episodes, "mean_abs_diff": round(self.mean_abs_diff, 4),
            "changed_fraction": round(self.changed_fraction, 5), "displacement": round(self.displacement, 3),
            "r2": [round(r, 4) for r in self.r2], "verdicts": self.verdicts, "verdict": self.verdict,
        }  # fmt: skip


def load_sample(
    path: Path, max_episodes: int = MAX_EPISODES
) -> tuple[dict[str, Any], np.ndarray, np.ndarray]:
    """The manifest, and images and actions of the first episodes (random episodes: any are as good)."""
    from sim.dataset import Dataset

    dataset = Dataset.open(path, verify=False)  # training verifies; the check only reads
    images, actions, count = [], [], 0
    for _, arrays in dataset._iter_shards():
        take = max_episodes - count
        images.append(arrays["images"][:take])
        actions.append(arrays["actions"][:take])
        count += len(images[-1])
        if count >= max_episodes:
            break
    return dataset.manifest, np.concatenate(images), np.concatenate(actions)


def _pixel_stats(images: np.ndarray) -> tuple[float, float, float]:
    """(mean |diff|, changed fraction, median centroid shift) of uint8 [E, T+1, S, S, C] frames."""
    frames = images.astype(np.int16)
    diff = np.abs(frames[:, 1:] - frames[:, :-1])
    mean_abs = float(diff.mean())
    changed = float((diff.max(axis=-1) > CHANGED_LEVEL).mean())
    background = np.median(frames, axis=1, keepdims=True)  # what stays put over an episode
    moving = (np.abs(frames - background).max(axis=-1) > CHANGED_LEVEL).astype(np.float32)  # [E,T+1,S,S]
    side = images.shape[2]
    grid = np.arange(side, dtype=np.float32)
    mass = moving.sum(axis=(2, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        cy = (moving.sum(axis=3) * grid).sum(axis=2) / mass
        cx = (moving.sum(axis=2) * grid).sum(axis=2) / mass
    shift = np.hypot(np.diff(cy, axis=1), np.diff(cx, axis=1))
    shift = shift[np.isfinite(shift)]
    return mean_abs, changed, float(np.median(shift)) if shift.size else 0.0


def _downsample(images: np.ndarray, side: int | None = None) -> np.ndarray:
    """Grey frames area-averaged to side x side: [E, T+1, side*side] floats in [0, 1]."""
    side = PROBE_SIDE if side is None else side
    grey = images.mean(axis=-1, dtype=np.float32) / 255.0
    size = grey.shape[-1]
    block = max(1, size // side)
    cut = block * (size // block)
    grey = grey[..., :cut, :cut]
    n = cut // block
    small = grey.reshape(*grey.shape[:2], n, block, n, block).mean(axis=(3, 5))
    return small.reshape(*grey.shape[:2], n * n)


def _features(x: np.ndarray, weights: np.ndarray, bias: np.ndarray) -> np.ndarray:
    return np.maximum(x @ weights + bias, 0.0)


def _r2(y: np.ndarray, pred: np.ndarray) -> np.ndarray:
    return 1.0 - ((y - pred) ** 2).mean(axis=0) / np.maximum(y.var(axis=0), 1e-12)


def _predict(
    f_fit: np.ndarray, y_fit: np.ndarray, f_eval: np.ndarray, ridges: tuple[float, ...]
) -> list[np.ndarray]:
    """Ridge predictions on `f_eval` for each penalty (a share of the features' mean variance)."""
    f_mean, y_mean = f_fit.mean(axis=0), y_fit.mean(axis=0)
    centred = f_fit - f_mean
    gram = (centred.T @ centred).astype(np.float64)
    target = (centred.T @ (y_fit - y_mean)).astype(np.float64)
    scale = max(float(np.trace(gram)) / len(gram), 1e-12)
    eye = np.eye(len(gram))
    return [(f_eval - f_mean) @ np.linalg.solve(gram + r * scale * eye, target) + y_mean for r in ridges]


def probe_r2(images: np.ndarray, actions: np.ndarray, seed: int = 0) -> list[float]:
    """Held-out R^2 per action dim of ridge on random ReLU features of (o_t, o_{t+1} - o_t, the change
    of that step); the penalty is chosen per dim on a split of the training episodes."""
    small = _downsample(images)
    step = small[:, 1:] - small[:, :-1]
    # o_t, o_{t+1} - o_t and the step before (zero at t = 0): a torque shows in the change of motion.
    before = np.concatenate([np.zeros_like(step[:, :1]), step[:, :-1]], axis=1)
    pairs = np.concatenate([small[:, :-1], 20.0 * step, 20.0 * (step - before)], axis=-1)
    rng = np.random.default_rng(seed)
    order = rng.permutation(len(images))
    n_test = max(1, round(HOLDOUT * len(images)))
    test, train = order[:n_test], order[n_test:]
    if len(train) * actions.shape[1] < MIN_PROBE_PAIRS:
        return [float("nan")] * actions.shape[-1]
    flat = pairs.shape[-1]
    x_train, x_test = pairs[train].reshape(-1, flat), pairs[test].reshape(-1, flat)
    y_train, y_test = (
        actions[train].reshape(-1, actions.shape[-1]),
        actions[test].reshape(-1, actions.shape[-1]),
    )
    mean, std = x_train.mean(axis=0), x_train.std(axis=0)
    # A pixel that never changes in training (a border, the sky) carries nothing: zeroed, not blown up.
    scale = np.where(std > 1e-3, 1.0 / np.maximum(std, 1e-3), 0.0)
    x_train, x_test = (x_train - mean) * scale, np.clip((x_test - mean) * scale, -10, 10)
    # Fewer features than pairs / 2: more fit noise, and a small dataset's R^2 went negative for it.
    n_features = int(np.clip(len(x_train) // 2, 128, PROBE_FEATURES))
    weights = rng.standard_normal((flat, n_features)).astype(np.float32) / np.sqrt(flat)
    bias = rng.uniform(-1.0, 1.0, n_features).astype(np.float32)
    f_train, f_test = _features(x_train, weights, bias), _features(x_test, weights, bias)
    # The penalty per dim, picked on the last fifth of the training pairs (whole episodes: they are in order).
    cut = int(0.8 * len(train)) * actions.shape[1]
    inner = _predict(f_train[:cut], y_train[:cut], f_train[cut:], PROBE_RIDGES)
    best = np.argmax(np.stack([_r2(y_train[cut:], p) for p in inner]), axis=0)
    final = _predict(f_train, y_train, f_test, PROBE_RIDGES)
    pred = np.stack([final[b][:, d] for d, b in enumerate(best)], axis=1)
    return [float(r) for r in _r2(y_test, pred)]


def _advice(report: CheckReport) -> list[str]:
    if report.verdict in ("ok", "unmeasured"):
        return []
    weak = [i for i, v in enumerate(report.verdicts) if v != "ok"]
    if report.little_motion:
        advice = [
            f"actions in dims {weak} barely show in the frames: one step moves what the camera sees by "
            f"~{report.displacement:.1f} px; DPN recovers an action from the pair of frames around it"
        ]
    else:
        # A torque-driven arm (gym's Reacher-v5, Pusher-v5) reads so: its frames move, but one step
        # shows mostly the speed the arm already had (docs/data.md, "Checking a dataset").
        moving = (
            f"the frames move (~{report.displacement:.1f} px per step) but the probe reads little of the "
            f"actions in dims {weak}: too few episodes for it, motion that is not the actions' "
            "(distractors, a moving camera), "
        )
        if report.joint_speeds:
            # Joints that lift the arm move it along a top camera's line of sight (docs/data.md).
            cause = (
                "or joints whose motion the camera barely sees (a joint that lifts an arm, seen "
                "from above): an oblique camera or several (--views), a larger --joint-speed"
            )
        else:
            cause = (
                "or actions that set forces or torques, whose step shows mostly the speed the scene "
                "already had: on a torque-driven MuJoCo arm, collect with `dpn collect --control "
                "joint-velocity` (the action becomes a joint speed)"
            )
        advice = [f"{moving}{cause}; experiments/action_visibility.py measures what each dim changes in view"]
    advice += [
        f"hold each action for several env steps: dpn collect --action-repeat K (now "
        f"{report.action_repeat}; K x the motion per recorded step)",
        "render larger or closer: --size (up to 128), a --camera nearer the effector, or the env's own "
        "camera distance in --env-kwargs",
    ]
    advice.append(
        f"longer segments: dpn train --horizon H moves the scene over H actions (episodes of "
        f"--length {report.length} allow H <= {report.length})"
    )
    if report.verdict == "none":
        advice.append(
            "`dpn train --force` trains anyway; expect validation action MSE at the mean-action floor"
        )
    return advice


def check_arrays(
    images: np.ndarray, actions: np.ndarray, manifest: dict[str, Any] | None = None
) -> CheckReport:
    """The check on episodes in memory: uint8 images [E, T+1, S, S, C], actions [E, T, A]."""
    manifest = manifest or {}
    mean_abs, changed, shift = _pixel_stats(images)
    r2 = probe_r2(images, actions)
    report = CheckReport(
        episodes=len(images), length=int(actions.shape[1]), image_size=int(images.shape[2]),
        action_repeat=int(manifest.get("action_repeat", 1)), mean_abs_diff=mean_abs,
        changed_fraction=changed, displacement=shift, r2=r2,
        joint_speeds=manifest.get("action_scale", {}).get("kind") == "joint-velocity",
    )  # fmt: skip
    report.verdicts = [
        "?" if not np.isfinite(r) else "ok" if r >= R2_OK else "weak" if r >= R2_WEAK else "none" for r in r2
    ]
    report.advice = _advice(report)
    return report


def check_dataset(path: str | Path, max_episodes: int = MAX_EPISODES) -> CheckReport:
    """The check on a dataset folder (its first `max_episodes` episodes)."""
    manifest, images, actions = load_sample(Path(path), max_episodes)
    return check_arrays(images, actions, manifest)


def print_check(path: Path, write: Any = print) -> CheckReport | None:
    """The check's lines for a dataset folder; None (and a line saying why) if it cannot be read."""
    from sim.dataset import DatasetError

    try:
        report = check_dataset(path)
    except (DatasetError, KeyError, ValueError, OSError) as exc:
        write(f"data check: skipped ({str(exc)[:200]})")
        return None
    for line in report.lines():
        write(line)
    return report
