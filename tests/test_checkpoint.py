"""The model repository: version numbering, round trips, and every refused-checkpoint case."""

from __future__ import annotations

import json
import pickle
from pathlib import Path

import pytest
import torch

from metric.checkpoint import (
    MANIFEST,
    WEIGHTS,
    CheckpointError,
    list_models,
    list_versions,
    load_version,
    read_manifest,
    save_version,
    version_path,
)
from metric.encoder import EncoderConfig, build_encoder

CONFIG = EncoderConfig(image_size=16, channels=(4, 4), strides=(2, 1))


@pytest.fixture
def repo(tmp_path: Path) -> Path:
    torch.manual_seed(0)
    save_version(tmp_path, "reach", build_encoder(CONFIG), CONFIG, method="dpn", steps_trained=7)
    return tmp_path


def frames(n: int = 5) -> torch.Tensor:
    return torch.randint(
        0, 256, (n, 16, 16, 3), dtype=torch.uint8, generator=torch.Generator().manual_seed(1)
    )


def test_versions_count_up_and_ignore_staging(repo: Path) -> None:
    (repo / "reach" / ".staging-leftover").mkdir()
    (repo / "reach" / "notes").mkdir()
    second = save_version(repo, "reach", build_encoder(CONFIG), CONFIG, method="dpn")
    assert second.version == 2
    assert list_versions(repo, "reach") == [1, 2]
    assert list_models(repo) == ["reach"]
    assert list_versions(repo, "absent") == []


def test_round_trip_gives_identical_embeddings(tmp_path: Path) -> None:
    encoder = build_encoder(CONFIG).eval()
    manifest = save_version(tmp_path, "m", encoder, CONFIG, method="vae", validation_metrics={"loss": 1.5})
    loaded = load_version(version_path(tmp_path, "m", manifest.version))
    with torch.no_grad():
        assert torch.equal(loaded.encoder(frames()), encoder(frames()))
    assert loaded.manifest.method == "vae"
    assert loaded.manifest.validation_metrics == {"loss": 1.5}


def test_manifest_alone_rebuilds_the_encoder(repo: Path) -> None:
    manifest = read_manifest(version_path(repo, "reach", 1))
    assert manifest.encoder_config() == CONFIG
    assert manifest.latent_dim == CONFIG.latent_dim == 8
    assert manifest.input.image_size == 16
    assert len(manifest.weights_sha256) == 64


def _corrupt(path: Path, how: str) -> None:
    weights, manifest_path = path / WEIGHTS, path / MANIFEST
    manifest = json.loads(manifest_path.read_text())
    if how == "truncated":
        weights.write_bytes(weights.read_bytes()[:-10])
    elif how == "hash_mismatch":
        manifest["weights_sha256"] = "0" * 64
    elif how == "pickle":
        # A pickle whose hash is "right": the format check must refuse it, not the hash.
        weights.write_bytes(pickle.dumps({"convs.0.weight": torch.zeros(1)}))
        from metric.checkpoint import sha256_file

        manifest["weights_sha256"] = sha256_file(weights)
    elif how == "unknown_architecture":
        manifest["architecture"]["kind"] = "transformer"
    elif how == "architecture_mismatch":
        manifest["architecture"]["channels"] = [4, 6]
        manifest["latent_dim"] = 12
    elif how == "bad_manifest":
        manifest_path.write_text("{not json")
        return
    elif how == "missing_field":
        del manifest["weights_sha256"]
    elif how == "missing_weights":
        weights.unlink()
    elif how == "other_version":
        manifest["version"] = 2  # in folder 1: it would answer pinned requests for version 1
    manifest_path.write_text(json.dumps(manifest))


@pytest.mark.parametrize(
    ("how", "message"),
    [
        ("truncated", "sha256"),
        ("hash_mismatch", "sha256"),
        ("pickle", "not a safetensors file"),
        ("unknown_architecture", "unknown architecture"),
        ("architecture_mismatch", "do not fit"),
        ("bad_manifest", "not valid JSON"),
        ("missing_field", "weights_sha256"),
        ("missing_weights", "missing"),
        ("other_version", "says version 2 but its folder is version 1"),
    ],
)
def test_bad_checkpoints_are_refused(repo: Path, how: str, message: str) -> None:
    path = version_path(repo, "reach", 1)
    _corrupt(path, how)
    with pytest.raises(CheckpointError, match=message) as refused:
        load_version(path)
    # Refusal reasons reach clients (409s, /v1/models): the file by its place in the repository only.
    assert str(repo) not in str(refused.value) and str(refused.value).startswith("reach/1/")


def test_the_served_reward_transform_is_in_the_manifest(tmp_path: Path) -> None:
    new = save_version(tmp_path, "m", build_encoder(CONFIG), CONFIG, method="dpn")
    paper = save_version(tmp_path, "m", build_encoder(CONFIG), CONFIG, method="dpn", reward_transform="paper")
    assert (new.reward_transform, paper.reward_transform) == ("neg-distance", "paper")
    # A manifest from before the field was served -exp(d): read without it, it keeps "paper".
    path = version_path(tmp_path, "m", new.version)
    raw = json.loads((path / MANIFEST).read_text())
    assert raw["reward_transform"] == "neg-distance"
    del raw["reward_transform"]
    (path / MANIFEST).write_text(json.dumps(raw))
    assert load_version(path).manifest.reward_transform == "paper"
    raw["reward_transform"] = "exp"
    (path / MANIFEST).write_text(json.dumps(raw))
    with pytest.raises(CheckpointError, match="field 'reward_transform'"):
        load_version(path)


def test_invalid_names_are_refused(tmp_path: Path) -> None:
    for name in ("", "a/b", ".hidden"):
        with pytest.raises(ValueError, match="invalid model name"):
            save_version(tmp_path, name, build_encoder(CONFIG), CONFIG, method="dpn")
