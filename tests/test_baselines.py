"""The paper's baselines: each loss falls, exports load back exactly, pixel distance by hand."""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from metric.checkpoint import load_version, save_version, version_path
from metric.encoder import EncoderConfig
from metric.reward import distance
from trainer.baselines import METHODS, VAE, InverseModel, PixelDistance
from trainer.config import PRESETS, TrainConfig
from trainer.methods import Batch, Method, build_method

SIZE = 16
ENCODER = EncoderConfig(image_size=SIZE, channels=(8, 8), strides=(2, 1))


def blob_episodes(episodes: int = 24, length: int = 6, seed: int = 0) -> dict[str, np.ndarray]:
    """A bright blob that each action moves: the action is recoverable from the two frames around it."""
    rng = np.random.default_rng(seed)
    actions = rng.uniform(-1, 1, (episodes, length, 2)).astype(np.float32)
    pos = np.empty((episodes, length + 1, 2), np.float32)
    pos[:, 0] = rng.uniform(-0.5, 0.5, (episodes, 2))
    for t in range(length):
        pos[:, t + 1] = np.clip(pos[:, t] + 0.25 * actions[:, t], -0.8, 0.8)
    grid = np.linspace(-1, 1, SIZE)
    gx = np.exp(-((grid[None, None, None, :] - pos[..., 0, None, None]) ** 2) / 0.03)
    gy = np.exp(-((grid[None, None, :, None] - pos[..., 1, None, None]) ** 2) / 0.03)
    blob = (255 * gx * gy).astype(np.uint8)
    images = np.stack([blob, blob // 2, 255 - blob], axis=-1)
    return {"images": images, "actions": actions, "states": pos.copy(), "true_pos": pos[:, :, None, :]}


def batch_of(episodes: dict[str, np.ndarray], horizon: int, n: int, seed: int) -> Batch:
    rng = np.random.default_rng(seed)
    ep = rng.integers(len(episodes["actions"]), size=n)
    t = rng.integers(episodes["actions"].shape[1] - horizon + 1, size=n)
    steps = t[:, None] + np.arange(horizon)
    return Batch(
        obs_start=torch.from_numpy(episodes["images"][ep, t]),
        actions=torch.from_numpy(episodes["actions"][ep[:, None], steps]),
        obs_end=torch.from_numpy(episodes["images"][ep, t + horizon]),
        state_start=torch.from_numpy(episodes["states"][ep, t]),
        state_end=torch.from_numpy(episodes["states"][ep, t + horizon]),
    )


def config(**overrides: Any) -> TrainConfig:
    return dataclasses.replace(PRESETS["tiny"], **{"encoder": ENCODER, "lr": 3e-3, **overrides})


def train(method: Method, episodes: dict[str, np.ndarray], horizon: int, steps: int) -> list[float]:
    torch.manual_seed(0)
    opt = torch.optim.Adam(method.parameters(), lr=3e-3)
    losses = []
    for step in range(steps):
        loss, _ = method.loss(batch_of(episodes, horizon, 32, seed=step))
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    return losses


@pytest.fixture(scope="module", autouse=True)
def one_thread() -> Iterator[None]:
    # Two threads per test process oversubscribe the shared cores; one is 3-5x faster here.
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def episodes() -> dict[str, np.ndarray]:
    return blob_episodes()


@pytest.mark.parametrize("horizon", [1, 3])
def test_inverse_model_beats_the_mean_action_floor_in_every_dim(
    episodes: dict[str, np.ndarray], horizon: int
) -> None:
    torch.manual_seed(0)
    model = InverseModel(config(horizon=horizon), action_dim=2, horizon=horizon)
    losses = train(model, episodes, horizon, steps=80)
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:5])
    held_out = batch_of(blob_episodes(episodes=8, seed=1), horizon, 256, seed=99)
    assert {"action_mse_d0", "action_mse_d1", "forward_loss", "consistency_loss"} <= set(
        model.validate(held_out)
    )
    with torch.no_grad():
        pred = model.predict_actions(model.encoder(held_out.obs_start), model.encoder(held_out.obs_end))
    assert pred.shape == (256, horizon, 2)
    # The end frames only reveal the summed displacement, so the sum over the segment is what must be
    # learned; its floor is the variance of the sum (what predicting the mean scores).
    true_sum, pred_sum = held_out.actions.sum(1), pred.sum(1)
    mse = (pred_sum - true_sum).pow(2).mean(0)
    floor = true_sum.var(0)
    assert (mse < 0.6 * floor).all(), (mse, floor)


