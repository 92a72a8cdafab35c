"""`dpn eval-metric`: does a model's latent distance rank states the way true distance does?

On the held-out episodes of a dataset, for every model (loaded from the model repository with
`metric.checkpoint.load_version` alone) and an untrained control encoder, this measures the
Spearman rank correlation between the metric distance `metric.reward.distance` and the true
distance (Euclidean between the dataset's `true_pos` points, averaged over points; points are 2-D or
3-D, in 3-D the distance is the 3-D Euclidean one):

    pairs   random pairs of held-out frames
    goals   every held-out frame to each of a few fixed goal frames (mean of per-goal correlations)
    local   frames 1-3 steps apart in one episode (what an RL reward needs)

and plots the normalised distance to the goal along trajectories that approach it
(see `trainer.eval_plots`). Writes metric_table.md, metrics.json and metric_along_trajectory.png.
The scoring itself lives in `trainer.rank_scores`; this file loads models and data and reports.
"""

from __future__ import annotations

import json
import math
import sys
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any, Literal, NamedTuple

import numpy as np
import torch
import tyro

from metric.checkpoint import (
    MANIFEST,
    CheckpointError,
    LoadedModel,
    list_models,
    list_versions,
    load_version,
    version_path,
)
from metric.encoder import check_images
from sim.dataset import Dataset, DatasetError
from sim.reacher import arm_points
from trainer import eval_plots
from trainer.rank_scores import (
    EvalError,
    MetricModel,
    control_model,
    embed,
    spearman,
    spearman_table,
)


@dataclass(frozen=True)
class EvalConfig:
    """Rank-correlate goal metrics from the model repository with true distance on held-out episodes."""

    names: str = ""
    """Comma-separated models: NAME (latest version in --repo), NAME:VERSION, or a model/version folder path."""
    data: Path | None = None
    """Dataset folder; its held-out (validation) episodes are evaluated (required)."""
    repo: Path = Path("models")
    """Model repository."""
    out: Path = Path("runs/eval")
    """Folder for metric_table.md, metrics.json and metric_along_trajectory.png."""
    goals: int = 5
    """Fixed goal frames for the goals column (Spearman averaged over them)."""
    pairs: int = 2000
    """Random frame pairs for the pairs column, and local pairs for the local column."""
    control: bool = True
    """Add the control row: an untrained encoder of the first learned model's architecture."""
    val_fraction: float | None = None
    """Held-out fraction of Dataset.split (default: the first model's training config, else 0.1)."""
    split_seed: int | None = None
    """Seed of Dataset.split (default: the first model's training seed, else 0)."""
    seed: int = 0
    """Seeds the pairs, the goals, the trajectories and the control encoder's weights."""
    trajectories: int = 4
    """Trajectories approaching a goal for the plot."""
    trajectory_steps: int = 20
    """Steps per approaching trajectory."""
    batch_size: int = 256
    """Frames per encoder forward pass."""
    device: str = "cpu"
    """Torch device for the encoders."""
    true_pos: str = ""
    """Comma-separated true points the true distance averages over (the dataset's `true_pos_names`, e.g.
    `target` on pusher; default: all of them)."""
    truth: Literal["points", "arm-pose"] = "points"
    """True distance: `points` (the dataset's true points, see --true-pos) or, on reacher, `arm-pose` (16
    points along both links from the joint angles: where the whole arm is, which a goal image fixes)."""


class ModelRef(NamedTuple):
    name: str
    version: int | None
    path: Path | None = None  # a model or version folder given directly, outside --repo


def parse_names(text: str) -> list[ModelRef]:
    refs = []
    for item in (s.strip() for s in text.split(",")):
        if not item:
            continue
        if "/" in item:
            refs.append(ModelRef(item, None, Path(item)))
            continue
        name, _, version = item.partition(":")
        if version and not (version.isdigit() and int(version) > 0):
            raise EvalError(f"--names: {item!r}: the version must be a positive integer")
        refs.append(ModelRef(name, int(version) if version else None))
    if not refs:
        raise EvalError("--names: give at least one model, e.g. --names dpn,inverse,vae,pixel")
    return refs


def _version_folder(repo: Path, ref: ModelRef) -> Path:
    if ref.path is not None:
        if (ref.path / MANIFEST).is_file():
            return ref.path
        repo, ref = ref.path.parent, ModelRef(ref.path.name, None)
    elif not Path(repo).is_dir():
        raise EvalError(f"--repo {repo}: no such folder")
    versions = list_versions(repo, ref.name)
    if not versions:
        available = ", ".join(list_models(repo)) or "none"
        raise EvalError(f"--names: no model {ref.name!r} in {repo} (models there: {available})")
    version = versions[-1] if ref.version is None else ref.version
    if version not in versions:
        raise EvalError(f"--names: model {ref.name!r} has no version {version} (versions: {versions})")
    return version_path(repo, ref.name, version)


