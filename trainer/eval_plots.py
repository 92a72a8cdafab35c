"""What eval-metric shows: trajectories that approach a goal, the plot along them, and the tables.

Random data holds no trajectories that approach a goal, so they are made:

- reacher datasets (`env == "reacher"`): the env is rebuilt from the dataset manifest, the block put
  where it stood in a held-out goal frame, the arm started at the pose of a held-out frame far from
  that goal, and a joint-space P-controller (action = clip(gain * wrapped angle error)) drives the
  arm to the goal frame's joint angles, rendering every step. These are real, smooth approaches.
- any other dataset: held-out frames sorted by true distance to the goal frame, taken at evenly
  spaced ranks from far to the goal itself (a "trajectory" in distance only).

The plot is the paper's Fig. rope_metric: per trajectory, every metric's distance to the goal
normalised to [0, 1], with the true distance normalised the same way.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from metric.reward import Reduction, distance

P_GAIN = 0.5  # overdamped joints: the angle error shrinks ~20% a step, no overshoot, ~20 steps to arrive


class Trajectory(NamedTuple):
    images: np.ndarray  # uint8 [L,S,S,3], ending at (or near) the goal
    goal_image: np.ndarray  # uint8 [S,S,3]
    true_distance: np.ndarray  # float [L], to the goal's true points
    source: str  # "reacher rollout" or "sorted held-out frames"
    goal: tuple[int, int]  # (episode, step) of the goal frame in the dataset


def _true_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.norm(a - b, axis=-1).mean(axis=-1)


def _wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


def reacher_rollouts(
    meta: Mapping[str, Any],
    episodes: Mapping[str, np.ndarray],
    indices: np.ndarray,
    n: int,
    steps: int,
    rng: np.random.Generator,
) -> list[Trajectory]:
    """P-controlled reacher approaches from far held-out poses to held-out goal frames."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import gymnasium

    import sim  # noqa: F401  registers the env ids

    env: Any = gymnasium.make(meta["env_id"], disable_env_checker=True, **meta["env_kwargs"]).unwrapped
    env.reset(seed=int(rng.integers(2**31)))
    nq = len(env.data.qpos)
    t1 = episodes["images"].shape[1]
    pos = episodes["true_pos"][indices]  # [E,T+1,K,2]
    out = []
    try:
        for _ in range(n):
            ge, gt = int(rng.integers(len(indices))), int(rng.integers(t1))
            goal_ep = int(indices[ge])
            far = _true_distance(pos, pos[ge, gt]).ravel()
            start = rng.choice(np.flatnonzero(far >= np.quantile(far, 0.75)))
            se, st = divmod(int(start), t1)
            goal_q = episodes["states"][goal_ep, gt, :nq].astype(np.float64)
            env.data.mocap_pos[0, :2] = episodes["target_pos"][goal_ep]
            env.set_state(episodes["states"][indices[se], st, :nq], np.zeros(nq))
            frames, points = [env.render()], [env.true_positions()]
            for _ in range(steps):
                env.step(np.clip(P_GAIN * _wrap(goal_q - env.data.qpos), -1.0, 1.0).astype(np.float32))
                frames.append(env.render())
                points.append(env.true_positions())
            out.append(
                Trajectory(
                    images=np.stack(frames),
                    goal_image=episodes["images"][goal_ep, gt],
                    true_distance=_true_distance(np.stack(points), episodes["true_pos"][goal_ep, gt]),
                    source="reacher rollout",
                    goal=(goal_ep, gt),
                )
            )
    finally:
        env.close()
    return out


