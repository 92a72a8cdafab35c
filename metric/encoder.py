"""Image encoders whose latent distance is the goal metric.

Every encoder takes raw `uint8 [N, H, W, 3]` frames and normalises inside `forward` (as DrQ-v2's
encoder does), so the service, the trainer and a user's own code feed it the same bytes.
An `EncoderConfig` is plain data: the model repository stores it in the manifest and
`build_encoder` rebuilds the module from it with nothing but this file.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields
from typing import Any, Literal

import torch
from torch import nn

EncoderKind = Literal["conv_softargmax", "pixel"]


@dataclass(frozen=True)
class EncoderConfig:
    """Architecture of an encoder: enough to rebuild it from a manifest."""

    kind: EncoderKind = "conv_softargmax"
    """conv_softargmax: conv stack + spatial soft-argmax (the paper); pixel: raw pixels as the latent."""
    image_size: int = 64
    """Input frames are image_size x image_size RGB."""
    channels: tuple[int, ...] = (32, 32, 32, 32)
    """Filters per conv layer (the paper: four layers of 64)."""
    strides: tuple[int, ...] = (2, 2, 1, 1)
    """Stride per conv layer (the authors' released code uses 2,2,1,1)."""
    kernel_size: int = 5
    """Square conv kernel size (the paper: 5)."""
    norm: Literal["none", "layer"] = "layer"
    """Normalisation after each conv: layer (GroupNorm with one group) keeps feature points spread at init."""
    activation: Literal["relu", "silu"] = "silu"
    """Nonlinearity after each conv."""
    sharpness: float = 10.0
    """Initial soft-argmax sharpness (logits are multiplied by it; learnable)."""
    learn_sharpness: bool = True
    """Whether the soft-argmax sharpness is a trained parameter."""
    head_dim: int = 0
    """Optional linear layer on the feature points (0: none; the VAE uses it for its mean)."""
    point_weights: bool = False
    """Scale each feature point by a fixed weight (a `point_weights` buffer, set after training: trainer.point_weights)."""

    def __post_init__(self) -> None:
        # Manifests are JSON: a value outside a Literal would otherwise build a different network.
        for field, value, allowed in (
            ("kind", self.kind, ("conv_softargmax", "pixel")),
            ("norm", self.norm, ("none", "layer")),
            ("activation", self.activation, ("relu", "silu")),
        ):
            if value not in allowed:
                raise ValueError(f"unknown encoder {field} {value!r} (one of: {', '.join(allowed)})")
        if not 8 <= self.image_size <= 512:
            raise ValueError(f"image_size must be in [8, 512], got {self.image_size}")
        if self.kind == "conv_softargmax":
            if not self.channels or len(self.channels) != len(self.strides):
                raise ValueError("channels and strides must be non-empty and of equal length")
            if min(self.channels) < 1 or min(self.strides) < 1 or self.kernel_size < 1:
                raise ValueError("channels, strides and kernel_size must be positive")
        if self.head_dim < 0:
            raise ValueError(f"head_dim must be >= 0, got {self.head_dim}")
        if self.point_weights and not self.feature_points:
            raise ValueError("point_weights needs a latent of feature points (conv_softargmax, head_dim 0)")

    @property
    def feature_points(self) -> bool:
        """The latent is the (x, y) feature points themselves: no pixels, no linear head mixing them."""
        return self.kind == "conv_softargmax" and not self.head_dim

    @property
    def latent_dim(self) -> int:
        if self.kind == "pixel":
            return self.image_size * self.image_size * 3
        return self.head_dim or 2 * self.channels[-1]

    def to_dict(self) -> dict[str, Any]:
        data = asdict(self)
        data["channels"] = list(self.channels)
        data["strides"] = list(self.strides)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> EncoderConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"unknown encoder config fields {unknown}")
        values = dict(data)
        for key in ("channels", "strides"):
            if key in values:
                values[key] = tuple(int(v) for v in values[key])
        return cls(**values)


