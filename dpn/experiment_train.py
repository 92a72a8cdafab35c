"""Stage 2 of `dpn experiment`, the models: one `dpn train` job per method, or the model it already made.

Each job is a TrainConfig (the method's preset, placed in the experiment's folders) written to
<out>/train/<method>/job.json and run as `dpn train --config job.json`. What that run will record is
predicted with the trainer's own functions (resolve_for_dataset, config_dict), and a model in the
repository whose manifest records the same training on the same dataset is reused instead.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

from dpn.experiment_plan import ExperimentConfig, UsageError

if TYPE_CHECKING:
    from trainer.config import TrainConfig

TRAIN_JOB = "job.json"  # <out>/train/<method>/job.json: the TrainConfig `dpn train --config` runs
# Training-config fields that say where a run lives, not what it learns: ignored when reusing a model.
# fail_fast_fraction only decides whether a run that learns nothing stops early; an exported one ran on.
LOCATION_FIELDS = {"repo", "out", "name", "data", "threads", "device", "resume", "fail_fast_fraction"}
_MISSING = object()


def same_training(
    recorded: dict[str, Any], expected: dict[str, Any], absent: dict[str, Any], ignored: set[str]
) -> bool:
    """Whether a recorded training config is the one expected, on every field but `ignored`.

    A field the record lacks was added to the trainer after that run, which then behaved as the
    field's default (`absent`) does: new fields default to the old behaviour."""
    return all(recorded.get(k, absent.get(k, _MISSING)) == v for k, v in expected.items() if k not in ignored)


def training_job(cfg: ExperimentConfig, method: str, data: Path, repo: Path, out: Path) -> TrainConfig:
    """The `dpn train` job of `method`: its preset, trained on `data` into `repo` and the run folder `out`."""
    from trainer.config import MethodName, preset_config

    name = cast(MethodName, method)  # one of the trainer's: make_plan checked it
    job = dataclasses.replace(
        preset_config(cfg.preset, method), data=data, method=name, repo=repo, name=method, out=out,
        seed=cfg.train_seed, threads=1,
    )  # fmt: skip
    return dataclasses.replace(job, steps=cfg.train_steps) if cfg.train_steps else job


def expected_training(job: TrainConfig, manifest: dict[str, Any]) -> dict[str, Any]:
    """What `dpn train` records for `job` on the dataset of `manifest` (the fields it takes from it)."""
    from trainer.config import UsageError as TrainUsageError
    from trainer.config import config_dict
    from trainer.train import resolve_for_dataset

    try:
        return config_dict(resolve_for_dataset(job, manifest))
    except TrainUsageError as exc:  # e.g. a preset that joins the state, on a dataset without states
        raise UsageError(f"--preset {job.preset} --methods {job.method}: {exc}") from exc


def _absent() -> dict[str, Any]:
    """What a record made before a field existed means by it: the field's default."""
    from trainer.config import TrainConfig, config_dict

    return config_dict(TrainConfig())


def reusable_version(repo: Path, method: str, expected: dict[str, Any], fingerprint: str) -> int | None:
    """The latest version of `method` in `repo` if it was trained as `expected` on the same dataset."""
    from metric.checkpoint import list_versions, read_manifest, version_path

    versions = list_versions(repo, method)
    if not versions:
        return None
    manifest = read_manifest(version_path(repo, method, versions[-1]))
    # Compared on the config's fields: what the trainer records beyond them (e.g. how many processes
    # trained it) says how it ran, not what it learns.
    same = same_training(manifest.training_config, expected, _absent(), LOCATION_FIELDS)
    return versions[-1] if same and manifest.dataset_fingerprint == fingerprint else None


def resumable(job: TrainConfig, expected: dict[str, Any], fingerprint: str) -> bool:
    """Whether the job's run folder holds an interrupted training of the same job, to resume."""
    from trainer.run_state import RESUME_FREE_FIELDS, STATE_JSON

    assert job.out is not None
    try:
        state = json.loads((Path(job.out) / STATE_JSON).read_text())
        return (
            same_training(state["config"], expected, _absent(), RESUME_FREE_FIELDS)
            and state.get("dataset_fingerprint", fingerprint) == fingerprint
            and int(state["step"]) <= int(expected["steps"])
        )
    except (OSError, json.JSONDecodeError, KeyError, TypeError, ValueError):
        return False


def model_record(repo: Path, method: str, reused: bool, train_seconds: float | None) -> dict[str, Any]:
    """The latest version of `method` in `repo`, as the later stages and the report see it."""
    from metric.checkpoint import list_versions, read_manifest, version_path

    version = list_versions(repo, method)[-1]
    manifest = read_manifest(version_path(repo, method, version))
    return {
        "name": method, "version": version, "weights_sha256": manifest.weights_sha256,
        "image_size": manifest.input.image_size, "steps_trained": manifest.steps_trained,
        "reward_transform": manifest.reward_transform,
        "dataset_fingerprint": manifest.dataset_fingerprint, "reused": reused,
        "train_seconds": round(train_seconds, 1) if train_seconds is not None else None,
        "validation_metrics": manifest.validation_metrics,
    }  # fmt: skip