def test_vae_loss_falls_and_decoder_reconstructs_image_shape(episodes: dict[str, np.ndarray]) -> None:
    torch.manual_seed(0)
    vae = VAE(config(), action_dim=2, horizon=1)
    losses = train(vae, episodes, 1, steps=25)
    assert np.mean(losses[-5:]) < 0.7 * np.mean(losses[:3])
    images = torch.from_numpy(episodes["images"][0])
    mean, logvar = vae.posterior(images)
    assert mean.shape == logvar.shape == (len(images), ENCODER.latent_dim)
    assert vae.decoder(mean).shape == (len(images), 3, SIZE, SIZE)
    # Sizes that are no multiple of 4 are cropped back to the input size.
    odd = VAE(config(encoder=dataclasses.replace(ENCODER, image_size=18)), 2, 1)
    assert odd.decoder(torch.zeros(2, ENCODER.latent_dim)).shape == (2, 3, 18, 18)
    # The exported encoder is the mean path alone.
    torch.testing.assert_close(vae.encoder(images), mean)
    assert vae.encoder_config.head_dim == ENCODER.latent_dim


@pytest.mark.parametrize("name", ["inverse", "vae"])
def test_exported_encoder_loads_back_with_identical_embeddings(
    name: str, episodes: dict[str, np.ndarray], tmp_path: Path
) -> None:
    torch.manual_seed(1)
    method = build_method(name, config(), 2, 1)
    train(method, episodes, 1, steps=3)
    manifest = save_version(
        tmp_path,
        name,
        method.encoder,
        method.encoder_config,
        method=name,
        reward_reduction=method.reward_reduction,
    )
    loaded = load_version(version_path(tmp_path, name, manifest.version))
    images = torch.from_numpy(episodes["images"][1])
    method.eval()
    with torch.no_grad():
        assert torch.equal(loaded.encoder(images), method.encoder(images))


def test_pixel_needs_no_training_and_its_distance_is_a_hand_computation(
    episodes: dict[str, np.ndarray], tmp_path: Path
) -> None:
    pixel = build_method("pixel", config(), 2, 1)
    assert isinstance(pixel, PixelDistance)
    assert not pixel.trainable and pixel.reward_reduction == "mean"
    assert list(pixel.parameters()) == []
    with pytest.raises(RuntimeError, match="nothing to train"):
        pixel.loss(batch_of(episodes, 1, 2, seed=0))
    manifest = save_version(
        tmp_path, "pixel", pixel.encoder, pixel.encoder_config, method="pixel", reward_reduction="mean"
    )
    loaded = load_version(version_path(tmp_path, "pixel", manifest.version))
    a = episodes["images"][0, 0]
    b = 255 - a  # pixels far apart and near alike: both branches of the Huber loss
    emb = loaded.encoder(torch.from_numpy(np.stack([a, b])))
    got = distance(emb[:1], emb[1], manifest.huber_delta, manifest.reward_reduction)
    diff = np.abs(a.astype(np.float64) - b.astype(np.float64)) / 255.0
    delta = manifest.huber_delta
    expected = np.mean(np.where(diff <= delta, 0.5 * diff**2, delta * diff - 0.5 * delta**2))
    assert (diff > delta).any() and (diff <= delta).any()
    assert float(got) == pytest.approx(expected, rel=1e-5)


def test_registry_names_every_baseline() -> None:
    assert set(METHODS) == {"inverse", "vae", "pixel"}
