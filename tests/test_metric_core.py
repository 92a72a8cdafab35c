"""The encoder and the reward formula of the shared core."""

from __future__ import annotations

import pytest
import torch

from metric.encoder import EncoderConfig, build_encoder, check_images
from metric.reward import MAX_EXPONENT, distance, huber, reward, reward_from_distance


def test_huber_matches_the_paper() -> None:
    x = torch.tensor([0.0, 0.5, -0.85, 1.0, -3.0])
    delta = 0.85
    expected = torch.tensor([0.0, 0.125, 0.36125, delta * 1.0 - 0.5 * delta**2, delta * 3.0 - 0.5 * delta**2])
    assert torch.allclose(huber(x, delta), expected)


def test_reward_is_minus_exp_of_summed_huber() -> None:
    goal = torch.zeros(3)
    obs = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.2, 2.0]])
    d = distance(obs, goal)
    assert d[0] == 0 and torch.isclose(d[1], huber(obs[1]).sum())
    assert torch.allclose(reward(obs, goal), -torch.exp(d))
    assert reward(obs[:1], goal).item() == -1.0  # at the goal the reward is its maximum, -1


def test_neg_distance_is_minus_the_same_summed_huber() -> None:
    goal = torch.zeros(3)
    obs = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.2, 2.0], [30.0, -40.0, 90.0]])
    d = distance(obs, goal)
    assert torch.equal(reward(obs, goal, transform="neg-distance"), -d)  # no cap: it cannot overflow
    assert torch.equal(reward_from_distance(d, "paper"), reward(obs, goal))
    with pytest.raises(ValueError, match="one of neg-distance, paper"):
        reward_from_distance(d, "exp")  # type: ignore[arg-type]


def test_reward_never_overflows() -> None:
    far = torch.full((1, 4000), 10.0)
    r = reward(far, torch.zeros(4000))
    assert torch.isfinite(r).all() and r.item() == pytest.approx(
        -torch.exp(torch.tensor(MAX_EXPONENT)).item()
    )


def test_mean_reduction_averages() -> None:
    obs = torch.tensor([[1.0, 0.0]])
    assert distance(obs, torch.zeros(2), reduction="mean") == pytest.approx(
        huber(torch.tensor(1.0)).item() / 2
    )


@pytest.mark.parametrize("norm", ["none", "layer"])
def test_conv_encoder_gives_spread_feature_points(norm: str) -> None:
    torch.manual_seed(0)
    cfg = EncoderConfig(image_size=32, channels=(8, 8, 8, 8), norm=norm)  # type: ignore[arg-type]
    enc = build_encoder(cfg)
    images = torch.randint(0, 256, (6, 32, 32, 3), dtype=torch.uint8)
    z = enc(images)
    assert z.shape == (6, cfg.latent_dim) == (6, 16)
    assert z.abs().max() <= 1.0
    if norm == "layer":
        # The failure the issue measured: feature points of every image at the centre (std ~5e-5).
        assert z.std(dim=0).mean() > 0.05


def test_pixel_encoder_is_pixels() -> None:
    cfg = EncoderConfig(kind="pixel", image_size=8)
    images = torch.full((2, 8, 8, 3), 255, dtype=torch.uint8)
    assert torch.allclose(build_encoder(cfg)(images), torch.ones(2, 192))


def test_config_round_trip_and_validation() -> None:
    cfg = EncoderConfig(image_size=48, channels=(16, 16), strides=(2, 1), head_dim=10)
    assert EncoderConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(ValueError, match="unknown encoder config fields"):
        EncoderConfig.from_dict({**cfg.to_dict(), "depth": 3})
    with pytest.raises(ValueError, match="equal length"):
        EncoderConfig(channels=(8, 8), strides=(2,))
    with pytest.raises(ValueError, match="unknown encoder kind"):
        EncoderConfig(kind="resnet")  # type: ignore[arg-type]
    # A manifest naming an activation or norm we do not build must not load as ReLU / no norm.
    with pytest.raises(ValueError, match="unknown encoder activation 'gelu'"):
        EncoderConfig.from_dict({**cfg.to_dict(), "activation": "gelu"})
    with pytest.raises(ValueError, match="unknown encoder norm 'batch'"):
        EncoderConfig.from_dict({**cfg.to_dict(), "norm": "batch"})


def test_check_images_names_the_problem() -> None:
    with pytest.raises(ValueError, match="uint8"):
        check_images(torch.zeros(1, 8, 8, 3), 8)
    with pytest.raises(ValueError, match=r"\[N, 8, 8, 3\]"):
        check_images(torch.zeros(1, 9, 8, 3, dtype=torch.uint8), 8)
