"""What `dpn experiment` writes at the end: results.md, results.json and two plots.

Every number is read back from the per-run files the SAC runs wrote (eval.csv, done.json,
metric_distances.json), never carried over in memory, so the report of a resumed experiment is the
same as that of an uninterrupted one and each number traces to a file that exists.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from dpn.experiment_plan import DONE, ORACLE, ExperimentConfig, ExperimentPlan, Run, write_json

TABLE_COLUMN = "final true distance (m)"
DISTRACTOR_COLUMN = "distractor moved (m)"
REWARD_WORDS = {
    "paper": "-exp(Huber distance), the paper's reward",
    "neg-distance": "-Huber distance (not the paper's -exp)",
}


def reward_words(asked: str | None, served: Sequence[str | None]) -> str:
    """The learned metrics' SAC reward in words: the transform asked for, or each model's served one."""
    if asked is not None:
        return f"{REWARD_WORDS[asked]}, asked of the service (`--reward-transform {asked}`)"
    names = sorted({s for s in served if s is not None})
    words = "; ".join(f"{REWARD_WORDS.get(n, n)}" for n in names) or "-"
    return f"each model's reward as served, by its manifest's `reward_transform` ({words})"


def eval_curve(path: Path) -> tuple[list[int], list[float]]:
    """(env steps, mean final true distance) of a run's evaluations; a repeated step keeps its last row.

    `dpn rl` evaluates every eval_every steps and once more at the end, after the last update, so the
    last row at the final step is the final policy's."""
    by_step: dict[int, float] = {}
    with open(path, newline="") as fh:
        for row in csv.DictReader(fh):
            by_step[int(float(row["timesteps"]))] = float(row["final_goal_distance"])
    steps = sorted(by_step)
    return steps, [by_step[s] for s in steps]


def mean_sem(values: Sequence[float]) -> tuple[float, float | None]:
    """Mean and standard error of the mean (None with a single value)."""
    array = np.asarray(values, dtype=np.float64)
    sem = float(array.std(ddof=1) / math.sqrt(len(array))) if len(array) > 1 else None
    return float(array.mean()), sem


def normalise(values: np.ndarray) -> np.ndarray:
    """A trajectory's distances mapped to [0, 1] (as trainer/eval_plots does); a flat one to zeros."""
    lo, hi = float(np.min(values)), float(np.max(values))
    return (values - lo) / (hi - lo) if hi > lo else np.zeros_like(values)


def run_records(out: Path, runs: Sequence[Run]) -> list[dict[str, Any]]:
    records = []
    for run in runs:
        folder = run.folder(out)
        done = json.loads((folder / DONE).read_text())
        steps, distances = eval_curve(folder / "eval.csv")
        records.append({
            "method": run.method, "task": run.task, "seed": run.seed,
            "final_true_distance": done["result"]["final_goal_distance"],
            "final_distractor_displacement": done["result"].get("final_distractor_displacement"),
            "steps": done["result"]["steps"], "seconds": done["result"]["seconds"],
            "transport": done["spec"]["transport"], "model_version": done["spec"]["version"],
            "reward_transform": done["result"].get("reward_transform"),
            "eval_csv": str((folder / "eval.csv").relative_to(out)),
            "done_json": str((folder / DONE).relative_to(out)),
            "curve": {"env_steps": steps, "true_distance": distances},
        })  # fmt: skip
    return records