def load_models(repo: Path, refs: Sequence[ModelRef], device: str = "cpu") -> list[LoadedModel]:
    """Each ref's version (NAME: latest in `repo`, NAME:V, or a model/version folder path), verified."""
    loaded = []
    for ref in refs:
        folder = _version_folder(repo, ref)
        try:
            loaded.append(load_version(folder, device))
        except CheckpointError as exc:
            raise EvalError(f"--names: {folder} cannot be loaded: {exc}") from exc
    return loaded


def _trained_split(config: dict[str, Any]) -> tuple[float, int]:
    return float(config.get("val_fraction", 0.1)), int(config.get("split_seed", config.get("seed", 0)))


def _split(dataset: Dataset, cfg: EvalConfig, models: Sequence[LoadedModel]) -> tuple[np.ndarray, float, int]:
    """Held-out episodes: the split the trained models were trained with unless given explicitly."""
    splits = {
        f"{m.manifest.name}:{m.manifest.version}": _trained_split(m.manifest.training_config)
        for m in models
        if m.manifest.training_config and m.manifest.steps_trained > 0
    }
    if len(set(splits.values())) > 1 and (cfg.val_fraction is None or cfg.split_seed is None):
        # Scoring on the first model's held-out episodes would score the others on their training data.
        raise EvalError(
            "--split-seed: the models held out different episodes (val_fraction, split_seed): "
            f"{splits}; score them separately, or pass --val-fraction and --split-seed to choose one split"
        )
    trained_fraction, trained_seed = next(iter(splits.values()), (0.1, 0))
    fraction = cfg.val_fraction if cfg.val_fraction is not None else trained_fraction
    split_seed = cfg.split_seed if cfg.split_seed is not None else trained_seed
    try:
        _, val = dataset.split(fraction, split_seed)
    except (ValueError, DatasetError) as exc:
        raise EvalError(f"--val-fraction: {exc}") from exc
    return val, fraction, split_seed


def select_true_pos(
    episodes: dict[str, np.ndarray], manifest: dict[str, Any], names: str
) -> tuple[dict[str, np.ndarray], list[str]]:
    """The episodes with `true_pos` cut to the named points (`--true-pos`), and the names kept."""
    if "true_pos" not in episodes:
        raise EvalError(
            f"--data: the dataset ({manifest.get('env', 'unknown env')}) has no true_pos, and eval-metric "
            "ranks against true positions: collect it with --true-pos module:function (gym envs) or "
            "import episodes with true_pos files (docs/data.md); training does not need them"
        )
    available = list(
        manifest.get("true_pos_names") or [f"point{i}" for i in range(episodes["true_pos"].shape[2])]
    )
    wanted = [n.strip() for n in names.split(",") if n.strip()] or available
    unknown = [n for n in wanted if n not in available]
    if unknown:
        raise EvalError(f"--true-pos: {unknown} not in this dataset's true points {available}")
    if len(set(wanted)) != len(wanted):
        raise EvalError(f"--true-pos: {names!r} repeats a point")
    keep = [available.index(n) for n in wanted]
    return {**episodes, "true_pos": episodes["true_pos"][:, :, keep]}, wanted


def arm_pose_truth(
    episodes: dict[str, np.ndarray], manifest: dict[str, Any], true_pos: str
) -> tuple[dict[str, np.ndarray], list[str]]:
    """`--truth arm-pose`: the episodes with `true_pos` replaced by points along the reacher's arm."""
    if manifest.get("env") != "reacher":
        raise EvalError(f"--truth arm-pose: only for reacher datasets, this one is {manifest.get('env')!r}")
    if true_pos:
        raise EvalError("--truth arm-pose: it replaces the dataset's true points; leave out --true-pos")
    points = arm_points(episodes["states"][..., :2]).astype(np.float32)
    return {**episodes, "true_pos": points}, [f"arm pose ({points.shape[-2]} points along both links)"]


def _row(label: str, method: str, model: str, latent_dim: int, steps: int) -> dict[str, Any]:
    return {
        "label": label,
        "method": method,
        "model": model,
        "latent_dim": latent_dim,
        "steps_trained": steps,
    }


