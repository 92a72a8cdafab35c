"""One small model repository, a tiny dataset folder and the real service for the console tests.

Three models, all 32x32 inputs: reacher (the default; version 2 names the dataset and a split in its
manifest, version 3 is refused at load), weighted (feature points with fixed weights, one of them 0) and pixels (no points)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from metric.checkpoint import WEIGHTS as WEIGHTS_FILE
from metric.checkpoint import save_version, version_path
from metric.encoder import EncoderConfig, build_encoder
from sim.dataset import Dataset, DatasetWriter, write_shard
from tests.utils.service import CONFIG, MODEL, SIZE, Server, add_version, running, settings_for

EPISODES, LENGTH = 6, 3  # 6 episodes of 4 frames
SPLIT = {"val_fraction": 0.34, "split_seed": 3}  # 2 held-out episodes: 8 frames
WEIGHTS = (0.0, 0.5, 1.0, 2.0, 1.0, 1.0, 1.0, 1.0)
MODELS = [MODEL, "weighted", "pixels"]


def scenes(count: int, seed: int) -> np.ndarray:
    """Frames with a few bright squares on a dark field, so feature points have something to find."""
    rng = np.random.default_rng(seed)
    out = np.full((count, SIZE, SIZE, 3), 30, np.uint8)
    for frame in out:
        for _ in range(3):
            y, x = rng.integers(0, SIZE - 6, 2)
            frame[y : y + 6, x : x + 6] = rng.integers(120, 256, 3)
    return out


def write_dataset(root: Path) -> Path:
    with DatasetWriter(root / "tiny") as writer:
        images = scenes(EPISODES * (LENGTH + 1), 1).reshape(EPISODES, LENGTH + 1, SIZE, SIZE, 3)
        arrays = {
            "images": images,
            "actions": np.zeros((EPISODES, LENGTH, 2), np.float32),
            "states": np.zeros((EPISODES, LENGTH + 1, 4), np.float32),
        }
        writer.add(write_shard(writer.staging, 0, arrays))
        return writer.commit({"env": "test", "length": LENGTH, "image_size": SIZE, "seed": 0})


@pytest.fixture(scope="package")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Dataset:
    return Dataset.open(write_dataset(tmp_path_factory.mktemp("data")))


@pytest.fixture(scope="package")
def repo(tmp_path_factory: pytest.TempPathFactory, dataset: Dataset) -> Path:
    repo = tmp_path_factory.mktemp("ui") / "models"
    add_version(repo, seed=0)
    add_version(repo, seed=1, training_config=dict(SPLIT), dataset_fingerprint=dataset.fingerprint)
    # Version 3 fails its sha256 check at load: the service keeps 2 active and lists 3 as refused.
    weights = version_path(repo, MODEL, add_version(repo, seed=2)) / WEIGHTS_FILE
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    weighted = EncoderConfig(image_size=SIZE, channels=CONFIG.channels, point_weights=True)
    torch.manual_seed(2)
    encoder = build_encoder(weighted)
    encoder.point_weights.copy_(torch.tensor(WEIGHTS))
    save_version(repo, "weighted", encoder, weighted, method="dpn")
    pixels = EncoderConfig(kind="pixel", image_size=SIZE)
    save_version(repo, "pixels", build_encoder(pixels), pixels, method="pixel", reward_reduction="mean")
    return repo


@pytest.fixture(scope="package")
def server(repo: Path, dataset: Dataset) -> Iterator[Server]:
    with running(settings_for(repo, model=MODELS, inspect_data=dataset.path)) as handle:
        yield handle