def sorted_frame_trajectories(
    episodes: Mapping[str, np.ndarray], indices: np.ndarray, n: int, steps: int, rng: np.random.Generator
) -> list[Trajectory]:
    """Held-out frames at evenly spaced ranks of true distance to a goal frame, far to near."""
    t1 = episodes["images"].shape[1]
    images = episodes["images"][indices].reshape(-1, *episodes["images"].shape[2:])
    pos = episodes["true_pos"][indices].reshape(-1, *episodes["true_pos"].shape[2:])
    out = []
    for _ in range(n):
        g = int(rng.integers(len(images)))
        dist = _true_distance(pos, pos[g])
        order = np.argsort(-dist, kind="stable")
        order = order[order != g]
        picks = order[np.linspace(0, len(order) - 1, steps).round().astype(int)]
        chosen = np.append(picks, g)
        out.append(
            Trajectory(
                images=images[chosen],
                goal_image=images[g],
                true_distance=dist[chosen],
                source="sorted held-out frames",
                goal=(int(indices[g // t1]), g % t1),
            )
        )
    return out


def approach_trajectories(
    meta: Mapping[str, Any],
    episodes: Mapping[str, np.ndarray],
    indices: np.ndarray,
    n: int,
    steps: int,
    rng: np.random.Generator,
) -> list[Trajectory]:
    if n < 1:
        return []
    if meta.get("env") == "reacher" and "target_pos" in episodes and "env_id" in meta:
        return reacher_rollouts(meta, episodes, indices, n, steps, rng)
    return sorted_frame_trajectories(episodes, indices, n, steps, rng)


def trajectory_distances(
    embed: Callable[[np.ndarray], torch.Tensor],
    huber_delta: float,
    reduction: Reduction,
    trajectories: Sequence[Trajectory],
) -> list[np.ndarray]:
    """Metric distance of every frame of each trajectory to its goal image (raw, not normalised)."""
    out = []
    for t in trajectories:
        emb = embed(np.concatenate([t.images, t.goal_image[None]]))
        out.append(distance(emb[:-1], emb[-1], huber_delta, reduction).numpy())
    return out


def normalise(values: np.ndarray) -> np.ndarray:
    """Map a trajectory's distances to [0, 1] (0 at its minimum); a flat one maps to all zeros."""
    lo, hi = float(np.min(values)), float(np.max(values))
    return (values - lo) / (hi - lo) if hi > lo else np.zeros_like(values)


def _fmt(x: float) -> str:
    return "n/a" if x is None or math.isnan(x) else f"{x:.3f}"


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """Markdown table: one row per metric, the Spearman and progress columns, latent size and steps trained."""
    lines = [
        "| method | model | latent dim | steps trained | Spearman pairs | Spearman goals (± over goals) "
        "| Spearman local | progress | progress signal |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for r in rows:
        s = r["spearman"]
        lines.append(
            f"| {r['method']} | {r['model']} | {r['latent_dim']} | {r['steps_trained']} | {_fmt(s['pairs'])} | "
            f"{_fmt(s['goals'])} ± {_fmt(s['goals_std'])} | {_fmt(s['local'])} | {_fmt(s['progress'])} | "
            f"{_signal(s['progress_signal'])} |"
        )
    return "\n".join(lines)


def _signal(x: float) -> str:
    # Reward units: pixel distance's signal is ~1e-4 where DPN's is ~0.5, so fixed decimals would show 0.
    return "n/a" if x is None or math.isnan(x) else f"{x:.2g}"


def json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    return value


COLUMNS = ("pairs", "goals", "local", "progress", "progress_signal")


def method_summary(rows: Sequence[Mapping[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per method: mean and std of each Spearman column over its models (e.g. training seeds)."""
    out: dict[str, dict[str, Any]] = {}
    for method in dict.fromkeys(r["method"] for r in rows):
        mine = [r for r in rows if r["method"] == method]
        values = {c: np.array([r["spearman"][c] for r in mine], dtype=float) for c in COLUMNS}
        out[method] = {"models": [r["model"] for r in mine]} | {
            c: {"mean": float(np.mean(v)), "std": float(np.std(v))} for c, v in values.items()
        }
    return out


def format_summary(rows: Sequence[Mapping[str, Any]]) -> str:
    lines = [
        "| method | models | Spearman pairs | Spearman goals | Spearman local | progress | progress signal |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for method, s in method_summary(rows).items():
        cells = " | ".join(
            f"{_signal(s[c]['mean'])} ± {_signal(s[c]['std'])}"
            if c == "progress_signal"
            else f"{_fmt(s[c]['mean'])} ± {_fmt(s[c]['std'])}"
            for c in COLUMNS
        )
        lines.append(f"| {method} | {len(s['models'])} | {cells} |")
    return "\n".join(lines)


LINESTYLES = ("-", "-.", ":", (0, (5, 1)), (0, (3, 1, 1, 1)), (0, (1, 3)))


def line_styles(methods: Sequence[str]) -> list[tuple[str, Any]]:
    """(colour, line style) per curve: one colour per method, in order of first appearance, and
    the method's models told apart by line style; so a table of 6 DPN seeds beside 3 baseline seeds
    each stays readable, where matplotlib's 10-colour cycle would give two methods one colour."""
    colours: dict[str, str] = {}
    seen: dict[str, int] = {}
    styles = []
    for method in methods:
        colours.setdefault(method, f"C{len(colours) % 10}")
        styles.append((colours[method], LINESTYLES[seen.get(method, 0) % len(LINESTYLES)]))
        seen[method] = seen.get(method, 0) + 1
    return styles


def plot_trajectories(
    curves: Mapping[str, Sequence[np.ndarray]],
    trajectories: Sequence[Trajectory],
    path: Path,
    methods: Sequence[str] | None = None,
) -> None:
    """One PNG: per trajectory, its start and goal frames above every metric's normalised distance
    (`methods`, one per curve: curves of one method share a colour)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    styles = line_styles(list(methods) if methods is not None else list(curves))
    n = max(1, len(trajectories))
    fig, axes = plt.subplots(
        2, n, figsize=(3.6 * n, 6.2), squeeze=False, gridspec_kw={"height_ratios": [1, 2]}
    )
    for i, t in enumerate(trajectories):
        axes[0, i].imshow(np.concatenate([t.images[0], t.images[len(t.images) // 2], t.goal_image], axis=1))
        axes[0, i].set_title(f"start | middle | goal (ep {t.goal[0]}, step {t.goal[1]})", fontsize=8)
        axes[0, i].axis("off")
        ax = axes[1, i]
        steps = np.arange(len(t.true_distance))
        ax.plot(steps, normalise(t.true_distance), "k--", lw=2, label="true distance")
        for (label, per_traj), (colour, style) in zip(curves.items(), styles, strict=True):
            ax.plot(steps, normalise(per_traj[i]), lw=1.4, color=colour, linestyle=style, label=label)
        ax.set_xlabel("step" if t.source == "reacher rollout" else "frame (far to near)")
        ax.set_ylim(-0.05, 1.05)
        if i == 0:
            ax.set_ylabel("normalised distance to goal")
    if not trajectories:
        axes[0, 0].axis("off")
        axes[1, 0].text(0.5, 0.5, "no trajectories", ha="center")
    handles, labels = axes[1, 0].get_legend_handles_labels()
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=min(4, len(labels)), fontsize=8)
    source = trajectories[0].source if trajectories else ""
    fig.suptitle(f"Metric distance to the goal along approaching trajectories ({source})", fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 0.96))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