def method_summary(rows: Sequence[str], records: Sequence[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    summary = {}
    for row in rows:
        mine = [r for r in records if r["method"] == row]
        mean, sem = mean_sem([r["final_true_distance"] for r in mine])
        # The curve over the evaluation steps every run of the row has (they all share eval_every).
        common = sorted(set.intersection(*(set(r["curve"]["env_steps"]) for r in mine)))
        points = [
            mean_sem([r["curve"]["true_distance"][r["curve"]["env_steps"].index(s)] for r in mine])
            for s in common
        ]
        moved = [r["final_distractor_displacement"] for r in mine]
        moved_mean, moved_sem = mean_sem(moved) if moved and None not in moved else (None, None)
        summary[row] = {
            "final_true_distance_mean": mean, "final_true_distance_sem": sem, "runs": len(mine),
            "final_distractor_displacement_mean": moved_mean, "final_distractor_displacement_sem": moved_sem,
            "curve": {"env_steps": common, "mean": [p[0] for p in points], "sem": [p[1] for p in points]},
        }  # fmt: skip
    return summary


def trajectory_summary(out: Path, rows: Sequence[str], runs: Sequence[Run]) -> dict[str, Any]:
    """Per policy (row): each metric's normalised distance to the goal along its rollouts, mean over runs."""
    result: dict[str, Any] = {}
    for row in rows:
        files = [r.folder(out) / "metric_distances.json" for r in runs if r.method == row]
        loaded = [json.loads(f.read_text()) for f in files]
        curves: dict[str, list[np.ndarray]] = {
            "true distance": [normalise(np.array(m["true_distance"])) for m in loaded]
        }
        for metric in loaded[0]["distances"] if loaded else []:
            curves[metric] = [normalise(np.array(m["distances"][metric])) for m in loaded]
        result[row] = {
            "rollouts": [str(f.relative_to(out)) for f in files],
            "normalised_mean": {k: np.mean(np.stack(v), axis=0).tolist() for k, v in curves.items()},
        }
    return result


def _count(items: Sequence[Any], noun: str) -> str:
    return f"{len(items)} {noun}{'' if len(items) == 1 else 's'}"


def _fmt(mean: float, sem: float | None) -> str:
    return f"{mean:.4f} ± {sem:.4f}" if sem is not None else f"{mean:.4f} ± n/a"


FLOOR_COLUMN = "val action MSE / floor"


def floor_cell(model: Mapping[str, Any] | None) -> str:
    """Per action dim, the trained model's validation action MSE over the mean-action floor.

    Near 1 the model did not learn that action, and its reward misses what that joint moves (a short
    run often leaves the elbow there); the VAE and pixel distance predict no actions.
    """
    metrics = (model or {}).get("validation_metrics") or {}
    ratios, d = [], 0
    while f"action_mse_d{d}_over_floor" in metrics:
        ratios.append(float(metrics[f"action_mse_d{d}_over_floor"]))
        d += 1
    return ", ".join(f"{r:.2f}" for r in ratios) or "-"


def markdown(
    cfg: ExperimentConfig, plan: ExperimentPlan, models: Mapping[str, Mapping[str, Any]], summary: Mapping[str, Any],
    timings: Mapping[str, Any], dataset: Mapping[str, Any], records: Sequence[Mapping[str, Any]],
) -> str:  # fmt: skip
    used: dict[str, list[str]] = {}
    for r in records:
        if r["transport"] != "env" and r["method"] not in used.setdefault(r["transport"], []):
            used[r["transport"]].append(r["method"])
    transports = ", ".join(f"{t} ({', '.join(ms)})" for t, ms in used.items()) or "-"
    lines = [
        f"# {cfg.env}: SAC on learned goal-image rewards, final true distance to the goal",
        "",
        f"Mean ± standard error over {_count(plan.tasks, 'task')} ({', '.join(map(str, plan.tasks))}) x "
        f"{_count(plan.seeds, 'seed')} ({', '.join(map(str, plan.seeds))}) of the final deterministic "
        f"evaluation ({_count(range(cfg.eval_episodes), 'episode')} each) after {cfg.rl_steps} env steps. "
        "Lower is better.",
        "",
        f"Reward of the learned metrics' SAC runs: "
        f"{reward_words(cfg.reward_transform, [r.get('reward_transform') for r in records])}; "
        "`oracle`: the env's reward, -true distance.",
        "",
    ]
    # A distractor column only where the env reports one (pusher): moving it is what a metric that
    # attends to the wrong object does.
    distractor = any(s["final_distractor_displacement_mean"] is not None for s in summary.values())
    extra = f" {DISTRACTOR_COLUMN} |" if distractor else ""
    lines += [
        f"| method | {TABLE_COLUMN} |{extra} runs | model version | steps trained | {FLOOR_COLUMN} |",
        "|---|---:|" + ("---:|" if distractor else "") + "---:|---:|---:|---|",
    ]
    for row, s in summary.items():
        model = models.get(row)
        version, steps = (model["version"], model["steps_trained"]) if model else ("env reward", "-")
        cell = _fmt(s["final_true_distance_mean"], s["final_true_distance_sem"])
        if distractor:
            moved = s["final_distractor_displacement_mean"]
            moved_cell = "-" if moved is None else _fmt(moved, s["final_distractor_displacement_sem"])
            cell += f" | {moved_cell}"
        lines.append(f"| {row} | {cell} | {s['runs']} | {version} | {steps} | {floor_cell(model)} |")
    lines += [
        "",
        "![true distance vs env steps](distance_vs_steps.png)",
        "![metric along the final policies' rollouts](metric_along_trajectory.png)",
        "",
        "## Settings",
        "",
        f"- dataset: {dataset['episodes']} random episodes x {dataset['length']} steps, "
        f"{dataset['image_size']} px, seed {dataset['seed']} (fingerprint {str(dataset['fingerprint'])[:12]})",
        f"- training: `dpn train --preset {cfg.preset}"
        + (f" --steps {cfg.train_steps}`" if cfg.train_steps else "` (the preset's steps)")
        + f", seed {cfg.train_seed}, one thread",
        f"- SAC: stable-baselines3 defaults except train_freq={cfg.train_freq}, gradient_steps={cfg.gradient_steps}, "
        f"learning_starts={cfg.learning_starts} (SB3 defaults: 1, 1, 100), the same for every method; "
        f"{cfg.rl_steps} env steps; the policy sees the env's state, the reward comes from the metric",
        f"- rewards from the service on loopback over {transports}; `oracle` uses the env's true-distance reward",
        "",
        "## Time per stage (this invocation; reused stages take ~0 s)",
        "",
        "| stage | seconds |",
        "|---|---:|",
        *(f"| {k} | {v['seconds']} |" for k, v in timings.items()),
    ]
    return "\n".join(lines) + "\n"


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_curves(summary: Mapping[str, Any], env: str, path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 4))
    for row, s in summary.items():
        steps, mean = np.array(s["curve"]["env_steps"]), np.array(s["curve"]["mean"])
        sem = np.array([e if e is not None else 0.0 for e in s["curve"]["sem"]])
        style = {"color": "k", "linestyle": "--"} if row == ORACLE else {}
        ax.plot(steps, mean, label=row, lw=1.6, **style)
        ax.fill_between(steps, mean - sem, mean + sem, alpha=0.2, **({"color": "k"} if row == ORACLE else {}))
    ax.set_xlabel("environment steps")
    ax.set_ylabel("final true distance to goal (m)")
    ax.set_title(f"{env}: SAC with each metric's reward (mean ± s.e.)", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_trajectories(trajectories: Mapping[str, Any], env: str, path: Path) -> None:
    plt = _plt()
    rows = list(trajectories)
    fig, axes = plt.subplots(1, len(rows), figsize=(3.4 * len(rows), 3.4), squeeze=False, sharey=True)
    for ax, row in zip(axes[0], rows, strict=True):
        for metric, curve in trajectories[row]["normalised_mean"].items():
            style = {"color": "k", "linestyle": "--", "lw": 2} if metric == "true distance" else {"lw": 1.4}
            ax.plot(np.arange(len(curve)), curve, label=metric, **style)
        ax.set_title(f"{row} policy ({len(trajectories[row]['rollouts'])} rollouts)", fontsize=9)
        ax.set_xlabel("step")
        ax.set_ylim(-0.05, 1.05)
    axes[0][0].set_ylabel("normalised distance to goal")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=min(5, len(labels)), fontsize=8)
    fig.suptitle(f"{env}: every metric along the final policies' rollouts (mean over runs)", fontsize=10)
    fig.tight_layout(rect=(0, 0.1, 1, 0.94))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _history(path: Path) -> list[Any]:
    try:
        return list(json.loads(path.read_text()))
    except (OSError, json.JSONDecodeError):
        return []


def write_report(
    out: Path, cfg: ExperimentConfig, plan: ExperimentPlan, models: Mapping[str, Mapping[str, Any]],
    runs: Sequence[Run], timings: Mapping[str, Any], data: Path,
) -> list[Path]:  # fmt: skip
    from sim.dataset import Dataset

    dataset_handle = Dataset.open(data)
    dataset = {k: dataset_handle.manifest.get(k) for k in ("env", "episodes", "length", "image_size", "seed")}
    dataset |= {"path": str(data), "fingerprint": dataset_handle.fingerprint}
    records = run_records(out, runs)
    summary = method_summary(plan.rows, records)
    trajectories = trajectory_summary(out, plan.rows, runs)
    config = {k: str(v) if isinstance(v, Path) else v for k, v in dataclasses.asdict(cfg).items()}
    keys = ("rl_steps", "train_freq", "gradient_steps", "learning_starts", "reward_transform")
    sac = {k: getattr(cfg, k) for k in keys}
    sac |= {"eval_every": cfg.eval_every, "eval_episodes": cfg.eval_episodes,
            "note": "stable-baselines3 SAC defaults otherwise; the same for every method"}  # fmt: skip
    results = {
        "table_column": TABLE_COLUMN, "reward_transform": cfg.reward_transform, "config": config,
        "sac": sac, "dataset": dataset, "models": models, "methods": summary, "runs": records,
        "metric_along_trajectory": trajectories, "timings": timings,
        "timings_every_invocation": _history(out / "timings.json"),
    }  # fmt: skip
    paths = [out / "results.json", out / "results.md", out / "distance_vs_steps.png"]
    paths.append(out / "metric_along_trajectory.png")
    write_json(paths[0], results)
    paths[1].write_text(markdown(cfg, plan, models, summary, timings, dataset, records))
    plot_curves(summary, cfg.env, paths[2])
    plot_trajectories(trajectories, cfg.env, paths[3])
    return paths