def evaluate(cfg: EvalConfig) -> dict[str, Any]:
    """Run the whole evaluation described by `cfg`, write its files, and return every number."""
    if cfg.data is None:
        raise EvalError("--data: required (a dataset folder written by dpn collect)")
    for flag, value in (("--goals", cfg.goals), ("--pairs", cfg.pairs), ("--batch-size", cfg.batch_size)):
        if value < 1:
            raise EvalError(f"{flag} must be >= 1, got {value}")
    refs = parse_names(cfg.names)
    models = load_models(cfg.repo, refs, cfg.device)
    try:
        dataset = Dataset.open(cfg.data)
        episodes = dataset.load()
    except DatasetError as exc:
        raise EvalError(f"--data: {exc}") from exc
    size = int(dataset.manifest["image_size"])
    if cfg.truth == "arm-pose":
        episodes, true_names = arm_pose_truth(episodes, dataset.manifest, cfg.true_pos)
    else:
        episodes, true_names = select_true_pos(episodes, dataset.manifest, cfg.true_pos)
    for m in models:
        try:
            check_images(torch.from_numpy(episodes["images"][0, :1]), m.manifest.input.image_size)
        except ValueError as exc:
            raise EvalError(
                f"--data: {m.manifest.name}:{m.manifest.version} takes {m.manifest.input.image_size}px frames, "
                f"the dataset has {size}px ({exc})"
            ) from exc
        if m.manifest.dataset_fingerprint not in (None, dataset.fingerprint):
            print(
                f"note: {m.manifest.name}:{m.manifest.version} was trained on another dataset",
                file=sys.stderr,
            )
    val, fraction, split_seed = _split(dataset, cfg, models)

    metrics = {f"{m.manifest.name}:{m.manifest.version}": MetricModel.from_loaded(m) for m in models}
    rows: list[dict[str, Any]] = [
        _row(label, m.manifest.method, label, m.manifest.latent_dim, m.manifest.steps_trained)
        | {"dataset_fingerprint": m.manifest.dataset_fingerprint}
        for label, m in zip(metrics, models, strict=True)
    ]
    learned = next((m for m in models if m.manifest.encoder_config().kind != "pixel"), None)
    if cfg.control and learned is not None:
        config = learned.manifest.encoder_config()
        label = f"control (untrained, as {learned.manifest.name}:{learned.manifest.version})"
        metrics[label] = control_model(config, cfg.seed, learned.manifest.huber_delta)
        rows.append(_row(label, "control", "untrained", config.latent_dim, 0))

    scores = spearman_table(
        metrics, episodes, val, cfg.pairs, cfg.goals, cfg.seed, cfg.batch_size, cfg.device
    )
    rng = np.random.default_rng(cfg.seed + 1)
    trajectories = eval_plots.approach_trajectories(
        dataset.manifest, episodes, val, cfg.trajectories, cfg.trajectory_steps, rng
    )
    curves = {}
    for row in rows:
        model = metrics[row["label"]]
        embed_fn = partial(embed, model.encoder, batch_size=cfg.batch_size, device=cfg.device)
        curves[row["label"]] = eval_plots.trajectory_distances(
            embed_fn, model.huber_delta, model.reward_reduction, trajectories
        )
        along = [
            spearman(c, t.true_distance) for c, t in zip(curves[row["label"]], trajectories, strict=True)
        ]
        row["spearman"] = scores[row["label"]]
        row["trajectory_spearman"] = float(np.nanmean(along)) if along else math.nan

    cfg.out.mkdir(parents=True, exist_ok=True)
    table = eval_plots.format_table(rows)
    if any(n > 1 for n in Counter(r["method"] for r in rows).values()):
        table += "\n\nMean ± std over the models of each method:\n\n" + eval_plots.format_summary(rows)
    header = (
        f"Held-out: {len(val)} episodes ({len(val) * episodes['images'].shape[1]} frames) of {cfg.data} "
        f"(split val_fraction={fraction}, seed={split_seed}); {cfg.pairs} random and {cfg.pairs} local pairs, "
        f"{cfg.goals} goals; eval seed {cfg.seed}; true distance: {', '.join(true_names)}."
    )
    (cfg.out / "metric_table.md").write_text(header + "\n\n" + table + "\n")
    plot_path = cfg.out / "metric_along_trajectory.png"
    legend = {
        r["label"] if r["label"].startswith(r["method"]) else f"{r['method']} ({r['label']})": r["label"]
        for r in rows
    }
    eval_plots.plot_trajectories(
        {k: curves[v] for k, v in legend.items()}, trajectories, plot_path, [r["method"] for r in rows]
    )
    report = {
        "config": {k: str(v) if isinstance(v, Path) else v for k, v in asdict(cfg).items()},
        "dataset": {"path": str(cfg.data), "fingerprint": dataset.fingerprint, "image_size": size},
        "true_pos": true_names,
        "split": {"val_fraction": fraction, "seed": split_seed, "episodes": [int(i) for i in val]},
        "rows": rows,
        "by_method": eval_plots.method_summary(rows),
        "trajectories": {
            "source": trajectories[0].source if trajectories else None,
            "true_distance": [t.true_distance.tolist() for t in trajectories],
            "metric_distance": {k: [c.tolist() for c in v] for k, v in curves.items()},
        },
        "header": header,
        "table_markdown": table,
        "files": {"table": str(cfg.out / "metric_table.md"), "plot": str(plot_path)},
    }
    (cfg.out / "metrics.json").write_text(json.dumps(eval_plots.json_safe(report), indent=2) + "\n")
    return report


def main(argv: list[str]) -> int:
    try:
        cfg = tyro.cli(EvalConfig, args=argv, prog="dpn eval-metric", description=__doc__)
    except SystemExit as exc:  # --help (0) or a usage error (2), already printed by tyro
        return exc.code if isinstance(exc.code, int) else 2
    try:
        report = evaluate(cfg)
    except EvalError as exc:
        print(f"dpn eval-metric: error: {exc}", file=sys.stderr)
        return 2
    print(report["header"] + "\n\n" + report["table_markdown"])
    print(f"wrote {cfg.out / 'metric_table.md'}, {cfg.out / 'metrics.json'}, {report['files']['plot']}")
    return 0