def normalize_images(images: torch.Tensor) -> torch.Tensor:
    """uint8 NHWC in [0, 255] -> float NCHW in [-0.5, 0.5]."""
    if images.dtype != torch.uint8:
        raise TypeError(f"images must be uint8, got {images.dtype}")
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be [N, H, W, 3], got {tuple(images.shape)}")
    return images.permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)


class SpatialSoftArgmax(nn.Module):
    """Expected (x, y) image position of each channel's softmax: the feature points of Levine et al."""

    def __init__(self, sharpness: float, learnable: bool) -> None:
        super().__init__()
        log_sharpness = torch.tensor(float(sharpness)).log()
        self.log_sharpness = nn.Parameter(log_sharpness, requires_grad=learnable)

    def forward(self, features: torch.Tensor) -> torch.Tensor:
        n, c, h, w = features.shape
        logits = features.flatten(2) * self.log_sharpness.exp()
        attention = torch.softmax(logits, dim=-1).view(n, c, h, w)
        ys = torch.linspace(-1.0, 1.0, h, device=features.device, dtype=attention.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=features.device, dtype=attention.dtype)
        x = (attention.sum(dim=2) * xs).sum(dim=-1)
        y = (attention.sum(dim=3) * ys).sum(dim=-1)
        return torch.stack((x, y), dim=-1).flatten(1)  # [N, 2C]: x0, y0, x1, y1, ...


class ConvSoftArgmaxEncoder(nn.Module):
    """The paper's encoder f: conv layers then spatial soft-argmax feature points."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config
        layers: list[nn.Module] = []
        in_ch = 3
        for out_ch, stride in zip(config.channels, config.strides, strict=True):
            layers.append(
                nn.Conv2d(in_ch, out_ch, config.kernel_size, stride, padding=config.kernel_size // 2)
            )
            if config.norm == "layer":
                layers.append(nn.GroupNorm(1, out_ch))
            layers.append(nn.SiLU() if config.activation == "silu" else nn.ReLU())
            in_ch = out_ch
        # The last nonlinearity would clip the logits the soft-argmax sees; keep the conv's raw output.
        self.convs = nn.Sequential(*layers[:-1])
        self.softargmax = SpatialSoftArgmax(config.sharpness, config.learn_sharpness)
        self.head = nn.Linear(2 * in_ch, config.head_dim) if config.head_dim else nn.Identity()
        self.point_weights: torch.Tensor | None
        if config.point_weights:
            # A buffer, so the weights file (and its sha256) holds the weights with the rest of f.
            self.register_buffer("point_weights", torch.ones(in_ch))
        else:
            self.point_weights = None

    def feature_maps(self, images: torch.Tensor) -> torch.Tensor:
        return self.convs(normalize_images(images))

    def points(self, images: torch.Tensor) -> torch.Tensor:
        """The (x, y) feature points [B, 2C], weighted where the version has point weights; before the head."""
        points = self.softargmax(self.feature_maps(images))
        if self.point_weights is not None:
            # unflatten, not view(len(points), ...): a Python int from the shape would fix the batch size
            # of an ONNX export (metric/onnx_export.py); the values are the same.
            points = (points.unflatten(-1, (-1, 2)) * self.point_weights[:, None]).flatten(1)
        return points

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.head(self.points(images))


class PixelEncoder(nn.Module):
    """Pixels in [0, 1] as the latent: the paper's pixel-distance baseline, served like any model."""

    def __init__(self, config: EncoderConfig) -> None:
        super().__init__()
        self.config = config

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return normalize_images(images).add_(0.5).flatten(1)


def build_encoder(config: EncoderConfig) -> nn.Module:
    if config.kind == "pixel":
        return PixelEncoder(config)
    return ConvSoftArgmaxEncoder(config)


def check_images(images: torch.Tensor, image_size: int) -> None:
    """Raise ValueError naming what is wrong with a batch of frames for an encoder of `image_size`."""
    if images.dtype != torch.uint8:
        raise ValueError(f"images must be uint8, got {images.dtype}")
    expected = (image_size, image_size, 3)
    if images.ndim != 4 or tuple(images.shape[1:]) != expected:
        raise ValueError(f"images must be [N, {image_size}, {image_size}, 3], got {list(images.shape)}")
