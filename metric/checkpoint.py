"""The model repository: versioned encoder checkpoints, like Triton's model repository.

    models/<name>/<version>/encoder.safetensors   weights only (never a pickle)
    models/<name>/<version>/manifest.json         what rebuilds and describes them, with their sha256

A version is staged in a hidden folder and renamed into place, so a reader never sees half of one.
Loading verifies the hash, the architecture and the weights' shapes, and refuses anything else.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import shutil
import time
import uuid
from pathlib import Path
from typing import Any, NamedTuple

import torch
from pydantic import BaseModel, Field, ValidationError
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from metric.digest import sha256_file
from metric.encoder import EncoderConfig, build_encoder
from metric.reward import EXPORT_TRANSFORM, HUBER_DELTA, Reduction, RewardTransform

FORMAT_VERSION = 1
WEIGHTS = "encoder.safetensors"
MANIFEST = "manifest.json"
LAST_SAVED = ".last-saved"  # in a model folder: the highest version number save_version gave out

log = logging.getLogger("dpn.checkpoint")


class CheckpointError(Exception):
    """A version that must not be served; the message says which file and why."""


class InputSpec(BaseModel):
    image_size: int
    channels: int = 3
    dtype: str = "uint8"
    layout: str = "NHWC"
    normalization: str = "x / 255 - 0.5, inside the encoder"


class Manifest(BaseModel):
    """Everything a reader needs to rebuild, verify and describe one encoder version."""

    format_version: int = FORMAT_VERSION
    name: str
    version: int = Field(ge=1)
    method: str
    architecture: dict[str, Any]
    input: InputSpec
    latent_dim: int = Field(ge=1)
    huber_delta: float = Field(default=HUBER_DELTA, gt=0)
    reward_reduction: Reduction = "sum"
    # "paper" when absent: manifests written before the field existed were served -exp(d), and a
    # pinned version must keep its numbers. save_version writes EXPORT_TRANSFORM (metric/reward.py).
    reward_transform: RewardTransform = "paper"
    created_at: str
    dataset_fingerprint: str | None = None
    steps_trained: int = 0
    validation_metrics: dict[str, float] = Field(default_factory=dict)
    training_config: dict[str, Any] = Field(default_factory=dict)
    weights_sha256: str

    def encoder_config(self) -> EncoderConfig:
        return EncoderConfig.from_dict(self.architecture)


class LoadedModel(NamedTuple):
    encoder: nn.Module
    manifest: Manifest
    path: Path


def list_models(repo: Path) -> list[str]:
    repo = Path(repo)
    if not repo.is_dir():
        return []
    return sorted(p.name for p in repo.iterdir() if p.is_dir() and not p.name.startswith("."))


def list_versions(repo: Path, name: str) -> list[int]:
    """Versions present for `name`, ascending; staging folders and stray names are not versions."""
    folder = Path(repo) / name
    if not folder.is_dir():
        return []
    return sorted(
        int(p.name) for p in folder.iterdir() if p.is_dir() and p.name.isdigit() and int(p.name) > 0
    )


def files_signature(folder: Path) -> tuple[tuple[str, int, int], ...]:
    """(name, size, mtime_ns) of the files in a version folder: changes when any is rewritten; ()
    if it cannot be read."""
    try:
        stats = [(p.name, p.stat()) for p in Path(folder).iterdir() if p.is_file()]
    except OSError:
        return ()
    return tuple(sorted((name, st.st_size, st.st_mtime_ns) for name, st in stats))


def version_path(repo: Path, name: str, version: int) -> Path:
    return Path(repo) / name / str(version)


def save_version(
    repo: Path,
    name: str,
    encoder: nn.Module,
    config: EncoderConfig,
    method: str,
    **fields: Any,
) -> Manifest:
    """Write `encoder` as the next version of `name`; returns its manifest.

    `fields` fill the remaining manifest entries (dataset_fingerprint, steps_trained,
    validation_metrics, training_config, huber_delta, reward_reduction, reward_transform: the
    served reward, EXPORT_TRANSFORM unless given).
    """
    fields.setdefault("reward_transform", EXPORT_TRANSFORM)
    if not name or "/" in name or name.startswith("."):
        raise ValueError(f"invalid model name {name!r}")
    folder = Path(repo) / name
    folder.mkdir(parents=True, exist_ok=True)
    staging = folder / f".staging-{uuid.uuid4().hex}"
    staging.mkdir()
    try:
        state = {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()}
        save_file(state, str(staging / WEIGHTS))
        while True:
            version = max((list_versions(repo, name) or [0])[-1], _last_saved(folder)) + 1
            manifest = Manifest(
                name=name,
                version=version,
                method=method,
                architecture=config.to_dict(),
                input=InputSpec(image_size=config.image_size),
                latent_dim=config.latent_dim,
                created_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                weights_sha256=sha256_file(staging / WEIGHTS),
                **fields,
            )
            (staging / MANIFEST).write_text(manifest.model_dump_json(indent=2) + "\n")
            try:
                # rename() refuses an existing target: two writers racing for one number both survive.
                os.rename(staging, version_path(repo, name, version))
                break
            except OSError:
                if not version_path(repo, name, version).exists():
                    raise
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    try:  # the version is out already: failing to note its number must not fail the save
        _record_saved(folder, version)
    except OSError as exc:
        log.warning("%s: could not record version %d in %s (%s)", folder, version, LAST_SAVED, exc)
    return manifest


def _last_saved(folder: Path) -> int:
    """The highest number save_version handed out here: numbers are never reused, so a version
    removed after a rollback can't come back under its number with other weights."""
    try:
        return int((folder / LAST_SAVED).read_text())
    except (OSError, ValueError):
        return 0


def _record_saved(folder: Path, version: int) -> None:
    # Under a lock on the model folder itself: two writers comparing and replacing at once could
    # move the mark backwards.
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        if version > _last_saved(folder):
            tmp = folder / f"{LAST_SAVED}.{uuid.uuid4().hex}"
            tmp.write_text(f"{version}\n")
            os.replace(tmp, folder / LAST_SAVED)
    finally:
        os.close(fd)  # closing releases the lock


def shown(path: Path) -> str:
    """`path` as <name>/<version>/<file>: refusal reasons reach clients (409s, /v1/models), and the
    server's own folders are none of their business."""
    return "/".join(Path(path).parts[-3:])


def read_manifest(path: Path) -> Manifest:
    manifest_path = Path(path) / MANIFEST
    where_file = shown(manifest_path)
    try:
        raw = json.loads(manifest_path.read_text())
    except FileNotFoundError as exc:
        raise CheckpointError(f"{where_file}: missing") from exc
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CheckpointError(f"{where_file}: not valid JSON ({exc})") from exc
    try:
        manifest = Manifest.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"])
        raise CheckpointError(f"{where_file}: field {where!r}: {first['msg']}") from exc
    if manifest.format_version != FORMAT_VERSION:
        raise CheckpointError(f"{where_file}: format_version {manifest.format_version} is not supported")
    return manifest


def load_version(path: Path, device: str | torch.device = "cpu") -> LoadedModel:
    """Rebuild and verify one version folder; raises CheckpointError for anything unservable."""
    path = Path(path)
    manifest = read_manifest(path)
    if path.name.isdigit() and int(path.name) != manifest.version:
        # Served under its folder's number, it would answer pinned requests for another version.
        raise CheckpointError(
            f"{shown(path / MANIFEST)}: says version {manifest.version} but its folder is version {path.name}"
        )
    weights = path / WEIGHTS
    if not weights.is_file():
        raise CheckpointError(f"{shown(weights)}: missing")
    if sha256_file(weights) != manifest.weights_sha256:
        raise CheckpointError(f"{shown(weights)}: sha256 does not match the manifest (truncated or altered)")
    try:
        config = manifest.encoder_config()
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"{shown(path / MANIFEST)}: unknown architecture ({exc})") from exc
    if config.latent_dim != manifest.latent_dim:
        raise CheckpointError(
            f"{shown(path / MANIFEST)}: latent_dim {manifest.latent_dim} disagrees with the architecture's "
            f"{config.latent_dim}"
        )
    if config.image_size != manifest.input.image_size:
        raise CheckpointError(f"{shown(path / MANIFEST)}: input.image_size disagrees with the architecture")
    try:
        # safetensors parses a fixed header and raw tensors: a pickle (or any other format) fails here.
        state = load_file(str(weights), device="cpu")
    except (SafetensorError, OSError, ValueError) as exc:
        raise CheckpointError(f"{shown(weights)}: not a safetensors file ({exc})") from exc
    encoder = build_encoder(config)
    try:
        encoder.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{shown(weights)}: weights do not fit the architecture ({exc})") from exc
    encoder.eval().to(device)
    for p in encoder.parameters():
        p.requires_grad_(False)
    return LoadedModel(encoder=encoder, manifest=manifest, path=path)
